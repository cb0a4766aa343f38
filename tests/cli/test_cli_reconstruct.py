"""The 3D endoscope from the command line on a small simulated set: calibrate every stripe from the
images alone, reconstruct, check against ground truth, refusals and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from endo3d.cli.main import app
from endo3d.io.images import read_image, write_png
from endo3d.io.ply import read_ply

runner = CliRunner()
pytestmark = pytest.mark.slow


def test_calibration_recovers_the_projector(coded_calibration):
    root, s, sysj, _ = coded_calibration
    data = json.loads(sysj.read_text())
    assert data["pattern"]["name"] == "direct" and data["pattern"]["n_stripes"] == 37
    truth = json.loads((s / "device.json").read_text())["projector"]["t_mm"]
    assert np.linalg.norm(np.array(data["projector"]["t_mm"]) - truth) < 0.15
    assert len(data["stripes"]) >= 20
    assert (root / "system_report" / "index.html").exists()


def test_reconstruct_writes_points_depth_and_mesh_close_to_the_truth(coded_calibration):
    root, s, sysj, _ = coded_calibration
    out = root / "rec"
    r = runner.invoke(app, ["reconstruct", "--system", str(sysj), str(s / "scenes"), "-o", str(out)])
    assert r.exit_code == 0, r.output
    ply = read_ply(out / "plane_30mm" / "points.ply")
    assert {"stripe_id", "confidence"} <= set(ply)
    pts = ply["points"]
    assert pts.shape[0] > 5000
    # against the true depth map (tests may read it): the points' depth at their own pixels
    from endo3d.geometry.camera import Camera  # noqa: F401  (the truth is compared along the rays)
    depth = np.load(s / "scenes" / "plane_30mm" / "depth.npy")
    sysf = json.loads(sysj.read_text())["camera"]
    from endo3d.io.system import CameraEntry
    cam = CameraEntry(**sysf).to_camera()
    uv, _ = cam.project(pts)
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
    dz = pts[:, 2] - depth[vi, ui]
    assert np.mean(np.abs(dz) < 0.5) > 0.97
    res = json.loads((out / "polyp_cap_8mm" / "result.json").read_text())
    assert res["refused"] is None and res["n_points"] > 3000
    assert (out / "polyp_cap_8mm" / "mesh.ply").exists() and (out / "polyp_cap_8mm" / "depth.png").exists()
    pic = read_image(out / "polyp_cap_8mm" / "depth.png")  # the depth picture and its colour bar beside it
    assert pic.shape[0] == depth.shape[0] and pic.shape[1] > depth.shape[1] + 40
    mesh = read_ply(out / "polyp_cap_8mm" / "mesh.ply")
    assert mesh["faces"].shape[0] > 1000 and "colors" in mesh


def test_reconstruct_refusals_and_bad_input(coded_calibration, tmp_path):
    root, s, sysj, _ = coded_calibration
    # the white-light frame in place of the pattern frame: no stripe decoded, an empty result with
    # the reason and a non-zero exit
    img = read_image(s / "scenes" / "plane_30mm" / "pattern.png")
    dark = tmp_path / "dark.png"
    write_png(dark, read_image(s / "scenes" / "plane_30mm" / "white.png"))
    r = runner.invoke(app, ["reconstruct", "--system", str(sysj), str(dark), "-o", str(tmp_path / "o1")])
    assert r.exit_code == 1 and "refused" in r.output
    assert json.loads((tmp_path / "o1" / "dark" / "result.json").read_text())["refused"]
    # a frame of another size: an error before anything is written
    small = tmp_path / "small.png"
    write_png(small, img[::2, ::2])
    r = runner.invoke(app, ["reconstruct", "--system", str(sysj), str(small), "-o", str(tmp_path / "o2")])
    assert r.exit_code == 2 and "calibration" in r.output and not (tmp_path / "o2").exists()
    # a calibration of another pattern
    r = runner.invoke(app, ["reconstruct", "--system", str(sysj), "--pattern", "debruijn", str(dark), "-o",
                            str(tmp_path / "o3")])
    assert r.exit_code == 2 and "pattern" in r.output and not (tmp_path / "o3").exists()
    # a corrupt frame is named
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n")
    r = runner.invoke(app, ["reconstruct", "--system", str(sysj), str(bad), "-o", str(tmp_path / "o4")])
    assert r.exit_code == 2 and "bad.png" in r.output


def test_min_confidence_keeps_only_the_surer_points(small_coded_calibration, tmp_path):
    root, s, sysj, _ = small_coded_calibration
    frame = s / "scenes" / "plane_30mm" / "pattern.png"
    clouds = {}
    for c in (0.5, 0.9):
        out = tmp_path / f"c{c}"
        r = runner.invoke(app, ["reconstruct", "--system", str(sysj), str(frame), "-o", str(out), "--no-dense",
                                "--no-mesh", "--min-confidence", str(c)])
        assert r.exit_code == 0, r.output
        clouds[c] = read_ply(out / "plane_30mm" / "points.ply")
    conf = {c: np.asarray(v["confidence"]) for c, v in clouds.items()}
    tol = 1e-6  # (stored as float32)
    assert conf[0.9].size > 0 and conf[0.9].min() >= 0.9 - tol and conf[0.5].min() >= 0.5 - tol
    assert abs(conf[0.9].size - int(np.sum(conf[0.5] >= 0.9 - tol))) <= int(np.sum(np.abs(conf[0.5] - 0.9) < tol))
    for bad in ("0.3", "1.5"):
        r = runner.invoke(app, ["reconstruct", "--system", str(sysj), str(frame), "-o", str(tmp_path / bad),
                                "--min-confidence", bad])
        assert r.exit_code == 2 and "--min-confidence" in r.output and not (tmp_path / bad).exists()
