"""Camera calibration (issue 3, part 1): real photographs against OpenCV's reference, simulated
fisheye / radtan / ChArUco sets against the simulator's ground truth, rejections and advice.

Ground truth (``device.json``, ``truth_calib.json``) is read here only, to compare.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from endo3d.calib.camera import (BoardDetection, CameraCalibError, CameraCalibOptions, board_pose, calibrate_camera,
                                 calibrate_camera_folder, calibrate_detections, detect_board, load_camera_views,
                                 reprojection_difference, synthetic_detections)
from endo3d.geometry.camera import Camera
from endo3d.io.board import Board, load_board
from endo3d.io.errors import InputError
from endo3d.io.images import read_image, write_png
from endo3d.patterns import line_pattern
from endo3d.sim.dataset import SimulateOptions, simulate_set
from endo3d.sim.device import circular_fisheye_device, default_device, device_from_dict, load_device

REF_RMS_PX = 0.39259098975581364  # avg_reprojection_error of reference_opencv_left_intrinsics.yml


# ------------------------------------------------------------------------------------------ data
@pytest.fixture(scope="module")
def real(real_data):
    root = real_data("opencv-left", "reference_opencv_left_intrinsics.yml").parent
    fs = cv2.FileStorage(str(root / "reference_opencv_left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    ref = Camera.from_opencv("radtan", fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat(),
                             (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())))
    fs.release()
    return load_camera_views(root / "calib" / "camera"), load_board(root / "calib" / "board.json"), ref


@pytest.fixture(scope="module")
def fish_set(tmp_path_factory) -> Path:
    """The default (fisheye, ~120 degrees) device at 960x540: 14 chessboard and 10 ChArUco views."""
    out = tmp_path_factory.mktemp("fish") / "set"
    opts = SimulateOptions(n_camera_views=14, n_projector_views=1, scenes=("plane_30mm",), seed=3, charuco_views=10)
    return simulate_set(out, default_device().scaled(960, 540), line_pattern(), opts)


@pytest.fixture(scope="module")
def rad_set(tmp_path_factory) -> Path:
    """A radtan device, 1280x720 resampled to 640x360."""
    dev = device_from_dict({
        "camera": {"model": "radtan", "width": 1280, "height": 720, "fx": 700.0, "fy": 702.0, "cx": 641.0,
                   "cy": 358.5, "dist": [-0.28, 0.09, 0.0008, -0.0005, -0.012]},
        "projector": {"rotvec_rad": [-0.02, 0.11, -0.03], "t_mm": [-3.2, 0.4, 0.2]},
    }).scaled(640, 360)
    out = tmp_path_factory.mktemp("rad") / "set"
    opts = SimulateOptions(n_camera_views=14, n_projector_views=1, scenes=("plane_30mm",), seed=4)
    return simulate_set(out, dev, line_pattern(), opts)


@pytest.fixture(scope="module")
def fish_result(fish_set):
    return calibrate_camera_folder(fish_set / "calib" / "camera")


def _all_corners(res) -> np.ndarray:
    return np.concatenate([res.image_points[n] for n in res.accepted])


def _true_camera(set_dir: Path) -> Camera:
    return load_device(set_dir / "device.json").camera_model()


# ------------------------------------------------------------------------------------------ real photographs
def test_real_photographs_default(real):
    """All 13 boards found; the default pipeline fits them better than the reference's corners."""
    views, board, ref = real
    res = calibrate_camera(views, board)
    assert len(views) == 13
    assert all(d.ok for d in res.detections.values()), [(n, d.reason) for n, d in res.detections.items()]
    assert res.rejected == [] and len(res.accepted) == 13
    # a ~65 degree lens: radtan wins; the fisheye fit folds over inside the image and is discarded with a reason
    assert res.model == "radtan"
    assert "radtan" in res.heldout_rms_px
    assert "fisheye" not in res.heldout_rms_px or res.heldout_rms_px["fisheye"] >= res.heldout_rms_px["radtan"]
    if "fisheye" in res.model_failures:
        assert res.model_failures["fisheye"].startswith("fisheye: ")
    # adaptive sub-pixel windows: 0.18 px measured (OpenCV's sample with an 11 px window: 0.41 px)
    assert res.rms_px < 0.25
    assert res.heldout_rms_px["radtan"] < 0.25
    # the reference camera explains these corners nearly as well (each view's pose refitted)
    sse = sum(board_pose(ref, res.object_points[n], res.image_points[n])[2] ** 2 * len(res.image_points[n])
              for n in res.accepted)
    ref_rms = float(np.sqrt(sse / sum(len(res.image_points[n]) for n in res.accepted)))
    assert ref_rms < res.rms_px + 0.03, (ref_rms, res.rms_px)


def test_real_photographs_reproduce_opencv_reference(real):
    """Same model, flags and corner refinement as OpenCV's sample: the same camera within a fraction of a pixel."""
    views, board, ref = real
    opts = CameraCalibOptions(models=("radtan",), fix_aspect_ratio=True, subpix_window=11, subpix_adaptive=False,
                              max_outlier_rounds=0)
    res = calibrate_camera(views, board, opts)
    assert len(res.accepted) == 13
    assert res.camera.fx == res.camera.fy
    assert abs(res.rms_px - REF_RMS_PX) < 0.03, res.rms_px  # measured 0.4088
    worst = max(res.per_view_rms_px, key=res.per_view_rms_px.get)
    assert worst == "left02.jpg" and res.per_view_rms_px[worst] > 1.0  # the reference: view 2, 1.18 px
    # where the corners are (the lens is measured there): measured max 0.20 px, mean 0.12 px
    mx, mean, _ = reprojection_difference(res.camera, ref, within=_all_corners(res))
    assert mx < 0.3 and mean < 0.15, (mx, mean)
    # the whole image, corners extrapolated: measured max 1.29 px, mean 0.14 px
    mx, mean, _ = reprojection_difference(res.camera, ref)
    assert mean < 0.2 and mx < 2.0, (mx, mean)
    assert abs(res.camera.fx - ref.fx) < 1.0 and abs(res.camera.cx - ref.cx) < 0.5 and abs(res.camera.cy - ref.cy) < 0.5


# ------------------------------------------------------------------------------------------ simulated sets
def test_fisheye_device_is_recovered(fish_set, fish_result):
    res = fish_result
    true = _true_camera(fish_set)
    assert res.model == "fisheye"
    assert res.rejected == [] and len(res.accepted) == 14
    # clean renders: measured RMS 0.069 px, held-out 0.069 px; radtan cannot hold this lens
    assert res.rms_px < 0.1
    assert res.heldout_rms_px["fisheye"] < 0.1
    assert "radtan" in res.model_failures or res.heldout_rms_px["radtan"] > res.heldout_rms_px["fisheye"]
    # where the board was seen: measured max 0.24 px, mean 0.13 px (0.18 / 0.10 up to a rotation)
    mx, mean, _ = reprojection_difference(res.camera, true, within=_all_corners(res))
    assert mx < 0.35 and mean < 0.2, (mx, mean)
    mx_r, _, _ = reprojection_difference(res.camera, true, within=_all_corners(res), align_rotation=True)
    assert mx_r < 0.25, mx_r
    # the whole image: the sim never puts the board into the image corners (measured max 0.97, mean 0.16)
    mx, mean, _ = reprojection_difference(res.camera, true)
    assert mean < 0.25 and mx < 2.0, (mx, mean)
    assert any("extrapolated" in w for w in res.warnings)
    # board poses in the board frame of docs/formats.md (the simulator's truth)
    truth = json.loads((fish_set / "truth_calib.json").read_text())["camera_views"]
    for i, name in enumerate(sorted(res.detections)):
        rvec, tvec = res.poses[name]
        assert np.linalg.norm(tvec - truth[i]["t_mm"]) < 0.1
        dR = cv2.Rodrigues(rvec)[0].T @ cv2.Rodrigues(np.array(truth[i]["rotvec_rad"]))[0]
        assert np.linalg.norm(cv2.Rodrigues(dR)[0]) < np.radians(0.2)
    s = res.summary()
    assert s["model"] == "fisheye" and s["n_views"] == 14 and json.dumps(s)


def test_radtan_device_is_recovered(rad_set):
    res = calibrate_camera_folder(rad_set / "calib" / "camera")
    true = _true_camera(rad_set)
    # measured: held-out radtan 0.100 px, fisheye 0.107 px; the board is too small to be found in one view
    assert set(res.heldout_rms_px) == {"radtan", "fisheye"}
    best = min(res.heldout_rms_px.values())
    assert res.heldout_rms_px[res.model] == best
    assert res.heldout_rms_px[res.model] < 0.15 and res.rms_px < 0.15
    assert len(res.accepted) >= 12
    # up to a rotation the lens is recovered (measured max 0.19 px, mean 0.07 px where the board was);
    # the principal point itself is only known to ~0.45 px (1 sigma) from 13 small views at 640x360
    mx, mean, _ = reprojection_difference(res.camera, true, within=_all_corners(res), align_rotation=True)
    assert mx < 0.3 and mean < 0.12, (mx, mean)
    mx, mean, _ = reprojection_difference(res.camera, true, within=_all_corners(res))
    assert mean < 1.2, (mx, mean)  # measured mean 0.59


def test_charuco_partial_views_calibrate(fish_set):
    folder = fish_set / "calib" / "camera_charuco"
    board = load_board(folder / "board.json")
    assert board.type == "charuco"
    res = calibrate_camera_folder(folder)
    true = _true_camera(fish_set)
    assert res.model == "fisheye"
    assert len(res.accepted) >= 9
    n_all = board.inner_corners[0] * board.inner_corners[1]
    assert any(len(res.ids[n]) < n_all for n in res.accepted)  # partial views are used
    for n in res.accepted:  # ids and object points agree with the board
        assert np.allclose(res.object_points[n], board.corner_points_mm()[res.ids[n]])
    # measured RMS 0.114 px, held-out 0.108 px; covered max 0.47 / mean 0.27 px (0.25 / 0.15 up to a rotation)
    assert res.rms_px < 0.2 and res.heldout_rms_px["fisheye"] < 0.2
    mx, mean, _ = reprojection_difference(res.camera, true, within=_all_corners(res), align_rotation=True)
    assert mx < 0.4 and mean < 0.25, (mx, mean)


# ------------------------------------------------------------------------------------------ rejections and advice
def test_bad_views_are_rejected_with_reasons(fish_set):
    views = load_camera_views(fish_set / "calib" / "camera")
    board = load_board(fish_set / "calib" / "board.json")
    good = views[:9]
    img = views[10][1]
    d0 = detect_board(img, board)
    assert d0.ok
    shifted = img.copy()
    v_mid = int(np.median(d0.image_points[:, 1]))
    shifted[v_mid:, 3:] = img[v_mid:, :-3]  # the lower half of the board moved 3 px right
    bad = [
        ("x_black.png", np.zeros_like(img)),
        ("x_scene.png", read_image(fish_set / "scenes" / "plane_30mm" / "white.png")),
        ("x_blurred.png", cv2.GaussianBlur(views[9][1], (0, 0), 6)),
        ("x_shifted.png", shifted),
    ]
    res = calibrate_camera(good + bad, board, CameraCalibOptions(folds=3))
    reasons = dict(res.rejected)
    assert set(reasons) == {n for n, _ in bad}, res.rejected
    assert reasons["x_black.png"].startswith("board not found")
    assert reasons["x_scene.png"].startswith("board not found")
    assert reasons["x_blurred.png"].startswith("blurred (")
    assert reasons["x_shifted.png"].startswith("outlier residuals (")
    assert res.accepted == [n for n, _ in good]
    assert res.model == "fisheye" and res.rms_px < 0.1


def test_too_few_views_says_what_to_capture(fish_set):
    views = load_camera_views(fish_set / "calib" / "camera")[:3]
    board = load_board(fish_set / "calib" / "board.json")
    black = np.zeros_like(views[0][1])
    blurred = cv2.GaussianBlur(views[0][1], (0, 0), 6)
    with pytest.raises(InputError) as err:
        calibrate_camera(views + [("b1.png", black), ("b2.png", black), ("c.png", blurred)], board)
    msg = str(err.value)
    assert isinstance(err.value, CameraCalibError)
    assert msg.startswith("only 3 usable views of 6 (board not found in 2, blurred in 1): ")
    assert "capture at least 6 views of the whole board, spread over the image and tilted up to 45 degrees" in msg


def test_coverage_warning_when_the_views_crowd_one_part_of_the_image():
    cam = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    board = Board(type="chessboard", inner_corners=(9, 6), square_mm=5.0)
    crowded = synthetic_detections(cam, board, n_views=9, seed=2, noise_px=0.05, region=(0.0, 0.0, 0.6, 0.6),
                                   span=(0.25, 0.4))
    res = calibrate_detections(crowded, board, cam.size, CameraCalibOptions(models=("radtan",)))
    cov = [w for w in res.warnings if w.startswith("no board corners in the ")]
    assert len(cov) == 1
    for cell in ("top-right", "bottom-left", "bottom-right", "bottom", "right"):
        assert cell in cov[0]
    assert "add views there" in cov[0]
    assert "top-left" not in cov[0].split(" of the image")[0].split("in the ")[1]
    # evenly spread views: no coverage warning, and the exact camera back
    dets = synthetic_detections(cam, board, n_views=9, seed=2)
    res = calibrate_detections(dets, board, cam.size, CameraCalibOptions(models=("radtan",)))
    assert not [w for w in res.warnings if w.startswith("no board corners")]
    assert reprojection_difference(res.camera, cam)[0] < 0.01


def test_depth_range_and_tilt_warnings():
    cam = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    board = Board(type="chessboard", inner_corners=(9, 6), square_mm=5.0)
    obj = board.corner_points_mm()
    dets = []
    rng = np.random.default_rng(0)
    for k in range(8):  # every board at ~100 mm, facing the camera
        t = np.array([-25.0 + rng.uniform(-20, 20), -17.5 + rng.uniform(-15, 15), 100.0 + rng.uniform(-3, 3)])
        rvec = rng.uniform(-0.05, 0.05, 3)
        uv, _ = cam.project(obj @ cv2.Rodrigues(rvec)[0].T + t)
        dets.append((f"{k}", BoardDetection(True, None, uv, obj, np.arange(len(obj)), 2.0, 2.0, 1.0, cam.size)))
    res = calibrate_detections(dets, board, cam.size, CameraCalibOptions(models=("radtan",), max_outlier_rounds=0))
    assert any(w.startswith("the board distances span only") for w in res.warnings), res.warnings
    assert any(w.startswith("every board faces the camera") for w in res.warnings), res.warnings


# ------------------------------------------------------------------------------------------ detection details
def test_detection_orders_corners_in_the_board_frame(fish_set):
    board = load_board(fish_set / "calib" / "board.json")
    img = read_image(fish_set / "calib" / "camera" / "05.png")
    h, w = img.shape[:2]
    d0 = detect_board(img, board)
    d180 = detect_board(np.ascontiguousarray(img[::-1, ::-1]), board)
    assert d0.ok and d180.ok
    assert np.array_equal(d0.ids, np.arange(54)) and np.allclose(d0.object_points, board.corner_points_mm())
    # turning the picture by 180 degrees does not turn the board frame: corner k stays corner k
    assert np.max(np.abs(d180.image_points - (np.array([w - 1.0, h - 1.0]) - d0.image_points))) < 0.01
    # 16-bit grey frames give the same corners as 8-bit colour ones
    g16 = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257
    d16 = detect_board(g16, board)
    assert d16.ok and np.max(np.abs(d16.image_points - d0.image_points)) < 0.05
    assert d0.image_points.dtype == np.float64 and d0.image_points.shape == (54, 2)


def test_charuco_too_few_corners(fish_set):
    folder = fish_set / "calib" / "camera_charuco"
    board = load_board(folder / "board.json")
    name, img = load_camera_views(folder)[0]
    det = detect_board(img, board)
    assert det.ok
    # keep only the left quarter of the picture around the board's first corners
    u0 = float(np.min(det.image_points[:, 0]))
    crop = img.copy()
    crop[:, int(u0 + 0.2 * (np.max(det.image_points[:, 0]) - u0)):] = 0
    d2 = detect_board(crop, board)
    assert not d2.ok
    assert d2.reason.startswith("too few corners") or d2.reason.startswith("board not found"), d2.reason
    d3 = detect_board(img, board, CameraCalibOptions(min_corners=det.n_corners + 1))
    assert d3.reason == f"too few corners ({det.n_corners} < {det.n_corners + 1})"


# ------------------------------------------------------------------------------------------ files
def test_load_camera_views(tmp_path, fish_set):
    with pytest.raises(InputError, match="no such folder"):
        load_camera_views(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    with pytest.raises(InputError, match="holds no images"):
        load_camera_views(tmp_path / "empty")
    d = tmp_path / "views"
    d.mkdir()
    img = read_image(fish_set / "calib" / "camera" / "00.png")
    write_png(d / "b.png", cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257)
    cv2.imwrite(str(d / "a.JPG"), img[..., ::-1])
    write_png(d / "c.png", img)
    views = load_camera_views(d)
    assert [n for n, _ in views] == ["a.JPG", "b.png", "c.png"]
    assert views[0][1].shape == img.shape and views[1][1].dtype == np.uint16 and views[1][1].ndim == 2
    (d / "d.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(InputError, match="d.png"):
        load_camera_views(d)


def test_views_of_different_sizes_are_refused(fish_set):
    views = load_camera_views(fish_set / "calib" / "camera")[:2]
    board = load_board(fish_set / "calib" / "board.json")
    small = ("small.png", views[1][1][:100, :200])
    with pytest.raises(InputError, match="small.png: image is 200x100"):
        calibrate_camera([views[0], small], board)


def test_options_are_checked():
    with pytest.raises(ValueError, match="models"):
        CameraCalibOptions(models=())
    with pytest.raises(ValueError, match="models"):
        CameraCalibOptions(models=("pinhole",))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min_views"):
        CameraCalibOptions(min_views=2)


def test_report_figures(tmp_path, fish_result):
    from endo3d.calib.report_camera import camera_report_figures

    paths = camera_report_figures(fish_result, None, tmp_path / "report")
    assert [p.name for p in paths] == ["camera_per_view_rms.png", "camera_residuals.png", "camera_coverage.png"]
    for p in paths:
        im = cv2.imread(str(p))
        assert im is not None and im.shape[0] > 100


def test_blur_is_judged_against_the_set():
    cam = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    board = Board(type="chessboard", inner_corners=(9, 6), square_mm=5.0)
    dets = synthetic_detections(cam, board, n_views=8, seed=3)  # edge width 2 px, fine detail 1.0
    soft = synthetic_detections(cam, board, n_views=9, seed=4)[-1][1]
    soft.edge_width_px = 6.0  # found, but 3x softer than the others
    lost_blurred = BoardDetection.failed("board not found", cam.size, image_edge_width_px=9.0, fine_detail=0.01)
    lost_scene = BoardDetection.failed("board not found", cam.size, image_edge_width_px=9.0, fine_detail=0.8)
    res = calibrate_detections(dets + [("soft", soft), ("lost_blurred", lost_blurred), ("lost_scene", lost_scene)],
                               board, cam.size, CameraCalibOptions(models=("radtan",)))
    reasons = dict(res.rejected)
    assert reasons["soft"] == "blurred (edge width 6.0 px > 2.5 x the median 2.0 px of the views)"
    assert reasons["lost_blurred"].startswith("blurred (edge width 9.0 px")
    assert reasons["lost_blurred"].endswith("the board could not be found")
    assert reasons["lost_scene"] == "board not found"
    assert len(res.accepted) == 8


# ------------------------------------------------------------------------------------------ lenses with an image circle
@pytest.fixture(scope="module")
def circ_set(tmp_path_factory) -> Path:
    """The circular fisheye (1032x778, 190 degrees across a 370 px image circle, black outside)."""
    out = tmp_path_factory.mktemp("circ") / "set"
    opts = SimulateOptions(n_camera_views=14, n_projector_views=1, scenes=("plane_30mm",), seed=5)
    return simulate_set(out, circular_fisheye_device(), line_pattern(), opts)


@pytest.fixture(scope="module")
def circ_result(circ_set):
    return calibrate_camera_folder(circ_set / "calib" / "camera")


def _opencv_fisheye_rms(res, guess: np.ndarray | None) -> float:
    """cv2.fisheye.calibrate on the corners endo3d used (endo3d's flags); NaN when OpenCV raises."""
    o = [res.object_points[n].reshape(1, -1, 3) for n in res.accepted]
    p = [res.image_points[n].reshape(1, -1, 2) for n in res.accepted]
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    if guess is not None:
        flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    K = np.zeros((3, 3)) if guess is None else guess.copy()
    try:
        rms, *_ = cv2.fisheye.calibrate(o, p, res.image_size, K, np.zeros((4, 1)), flags=flags,
                                        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10))
    except cv2.error:
        return float("nan")
    return float(rms)


#: Fragments of OpenCV's own error text that must never reach the user.
RAW_OPENCV = ("cv::", "error: (", "Assertion", "minimumHomographyPoints", "CALIB_", "input array", ">     ")


def _user_texts(res) -> list[str]:
    return list(res.warnings) + [r for _, r in res.rejected] + list(res.model_failures.values())


def test_circular_fisheye_device_is_recovered(circ_set, circ_result):
    res = circ_result
    true = _true_camera(circ_set)
    assert res.model == "fisheye" and res.rejected == [] and len(res.accepted) == 14
    # the circle from the views alone: measured (515.84, 389.14, 369.69) against (515.8, 389.1, 370.0)
    assert res.image_circle is not None
    assert np.allclose(res.image_circle, true.circle, atol=1.0), (res.image_circle, true.circle)
    assert res.camera.circle == res.image_circle  # the lens model holds over the whole circle
    # clean renders: measured RMS 0.052 px, held-out 0.053 px; radtan cannot hold 190 degrees
    assert res.rms_px < 0.1 and res.heldout_rms_px["fisheye"] < 0.1
    # intrinsics: measured fx 218.87 against 219.07 (0.09 %), principal point within 0.02 px
    assert abs(res.camera.fx / true.fx - 1) < 0.005 and abs(res.camera.fy / true.fy - 1) < 0.005
    assert abs(res.camera.cx - true.cx) < 0.5 and abs(res.camera.cy - true.cy) < 0.5
    # where the board was seen: measured max 0.16 px, mean 0.10 px
    mx, mean, _ = reprojection_difference(res.camera, true, within=_all_corners(res))
    assert mx < 0.3 and mean < 0.2, (mx, mean)
    # the warnings look inside the circle: its rim, never the frame's corners (which image nothing)
    assert not any("image corners" in w for w in res.warnings), res.warnings
    cov = [w for w in res.warnings if w.startswith("no board corners")]
    assert all("of the image circle" in w for w in cov)
    assert not any(c in w for w in cov for c in ("top-left", "top-right", "bottom-left", "bottom-right"))
    assert not any(f in t for t in _user_texts(res) for f in RAW_OPENCV)
    s = res.summary()
    assert s["image_circle"]["radius_px"] == pytest.approx(res.image_circle[2]) and json.dumps(s)


def test_circular_fisheye_matches_opencv_on_the_same_corners(circ_result):
    res = circ_result
    # OpenCV's own start (180 degrees across the frame's long side) does not get going on these corners
    own = _opencv_fisheye_rms(res, None)
    # from a first guess it reaches its optimum: endo3d's fit is there (measured 0.0522 and 0.0522 px)
    guessed = _opencv_fisheye_rms(res, res.camera.K)
    best = np.nanmin([own, guessed])
    assert res.rms_px <= 1.1 * best, (res.rms_px, own, guessed)


def test_circular_fisheye_report_figures(tmp_path, circ_result):
    from endo3d.calib.report_camera import camera_report_figures

    paths = camera_report_figures(circ_result, None, tmp_path / "report")
    assert [p.name for p in paths] == ["camera_per_view_rms.png", "camera_residuals.png", "camera_coverage.png"]
    assert all(cv2.imread(str(p)) is not None for p in paths)


def test_coverage_and_reach_warnings_use_the_circle():
    cam = Camera("fisheye", 1032, 778, 219.0, 219.0, 515.8, 389.1, (0.012, -0.003, 0.0004, 0.0), (515.8, 389.1, 370.0))
    board = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)
    dets = synthetic_detections(cam, board, n_views=9, seed=3, region=(0.38, 0.36, 0.62, 0.64), span=(0.3, 0.5))
    opts = CameraCalibOptions(models=("fisheye",))
    res = calibrate_detections(dets, board, cam.size, opts, image_circle=cam.circle)
    assert res.image_circle == cam.circle
    reach = [w for w in res.warnings if "far from" in w]
    assert len(reach) == 1 and "rim of the image circle" in reach[0] and "image corners" not in reach[0]
    cov = [w for w in res.warnings if w.startswith("no board corners")]
    # the frame's corner cells image (almost) nothing: only the cells inside the circle are named
    assert len(cov) == 1 and "of the image circle" in cov[0]
    assert not any(c in cov[0] for c in ("top-left", "top-right", "bottom-left", "bottom-right"))
    # the same corners without the circle: the frame's corners are asked for
    plain = Camera("fisheye", 1032, 778, 219.0, 219.0, 515.8, 389.1, (0.012, -0.003, 0.0004, 0.0))
    res2 = calibrate_detections(dets, board, plain.size, opts)
    assert any("image corners" in w for w in res2.warnings)
    assert any("top-left" in w for w in res2.warnings if w.startswith("no board corners"))


def test_fisheye_projection_and_its_jacobian():
    from endo3d.calib.lens import _fisheye_project

    x = np.array([219.0, 221.0, 515.8, 389.1, 0.012, -0.003, 0.0004, -0.0001])
    cam = Camera("fisheye", 1032, 778, *x[:4], tuple(x[4:]), (515.8, 389.1, 370.0))
    obj = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0).corner_points_mm()
    rv, tv = np.array([0.0, 1.0, 0.1]), np.array([8.0, -8.0, 4.0])  # corners from 76 to 122 degrees
    X = obj @ cv2.Rodrigues(rv)[0].T + tv
    assert np.any(X[:, 2] < 0) and np.any(X[:, 2] > 0)
    uv, Ji, Jp = _fisheye_project(x, obj, rv, tv, jac=True)
    np.testing.assert_allclose(uv, cam.project(X)[0], atol=1e-9)
    for J, base, k in ((Ji, x, 8), (Jp, np.concatenate([rv, tv]), 6)):
        for j in range(k):
            h = 1e-6 * max(1.0, abs(base[j]))
            d = np.zeros(k)
            d[j] = h
            if k == 8:
                num = (_fisheye_project(x + d, obj, rv, tv) - _fisheye_project(x - d, obj, rv, tv)) / (2 * h)
            else:
                num = (_fisheye_project(x, obj, rv + d[:3], tv + d[3:])
                       - _fisheye_project(x, obj, rv - d[:3], tv - d[3:])) / (2 * h)
            np.testing.assert_allclose(J[:, :, j], num, rtol=1e-5, atol=1e-5)


def _fisheye_case():
    cam = Camera("fisheye", 960, 540, 420.0, 420.0, 481.0, 268.0, (-0.04, 0.01, -0.002, 0.0))
    board = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)
    return cam, board, synthetic_detections(cam, board, n_views=9, seed=5, noise_px=0.05)


def test_opencv_stopping_on_a_view_is_said_in_plain_words(monkeypatch):
    cam, board, dets = _fisheye_case()
    real = cv2.fisheye.calibrate
    n_all = len(dets)

    def calibrate(o, p, *args, **kwargs):  # OpenCV's CALIB_CHECK_COND on the third view of the whole set
        if len(o) == n_all:
            raise cv2.error("OpenCV(5.1.0) /io/opencv/modules/calib/src/fisheye.cpp:1025: error: (-5:Bad argument) "
                            "CALIB_CHECK_COND - Ill-conditioned matrix for input array 2 in function "
                            "'CalibrateExtrinsics'")
        return real(o, p, *args, **kwargs)

    monkeypatch.setattr(cv2.fisheye, "calibrate", calibrate)
    res = calibrate_detections(dets, board, cam.size, CameraCalibOptions(models=("fisheye",)))
    # the view is left out of OpenCV's fit only: endo3d's own least squares takes it back
    assert res.model == "fisheye" and res.rejected == [] and "02" in res.accepted
    assert res.rms_px < 0.1
    note = [w for w in res.warnings if w.startswith("02: ")]
    assert len(note) == 1, res.warnings
    assert "ill-conditioned" in note[0] and "retake it with the board tilted less" in note[0]
    assert not any(f in t for t in _user_texts(res) for f in RAW_OPENCV)


def test_opencv_stopping_everywhere_falls_back_to_endo3d(monkeypatch):
    cam, board, dets = _fisheye_case()

    def calibrate(*args, **kwargs):  # what OpenCV 5.1 says when its first guess cannot place a view
        raise cv2.error("OpenCV(5.1.0) fisheye.cpp:840: error: (-215:Assertion failed) Too few image points can be "
                        "undistorted to estimate the initial pose (expected: 'validImagePoints.rows >= "
                        "minimumHomographyPoints'), where\n>     'validImagePoints.rows' is 2\n> must be greater than "
                        "or equal to\n>     'minimumHomographyPoints' is 4")

    monkeypatch.setattr(cv2.fisheye, "calibrate", calibrate)
    res = calibrate_detections(dets, board, cam.size, CameraCalibOptions(models=("fisheye",)))
    assert res.model == "fisheye" and len(res.accepted) == 9
    # the same optimum as OpenCV's (unpatched) fit: measured RMS 0.0684 px both
    monkeypatch.undo()
    ref = calibrate_detections(dets, board, cam.size, CameraCalibOptions(models=("fisheye",)))
    assert abs(res.rms_px - ref.rms_px) < 1e-3 * ref.rms_px, (res.rms_px, ref.rms_px)
    assert reprojection_difference(res.camera, ref.camera)[0] < 0.01
    note = [w for w in res.warnings if "could not start from any first guess" in w]
    assert len(note) == 1 and "cannot place the corners" in note[0]
    assert not any(f in t for t in _user_texts(res) for f in RAW_OPENCV)


# ------------------------------------------------------------------------------------------ real circular fisheye
#: The photographs in which OpenCV's SB detector finds the 8x11 board (the data set's README.txt).
DELTILLE_BOARDS = ("0000.png", "0001.png", "0002.png", "0004.png", "0143.png", "0217.png")


@pytest.fixture(scope="module")
def deltille(tmp_path_factory, real_data):
    """The Deltille photographs (1600x1200, circular fisheye) as a capture: calib/board.json and calib/camera/."""
    root = real_data("deltille-fisheye", "fisheye").parent
    calib = tmp_path_factory.mktemp("deltille") / "calib"
    (calib / "camera").mkdir(parents=True)
    # patterns/checkerboard_8x11_20mm.pdf: 9x12 squares of 20 mm
    (calib / "board.json").write_text(json.dumps({"type": "chessboard", "inner_corners": [8, 11], "square_mm": 20.0}))
    for f in sorted((root / "fisheye").glob("*.png")):
        (calib / "camera" / f.name).write_bytes(f.read_bytes())
    # six photographs show the board and one of them is refused (see below): five views, one fewer
    # than the default minimum, which asks for a set larger than this sample of the data set
    return calibrate_camera_folder(calib / "camera", CameraCalibOptions(min_views=5)), calib / "camera"


@pytest.mark.slow  # calibrates the real 1032x778 fisheye photographs (35-60 s)
def test_real_circular_fisheye_photographs(deltille):
    res, folder = deltille
    assert len(res.detections) == 9 and res.model == "fisheye"
    # the image circle, against the lit extent of the brightest image along the row through its centre:
    # measured (793.6, 610.5), radius 597.7 px; the lit row spans columns 200-1390 (595 px, centre 795)
    assert res.image_circle is not None
    u0, v0, r = res.image_circle
    from endo3d.calib.circle import max_image

    M = max_image(read_image(p) for p in sorted(folder.glob("*.png")))
    row = M[int(v0) - 10:int(v0) + 11].mean(axis=0)
    lit = np.nonzero(row > 0.5 * np.median(row[row > 0.1]))[0]
    r_lit, u_lit = (lit[-1] - lit[0]) / 2, (lit[-1] + lit[0]) / 2
    assert abs(r - r_lit) < 0.02 * r and abs(u0 - u_lit) < 5.0, (res.image_circle, lit[0], lit[-1])
    # every view that shows the board is used or refused with its reason; the others: no board
    reasons = dict(res.rejected)
    for n in DELTILLE_BOARDS:
        assert n in res.accepted or reasons.get(n, "").startswith("outlier residuals ("), (n, reasons.get(n))
    assert {n for n in res.detections if n not in DELTILLE_BOARDS} == {n for n, r in res.rejected
                                                                         if r.startswith("board not found")}
    # measured: 0217.png refused (its outer column of squares, squeezed at 110 degrees, is detected
    # several px off: RMS 1.74 px against 0.13 px); OpenCV could not take it either, and a warning says so
    assert len(res.accepted) >= 5
    for n in reasons:
        if n in DELTILLE_BOARDS:
            assert any(w.startswith(f"{n}: OpenCV's fisheye calibration") for w in res.warnings), res.warnings
    # RMS within 10 % of OpenCV's on the same corners: OpenCV's own start does not get going (5.1 stops
    # or diverges); from a first guess it reaches 0.1550 px, endo3d 0.1550 px
    own = _opencv_fisheye_rms(res, None)
    guessed = _opencv_fisheye_rms(res, res.camera.K)
    assert math.isfinite(guessed)
    assert res.rms_px <= 1.1 * np.nanmin([own, guessed]), (res.rms_px, own, guessed)
    # beyond the outermost corners the polynomial folds over: the camera holds out to a smaller circle, said so
    assert res.camera.circle is not None and res.camera.circle[2] <= r
    if res.camera.circle[2] < r - 0.5:
        assert any(w.startswith("the fitted lens model is one-to-one only out to") for w in res.warnings)
    assert not any(f in t for t in _user_texts(res) for f in RAW_OPENCV)
