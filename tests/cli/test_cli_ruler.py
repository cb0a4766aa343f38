"""The ruler from the command line on a small simulated set: calibrate, measure, refusals, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from endo3d.cli.main import app
from endo3d.io.images import read_image, write_png

runner = CliRunner()


@pytest.fixture(scope="module")
def calibrated(ruler_calibration):
    root, s, sysj, out = ruler_calibration
    return s, sysj, out


def test_calibrate_writes_system_and_report(calibrated):
    s, sysj, out = calibrated
    data = json.loads(sysj.read_text())
    assert data["kind"] == "endo3d-system" and data["version"] == 1
    assert data["camera"]["model"] == "fisheye"
    assert data["camera"]["rms_px"] < 0.15
    assert set(data["stripes"][0]["heldout_rms_mm"]) >= {"plane", "spline"}
    assert data["stripes"][0]["spline"] is not None
    lo, hi = data["depth_range_mm"]
    assert 10 < lo < 25 and 40 < hi < 60
    assert data["laser"]["channel_weights"][0] > 0.5  # a red laser, found from the images
    rep = sysj.with_name("system_report")
    assert (rep / "index.html").exists() and list(rep.glob("*.png"))
    assert "reprojection RMS" in out


def test_measure_a_polyp_and_a_distance(calibrated, tmp_path):
    s, sysj, _ = calibrated
    frame = s / "scenes" / "polyp_cap_8mm" / "pattern.png"
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(frame), "--polyp", "--json",
                            "--overlay", str(tmp_path / "ov")])
    assert r.exit_code == 0, r.output
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["refused"] is None and rec["polyp"]["found"]
    assert abs(rec["polyp"]["size_mm"] - 8.0) < 0.8
    assert rec["uncertainty_mm"] > 0
    assert list((tmp_path / "ov").glob("*.png"))
    assert rec["distance_mm"] == pytest.approx(rec["polyp"]["size_mm"])
    # a distance between two points on the line, clicked a little off it (snapped)
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(frame), "--from", "510,240", "--to", "508,330",
                            "--json"])
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    assert m["refused"] is None and 2.0 < m["distance_mm"] < 9.0
    # the surface is at least as long as the chord, within the along-surface answer's uncertainty
    assert m["along_surface_mm"] >= m["distance_mm"] - 2 * m["along_surface_uncertainty_mm"]
    assert abs(m["from_px"][1] - 240) < 1.5 and abs(m["to_px"][1] - 330) < 1.5


def test_several_frames_in_one_call(calibrated):
    s, sysj, _ = calibrated
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(s / "scenes"), "--from", "480,200",
                            "--to", "480,300", "--json"])
    lines = [json.loads(x) for x in r.stdout.strip().splitlines()]
    assert len(lines) == 2  # two pattern frames (white frames are not measured)


def test_refusals_exit_non_zero(calibrated, tmp_path):
    s, sysj, _ = calibrated
    frame = s / "scenes" / "plane_30mm" / "pattern.png"
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(frame), "--from", "10,10", "--to", "50,50", "--json"])
    assert r.exit_code == 1
    rec = json.loads(r.stdout)
    assert rec["distance_mm"] is None and "px from the laser line" in rec["refused"]
    # a pattern frame with no line
    dark = tmp_path / "dark.png"
    write_png(dark, np.zeros((540, 960, 3), np.uint8))
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(dark), "--from", "10,10", "--to", "50,50"])
    assert r.exit_code == 1 and "no laser line found" in r.output
    assert "mm" not in r.stdout
    # the white-light frame of a textured scene (the laser off): no line either, in words
    white = s / "scenes" / "polyp_cap_8mm" / "white.png"
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(white), "--polyp", "--json"])
    rec = json.loads(r.stdout)
    assert r.exit_code == 1 and rec["refused"] == "no laser line found"
    assert rec["polyp"]["reason"] == "no laser line found"
    from endo3d.io.system import load_system
    from endo3d.video.process import make_processor

    res = make_processor(load_system(sysj)).process(read_image(white))
    assert res.record["refused"] == "no laser line found" and res.record["ruler"]["n_points"] == 0


def test_bad_inputs(calibrated, tmp_path):
    s, sysj, _ = calibrated
    frame = s / "scenes" / "plane_30mm" / "pattern.png"
    small = tmp_path / "small.png"
    write_png(small, read_image(frame)[::2, ::2].copy())
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(small), "--from", "1,1", "--to", "2,2"])
    assert r.exit_code == 2 and "480x270" in r.output and "960x540" in r.output
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"not an image")
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(bad), "--from", "1,1", "--to", "2,2"])
    assert r.exit_code == 2 and "corrupt.png" in r.output and "not a readable image" in r.output
    r = runner.invoke(app, ["measure", "--system", str(tmp_path / "none.json"), str(frame), "--from", "1,1",
                            "--to", "2,2"])
    assert r.exit_code == 2 and "no such file" in r.output
    other = tmp_path / "other.json"
    d = json.loads(sysj.read_text())
    d["version"] = 99
    other.write_text(json.dumps(d))
    r = runner.invoke(app, ["measure", "--system", str(other), str(frame), "--from", "1,1", "--to", "2,2"])
    assert r.exit_code == 2 and "version" in r.output
    r = runner.invoke(app, ["measure", "--system", str(sysj), str(frame), "--from", "1;1", "--to", "2,2"])
    assert r.exit_code == 2 and "--from" in r.output


def test_calibration_bad_inputs(calibrated, tmp_path):
    s, _, _ = calibrated
    # too few usable views: an error that says what to capture
    c = tmp_path / "calib"
    shutil.copytree(s / "calib", c)
    for p in sorted((c / "camera").glob("*.png"))[3:]:
        p.unlink()
    r = runner.invoke(app, ["calibrate", str(c), "-o", str(tmp_path / "sys.json")])
    assert r.exit_code == 2 and "capture" in r.output
    assert not (tmp_path / "sys.json").exists()
    # plain stripes carry no code: neither a ruler nor a 3D calibration
    r = runner.invoke(app, ["calibrate", str(s / "calib"), "--pattern", "stripes", "-o", str(tmp_path / "x.json")])
    assert r.exit_code == 2 and "no code" in r.output and not (tmp_path / "x.json").exists()
    # the ruler's frames do not show a coded pattern: no zero order, no stripes to count
    r = runner.invoke(app, ["calibrate", str(s / "calib"), "--pattern", "direct", "-o", str(tmp_path / "x.json")])
    assert r.exit_code == 2 and "zero order" in r.output and not (tmp_path / "x.json").exists()
    # a corrupt view is named
    c2 = tmp_path / "calib2"
    shutil.copytree(s / "calib", c2)
    (c2 / "camera" / "00.png").write_bytes(b"\x89PNG\r\n")
    r = runner.invoke(app, ["calibrate", str(c2), "-o", str(tmp_path / "y.json")])
    assert r.exit_code == 2 and "00.png" in r.output
    # a projector frame of another size
    c3 = tmp_path / "calib3"
    shutil.copytree(s / "calib", c3)
    p = c3 / "projector" / "00_pattern.png"
    write_png(p, read_image(p)[::2, ::2].copy())
    r = runner.invoke(app, ["calibrate", str(c3), "-o", str(tmp_path / "z.json")])
    assert r.exit_code == 2 and "00_pattern.png" in r.output and "expected 960x540" in r.output
    r = runner.invoke(app, ["calibrate", str(tmp_path / "nowhere"), "-o", str(tmp_path / "w.json")])
    assert r.exit_code == 2 and "no such folder" in r.output
