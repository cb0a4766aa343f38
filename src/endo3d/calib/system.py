"""``endo3d calibrate``: camera first, then the laser, from a capture set's ``calib/`` folder alone.

Camera: OpenCV calibration of the board views (radtan and fisheye, chosen by held-out error).
Laser: for each ``NN_white`` / ``NN_pattern`` pair, the board pose from the white frame, the line's
sub-pixel centres from the pattern frame, lifted onto the board plane: 3D points of the light sheet;
then the light-surface models and the depth spline (see :mod:`endo3d.calib.laser`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endo3d import __version__
from endo3d.calib.camera import CameraCalibOptions, CameraCalibResult, calibrate_camera, load_camera_views
from endo3d.calib.laser import LaserCalibOptions, LaserCalibResult, PoseSheet, calibrate_light_sheet
from endo3d.calib.pairs import board_line_points, flat_field, laser_colour, load_pairs, pair_board_pose
from endo3d.detect.line import LineDetectOptions, detect_line
from endo3d.io.board import load_board
from endo3d.io.errors import InputError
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
    """What became of one board/pattern pair: used (with its points and depth) or refused (why)."""

    name: str
    ok: bool
    reason: str | None
    n_points: int = 0
    depth_mm: float | None = None
    note: str = ""  # how the pair was taken (CalibPair.note)
    file: str = ""  # its pattern frame's file name


@dataclass
class SystemCalibResult:
    system: SystemFile
    camera: CameraCalibResult
    laser: LaserCalibResult
    pairs: list[PairResult]
    sheets: list[PoseSheet]


def _camera_and_pairs(calib_dir: Path, options: CalibrateOptions, step):
    """Camera calibration, and the board/pattern pairs of ``projector/`` with the laser's colour weights."""
    board = load_board(calib_dir / "board.json")
    step("camera calibration")
    views = load_camera_views(calib_dir / "camera")
    cam_res = calibrate_camera(views, board, options.camera)
    cam = cam_res.camera
    proj_dir = calib_dir / "projector"
    pairs = load_pairs(proj_dir, cam.size)
    # the laser's colour, as seen by this camera in the calibration pairs (grey frames: equal weights)
    w = laser_colour(pairs, options.detect)
    return cam_res, cam, board, proj_dir, pairs, w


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
    cam_res, cam, board, proj_dir, pairs, w = _camera_and_pairs(calib_dir, options, step)
    results: list[PairResult] = []
    sheets: list[PoseSheet] = []
    widths = []
    for k, pair in enumerate(pairs):
        name = pair.name
        step(f"laser pair {name} ({k + 1}/{len(pairs)})")
        pose = pair_board_pose(pair, board, cam, w, options.camera, options.detect)
        if isinstance(pose, str):
            results.append(PairResult(name, False, pose, note=pair.note, file=pair.label))
            continue
        R, t = pose
        # the line read in the flat-fielded frame: the same on paper, on ink and across square edges
        det = detect_line(flat_field(pair, options.detect.line_sigma_px, options.detect.axis), w, options.detect)
        v = det.valid()
        if v.sum() == 0:
            results.append(PairResult(name, False, f"{pair.label}: no laser line found", note=pair.note,
                                      file=pair.label))
            continue
        widths.append(np.nanmedian(det.width_px[v]) / 2.355)  # FWHM -> sigma
        uv, X, _ = board_line_points(cam, board, R, t, det.uv[v])
        if X.shape[0] < options.laser.min_points_per_pose:
            results.append(PairResult(name, False, f"{pair.label}: only {X.shape[0]} line points on the board",
                                      note=pair.note, file=pair.label))
            continue
        sheets.append(PoseSheet(name, uv, X))
        results.append(PairResult(name, True, None, int(X.shape[0]), float(np.median(X[:, 2])), note=pair.note,
                                  file=pair.label))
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
