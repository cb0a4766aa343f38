"""Calibrating the ruler's line: its light sheet from the board/pattern pairs, the camera known.

For each ``NN_white`` / ``NN_pattern`` pair (or a laser-on photo alone, :mod:`endo3d.calib.pairs`)
the board pose comes from the laser-free view, the line's sub-pixel centres from the flat-fielded
pattern frame, lifted onto the board's plane: 3D points of the light sheet. Pairs whose line lies
off the sheet the others share are left out (:func:`odd_sheets`); then the light-surface models and
the depth spline are fitted and compared on held-out poses (:mod:`endo3d.calib.laser`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endo3d import __version__
from endo3d.calib.camera import CameraCalibResult
from endo3d.calib.laser import PoseSheet, calibrate_light_sheet, fit_plane
from endo3d.calib.pairs import CalibPair, board_line_points, flat_field, pair_board_pose, print_weights
from endo3d.calib.result import CalibrationResult, PairResult
from endo3d.detect.line import detect_line
from endo3d.io.board import Board
from endo3d.io.errors import InputError
from endo3d.io.system import (SYSTEM_FILE_VERSION, CameraEntry, LaserEntry, PatternEntry, SplineEntry, StripeEntry,
                              SurfaceEntry, SystemFile, now_iso, pattern_fingerprint)
from endo3d.patterns.pattern import Pattern


def odd_sheets(sheets: list[PoseSheet], factor: float = 5.0, floor: float = 1e-3) -> dict[str, str]:
    """The poses whose line does not lie on the light sheet the others share: name -> why.

    Each pose against a plane fitted to all the others (leave one out): its median distance to that
    plane is compared with the other poses' own; beyond ``factor`` times their median (and beyond
    ``floor`` times the pose's depth, as a plane fit is good to a small share of the depth), the
    pose is odd: its board pose is off (a poor detection, a bent board) or its line is not the
    laser's. Needs 5 poses or more; the worst is taken out first, then the rest looked at again.
    """
    out: dict[str, str] = {}
    live = list(sheets)
    while len(live) >= 5:
        med = []
        for i, s in enumerate(live):
            pl = fit_plane(np.concatenate([o.points for j, o in enumerate(live) if j != i]))
            med.append(float(np.median(np.abs(s.points @ pl.normal - pl.offset))))
        med = np.array(med)
        k = int(np.argmax(med))
        typical = float(np.median(np.delete(med, k)))
        depth = float(np.median(live[k].points[:, 2]))
        if med[k] <= max(factor * typical, floor * depth):
            break
        out[live[k].name] = (f"its line lies {med[k]:.3f} mm off the light sheet the other pairs share (theirs: "
                             f"{typical:.3f} mm): a poor board pose, or not the laser's line")
        live.pop(k)
    return out


def calibrate_line_pairs(cam_res: CameraCalibResult, board: Board, pairs: list[CalibPair], w: np.ndarray, proj_dir: Path,
                         pattern: Pattern, options, step) -> CalibrationResult:
    """The ruler's light sheet from the board/pattern pairs, the camera calibrated (called by
    :func:`endo3d.calib.system.calibrate_system`).

    Parameters
    ----------
    cam_res : CameraCalibResult
    board : Board
    pairs : list of CalibPair (frames read)
    w : (3,) float64 — the laser's colour weights
    proj_dir : Path — for the messages
    pattern : Pattern — the single line
    options : CalibrateOptions — its ``camera``, ``detect`` and ``laser`` stages
    step : callable(label) — progress

    Raises
    ------
    InputError
        Too few usable pairs (the message names the refused ones and why).
    """
    cam = cam_res.camera
    board_poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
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
        # the line read in the flat-fielded frame: the same on paper, on ink and across square edges;
        # where dividing by a dark background leaves more clutter than the detector accepts, in the
        # frame as it is
        det = detect_line(flat_field(pair, options.detect.line_sigma_px, options.detect.axis), w, options.detect)
        if not det.found:
            det = detect_line(pair.pattern, w, options.detect)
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
        board_poses[name] = (R, t)
        results.append(PairResult(name, True, None, int(X.shape[0]), float(np.median(X[:, 2])), note=pair.note,
                                  file=pair.label))
    if sheets:  # each point weighted by the noise of the print under it (ink is noisier than paper)
        for s, wt in zip(sheets, print_weights(board, cam, [(s.points, *board_poses[s.name]) for s in sheets])):
            s.weights = wt
    for name, why in odd_sheets(sheets).items():
        r = next(r for r in results if r.name == name)
        r.ok, r.reason, r.n_points, r.depth_mm = False, f"{r.file}: {why}", 0, None
        sheets = [s for s in sheets if s.name != name]
    try:
        las = calibrate_light_sheet(cam, sheets, options.laser)
    except ValueError as err:
        bad = "; ".join(r.reason for r in results if not r.ok)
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
    return CalibrationResult(sysf, cam_res, results, laser=las, sheets=sheets)
