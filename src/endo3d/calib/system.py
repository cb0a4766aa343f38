"""``endo3d calibrate``: camera first, then the laser, from a capture set's ``calib/`` folder alone.

Camera: OpenCV calibration of the board views (radtan and fisheye, chosen by held-out error).
Laser: for each ``NN_white`` / ``NN_pattern`` pair, the board pose from the white frame, the line's
sub-pixel centres from the pattern frame, lifted onto the board plane: 3D points of the light sheet;
then the light-surface models and the depth spline (see :mod:`endo3d.calib.laser`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from endo3d import __version__
from endo3d.calib.camera import CameraCalibOptions, CameraCalibResult, calibrate_camera, detect_board, load_camera_views
from endo3d.calib.laser import LaserCalibOptions, LaserCalibResult, PoseSheet, calibrate_light_sheet
from endo3d.detect.line import LineDetectOptions, detect_line, laser_weights_from_frames
from endo3d.geometry.camera import Camera
from endo3d.io.board import Board, load_board
from endo3d.io.errors import InputError
from endo3d.io.images import read_image
from endo3d.io.system import (SYSTEM_FILE_VERSION, CameraEntry, LaserEntry, PatternEntry, SplineEntry, StripeEntry,
                              SurfaceEntry, SystemFile, now_iso, pattern_fingerprint)
from endo3d.patterns.pattern import Pattern


@dataclass(frozen=True)
class CalibrateOptions:
    """Options of ``endo3d calibrate`` (camera, laser and detection stages)."""

    camera: CameraCalibOptions = field(default_factory=CameraCalibOptions)
    laser: LaserCalibOptions = field(default_factory=LaserCalibOptions)
    detect: LineDetectOptions = field(default_factory=LineDetectOptions)


@dataclass
class PairResult:
    name: str
    ok: bool
    reason: str | None
    n_points: int = 0
    depth_mm: float | None = None


@dataclass
class SystemCalibResult:
    system: SystemFile
    camera: CameraCalibResult
    laser: LaserCalibResult
    pairs: list[PairResult]
    sheets: list[PoseSheet]


def board_pose(camera: Camera, image_points: np.ndarray, object_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Board pose (R_cam_from_board (3, 3), t_cam_from_board (3,) mm) from detected corners, any lens model."""
    xy = camera.undistort_points(image_points)
    ok = np.isfinite(xy).all(axis=1)
    if ok.sum() < 6:
        raise ValueError("too few board corners inside the lens' domain")
    good, rvec, tvec = cv2.solvePnP(object_points[ok].astype(np.float64), xy[ok].astype(np.float64), np.eye(3),
                                    None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not good:
        raise ValueError("board pose estimation failed")
    rvec, tvec = cv2.solvePnPRefineLM(object_points[ok].astype(np.float64), xy[ok].astype(np.float64), np.eye(3),
                                      None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.ravel()


def white_board_pose(white: np.ndarray, board: Board, camera: Camera, options: CalibrateOptions):
    """(R_cam_from_board, t_cam_from_board) from the white frame of a pair, or the reason (str) it failed."""
    det_b = detect_board(white, board, options.camera)
    if not det_b.ok:
        return f"white frame: {det_b.reason}"
    try:
        return board_pose(camera, det_b.image_points, det_b.object_points)
    except ValueError as err:
        return f"white frame: {err}"


def light_sheet_points(camera: Camera, board: Board, R: np.ndarray, t: np.ndarray, uv: np.ndarray,
                       margin_mm: float = 0.0, line_sigma_px: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Lift line pixels (N, 2) onto the board plane; keep those on the paper squares of the board.

    Where the printed squares change from ink to paper under the line, the line's cross profile is
    no longer symmetric and its centre is pulled toward the paper: points within 3 line widths of a
    square edge are left out, and so are points on ink (a twentieth of the light, so noisy). Returns
    (uv (M, 2), points (M, 3) mm, camera frame).
    """
    rays = camera.unproject(uv)
    n = R[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (n @ t) / (rays @ n)
    X = rays * s[:, None]
    Xb = (X - t) @ R
    w, h = board.size_mm
    inside = (np.isfinite(Xb).all(axis=1) & (s > 0) & (Xb[:, 0] >= margin_mm) & (Xb[:, 0] <= w - margin_mm)
              & (Xb[:, 1] >= margin_mm) & (Xb[:, 1] <= h - margin_mm))
    sq = board.square_mm
    with np.errstate(invalid="ignore"):
        gx, gy = Xb[:, 0] / sq, Xb[:, 1] / sq
        edge = np.minimum(np.abs(gx - np.round(gx)), np.abs(gy - np.round(gy))) * sq
        # the line's 1-sigma width on the board, mm: pixel footprint at that distance
        foot = np.linalg.norm(X, axis=1) / camera.fx / np.clip(np.abs(rays @ n), 0.2, 1.0)
        keep = inside & (edge > 3.0 * line_sigma_px * foot)
        if board.type == "chessboard":
            paper = (np.floor(gx).astype(np.int64) + np.floor(gy).astype(np.int64)) % 2 == 1
            keep &= paper
    return uv[keep], X[keep]


def _pairs(folder: Path) -> list[tuple[str, Path, Path]]:
    out = []
    for w in sorted(folder.glob("*_white.*")):
        stem = w.name[: -len("_white" + w.suffix)]
        cands = [p for p in folder.glob(f"{stem}_pattern.*")]
        if not cands:
            raise InputError(f"{w}: no matching {stem}_pattern image next to it")
        out.append((stem, w, cands[0]))
    return out


def _camera_and_pairs(calib_dir: Path, options: CalibrateOptions, step):
    """Camera calibration, and the pattern/white pairs of ``projector/`` with the laser's colour weights."""
    board = load_board(calib_dir / "board.json")
    step("camera calibration")
    views = load_camera_views(calib_dir / "camera")
    cam_res = calibrate_camera(views, board, options.camera)
    cam = cam_res.camera
    proj_dir = calib_dir / "projector"
    if not proj_dir.is_dir():
        raise InputError(f"{proj_dir}: no such folder (the laser calibration needs NN_white/NN_pattern pairs)")
    pairs = _pairs(proj_dir)
    if not pairs:
        raise InputError(f"{proj_dir}: no NN_white / NN_pattern pairs found")
    loaded = []
    weights = []
    for name, wp, pp in pairs:
        white = read_image(wp, expect_size=cam.size)
        pat = read_image(pp, expect_size=cam.size)
        loaded.append((name, white, pat))
        if white.ndim == 3 and pat.ndim == 3:
            weights.append(laser_weights_from_frames(pat, white))
    # the laser's colour, as seen by this camera in the calibration pairs (grey frames: equal weights)
    w = np.median(np.array(weights), axis=0) if weights else np.array([1 / 3, 1 / 3, 1 / 3])
    w = w / max(np.sum(np.abs(w)), 1e-12)
    return cam_res, cam, board, proj_dir, loaded, w


def calibrate_system(calib_dir: str | Path, pattern: Pattern, options: CalibrateOptions = CalibrateOptions(),
                     progress=None) -> SystemCalibResult:
    """Calibrate camera and laser from ``calib_dir`` (``board.json``, ``camera/``, ``projector/``)."""
    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise InputError(f"{calib_dir}: no such folder")
    if len(pattern.stripes) != 1:
        from endo3d.calib.coded import calibrate_coded_system

        return calibrate_coded_system(calib_dir, pattern, options, progress)
    step = progress or (lambda label: None)
    cam_res, cam, board, proj_dir, loaded, w = _camera_and_pairs(calib_dir, options, step)
    pairs = loaded
    results: list[PairResult] = []
    sheets: list[PoseSheet] = []
    widths = []
    for k, (name, white, pat) in enumerate(loaded):
        step(f"laser pair {name} ({k + 1}/{len(loaded)})")
        pose = white_board_pose(white, board, cam, options)
        if isinstance(pose, str):
            results.append(PairResult(name, False, pose))
            continue
        R, t = pose
        det = detect_line(pat, w, options.detect)
        v = det.valid()
        if v.sum() == 0:
            results.append(PairResult(name, False, "pattern frame: no laser line found"))
            continue
        widths.append(np.nanmedian(det.width_px[v]) / 2.355)  # FWHM -> sigma
        uv, X = light_sheet_points(cam, board, R, t, det.uv[v], line_sigma_px=widths[-1])
        if X.shape[0] < options.laser.min_points_per_pose:
            results.append(PairResult(name, False, f"pattern frame: only {X.shape[0]} line points on the board"))
            continue
        sheets.append(PoseSheet(name, uv, X))
        results.append(PairResult(name, True, None, int(X.shape[0]), float(np.median(X[:, 2]))))
    try:
        las = calibrate_light_sheet(cam, sheets, options.laser)
    except ValueError as err:
        bad = "; ".join(f"{r.name}: {r.reason}" for r in results if not r.ok)
        raise InputError(f"{proj_dir}: {err}" + (f" (rejected: {bad})" if bad else "")) from None
    stripe = pattern.stripes[0]
    if las.surface_model == "cone" and las.cone is not None:
        surf = SurfaceEntry(model="cone", apex_mm=tuple(las.cone.apex), axis=tuple(las.cone.axis),
                            alpha=las.cone.alpha, rms_mm=las.cone.rms_mm)
    else:
        surf = SurfaceEntry(model="plane", normal=tuple(las.plane.normal), offset_mm=las.plane.offset,
                            rms_mm=las.plane.rms_mm)
    spl = None
    if las.spline is not None:
        s = las.spline
        spl = SplineEntry(tx=list(map(float, s.tx)), ty=list(map(float, s.ty)), coeffs=list(map(float, s.coeffs)),
                          kx=s.kx, ky=s.ky, bbox=s.bbox, rms_mm=s.rms_mm)
    heldout = {k: float(v) for k, v in las.heldout_rms_mm.items()}
    sysf = SystemFile(
        version=SYSTEM_FILE_VERSION, generator=f"endo3d {__version__} calibrate", created=now_iso(),
        image_size=cam.size,
        camera=CameraEntry.from_camera(cam, cam_res.rms_px, {k: float(v) for k, v in cam_res.heldout_rms_px.items()},
                                       len(cam_res.accepted)),
        laser=LaserEntry(wavelength_nm=pattern.wavelength_nm, channel_weights=tuple(map(float, w)),
                         line_axis=options.detect.axis,
                         line_sigma_px=float(np.median(widths)) if widths else options.detect.line_sigma_px),
        pattern=PatternEntry(name=pattern.name, n_stripes=len(pattern.stripes), fingerprint=pattern_fingerprint(pattern)),
        stripes=[StripeEntry(id=stripe.id, alpha=stripe.alpha, surface=surf, spline=spl,
                             default_method=las.default_method, heldout_rms_mm=heldout)],
        depth_range_mm=las.depth_range_mm,
        quality={"camera_rms_px": float(cam_res.rms_px), "camera_model": cam_res.model,
                 "laser_points": las.n_points, "laser_pairs_used": len(sheets), "laser_pairs": len(pairs),
                 **{f"laser_heldout_rms_mm_{k}": float(v) for k, v in heldout.items()}},
        warnings=list(cam_res.warnings) + list(las.warnings)
        + [f"pair {r.name} skipped: {r.reason}" for r in results if not r.ok],
    )
    return SystemCalibResult(sysf, cam_res, las, results, sheets)
