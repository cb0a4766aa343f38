"""``endo3d calibrate``: the camera alone, a camera reused, the camera kept when the laser fails, and a
summary that says how many pairs were used and how."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from endo3d.calib.report import method_usable, summary_lines
from endo3d.cli.main import app
from endo3d.io.system import load_camera, load_system

runner = CliRunner()


def _run(args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def laser_on_set(tmp_path_factory):
    """A 640-px ruler set as a rig without laser-off frames takes it: 8 laser-on photos, line anywhere."""
    root = tmp_path_factory.mktemp("laser_on")
    r = _run(["simulate", "--out", root / "S", "--width", "640", "--camera-views", "12", "--projector-views", "8",
              "--only", "plane_30mm", "--line-placement", "anywhere", "--laser-on-only", "--seed", "4"])
    assert r.exit_code == 0, r.output
    return root / "S"


def test_camera_only_then_the_laser_with_that_camera(laser_on_set, tmp_path):
    cam = tmp_path / "camera.json"
    r = _run(["calibrate", laser_on_set / "calib", "--camera-only", "-o", cam])
    assert r.exit_code == 0, r.output
    cf = load_camera(cam)
    assert cf.kind == "endo3d-camera" and cf.image_size == (640, 360)
    assert (tmp_path / "camera_report" / "index.html").is_file()
    sysj = tmp_path / "system.json"
    r = _run(["calibrate", laser_on_set / "calib", "--camera", cam, "-o", sysj])
    assert r.exit_code == 0, r.output
    sf = load_system(sysj)
    assert sf.camera.fx == cf.camera.fx and sf.camera.dist == cf.camera.dist  # the very same camera
    assert f"camera: reused from {cam}" in r.stderr
    assert "laser: 8 of 8 pairs used (8 laser-on only, 0 with a laser-off frame)" in r.stderr
    # a system.json's camera can be reused as well
    r = _run(["calibrate", laser_on_set / "calib", "--camera", sysj, "-o", tmp_path / "again.json"])
    assert r.exit_code == 0, r.output


def test_a_failed_laser_stage_keeps_the_camera(laser_on_set, tmp_path):
    calib = tmp_path / "calib"
    shutil.copytree(laser_on_set / "calib", calib)
    for p in sorted((calib / "projector").iterdir())[:-1]:
        p.unlink()  # one pair left: too few for the light sheet
    out = tmp_path / "out" / "system.json"
    out.parent.mkdir()
    r = _run(["calibrate", calib, "-o", out])
    assert r.exit_code == 2
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and "only 1 usable board/pattern pairs" in line
    kept = tmp_path / "out" / "system_camera.json"
    assert f"the camera's calibration is kept in {kept}" in line and f"--camera {kept}" in line
    assert load_camera(kept).camera.model in ("fisheye", "radtan")
    assert not out.exists() and not (tmp_path / "out" / "system_report").exists()
    # the kept camera calibrates the laser once the pairs are there
    shutil.rmtree(calib / "projector")
    shutil.copytree(laser_on_set / "calib" / "projector", calib / "projector")
    r = _run(["calibrate", calib, "--camera", kept, "-o", out])
    assert r.exit_code == 0, r.output


def test_camera_options_that_do_not_go_together(laser_on_set, tmp_path):
    r = _run(["calibrate", laser_on_set / "calib", "--camera-only", "--camera", tmp_path / "c.json"])
    assert r.exit_code == 2 and "give one of them" in r.stderr
    (tmp_path / "bad.json").write_text(json.dumps({"kind": "endo3d-camera", "version": 1}))
    r = _run(["calibrate", laser_on_set / "calib", "--camera", tmp_path / "bad.json", "-o", tmp_path / "s.json"])
    assert r.exit_code == 2 and "bad.json: field 'image_size': missing" in r.stderr
    (tmp_path / "notes.json").write_text("{}")
    r = _run(["calibrate", laser_on_set / "calib", "--camera-only", "-o", tmp_path / "notes.json"])
    assert r.exit_code == 2 and "exists and is not an endo3d camera calibration" in r.stderr


def test_unusable_methods_are_said_so():
    assert method_usable({"plane": 0.02, "spline": 242849.0}) == {"plane": True, "spline": False}
    assert method_usable({"plane": float("nan"), "cone": 0.03}) == {"plane": False, "cone": True}


def test_the_summary_warns_when_fewer_than_half_the_pairs_are_used(laser_on_set, tmp_path):
    from endo3d.calib.system import calibrate_system
    from endo3d.patterns import line_pattern

    calib = tmp_path / "calib"
    shutil.copytree(laser_on_set / "calib", calib)
    proj = calib / "projector"
    for p in sorted(proj.iterdir()):  # the same eight poses twice: 16 pairs
        shutil.copy(p, proj / f"{int(p.name[:2]) + 8:02d}{p.name[2:]}")
    blank = next(iter(sorted((calib / "camera").iterdir())))
    for p in sorted(proj.iterdir())[:9]:
        shutil.copy(blank, p)  # nine board views without the line, as when laser-off photos are mixed in
    res = calibrate_system(calib, line_pattern())
    assert [r.reason for r in res.pairs[:9]] == [f"{i:02d}_pattern.png: no laser line found" for i in range(9)]
    lines = summary_lines(res)
    assert any(ln.startswith("laser: 7 of 16 pairs used") for ln in lines), lines
    warn = next(ln for ln in lines if ln.startswith("warning: only 7 of 16 board/pattern pairs were used"))
    assert "no laser line found (9)" in warn


@pytest.fixture(scope="module")
def no_zero_order_set(tmp_path_factory):
    """A coded set from a device drawn at random (projector on the camera's -x side), its DOE without
    a zero order: no board shows the spot, the stripes' identities must come from the dashes."""
    import numpy as np

    import endo3d
    from endo3d.patterns.coded import direct_pattern
    from endo3d.sim.device import random_device

    root = tmp_path_factory.mktemp("no_zero")
    dev = random_device(np.random.default_rng(6), (800, 450))
    return endo3d.simulate(root / "S", dev, direct_pattern(zero_order=0.0), endo3d.SimulateOptions(
        seed=2, n_camera_views=12, n_projector_views=10, scenes=("plane_30mm",)))


@pytest.mark.slow
def test_stripes_identified_by_their_dashes_without_a_zero_order(no_zero_order_set, tmp_path):
    import numpy as np

    from endo3d.bench.threed import evaluate_frame
    from endo3d.patterns import builtin_pattern
    from endo3d.reconstruct.pipeline import Reconstructor
    from endo3d.sim.device import load_device

    s = no_zero_order_set
    out = tmp_path / "system.json"
    r = _run(["calibrate", s / "calib", "--pattern", "direct", "-o", out])
    assert r.exit_code == 0, r.output
    assert "stripes identified by the pattern's dashes (no zero order on 2 boards)" in r.stderr
    assert "from 10 of 10 pairs" in r.stderr
    sysf = load_system(out)
    assert sysf.quality["stripe_identity"] == "code"
    dev = load_device(s / "device.json")
    pat = builtin_pattern("direct")
    P, T = sysf.projector.to_projector(), dev.projector_model(pat)
    assert np.linalg.norm(P.centre_cam - T.centre_cam) < 0.05
    # the projector sits at -x: its axes are the true ones turned by 180 degrees about z (mirror naming)
    Rt = T.R_cam_from_proj @ np.diag([-1.0, -1.0, 1.0])
    ang = np.degrees(np.arccos(np.clip(np.sum(P.R_cam_from_proj * Rt, axis=0), -1, 1)))
    assert np.all(ang < 0.1), ang
    # the same figures as the same device's calibration from the zero order gives (94.6 % within 0.5 mm
    # at 800x450 and 30 mm: this device's own precision, 83 % coverage, no wrong stripe)
    f = evaluate_frame(Reconstructor(load_system(out, pat), pat), dev, pat, s / "scenes" / "plane_30mm")
    assert not f["refused"] and f["within"] >= 0.93 and f["coverage"] >= 0.8 and f["wrong_points"] == 0, f
    # asked for the zero order, the same set is refused in one line, the camera kept
    out2 = tmp_path / "z" / "system.json"
    out2.parent.mkdir()
    r = _run(["calibrate", s / "calib", "--pattern", "direct", "--stripe-identity", "zero_order", "-o", out2])
    assert r.exit_code == 2
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and "the zero order and the central stripe were found on fewer than 2 boards" \
        in line and "system_camera.json" in line
    assert not out2.exists()


def test_stripe_identity_option_is_checked(laser_on_set, tmp_path):
    r = _run(["calibrate", laser_on_set / "calib", "--stripe-identity", "dashes", "-o", tmp_path / "s.json"])
    assert r.exit_code == 2 and "--stripe-identity: 'dashes' is not one of auto, zero_order, code" in r.stderr
    assert not (tmp_path / "s.json").exists()
