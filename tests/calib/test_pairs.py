"""Board/pattern pairs as real rigs take them: laser-on only, the line on the margin and along edges."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from endo3d.calib.camera import CameraCalibOptions
from endo3d.calib.pairs import (CalibPair, board_line_points, find_pairs, flat_field, laser_colour, load_pairs,
                                pair_board_pose)
from endo3d.calib.result import CalibrationResult
from endo3d.calib.system import CalibrateOptions, calibrate_system
from endo3d.detect.line import LineDetectOptions, detect_line, laser_weights_from_frame, laser_weights_from_frames
from endo3d.geometry.projector import rotation_from_rotvec
from endo3d.io.board import load_board
from endo3d.io.errors import InputError
from endo3d.patterns import line_pattern
from endo3d.sim.dataset import SimulateOptions, simulate_set
from endo3d.sim.device import load_device


def _set(root, device, laser_on_only: bool, seed: int):
    out = root / ("on_only" if laser_on_only else "twins")
    opts = SimulateOptions(seed=seed, n_camera_views=12, n_projector_views=8, scenes=("plane_30mm",),
                           line_placement="anywhere", laser_on_only=laser_on_only)
    return simulate_set(out, device, line_pattern(), opts)


@pytest.fixture(scope="module")
def sets(tmp_path_factory, hd_device):
    """Two 640-px sets of the same poses: with laser-off twins, and laser-on only (room light on)."""
    root = tmp_path_factory.mktemp("pairs")
    dev = hd_device.scaled(640, 360)
    return {k: _set(root, dev, k == "on_only", 4) for k in ("twins", "on_only")}


def _truth_plane(set_dir):
    P = load_device(set_dir / "device.json").projector_model(line_pattern())
    n = P.R_cam_from_proj[:, 0]
    off = float(n @ P.centre_cam)
    return (n, off) if off >= 0 else (-n, -off)


def _truth_pose(set_dir, name: str):
    v = json.loads((set_dir / "truth_calib.json").read_text())["projector_views"][int(name)]
    return rotation_from_rotvec(np.array(v["rotvec_rad"])), np.array(v["t_mm"])


def test_pairs_of_every_kind_are_found(tmp_path):
    d = tmp_path / "projector"
    d.mkdir()
    (d / "00_pattern.png").write_bytes(b"a")
    (d / "00_white.png").write_bytes(b"b")
    (d / "01_pattern.png").write_bytes(b"c")
    (d / "02_pattern.jpg").write_bytes(b"same")
    (d / "02_white.jpg").write_bytes(b"same")
    pairs = find_pairs(d)
    assert [(p.name, p.laser_on_only) for p in pairs] == [("00", False), ("01", True), ("02", True)]
    assert pairs[2].note == "laser-on only (02_white.jpg is the same photo)"
    (d / "03_white.png").write_bytes(b"x")
    with pytest.raises(InputError, match="03_white.png: no matching 03_pattern image"):
        find_pairs(d)
    with pytest.raises(InputError, match="no such folder"):
        find_pairs(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no NN_pattern images"):
        find_pairs(tmp_path / "empty")


def test_the_laser_colour_from_the_laser_on_photo_alone(sets):
    twins = load_pairs(sets["twins"] / "calib" / "projector", (640, 360))
    alone = load_pairs(sets["on_only"] / "calib" / "projector", (640, 360))
    for a, b in zip(twins, alone):
        ref = laser_weights_from_frames(a.pattern, a.white)
        got = laser_weights_from_frame(b.pattern)
        # a faint line (5-10 DN over the room light on an 8-bit sensor) reads its colour to ~0.2
        assert np.abs(got - ref).max() < 0.25, (a.name, got, ref)
    # over the pairs, as the calibration takes it
    assert np.abs(laser_colour(alone) - laser_colour(twins)).max() < 0.03
    assert np.argmax(laser_colour(alone)) == 0  # the 650 nm laser is red


def test_the_board_pose_from_a_laser_on_photo(sets):
    s = sets["on_only"]
    board = load_board(s / "calib" / "board.json")
    cam = load_device(s / "device.json").camera_model()  # the true camera: the pose alone is tested
    pairs = load_pairs(s / "calib" / "projector", cam.size)
    w = laser_colour(pairs)
    for p in pairs:
        pose = pair_board_pose(p, board, cam, w, CameraCalibOptions(), LineDetectOptions())
        assert not isinstance(pose, str), pose
        R, t = pose
        Rt, tt = _truth_pose(s, p.name)
        ang = np.degrees(np.arccos(np.clip((np.trace(R.T @ Rt) - 1) / 2, -1, 1)))
        assert ang < 0.3 and np.linalg.norm(t - tt) < 0.1, (p.name, ang, t - tt)


@pytest.mark.parametrize("kind", ["twins", "on_only"])
def test_flat_fielding_reads_the_line_on_ink_and_across_edges(sets, kind):
    """With the true poses: every centre on the board, ink and edges included, lies on the true light sheet."""
    s = sets[kind]
    board = load_board(s / "calib" / "board.json")
    cam = load_device(s / "device.json").camera_model()
    n, off = _truth_plane(s)
    pairs = load_pairs(s / "calib" / "projector", cam.size)
    w = laser_colour(pairs)
    d_raw, d_ff = [], []
    for p in pairs:
        R, t = _truth_pose(s, p.name)
        for img, out in ((p.pattern, d_raw), (flat_field(p), d_ff)):
            det = detect_line(img, w)
            _, X, _ = board_line_points(cam, board, R, t, det.uv[det.valid()])
            out.append(X @ n - off)
    raw, ff = np.concatenate(d_raw), np.concatenate(d_ff)
    assert ff.size >= raw.size
    rms = float(np.sqrt(np.mean(ff ** 2)))
    assert rms < 0.02, rms  # mm, at 20-50 mm on a 640-px sensor
    assert rms <= 1.05 * float(np.sqrt(np.mean(raw ** 2)))


def test_off_board_points_are_left_out(sets):
    """Centres off the trace of the line on the board's plane (a hand, the table) are not kept."""
    s = sets["twins"]
    board = load_board(s / "calib" / "board.json")
    cam = load_device(s / "device.json").camera_model()
    p = load_pairs(s / "calib" / "projector", cam.size)[0]
    R, t = _truth_pose(s, p.name)
    det = detect_line(flat_field(p), laser_colour([p]))
    uv = det.uv[det.valid()]
    _, X, idx = board_line_points(cam, board, R, t, uv)
    bad = uv[idx[:: max(1, idx.size // 10)]] + [12.0, 0.0]  # ten points moved 12 px across the line
    both = np.r_[uv[idx], bad]
    _, _, keep = board_line_points(cam, board, R, t, both)
    assert set(range(idx.size)) <= set(keep.tolist()) and not (set(keep.tolist()) & set(range(idx.size, both.shape[0])))


@pytest.mark.parametrize("kind", ["twins", "on_only"])
def test_calibration_uses_every_pair_where_the_line_crosses_the_board(sets, kind):
    res = calibrate_system(sets[kind] / "calib", line_pattern())
    assert isinstance(res, CalibrationResult) and not res.coded and res.laser is not None
    used = [r for r in res.pairs if r.ok]
    assert len(used) >= 0.8 * len(res.pairs), [(r.file, r.reason) for r in res.pairs if not r.ok]
    n, off = _truth_plane(sets[kind])
    pl = res.laser.plane
    ang = np.degrees(np.arccos(min(1.0, abs(float(pl.normal @ n)))))
    assert ang < 0.1 and abs(abs(pl.offset) - off) < 0.05, (ang, pl.offset, off)
    assert all(r.note.startswith("laser-on only" if kind == "on_only" else "with its laser-off frame")
               for r in res.pairs)


def test_a_copy_of_the_pattern_frame_as_white_counts_as_laser_on_only(sets, tmp_path):
    calib = tmp_path / "calib"
    shutil.copytree(sets["on_only"] / "calib", calib)
    for p in sorted((calib / "projector").glob("*_pattern.png")):
        shutil.copy(p, p.with_name(p.name.replace("_pattern", "_white")))
    res = calibrate_system(calib, line_pattern())
    assert sum(r.ok for r in res.pairs) >= 0.8 * len(res.pairs)
    assert all("is the same photo" in r.note for r in res.pairs)


def test_calib_pair_labels():
    p = CalibPair("03", __import__("pathlib").Path("/x/03_pattern.png"), None)
    assert p.laser_on_only and p.label == "03_pattern.png"


def test_a_pose_off_the_shared_light_sheet_is_left_out(rng):
    from endo3d.calib.laser import PoseSheet
    from endo3d.calib.line import odd_sheets

    n = np.array([0.995, 0.0, -0.0998])
    n /= np.linalg.norm(n)
    sheets = []
    for k, z in enumerate(np.linspace(20, 50, 8)):
        y = rng.uniform(-5, 5, 60)
        x = (4.0 - n[1] * y - n[2] * z) / n[0]  # on the plane n . X = 4
        P = np.c_[x, y, np.full(60, z)] + rng.normal(0, 0.004, (60, 3))
        if k == 3:
            P = P + 0.3 * n  # a board pose 0.3 mm off
        sheets.append(PoseSheet(f"{k:02d}", np.zeros((60, 2)), P))
    odd = odd_sheets(sheets)
    assert list(odd) == ["03"] and "off the light sheet the other pairs share" in odd["03"]
    assert odd_sheets(sheets[:3] + sheets[4:]) == {}


@pytest.mark.slow
def test_a_coded_pattern_from_laser_on_photos_held_anywhere(tmp_path, hd_device, monkeypatch):
    """The 3D endoscope's stripes from laser-on photos (room light on) of boards held anywhere across the
    pattern: the zero order is off many boards, every stripe covers the board's corners. The stripe
    stages' options are the ones given in CalibrateOptions."""
    from endo3d.calib import coded
    from endo3d.calib.stripes import StripesCalibOptions
    from endo3d.detect.stripes import StripeDetectOptions
    from endo3d.patterns import builtin_pattern

    seen = []
    real_fit, real_detect = coded.calibrate_stripes, coded.detect_stripes
    monkeypatch.setattr(coded, "calibrate_stripes", lambda *a: seen.append(a[-1]) or real_fit(*a))
    monkeypatch.setattr(coded, "detect_stripes", lambda *a: seen.append(a[-1]) or real_detect(*a))
    # the defaults' values in instances of their own: the stages must be handed these very objects
    opts = CalibrateOptions(stripes=StripesCalibOptions(), stripe_detect=StripeDetectOptions())

    pat = builtin_pattern("direct")
    dev = hd_device.scaled(1280, 720)
    s = simulate_set(tmp_path / "S", dev, pat, SimulateOptions(seed=0, n_camera_views=16, n_projector_views=20,
                                                               scenes=("plane_30mm",), line_placement="anywhere",
                                                               laser_on_only=True))
    res = calibrate_system(s / "calib", pat, opts)
    assert isinstance(res, CalibrationResult) and res.coded and res.laser is None
    assert seen and all(o is opts.stripes or o is opts.stripe_detect for o in seen)
    used = [r for r in res.pairs if r.ok]
    assert all(r.n_stripes >= 3 for r in used)
    assert len(used) >= 0.8 * len(res.pairs), [(r.file, r.reason) for r in res.pairs if not r.ok]
    P = res.system.projector.to_projector()
    T = load_device(s / "device.json").projector_model(pat)
    ang = np.degrees(np.arccos(np.clip(P.R_cam_from_proj[:, 0] @ T.R_cam_from_proj[:, 0], -1, 1)))
    assert ang < 0.05 and np.linalg.norm(P.centre_cam - T.centre_cam) < 0.05, (ang, P.centre_cam - T.centre_cam)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["saturated", "low light"])
@pytest.mark.parametrize("laser_on_only", [False, True])
def test_saturated_line_cores_and_low_light(tmp_path, hd_device, kind, laser_on_only):
    """A laser six times too bright (its core clipped), or a dim board and a faint laser."""
    laser = {"power": 6.0} if kind == "saturated" else {"power": 0.25}
    sensor = {} if kind == "saturated" else {"white_level": 0.08}
    dev = hd_device.model_copy(update={"laser": hd_device.laser.model_copy(update=laser),
                                       "sensor": hd_device.sensor.model_copy(update=sensor)}).scaled(640, 360)
    s = simulate_set(tmp_path / "S", dev, line_pattern(), SimulateOptions(
        seed=5, n_camera_views=12, n_projector_views=8, scenes=("plane_30mm",), line_placement="anywhere",
        laser_on_only=laser_on_only))
    if kind == "saturated":
        frames = [p.pattern for p in load_pairs(s / "calib" / "projector", (640, 360))]
        clipped = [int((f.max(axis=2) >= 250).sum()) for f in frames]
        assert sum(c >= 20 for c in clipped) >= len(frames) / 2, clipped  # most lines' cores are clipped
    res = calibrate_system(s / "calib", line_pattern())
    assert sum(r.ok for r in res.pairs) >= 0.8 * len(res.pairs), [(r.file, r.reason) for r in res.pairs]
    n, off = _truth_plane(s)
    ang = np.degrees(np.arccos(min(1.0, abs(float(res.laser.plane.normal @ n)))))
    assert ang < 0.1 and abs(abs(res.laser.plane.offset) - off) < 0.05, (ang, res.laser.plane.offset, off)


def test_the_laser_colour_of_real_laser_on_photos(real_data):
    """b33boy's red line laser on a flat plane, laser on only (webcam, 640x480): red, from each photo alone."""
    from endo3d.io.images import read_image

    photos = sorted(real_data("b33boy-red-laser", "res", "cal_theta_in").glob("*.png"))
    assert len(photos) == 10
    for p in photos:
        w = laser_weights_from_frame(read_image(p))
        assert np.argmax(w) == 0 and w[0] == 1.0 and max(w[1], w[2]) < 0.7, (p.name, w)


def test_a_real_camera_alone_from_the_command_line(real_data, tmp_path):
    """OpenCV's own chessboard photos: --camera-only gives OpenCV's reference camera."""
    from typer.testing import CliRunner

    from endo3d.cli.main import app
    from endo3d.io.system import load_camera

    calib = real_data("opencv-left", "calib")
    r = CliRunner().invoke(app, ["calibrate", str(calib), "--camera-only", "--fix-aspect-ratio", "-o",
                                 str(tmp_path / "camera.json")])
    assert r.exit_code == 0, r.output
    cam = load_camera(tmp_path / "camera.json").camera
    assert cam.model == "radtan" and abs(cam.fx - 535.9157) < 3.0 and abs(cam.cx - 342.2832) < 3.0, cam
    assert "over 13 views" in r.stderr
