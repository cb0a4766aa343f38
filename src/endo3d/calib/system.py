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
from endo3d.calib.pairs import board_line_points, flat_field, laser_colour, load_pairs, pair_board_pose, print_weights
from endo3d.detect.line import LineDetectOptions, detect_line
from endo3d.io.board import Board, load_board
from endo3d.io.errors import InputError
from endo3d.io.system import (CAMERA_FILE_VERSION, SYSTEM_FILE_VERSION, CameraEntry, CameraFile, LaserEntry, PatternEntry, SplineEntry, StripeEntry,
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


class ProjectorStageError(InputError):
    """The laser or stripe calibration failed after the camera was calibrated: ``camera`` keeps it."""

    def __init__(self, message: str, camera: CameraCalibResult):
        super().__init__(message)
        self.camera = camera


@dataclass
class CameraOnlyResult:
    """``endo3d calibrate --camera-only``: the camera on its own (:class:`CameraFile`) and its calibration."""

    camera_file: CameraFile
    camera: CameraCalibResult


def camera_file(cam_res: CameraCalibResult) -> CameraFile:
    """The ``camera.json`` of a camera calibration."""
    cam = cam_res.camera
    return CameraFile(version=CAMERA_FILE_VERSION, generator=f"endo3d {__version__} calibrate", created=now_iso(),
                      image_size=cam.size,
                      camera=CameraEntry.from_camera(cam, cam_res.rms_px, {k: float(v) for k, v in
                                                                           cam_res.heldout_rms_px.items()},
                                                     len(cam_res.accepted)),
                      quality={"camera_rms_px": float(cam_res.rms_px), "camera_model": cam_res.model,
                               "views_used": len(cam_res.accepted), "views_rejected": len(cam_res.rejected)},
                      warnings=list(cam_res.warnings))


def _reused_camera(cf: CameraFile, board: Board, source: str) -> CameraCalibResult:
    """A camera given by the user (``--camera``), in the shape of a calibration result with no views."""
    cam = cf.camera.to_camera()
    return CameraCalibResult(camera=cam, model=cam.model, rms_px=cf.camera.rms_px, per_view_rms_px={},
                             heldout_rms_px=dict(cf.camera.heldout_rms_px), model_failures={}, rejected=[],
                             accepted=[], poses={}, image_points={}, object_points={}, ids={}, residuals={},
                             detections={}, warnings=[f"camera reused from {source} (not calibrated again)"],
                             image_size=cam.size, board=board, image_circle=cam.circle)


def _camera_stage(calib_dir: Path, options: CalibrateOptions, step, camera: CameraFile | None = None,
                  camera_source: str = "camera.json") -> tuple[CameraCalibResult, Board]:
    """The board, and the camera: calibrated from ``camera/``, or the one given."""
    board = load_board(calib_dir / "board.json")
    if camera is not None:
        return _reused_camera(camera, board, camera_source), board
    step("camera calibration")
    views = load_camera_views(calib_dir / "camera")
    return calibrate_camera(views, board, options.camera), board


def calibrate_camera_only(calib_dir: str | Path, options: CalibrateOptions = CalibrateOptions(),
                          progress=None) -> CameraOnlyResult:
    """Calibrate the camera alone from ``calib_dir`` (``board.json``, ``camera/``)."""
    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise InputError(f"{calib_dir}: no such folder")
    cam_res, _ = _camera_stage(calib_dir, options, progress or (lambda label: None))
    return CameraOnlyResult(camera_file(cam_res), cam_res)


def calibrate_system(calib_dir: str | Path, pattern: Pattern, options: CalibrateOptions = CalibrateOptions(),
                     progress=None, camera: CameraFile | None = None, camera_source: str = "camera.json"):
    """Calibrate the camera, then the laser (the ruler's line) or every stripe (a coded pattern).

    Parameters
    ----------
    calib_dir : path
        ``board.json``, ``camera/`` (unless ``camera`` is given) and ``projector/``.
    pattern : Pattern
        One stripe: the ruler (:class:`SystemCalibResult`); a coded pattern:
        :func:`endo3d.calib.coded.calibrate_coded_pairs` (:class:`endo3d.calib.coded.CodedCalibResult`).
    options : CalibrateOptions
    progress : callable(label), optional
    camera : CameraFile, optional
        A camera calibrated before (``--camera camera.json``): ``camera/`` is not used.
    camera_source : str
        Its file name, for the messages.

    Raises
    ------
    ProjectorStageError
        The laser or stripe stage failed; the calibrated camera is in its ``camera``.
    InputError
        The camera stage failed, or the inputs are unreadable.
    """
    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise InputError(f"{calib_dir}: no such folder")
    if len(pattern.stripes) != 1:
        from endo3d.calib.coded import check_coded_pattern

        check_coded_pattern(pattern)  # before the camera's minutes of work
    step = progress or (lambda label: None)
    cam_res, board = _camera_stage(calib_dir, options, step, camera, camera_source)
    proj_dir = calib_dir / "projector"
    try:
        pairs = load_pairs(proj_dir, cam_res.camera.size)
        # the laser's colour, as seen by this camera in the calibration pairs (grey frames: equal weights)
        w = laser_colour(pairs, options.detect, many_lines=len(pattern.stripes) > 1)
        if len(pattern.stripes) != 1:
            from endo3d.calib.coded import calibrate_coded_pairs

            return calibrate_coded_pairs(cam_res, board, pairs, w, proj_dir, pattern, options, step)
        return _calibrate_laser(cam_res, board, pairs, w, proj_dir, pattern, options, step)
    except ProjectorStageError:
        raise
    except InputError as err:
        raise ProjectorStageError(str(err), cam_res) from None


def odd_sheets(sheets: list[PoseSheet], factor: float = 5.0, floor: float = 1e-3) -> dict[str, str]:
    """The poses whose line does not lie on the light sheet the others share: name -> why.

    Each pose against a plane fitted to all the others (leave one out): its median distance to that
    plane is compared with the other poses' own; beyond ``factor`` times their median (and beyond
    ``floor`` times the pose's depth, as a plane fit is good to a small share of the depth), the
    pose is odd: its board pose is off (a poor detection, a bent board) or its line is not the
    laser's. Needs 5 poses or more; the worst is taken out first, then the rest looked at again.
    """
    from endo3d.calib.laser import fit_plane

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


def _calibrate_laser(cam_res: CameraCalibResult, board: Board, pairs, w: np.ndarray, proj_dir: Path,
                     pattern: Pattern, options: CalibrateOptions, step) -> SystemCalibResult:
    """The ruler's light sheet from the board/pattern pairs, with the camera calibrated."""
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
    return SystemCalibResult(sysf, cam_res, las, results, sheets)
