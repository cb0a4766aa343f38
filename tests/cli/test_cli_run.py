"""``endo3d run`` on the simulator with calibrated systems (the ruler and the 3D pattern), and its errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from endo3d.cli.main import app
from endo3d.io.images import write_png
from endo3d.io.ply import read_ply

runner = CliRunner()
pytestmark = pytest.mark.slow


def _records(path):
    return [json.loads(x) for x in (path / "results.jsonl").read_text().splitlines()]


def test_ruler_run_on_the_moving_simulator(ruler_calibration, tmp_path):
    _, _, sysj, _ = ruler_calibration
    out = tmp_path / "run"
    r = runner.invoke(app, ["run", "--system", str(sysj), "--source", "sim:poses=2,drop=0.1,flip_every=9",
                            "--no-pace", "--max-frames", "30", "--out", str(out), "--sim-cache", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    recs = _records(out)
    assert recs[0]["record"] == "run" and recs[0]["kind"] == "ruler" and recs[-1]["record"] == "end"
    frames = [x for x in recs if x["record"] == "frame"]
    assert len(frames) >= 8
    for f in frames:  # the colon wall with its polyp, 15-50 mm from the tip
        assert f["refused"] is None and 15 < f["ruler"]["median_depth_mm"] < 50
    stats = recs[-1]["stats"]
    assert stats["pattern_dropped"] == 0 and stats["frames_in"] == 30
    cap = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == stats["white_out"]
    cap.release()


def test_two_worker_processes_give_the_same_results(ruler_calibration, tmp_path):
    _, _, sysj, _ = ruler_calibration
    runs = {}
    for name, extra in (("thread", []), ("procs", ["--workers", "2", "--processes"])):
        out = tmp_path / name
        r = runner.invoke(app, ["run", "--system", str(sysj), "--source", "sim:poses=2", "--no-pace", "--max-frames",
                                "16", "--no-video", "--clouds-every", "2", "--out", str(out),
                                "--sim-cache", str(tmp_path / "c"), *extra])
        assert r.exit_code == 0, r.output
        runs[name] = {x["index"]: x for x in _records(out) if x["record"] == "frame"}
    assert runs["thread"].keys() == runs["procs"].keys() and len(runs["procs"]) >= 6
    for i, a in runs["thread"].items():
        b = runs["procs"][i]
        assert a["ruler"] == b["ruler"] and ("cloud" in a) == ("cloud" in b)
    assert len(list((tmp_path / "procs" / "clouds").glob("*.ply"))) == sum("cloud" in x for x in runs["procs"].values())


def test_3d_run_writes_point_clouds(coded_calibration, tmp_path):
    _, _, sysj, _ = coded_calibration
    out = tmp_path / "run"
    r = runner.invoke(app, ["run", "--system", str(sysj), "--source", "sim:poses=1", "--no-pace", "--max-frames", "8",
                            "--clouds-every", "1", "--no-video", "--out", str(out)])
    assert r.exit_code == 0, r.output
    frames = [x for x in _records(out) if x["record"] == "frame"]
    assert len(frames) >= 3 and all(f["refused"] is None for f in frames)
    ply = read_ply(out / frames[0]["cloud"])
    assert ply["points"].shape[0] == frames[0]["reconstruction"]["n_points"] > 1000
    assert ply["stripe_id"].shape == ply["confidence"].shape == (ply["points"].shape[0],)
    assert not (out / "annotated.mp4").exists()


def test_bad_sources_and_settings_are_one_line_errors(ruler_calibration, tmp_path):
    _, s, sysj, _ = ruler_calibration
    small = tmp_path / "small"
    small.mkdir()
    write_png(small / "f_0.png", np.zeros((100, 200, 3), np.uint8))
    cases = [(["--source", str(small)], "200x100"),
             (["--source", str(tmp_path / "none.mp4")], "no such file"),
             (["--source", "sim:fps=0"], "fps"),
             (["--source", "sim", "--phase", "sometimes"], "phase")]
    bad = tmp_path / "bad.mkv"
    bad.write_bytes(b"garbage" * 50)
    cases.append((["--source", str(bad)], "bad.mkv"))
    for args, what in cases:
        out = tmp_path / "o"
        r = runner.invoke(app, ["run", "--system", str(sysj), "--no-pace", "--out", str(out), *args])
        assert r.exit_code == 2, (args, r.output)
        assert what in r.output and r.output.count("error:") == 1, r.output
        assert not out.exists()
    r = runner.invoke(app, ["run", "--system", str(tmp_path / "missing.json"), "--source", "sim"])
    assert r.exit_code == 2 and "missing.json" in r.output


def test_a_folder_with_a_corrupt_frame_stops_with_the_results_so_far(ruler_calibration, tmp_path):
    _, s, sysj, _ = ruler_calibration
    frames = tmp_path / "frames"
    frames.mkdir()
    scene = s / "scenes" / "plane_30mm"
    for i in range(6):
        (frames / f"f_{2 * i}.png").write_bytes((scene / "white.png").read_bytes())
        (frames / f"f_{2 * i + 1}.png").write_bytes((scene / "pattern.png").read_bytes())
    (frames / "f_8.png").write_bytes(b"broken")
    out = tmp_path / "o"
    r = runner.invoke(app, ["run", "--system", str(sysj), "--source", str(frames), "--no-pace", "--out", str(out)])
    assert r.exit_code == 1 and "f_8.png" in r.output
    recs = _records(out)
    assert recs[-1]["broken"] and 3 <= sum(x["record"] == "frame" for x in recs) <= 4
