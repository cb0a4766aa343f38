"""The camera stage's types: its options (:class:`CameraCalibOptions`), its error, a board's detection in
one view (:class:`BoardDetection`) and the stage's result (:class:`CameraCalibResult`).

The stage itself is :mod:`endo3d.calib.camera`; conventions there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.io.board import Board
from endo3d.io.errors import InputError

ModelName = Literal["radtan", "fisheye"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

#: What to tell the user when too few views are usable.
CAPTURE_ADVICE = ("capture at least {n} views of the whole board, spread over the image and tilted up to "
                  "45 degrees")


class CameraCalibError(InputError):
    """The views do not allow a camera calibration; the message says what to capture or fix."""


@dataclass(frozen=True)
class CameraCalibOptions:
    """Options of the camera calibration; the defaults work for endoscopes and ordinary cameras.

    Attributes
    ----------
    models : tuple of {"radtan", "fisheye"}
        Candidate lens models; the one with the lowest held-out reprojection error wins.
    folds : int
        k of the k-fold cross-validation over views used to choose the model (at most the number of
        views: leave-one-out then). Only used with more than one candidate model.
    min_views : int
        Fewest usable views accepted; below that :class:`CameraCalibError` says what to capture.
    outlier_factor, outlier_min_px : float
        A view whose reprojection RMS exceeds both ``outlier_factor`` x the median over the views and
        ``outlier_min_px`` is an outlier: it is removed and the camera refitted.
    max_outlier_rounds : int
        Rounds of outlier removal (each refits the camera).
    blur_rel : float
        A view is blurred when its edge width exceeds ``blur_rel`` x the median edge width of the set
        (and ``blur_min_px``).
    blur_min_px : float
        Edge widths (10-90 % rise distance, px) at or below this are never called blurred.
    blur_max_px : float
        Absolute limit: a board whose edges are wider than this (px) is blurred whatever the set.
    min_corners : int
        Fewest corners a (partial) ChArUco view must show.
    fix_aspect_ratio : bool
        radtan: fit fx = fy (OpenCV's ``CALIB_FIX_ASPECT_RATIO`` with ratio 1). OpenCV's fisheye
        calibration cannot fix it; it then fits fx and fy freely and says so in the warnings.
    zero_tangential : bool
        radtan: fix p1 = p2 = 0 (``CALIB_ZERO_TANGENT_DIST``).
    fix_k3 : bool
        radtan: fix k3 = 0 (``CALIB_FIX_K3``), for narrow lenses and few views.
    subpix_window : int
        Half-size (px) of the ``cv2.cornerSubPix`` window (OpenCV's ``winSize``).
    subpix_adaptive : bool
        Shrink the window on small or steep boards to 0.4 x the smallest corner spacing (a window
        reaching the next corners biases them). False uses ``subpix_window`` everywhere, as OpenCV's
        calibration sample does.
    try_upscaled : bool
        When the chessboard is not found, look again in the image enlarged 2x (small, distant boards)
        and shrunk 2x (large, soft ones).
    coverage_grid : int
        The image is split into ``coverage_grid`` x ``coverage_grid`` cells; a cell with no corner of
        any accepted view is named in a warning (with an image circle, only the cells that hold image).
    coverage_inside_share : float
        With an image circle, a cell holds image when at least this share of it lies inside the circle.
    corner_reach : float
        A warning is given when no board corner comes within this share of the half-diagonal of an
        image corner (the lens model is extrapolated there; it matters most for wide-angle lenses).
        With an image circle: within this share of the radius of the rim, in eight directions (the
        frame's corners image nothing).
    find_circle : bool
        Look for an image circle in the views (:func:`endo3d.calib.circle.find_image_circle`): a lens
        that images a disc smaller than the frame. The coverage and reach warnings and the lens
        model's fold-over check then use the circle instead of the frame.
    min_depth_ratio : float
        A warning is given when the farthest board is less than this factor farther than the nearest.
    min_tilt_deg : float
        A warning is given when no board is tilted more than this from facing the camera.
    """

    models: tuple[ModelName, ...] = ("radtan", "fisheye")
    folds: int = 5
    min_views: int = 6
    outlier_factor: float = 3.0
    outlier_min_px: float = 0.5
    max_outlier_rounds: int = 3
    blur_rel: float = 2.5
    blur_min_px: float = 4.0
    blur_max_px: float = 12.0
    min_corners: int = 10
    fix_aspect_ratio: bool = False
    zero_tangential: bool = False
    fix_k3: bool = False
    subpix_window: int = 11
    subpix_adaptive: bool = True
    try_upscaled: bool = True
    coverage_grid: int = 3
    coverage_inside_share: float = 0.25
    corner_reach: float = 0.15
    find_circle: bool = True
    min_depth_ratio: float = 1.5
    min_tilt_deg: float = 15.0

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("models: give at least one candidate lens model")
        for m in self.models:
            if m not in ("radtan", "fisheye"):
                raise ValueError(f"models: must be 'radtan' or 'fisheye', got {m!r}")
        if len(set(self.models)) != len(self.models):
            raise ValueError(f"models: listed twice in {self.models}")
        if self.min_views < 3:
            raise ValueError(f"min_views: at least 3 views are needed, got {self.min_views}")
        if self.folds < 2:
            raise ValueError(f"folds: k-fold needs k >= 2, got {self.folds}")
        if self.subpix_window < 2:
            raise ValueError(f"subpix_window: must be at least 2 px, got {self.subpix_window}")
        if self.min_corners < 6:
            raise ValueError(f"min_corners: a pose needs at least 6 corners, got {self.min_corners}")
        if self.coverage_grid < 1:
            raise ValueError(f"coverage_grid: must be at least 1, got {self.coverage_grid}")
        if not 0.0 < self.coverage_inside_share <= 1.0:
            raise ValueError(f"coverage_inside_share: must lie within (0, 1], got {self.coverage_inside_share}")
        if not self.corner_reach > 0:
            raise ValueError(f"corner_reach: must be positive, got {self.corner_reach}")


@dataclass
class BoardDetection:
    """The board found (or not) in one view.

    Attributes
    ----------
    ok : bool
        True when the board was found with enough corners and is sharp enough on its own
        (the set-relative blur test is done by :func:`calibrate_camera`).
    reason : str or None
        Why the view is not usable ("board not found", "too few corners (7 < 10)",
        "blurred (edge width 14.2 px > 12 px)", ...); None when ``ok``.
    image_points : (N, 2) float64, px
        Corner positions (u, v), sub-pixel.
    object_points : (N, 3) float64, mm
        The same corners in the board frame (inner corner (i, j) at ((i+1) s, (j+1) s, 0)).
    ids : (N,) int64
        Corner ids, ``j * cols + i`` (OpenCV's order of :meth:`Board.corner_points_mm`).
    edge_width_px : float
        Sharpness of the board: 10-90 % width of its edges (px), NaN when it was not found.
        Smaller is sharper.
    image_edge_width_px : float
        The same figure over the whole image (also when the board was not found).
    fine_detail : float
        Energy of fine detail (Laplacian) over contrast, of the whole image: high for sharp or
        textured images, very low for blurred ones.
    image_size : (int, int)
        (width, height) of the view.
    """

    ok: bool
    reason: str | None
    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray
    edge_width_px: float = float("nan")
    image_edge_width_px: float = float("nan")
    fine_detail: float = float("nan")
    image_size: tuple[int, int] = (0, 0)

    @classmethod
    def failed(cls, reason: str, image_size: tuple[int, int], image_edge_width_px: float = float("nan"),
               fine_detail: float = float("nan"), edge_width_px: float = float("nan")) -> BoardDetection:
        return cls(False, reason, np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64), edge_width_px,
                   image_edge_width_px, fine_detail, image_size)

    @property
    def n_corners(self) -> int:
        return int(self.image_points.shape[0])


@dataclass
class CameraCalibResult:
    """The outcome of :func:`calibrate_camera`.

    Attributes
    ----------
    camera : Camera
        The calibrated camera (of the chosen model), valid over the whole image.
    model : {"radtan", "fisheye"}
    rms_px : float
        Reprojection RMS over all corners of the accepted views, px.
    per_view_rms_px : dict name -> float
        Reprojection RMS of each accepted view, px.
    heldout_rms_px : dict model -> float
        Held-out reprojection RMS of each candidate model that could be fitted, px (k-fold over views:
        intrinsics from the other views, the view's own pose by PnP). Empty with one candidate.
    model_failures : dict model -> str
        Why a candidate model was discarded (fit failed, lens folds over inside the image, ...).
    rejected : list of (name, reason)
    accepted : list of str
    poses : dict name -> (rvec (3,), tvec (3,))
        Board pose of each accepted view, ``X_cam = R(rvec) @ X_board + tvec``, mm.
    image_points, object_points, ids : dict name -> array
        The corners used, (N, 2) px, (N, 3) mm and (N,).
    residuals : dict name -> (N, 2) float64
        Observed minus reprojected corner positions, px.
    detections : dict name -> BoardDetection
        Every view's detection, the rejected ones included.
    warnings : list of str
        Advice on the capture (uncovered parts of the image, narrow depth range, no tilt, ...).
    image_size : (int, int)
        (width, height).
    board : Board
    options : CameraCalibOptions
    image_circle : (u, v, radius) float, px, or None
        The lens's image circle found in the views (also ``camera.circle``); None when the image
        fills the frame.
    """

    camera: Camera
    model: str
    rms_px: float
    per_view_rms_px: dict[str, float]
    heldout_rms_px: dict[str, float]
    model_failures: dict[str, str]
    rejected: list[tuple[str, str]]
    accepted: list[str]
    poses: dict[str, tuple[np.ndarray, np.ndarray]]
    image_points: dict[str, np.ndarray]
    object_points: dict[str, np.ndarray]
    ids: dict[str, np.ndarray]
    residuals: dict[str, np.ndarray]
    detections: dict[str, BoardDetection]
    warnings: list[str]
    image_size: tuple[int, int]
    board: Board
    options: CameraCalibOptions = field(default_factory=CameraCalibOptions)
    image_circle: tuple[float, float, float] | None = None

    def summary(self) -> dict:
        """JSON-ready quality figures (for ``system.json`` and reports)."""
        return {
            "model": self.model,
            "image_size": list(self.image_size),
            "rms_px": float(self.rms_px),
            "heldout_rms_px": {k: float(v) for k, v in self.heldout_rms_px.items()},
            "model_failures": dict(self.model_failures),
            "n_views": len(self.accepted) + len(self.rejected),
            "accepted": list(self.accepted),
            "per_view_rms_px": {k: float(v) for k, v in self.per_view_rms_px.items()},
            "rejected": [{"view": n, "reason": r} for n, r in self.rejected],
            "warnings": list(self.warnings),
            "image_circle": (None if self.image_circle is None else
                             {"centre_px": [float(self.image_circle[0]), float(self.image_circle[1])],
                              "radius_px": float(self.image_circle[2])}),
        }
