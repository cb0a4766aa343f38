"""``endo3d calibrate``: camera first, then the laser or the stripes, from a capture set's ``calib/`` alone.

Camera: OpenCV calibration of the board views (radtan and fisheye, chosen by held-out error;
:mod:`endo3d.calib.camera`), or a camera calibrated before. Then the board/pattern pairs
(:mod:`endo3d.calib.pairs`) calibrate the ruler's light sheet (:mod:`endo3d.calib.line`) or every
stripe of a coded pattern and the projector (:mod:`endo3d.calib.coded`). Either way the result is a
:class:`~endo3d.calib.result.CalibrationResult`; when that second stage fails, the camera is kept
(:class:`ProjectorStageError`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


from endo3d import __version__
from endo3d.calib.camera import CameraCalibOptions, CameraCalibResult, calibrate_camera, load_camera_views
from endo3d.calib.coded import calibrate_coded_pairs, check_coded_pattern
from endo3d.calib.laser import LaserCalibOptions
from endo3d.calib.line import calibrate_line_pairs
from endo3d.calib.pairs import laser_colour, load_pairs
from endo3d.calib.result import CalibrationResult, CameraOnlyResult
from endo3d.calib.stripes import StripesCalibOptions
from endo3d.detect.line import LineDetectOptions
from endo3d.detect.stripes import StripeDetectOptions
from endo3d.io.board import Board, load_board
from endo3d.io.errors import InputError
from endo3d.io.system import CAMERA_FILE_VERSION, CameraEntry, CameraFile, now_iso
from endo3d.patterns.pattern import Pattern


@dataclass(frozen=True)
class CalibrateOptions:
    """Options of ``endo3d calibrate``, one per stage: the camera; the ruler's line (its detection and
    the light-sheet fit); a coded pattern's stripes (their detection and the projector and stripe fits)."""

    camera: CameraCalibOptions = field(default_factory=CameraCalibOptions)
    laser: LaserCalibOptions = field(default_factory=LaserCalibOptions)
    detect: LineDetectOptions = field(default_factory=LineDetectOptions)
    stripe_detect: StripeDetectOptions = field(default_factory=StripeDetectOptions)
    stripes: StripesCalibOptions = field(default_factory=StripesCalibOptions)


class ProjectorStageError(InputError):
    """The laser or stripe calibration failed after the camera was calibrated: ``camera`` keeps it."""

    def __init__(self, message: str, camera: CameraCalibResult):
        super().__init__(message)
        self.camera = camera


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
                     progress=None, camera: CameraFile | None = None,
                     camera_source: str = "camera.json") -> CalibrationResult:
    """Calibrate the camera, then the laser (the ruler's line) or every stripe (a coded pattern).

    Parameters
    ----------
    calib_dir : path
        ``board.json``, ``camera/`` (unless ``camera`` is given) and ``projector/``.
    pattern : Pattern
        One stripe: the ruler (:func:`endo3d.calib.line.calibrate_line_pairs`); a coded pattern
        (:func:`endo3d.calib.coded.calibrate_coded_pairs`).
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
        check_coded_pattern(pattern)  # before the camera's minutes of work
    step = progress or (lambda label: None)
    cam_res, board = _camera_stage(calib_dir, options, step, camera, camera_source)
    proj_dir = calib_dir / "projector"
    try:
        pairs = load_pairs(proj_dir, cam_res.camera.size)
        # the laser's colour, as seen by this camera in the calibration pairs (grey frames: equal weights)
        w = laser_colour(pairs, options.detect, many_lines=len(pattern.stripes) > 1)
        if len(pattern.stripes) != 1:
            return calibrate_coded_pairs(cam_res, board, pairs, w, proj_dir, pattern, options, step)
        return calibrate_line_pairs(cam_res, board, pairs, w, proj_dir, pattern, options, step)
    except ProjectorStageError:
        raise
    except InputError as err:
        raise ProjectorStageError(str(err), cam_res) from None
