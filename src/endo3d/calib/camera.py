"""Camera calibration from views of a chessboard or ChArUco board (issue 3, part 1).

The stage takes white-light views of the calibration board (``calib/camera/*.png``), finds the board
in each, rejects the views that would spoil the fit (board not found, blurred, too few corners,
outlier residuals) with a reason each, fits every candidate lens model with OpenCV
(``cv2.calibrateCamera`` for ``"radtan"``, ``cv2.fisheye.calibrate`` for ``"fisheye"``), picks the
model by its **held-out** reprojection error (k-fold over the views: a model that only fits the views
it was fitted on loses) and refits the chosen one on all the accepted views.

A lens with an image circle (a circular fisheye, black outside a disc inside the frame) is
recognised from the views (:func:`endo3d.calib.circle.find_image_circle`): the lens model is then
checked for fold-over inside the circle, the coverage and reach warnings look inside it, and the
fisheye fit starts from a lens matched to it. Views OpenCV's fisheye calibration cannot take
(boards beyond 90 degrees from the axis, or a view it stops on) are left out of OpenCV's fit and
brought back by endo3d's own least squares on the same model; OpenCV's failures are said in plain
words, naming the view's file, never in OpenCV's own text.

Conventions (``docs/conventions.md``): pixels (u, v) = (column, row), (0, 0) the centre of the top-left
pixel; millimetres; board poses ``X_cam = R_cam_from_board @ X_board + t_cam_from_board`` given as
OpenCV rotation vectors. Board frame (``docs/formats.md``): origin at the top-left outer corner of the
squares, x along a row, y down, z into the board.

Examples
--------
A synthetic check of the whole chain on exact corners (no images needed):

>>> import numpy as np
>>> from endo3d.geometry.camera import Camera
>>> from endo3d.io.board import Board
>>> cam = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.2, 0.05, 0.0, 0.0, 0.0))
>>> board = Board(type="chessboard", inner_corners=(9, 6), square_mm=5.0)
>>> dets = synthetic_detections(cam, board, n_views=8, seed=1)
>>> res = calibrate_detections(dets, board, (640, 480), CameraCalibOptions(models=("radtan",)))
>>> res.model, len(res.accepted), res.rms_px < 1e-3
('radtan', 8, True)
>>> bool(abs(res.camera.fx - 500.0) < 0.01)
True
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

from endo3d.calib.circle import find_image_circle
from endo3d.geometry.camera import Camera
from endo3d.io.board import Board, load_board
from endo3d.io.errors import InputError
from endo3d.io.images import read_image, to_gray_float

__all__ = [
    "BoardDetection",
    "CameraCalibError",
    "CameraCalibOptions",
    "CameraCalibResult",
    "board_pose",
    "calibrate_camera",
    "calibrate_camera_folder",
    "calibrate_detections",
    "detect_board",
    "coverage_cells",
    "image_sharpness",
    "imaged_cells",
    "load_camera_views",
    "reprojection_difference",
    "synthetic_detections",
]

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


# ---------------------------------------------------------------------------------------------- images
def load_camera_views(folder: str | Path) -> list[tuple[str, np.ndarray]]:
    """Read the calibration views of a folder, sorted by file name.

    Parameters
    ----------
    folder : path
        A folder of ``*.png``, ``*.jpg`` or ``*.jpeg`` frames (8- or 16-bit, grey or colour), e.g.
        ``SET/calib/camera``.

    Returns
    -------
    list of (name, image)
        ``name`` is the file name; ``image`` is (H, W) or (H, W, 3) RGB, uint8 or uint16.

    Raises
    ------
    InputError
        The folder is missing or holds no images, or a file is unreadable (the message names it).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder (expected the camera calibration views, e.g. calib/camera)")
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: p.name)
    if not files:
        raise InputError(f"{folder}: holds no images (*.png, *.jpg, *.jpeg) of the calibration board")
    return [(p.name, read_image(p)) for p in files]


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))):
        raise InputError(f"image: expected an (H, W) or (H, W, 3) array, got shape {img.shape}")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.dtype not in (np.uint8, np.uint16):
        if np.issubdtype(img.dtype, np.floating):
            g = img.astype(np.float32)
            return g @ np.array([0.299, 0.587, 0.114], np.float32) if g.ndim == 3 else g
        raise InputError(f"image: unsupported pixel type {img.dtype} (8- or 16-bit images only)")
    return to_gray_float(img)


def _to_u8(gray: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip((gray - lo) * (255.0 / max(hi - lo, 1e-9)), 0, 255).astype(np.uint8)


def image_sharpness(gray: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """Sharpness figures of a grey image.

    Parameters
    ----------
    gray : (H, W) float32 in [0, 1]
    mask : (H, W) bool, optional
        Where to measure (the board); the whole image when None.

    Returns
    -------
    edge_width_px : float
        Contrast over the steepest gradients: for a step edge blurred by a Gaussian of sigma px it is
        about 2.5 sigma, the 10-90 % rise distance. Smaller is sharper; NaN on a uniform image.
    fine_detail : float
        Variance of the Laplacian over the squared contrast (texture and sharp edges give high
        values, a blurred picture very low ones).

    Examples
    --------
    >>> import numpy as np, cv2
    >>> step = np.zeros((64, 64), np.float32); step[:, 32:] = 1.0
    >>> w_sharp, _ = image_sharpness(cv2.GaussianBlur(step, (0, 0), 1.0))
    >>> w_blur, _ = image_sharpness(cv2.GaussianBlur(step, (0, 0), 4.0))
    >>> bool(2.0 < w_sharp < 4.0), bool(9.0 < w_blur < 12.0)
    (True, True)
    """
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 0.7)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = np.hypot(gx, gy)
    lap = cv2.Laplacian(g, cv2.CV_32F)
    if mask is not None and np.count_nonzero(mask) > 64:
        vals, mags, laps = g[mask], mag[mask], lap[mask]
        lo, hi = np.percentile(vals, [3.0, 97.0])
        top = np.percentile(mags, 98.0)
    else:
        vals, mags, laps = g.ravel()[::3], mag.ravel()[::3], lap.ravel()[::3]
        lo, hi = np.percentile(vals, [1.0, 99.0])
        top = np.percentile(mags, 99.5)
    contrast = float(hi - lo)
    if contrast < 1e-3 or top <= 0:
        return float("nan"), float("nan")
    return float(contrast / top), float(np.var(laps) / contrast ** 2)


# ---------------------------------------------------------------------------------------------- detection
def _subpix_window(spacing_px: float, options: CameraCalibOptions) -> int:
    """cornerSubPix half-size for corners ``spacing_px`` apart."""
    if not options.subpix_adaptive or not math.isfinite(spacing_px):
        return int(options.subpix_window)
    return int(max(2, min(options.subpix_window, math.floor(0.4 * spacing_px))))


def _neighbour_spacing(uv: np.ndarray, ids: np.ndarray, cols: int) -> float:
    """Smallest image distance between corners that are grid neighbours, px."""
    pos = {int(i): p for i, p in zip(ids, uv)}
    best = np.inf
    for i, p in pos.items():
        for j in (i + 1, i + cols):
            if j in pos and (j != i + 1 or (i % cols) != cols - 1):
                best = min(best, float(np.hypot(*(pos[j] - p))))
    return best


def _sample(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``gray`` at (M, 2) points (u, v); NaN outside the image."""
    h, w = gray.shape
    pts = np.asarray(pts, np.float32).reshape(-1, 2)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    vals = cv2.remap(gray, pts[:, 0].reshape(-1, 1), pts[:, 1].reshape(-1, 1), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).ravel().astype(np.float64)
    vals[~inside] = np.nan
    return vals


def _square_brightness(gray: np.ndarray, grid: np.ndarray, a0: int, b0: int, sa: int, sb: int) -> float:
    """Darkness contrast of the outer corner square next to inner corner (a0, b0) of ``grid`` (rows, cols, 2).

    (sa, sb) = (-1, -1) looks at the square beyond the first corner, (+1, +1) beyond the last.
    Returns mean(neighbour squares) - (outer square): positive when the outer square is dark.
    """
    rows, cols = grid.shape[:2]
    ia = np.clip([a0, a0 - sa, a0 - 2 * sa], 0, cols - 1)
    ib = np.clip([b0, b0 - sb, b0 - 2 * sb], 0, rows - 1)
    src = np.array([[a, b] for b in ib for a in ia], np.float64)
    dst = np.array([grid[b, a] for b in ib for a in ia], np.float64)
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None:
        return 0.0
    offs = np.array([[dx, dy] for dx in (-0.2, 0.0, 0.2) for dy in (-0.2, 0.0, 0.2)])

    def mean_at(ca: float, cb: float) -> float:
        p = np.column_stack([ca + offs[:, 0], cb + offs[:, 1], np.ones(len(offs))]) @ H.T
        v = _sample(gray, p[:, :2] / p[:, 2:3])
        return float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan")

    outer = mean_at(a0 + 0.5 * sa, b0 + 0.5 * sb)
    nb = [mean_at(a0 - 0.5 * sa, b0 + 0.5 * sb), mean_at(a0 + 0.5 * sa, b0 - 0.5 * sb)]
    nb = [x for x in nb if math.isfinite(x)]
    if not math.isfinite(outer) or not nb:
        return 0.0
    return float(np.mean(nb) - outer)


def _orient_chessboard(gray: np.ndarray, corners: np.ndarray, board: Board) -> np.ndarray:
    """Reorder detected chessboard corners (N, 2) to the board frame's order.

    OpenCV returns the grid row by row with ``cols`` corners a row, but it may start from any of its
    four ends. The board frame is right-handed with z into the board, so seen from the front the
    image of its x axis turns clockwise (u right, v down) onto its y axis: mirrored orders are
    flipped. The remaining 180-degree ambiguity is resolved by the colour of the corner squares:
    inner corner 0 is the one next to a **dark** corner square (OpenCV's sample boards and the
    simulator's). A board whose two ends look alike (``cols + rows`` even) is symmetric; its order
    is then kept as found (both are equally valid).
    """
    cols, rows = board.inner_corners
    grid = corners.reshape(rows, cols, 2).copy()
    ex = grid[0, -1] - grid[0, 0]
    ey = grid[-1, 0] - grid[0, 0]
    if ex[0] * ey[1] - ex[1] * ey[0] < 0:
        grid = grid[::-1].copy()
    if (cols + rows) % 2 == 1:
        score = (_square_brightness(gray, grid, 0, 0, -1, -1)
                 - _square_brightness(gray, grid, cols - 1, rows - 1, 1, 1))
        if score < 0:
            grid = grid[::-1, ::-1].copy()
    return grid.reshape(-1, 2)


def _find_chessboard(u8: np.ndarray, pattern: tuple[int, int], try_rescaled: bool) -> np.ndarray | None:
    """Coarse chessboard corners (N, 2) px in ``u8`` (classic detector, then the SB one, then rescaled)."""
    classic = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    sb = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    scales = [1.0]
    if try_rescaled:
        if max(u8.shape) <= 2400:
            scales.append(2.0)
        if min(u8.shape) >= 240:
            scales.append(0.5)
    for s in scales:
        img = u8 if s == 1.0 else cv2.resize(u8, None, fx=s, fy=s,
                                             interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA)
        ok, c = cv2.findChessboardCorners(img, pattern, flags=classic)
        if not ok:
            ok, c = cv2.findChessboardCornersSB(img, pattern, flags=sb)
        if ok and c is not None and len(c) == pattern[0] * pattern[1]:
            # corners are at pixel centres in both images: u_full = (u_s + 0.5) / s - 0.5
            return (c.reshape(-1, 2).astype(np.float64) + 0.5) / s - 0.5
    return None


def _board_mask(shape: tuple[int, int], uv: np.ndarray, grow_px: float) -> np.ndarray:
    hull = cv2.convexHull(uv.astype(np.float32))
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(hull.reshape(-1, 2)).astype(np.int32), 1)
    k = int(max(1, round(grow_px)))
    mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)))
    return mask.astype(bool)


def detect_board(image: np.ndarray, board: Board, options: CameraCalibOptions = CameraCalibOptions()) -> BoardDetection:
    """Find the calibration board in one view.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 or uint16
        The view (RGB when colour).
    board : Board
        Chessboard: ``cv2.findChessboardCorners`` (then ``cv2.findChessboardCornersSB``, then the image
        rescaled) and ``cv2.cornerSubPix``; the whole board must be seen. ChArUco:
        ``cv2.aruco.CharucoDetector``; partial views count (at least ``options.min_corners`` corners).
    options : CameraCalibOptions

    Returns
    -------
    BoardDetection
        ``ok`` False with a reason when the board is not found, shows too few corners or is blurred
        beyond ``options.blur_max_px`` (the set-relative blur test is done by :func:`calibrate_camera`).
        Chessboard corners are ordered as :meth:`Board.corner_points_mm`; see the board-frame rules
        in :func:`_orient_chessboard`.

    Examples
    --------
    >>> import numpy as np
    >>> from endo3d.io.board import Board
    >>> board = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0)
    >>> det = detect_board(np.zeros((120, 160), np.uint8), board)
    >>> det.ok, det.reason
    (False, 'board not found (the image is nearly uniform: too dark, or nothing in view)')
    """
    gray = _gray(image)
    h, w = gray.shape
    size = (w, h)
    lo, hi = np.percentile(gray, [0.5, 99.5])
    if hi - lo < 0.01:
        return BoardDetection.failed("board not found (the image is nearly uniform: too dark, or nothing in view)",
                                     size)
    u8 = _to_u8(gray, float(lo), float(hi))
    width_all, detail = image_sharpness(gray)
    cols, rows = board.inner_corners
    if board.type == "chessboard":
        coarse = _find_chessboard(u8, (cols, rows), options.try_upscaled)
        if coarse is None:
            return BoardDetection.failed("board not found", size, width_all, detail)
        coarse = _orient_chessboard(gray, coarse, board)
        ids = np.arange(cols * rows, dtype=np.int64)
        win = _subpix_window(_neighbour_spacing(coarse, ids, cols), options)
        uv = cv2.cornerSubPix(gray, coarse.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1),
                              (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-4)).reshape(-1, 2)
        uv = uv.astype(np.float64)
    else:
        det = cv2.aruco.CharucoDetector(board.opencv_charuco())
        ch_corners, ch_ids, _, marker_ids = det.detectBoard(u8)
        n = 0 if ch_ids is None else len(ch_ids)
        if n == 0:
            nm = 0 if marker_ids is None else len(marker_ids)
            reason = "board not found" if nm == 0 else f"too few corners (0 < {options.min_corners}; {nm} markers seen)"
            return BoardDetection.failed(reason, size, width_all, detail)
        ids = ch_ids.ravel().astype(np.int64)
        order = np.argsort(ids)
        ids = ids[order]
        uv = ch_corners.reshape(-1, 2).astype(np.float64)[order]
        if n < options.min_corners:
            return BoardDetection.failed(f"too few corners ({n} < {options.min_corners})", size, width_all, detail)
    obj = board.corner_points_mm()[ids]
    # a partial view with its corners on a line does not fix a pose
    sv = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(axis=0), compute_uv=False)
    if sv[1] < 0.5 * board.square_mm:
        return BoardDetection.failed("too few corners (they lie on one line of the board)", size, width_all, detail)
    spacing = _neighbour_spacing(uv, ids, cols)
    grow = 0.7 * spacing if math.isfinite(spacing) else 10.0
    width_board, _ = image_sharpness(gray, _board_mask(gray.shape, uv, grow))
    if math.isfinite(width_board) and width_board > options.blur_max_px:
        return BoardDetection.failed(f"blurred (edge width {width_board:.1f} px > {options.blur_max_px:g} px)", size,
                                     width_all, detail, width_board)
    return BoardDetection(True, None, uv, obj, ids, width_board, width_all, detail, size)


# ---------------------------------------------------------------------------------------------- fitting
@dataclass
class _Fit:
    model: str
    camera: Camera | None
    rms: float
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    reason: str | None = None
    notes: list[str] = field(default_factory=list)  # plain sentences on views OpenCV could not use


def _radtan_flags(options: CameraCalibOptions) -> int:
    flags = 0
    if options.fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if options.zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if options.fix_k3:
        flags |= cv2.CALIB_FIX_K3
    return flags


def _camera_or_reason(model: str, K: np.ndarray, D: np.ndarray, size: tuple[int, int],
                      circle: tuple[float, float, float] | None = None,
                      corners: np.ndarray | None = None) -> tuple[Camera | None, str | None]:
    """The fitted camera, or why it is not valid over the image.

    With an image circle and the board corners (M, 2) px it was fitted to, a lens model that folds
    over between the outermost corners and the rim (where nothing was measured: the polynomial is
    extrapolated) is kept with its circle shrunk to where it is one-to-one
    (:func:`_shrunk_circle`); a fold among the corners is a failure.
    """
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(D))):
        return None, f"{model}: the fit diverged (non-finite parameters)"
    try:
        return Camera.from_opencv(model, K, D, size, circle), None
    except ValueError as err:
        if circle is not None and corners is not None:
            cam = _shrunk_circle(model, K, D, size, circle, corners)
            if cam is not None:
                return cam, None
        return None, f"{model}: the fitted camera is not valid over the image ({err})"


def _shrunk_circle(model: str, K: np.ndarray, D: np.ndarray, size: tuple[int, int],
                   circle: tuple[float, float, float], corners: np.ndarray) -> Camera | None:
    """The camera with the largest image circle (same centre, radius at most ``circle``'s) over which
    its lens model is one-to-one, if that circle holds every board corner with a margin; else None."""
    u0, v0, r_max = circle
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    r_need = float(np.max(np.hypot(c[:, 0] - u0, c[:, 1] - v0))) + 2.0  # the corners, and a margin

    def build(r: float) -> Camera | None:
        try:
            return Camera.from_opencv(model, K, D, size, (u0, v0, r))
        except ValueError:
            return None

    if r_need >= r_max or build(r_need) is None:
        return None
    lo, hi = r_need, r_max  # build(lo) works, build(hi) does not
    while hi - lo > 0.5:
        mid = 0.5 * (lo + hi)
        if build(mid) is not None:
            lo = mid
        else:
            hi = mid
    return build(math.floor(lo))


def _fit_radtan(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                options: CameraCalibOptions, circle: tuple[float, float, float] | None = None) -> _Fit:
    K0 = np.eye(3)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, np.finfo(float).eps)
    try:
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera([o.astype(np.float32) for o in obj],
                                                      [p.astype(np.float32) for p in img], size, K0, None,
                                                      flags=_radtan_flags(options), criteria=crit)
    except cv2.error as err:
        return _Fit("radtan", None, float("nan"), [], [], "radtan: " + _cv_explained(err, "radial-tangential"))
    cam, reason = _camera_or_reason("radtan", K, D, size, circle, np.concatenate(img))
    return _Fit("radtan", cam, float(rms), [np.asarray(r, float).ravel() for r in rvecs],
                [np.asarray(t, float).ravel() for t in tvecs], reason)


#: What OpenCV's fisheye calibration says, in plain words: (fragment of its message, explanation).
_CV_FISHEYE_WHY = (
    ("ill-conditioned", "the board's pose in it is ill-conditioned (the board is seen too obliquely or covers too "
                        "little of the image)"),
    ("degenerate", "no first pose of the board could be computed in it (the board is seen nearly edge-on, or "
                   "reaches too near the rim of the image)"),
    ("too few image points can be undistorted", "its first guess of the lens cannot place the corners of a view "
                                                "(corners at or beyond 90 degrees from the lens axis, where its "
                                                "model stops)"),
)


def _cv_explained(err: cv2.error, what: str) -> str:
    """OpenCV's failure as a plain sentence (never its raw text, which names C++ internals)."""
    text = str(err).lower()
    for key, why in _CV_FISHEYE_WHY:
        if key in text:
            return f"OpenCV's {what} calibration stopped: {why}"
    why = ("usually a view whose corners its first guess of the lens cannot undistort" if what == "fisheye"
           else "the views do not fit this lens model")
    return f"OpenCV's {what} calibration stopped on one of its internal checks ({why})"


def _cv_view_index(err: cv2.error) -> int | None:
    """The view OpenCV names in its message ("... for input array 5 ..."), as an index into its input."""
    m = re.search(r"input array (\d+)", str(err))
    return int(m.group(1)) if m else None


def _field_angles_deg(obj: list[np.ndarray], rvecs: list[np.ndarray], tvecs: list[np.ndarray]) -> np.ndarray:
    """Largest field angle (degrees) of the board corners of each view at its pose."""
    out = []
    for o, r, t in zip(obj, rvecs, tvecs):
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            out.append(np.nan)
            continue
        X = o @ _rodrigues(r).T + t
        out.append(float(np.degrees(np.max(np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2])))))
    return np.array(out)


def _fisheye_project(x: np.ndarray, obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                     jac: bool = False):
    """OpenCV's fisheye projection of board points (N, 3) at a pose, with its Jacobian.

    ``x = (fx, fy, cx, cy, k1, k2, k3, k4)``. The field angle is ``atan2(rho, z)`` as in
    :meth:`Camera.project`, so corners at or beyond 90 degrees project too (OpenCV's own
    ``atan(rho / z)`` folds them back). Returns uv (N, 2) and, with ``jac``, d uv / d x (N, 2, 8)
    and d uv / d (rvec, tvec) (N, 2, 6).
    """
    R, dR = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    X = obj @ R.T + np.asarray(tvec, np.float64).ravel()
    fx, fy, cx, cy, k1, k2, k3, k4 = x
    a, b, z = X[:, 0], X[:, 1], X[:, 2]
    rho2 = a * a + b * b
    rho = np.sqrt(rho2)
    tiny = rho < 1e-12
    rho_s = np.where(tiny, 1.0, rho)
    th = np.arctan2(rho, z)
    t2 = th * th
    poly = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    thd = th * poly
    # scale from (a, b) to the distorted normalised position; 1/z on the axis (the limit of thd/rho)
    sc = np.where(tiny, 1.0 / np.where(z != 0, z, 1.0), thd / rho_s)
    uv = np.column_stack([fx * a * sc + cx, fy * b * sc + cy])
    if not jac:
        return uv
    n = len(obj)
    Ji = np.zeros((n, 2, 8))
    Ji[:, 0, 0] = a * sc
    Ji[:, 1, 1] = b * sc
    Ji[:, 0, 2] = 1.0
    Ji[:, 1, 3] = 1.0
    powers = th[:, None] ** np.array([3, 5, 7, 9])[None, :]  # d thd / d k
    Ji[:, 0, 4:] = (fx * a / rho_s)[:, None] * powers
    Ji[:, 1, 4:] = (fy * b / rho_s)[:, None] * powers
    # d sc / d X, with d theta / d (a, b, z) = (z a / rho, z b / rho, -rho) / (rho^2 + z^2)
    dthd = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + 9 * k4 * t2)))
    r2 = rho2 + z * z
    dth = np.column_stack([z * a / (rho_s * r2), z * b / (rho_s * r2), -rho / r2])
    dsc = dthd[:, None] * dth / rho_s[:, None]
    dsc[:, 0] -= thd * a / rho_s ** 3
    dsc[:, 1] -= thd * b / rho_s ** 3
    dsc[tiny] = 0.0
    dX = np.empty((n, 2, 3))
    dX[:, 0, :] = fx * a[:, None] * dsc
    dX[:, 1, :] = fy * b[:, None] * dsc
    dX[:, 0, 0] += fx * sc
    dX[:, 1, 1] += fy * sc
    # d X / d rvec: dR (3, 9) holds d R[i, j] / d r_k at [k, 3 i + j]
    dXr = np.einsum("kij,nj->nik", dR.reshape(3, 3, 3), obj)
    Jp = np.empty((n, 2, 6))
    Jp[:, :, :3] = dX @ dXr
    Jp[:, :, 3:] = dX
    return uv, Ji, Jp


def _refine_fisheye(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int], K: np.ndarray,
                    D: np.ndarray, rvecs: list[np.ndarray], tvecs: list[np.ndarray],
                    circle: tuple[float, float, float] | None) -> _Fit | None:
    """endo3d's own fisheye bundle adjustment: OpenCV's model and objective (fx, fy, cx, cy, k1..k4, no
    skew, a pose a view), Levenberg-Marquardt from the given start, corners beyond 90 degrees included.

    Returns None when it does not give a valid camera (e.g. the lens folds over inside the image).
    """
    n = len(obj)
    x0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(D, float).ravel()[:4]]
                        + [np.concatenate([np.asarray(r, float).ravel(), np.asarray(t, float).ravel()])
                           for r, t in zip(rvecs, tvecs)])
    if not np.all(np.isfinite(x0)):
        return None
    sizes = [len(o) for o in obj]
    rows = np.concatenate([[0], np.cumsum(sizes)]) * 2

    def resid(x: np.ndarray) -> np.ndarray:
        out = [(_fisheye_project(x[:8], obj[i], x[8 + 6 * i:11 + 6 * i], x[11 + 6 * i:14 + 6 * i]) - img[i]).ravel()
               for i in range(n)]
        return np.nan_to_num(np.concatenate(out), nan=1e6, posinf=1e6, neginf=-1e6)

    def jac(x: np.ndarray) -> np.ndarray:
        J = np.zeros((rows[-1], 8 + 6 * n))
        for i in range(n):
            _, Ji, Jp = _fisheye_project(x[:8], obj[i], x[8 + 6 * i:11 + 6 * i], x[11 + 6 * i:14 + 6 * i], jac=True)
            J[rows[i]:rows[i + 1], :8] = Ji.reshape(-1, 8)
            J[rows[i]:rows[i + 1], 8 + 6 * i:14 + 6 * i] = Jp.reshape(-1, 6)
        return np.nan_to_num(J)

    try:
        sol = least_squares(resid, x0, jac=jac, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                            max_nfev=200 * (8 + 6 * n))
    except (ValueError, np.linalg.LinAlgError):
        return None
    x = sol.x
    Kf = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
    cam, _ = _camera_or_reason("fisheye", Kf, x[4:8], size, circle, np.concatenate(img))
    if cam is None:
        return None
    r = resid(x)
    return _Fit("fisheye", cam, float(math.sqrt(2.0 * np.mean(r * r))),
                [x[8 + 6 * i:11 + 6 * i].copy() for i in range(n)], [x[11 + 6 * i:14 + 6 * i].copy() for i in range(n)])


@dataclass
class _Start:
    """A first guess of a fisheye lens: equidistant (k = 0) from the image circle or the frame."""

    K: np.ndarray
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    angles_deg: np.ndarray  # largest field angle of each view's corners


def _fisheye_start(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                   circle: tuple[float, float, float] | None) -> _Start | None:
    """The equidistant lens (principal point at the circle's centre or the frame's) whose focal length
    lets every view's board pose explain its corners best, over half-fields of 30-130 degrees across
    the circle's radius (or the half-diagonal). Independent of OpenCV's own first guess, which
    assumes a 180-degree lens across the frame's longer side.
    """
    w, h = size
    if circle is not None:
        cu, cv_, reach = circle
    else:
        cu, cv_, reach = (w - 1) / 2, (h - 1) / 2, 0.5 * math.hypot(w, h)

    def pnp(f: float, o: np.ndarray, uv: np.ndarray) -> float:
        """Squared reprojection error of a view's corners, posed by PnP through the equidistant lens."""
        xd = (uv - [cu, cv_]) / f
        th = np.hypot(xd[:, 0], xd[:, 1])
        ok = th < math.radians(80.0)  # the pinhole coordinates of PnP end at 90 degrees
        if np.count_nonzero(ok) < 6:
            return 1e6 * len(o)
        xy = xd[ok] * (np.tan(th[ok]) / np.where(th[ok] > 1e-12, th[ok], 1.0))[:, None]
        try:
            good, r, t = cv2.solvePnP(o[ok], xy, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            good = False
        if not good:
            return 1e6 * len(o)
        res = _fisheye_project(np.array([f, f, cu, cv_, 0.0, 0.0, 0.0, 0.0]), o, r.ravel(), t.ravel()) - uv
        return float(np.sum(np.nan_to_num(res * res, nan=1e6)))

    def score(f: float) -> float:
        return sum(pnp(f, o, uv) for o, uv in zip(obj, img))

    fs = [reach / math.radians(a) for a in range(30, 131, 10)]
    sse, f = min((score(f), f) for f in fs)
    coarse = f
    for k in (0.92, 0.96, 1.04, 1.08):  # the coarse steps are up to 30 % apart
        cand = score(coarse * k)
        if cand < sse:
            sse, f = cand, coarse * k
    try:
        cam = Camera("fisheye", w, h, f, f, cu, cv_, (0.0, 0.0, 0.0, 0.0), circle)
    except ValueError:
        return None
    poses = [board_pose(cam, o, uv)[:2] for o, uv in zip(obj, img)]
    rvecs = [r for r, _ in poses]
    tvecs = [t for _, t in poses]
    K = np.array([[f, 0.0, cu], [0.0, f, cv_], [0.0, 0.0, 1.0]])
    return _Start(K, rvecs, tvecs, _field_angles_deg(obj, rvecs, tvecs))


def _fit_fisheye(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                 K_guesses: Sequence[np.ndarray | str | None], good_rms: float = float("inf"),
                 names: Sequence[str] | None = None, circle: tuple[float, float, float] | None = None) -> _Fit:
    """cv2.fisheye.calibrate from the initial K's in turn (None: OpenCV's own start; "start": the
    equidistant guess of :func:`_fisheye_start`).

    The first valid fit with an RMS at most ``good_rms`` is taken; otherwise the best valid one. When
    OpenCV stops on a view (it names it, or its first guess cannot place a view's corners), the fit
    is retried without that view (at most a third of the views), whose pose is then found with the
    fitted camera, and all views are refined together by :func:`_refine_fisheye`; the fit's
    ``notes`` say so, naming the view. When OpenCV stops from every start, the equidistant guess is
    refined by :func:`_refine_fisheye` alone.
    """
    base = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    names = list(names) if names is not None else [f"view {i + 1}" for i in range(len(obj))]
    n = len(obj)
    o = [x.reshape(1, -1, 3).astype(np.float64) for x in obj]
    p = [x.reshape(1, -1, 2).astype(np.float64) for x in img]
    reasons: list[str] = []
    answered = [False]  # OpenCV returned a camera from some start (valid or not)
    start: list[_Start | None] = []  # computed once, when needed

    def get_start() -> _Start | None:
        if not start:
            start.append(_fisheye_start(obj, img, size, circle))
        return start[0]

    def widest(active: list[int], limit_deg: float, compute: bool = True) -> tuple[int, float] | None:
        """The active view whose board reaches farthest from the lens axis (by the equidistant start,
        computed now only with ``compute``), if that is at least ``limit_deg``."""
        st = get_start() if compute or start else None
        if st is None:
            return None
        ang = np.full(n, -1.0)
        ang[active] = np.nan_to_num(st.angles_deg[active], nan=-1.0)
        i = int(np.argmax(ang))
        return (i, float(ang[i])) if ang[i] >= limit_deg else None

    def beyond(angle: float) -> str:
        return (f"OpenCV's fisheye calibration cannot use it: its board reaches {angle:.0f} degrees from the lens "
                "axis, and OpenCV's fisheye model stops at 90 degrees")

    def opencv_from(K0: np.ndarray | None) -> _Fit | None:
        flags = base | (cv2.fisheye.CALIB_USE_INTRINSIC_GUESS if K0 is not None else 0)
        active = list(range(n))
        dropped: dict[int, str] = {}
        if start and start[0] is not None:
            # corners clearly beyond 90 degrees (by the equidistant start, a few degrees off): OpenCV's
            # model, on x/z and y/z, folds them back in front of the lens and cannot fit them
            for i in np.nonzero(np.nan_to_num(start[0].angles_deg) >= 95.0)[0][: max(1, n // 3)]:
                if len(active) > 3:
                    dropped[int(i)] = beyond(float(start[0].angles_deg[i]))
                    active.remove(int(i))
        while True:
            K = np.array(K0, np.float64) if K0 is not None else np.zeros((3, 3))
            bad, why, result = None, "", None
            try:
                result = cv2.fisheye.calibrate([o[i] for i in active], [p[i] for i in active], size, K,
                                               np.zeros((4, 1)), flags=flags, criteria=crit)
            except cv2.error as err:
                why = _cv_explained(err, "fisheye")
                idx = _cv_view_index(err)
                bad = active[idx] if idx is not None and 0 <= idx < len(active) else None
            if result is not None:
                cam, reason = _camera_or_reason("fisheye", result[1], result[2], size, circle,
                                                np.concatenate([img[i] for i in active]))
                answered[0] = True
                if cam is not None:
                    break
                why = reason.removeprefix("fisheye: ")
            if bad is None:  # OpenCV names no view (or diverged): the one reaching farthest from the axis
                # (a diverged fit of an ordinary lens does not pay for the start, unless it has a circle)
                wide = widest(active, 80.0, compute=result is None or circle is not None)
                if wide is not None:
                    bad, why = wide[0], beyond(wide[1])
            if bad is None or len(dropped) + 1 > max(1, n // 3) or len(active) - 1 < 3:
                reasons.append(why)
                return None
            dropped[bad] = why
            active.remove(bad)
        rms, K, D, rvecs, tvecs = result
        rv = dict(zip(active, (np.asarray(r, float).ravel() for r in rvecs)))
        tv = dict(zip(active, (np.asarray(t, float).ravel() for t in tvecs)))
        if not dropped:
            return _Fit("fisheye", cam, float(rms), [rv[i] for i in range(n)], [tv[i] for i in range(n)])
        for i in dropped:  # the left-out view's pose with the fitted camera, then all views together
            rv[i], tv[i], _ = board_pose(cam, obj[i], img[i])
        rl, tl = [rv[i] for i in range(n)], [tv[i] for i in range(n)]
        fit = _refine_fisheye(obj, img, size, K, D, rl, tl, circle)
        then = "then with it by endo3d's own least squares"
        if fit is None:
            sse = sum(_view_rms(cam, obj[i], img[i], rl[i], tl[i])[0] ** 2 * len(obj[i]) for i in range(n))
            fit = _Fit("fisheye", cam, float(math.sqrt(sse / sum(len(x) for x in obj))), rl, tl)
            then = "and its board pose found afterwards"
        fit.notes = [f"{names[i]}: {why}; the camera was fitted without it first, {then} (if it is refused, "
                     "retake it with the board tilted less and nearer the middle of the image)"
                     for i, why in dropped.items()]
        return fit

    best: _Fit | None = None
    tried_start = False
    for K0 in K_guesses:
        if isinstance(K0, str):
            tried_start = True
            st = get_start()
            if st is None:
                continue
            K0 = st.K
        fit = opencv_from(K0)
        if fit is not None and (best is None or fit.rms < best.rms):
            best = fit
        if best is not None and best.rms <= good_rms:
            break
    if best is None and not answered[0]:
        # OpenCV stopped from every start: from the equidistant guess, then by endo3d's own fit alone
        st = get_start()
        if st is not None and not tried_start:
            best = opencv_from(st.K)
        if best is None and st is not None:
            best = _refine_fisheye(obj, img, size, st.K, np.zeros(4), st.rvecs, st.tvecs, circle)
            if best is not None:
                whys = dict.fromkeys(r.removeprefix("OpenCV's fisheye calibration stopped: ") for r in reasons)
                best.notes = ["OpenCV's fisheye calibration could not start from any first guess of the lens ("
                              + "; ".join(whys) + "): endo3d fitted the same model by its own least squares, "
                              "from an equidistant lens matched to the image" + (" circle" if circle else "")]
    if best is None:
        return _Fit("fisheye", None, float("nan"), [], [], "fisheye: " + "; ".join(dict.fromkeys(reasons)))
    return best


def _fit(model: str, obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
         options: CameraCalibOptions, radtan: _Fit | None = None, names: Sequence[str] | None = None,
         circle: tuple[float, float, float] | None = None) -> _Fit:
    if model == "radtan":
        return _fit_radtan(obj, img, size, options, circle)
    w, h = size
    guesses: list[np.ndarray | str | None] = []
    if circle is not None:
        # the lens images a disc: a first guess matched to it (OpenCV's own assumes 180 degrees
        # across the frame's longer side, and a pinhole guess does not place wide views at all)
        guesses.append("start")
    if radtan is not None and radtan.camera is not None:
        guesses.append(radtan.camera.K)
    elif radtan is None:
        rt = _fit_radtan(obj, img, size, CameraCalibOptions(models=("radtan",), fix_k3=True), circle)
        if rt.camera is not None:
            guesses.append(rt.camera.K)
    try:
        K2 = cv2.initCameraMatrix2D([o.astype(np.float32) for o in obj], [q.astype(np.float32) for q in img], size)
        if np.all(np.isfinite(K2)) and K2[0, 0] > 0:
            guesses.append(np.array([[K2[0, 0], 0, (w - 1) / 2], [0, K2[1, 1], (h - 1) / 2], [0, 0, 1.0]]))
    except cv2.error:
        pass
    guesses.append(None)
    good = 1.2 * radtan.rms if radtan is not None and radtan.camera is not None else float("inf")
    if circle is not None:
        # every start, the best kept: wide circular views have poor local minima, and the radtan fit
        # is no yardstick there
        good = -float("inf")
    return _fit_fisheye(obj, img, size, guesses, good, names, circle)


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def _project(camera: Camera, obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    X = obj @ _rodrigues(rvec).T + np.asarray(tvec).ravel()
    uv, _ = camera.project(X)
    return uv


def board_pose(camera: Camera, object_points: np.ndarray,
               image_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose of the board seen by a calibrated camera (any model), by PnP then pixel refinement.

    Parameters
    ----------
    camera : Camera
    object_points : (N, 3) float64, mm, board frame (z = 0)
    image_points : (N, 2) float64, px

    Returns
    -------
    rvec : (3,) float64
        ``R_cam_from_board`` as a rotation vector, radians.
    tvec : (3,) float64, mm
        ``t_cam_from_board``.
    rms_px : float
        Reprojection RMS of the corners, px (NaN when no pose could be found).

    Examples
    --------
    >>> import numpy as np
    >>> from endo3d.geometry.camera import Camera
    >>> from endo3d.io.board import Board
    >>> cam = Camera("fisheye", 640, 480, 300.0, 300.0, 319.5, 239.5, (0.02, -0.01, 0.0, 0.0))
    >>> obj = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0).corner_points_mm()
    >>> uv = _project(cam, obj, np.array([0.2, -0.1, 0.05]), np.array([-10.0, -6.0, 30.0]))
    >>> r, t, rms = board_pose(cam, obj, uv)
    >>> bool(np.allclose(t, [-10.0, -6.0, 30.0], atol=1e-6)), rms < 1e-6
    (True, True)
    """
    obj = np.asarray(object_points, np.float64).reshape(-1, 3)
    uv = np.asarray(image_points, np.float64).reshape(-1, 2)
    xy = camera.undistort_points(uv)
    good = np.all(np.isfinite(xy), axis=1)
    if np.count_nonzero(good) < 4:
        return np.full(3, np.nan), np.full(3, np.nan), float("nan")
    flags = cv2.SOLVEPNP_IPPE if np.allclose(obj[:, 2], 0.0) else cv2.SOLVEPNP_ITERATIVE
    try:
        ok, rvec, tvec = cv2.solvePnP(obj[good], xy[good], np.eye(3), None, flags=flags)
    except cv2.error:
        ok = False
    if not ok:
        return np.full(3, np.nan), np.full(3, np.nan), float("nan")
    x0 = np.concatenate([rvec.ravel(), tvec.ravel()])

    def resid(x: np.ndarray) -> np.ndarray:
        r = _project(camera, obj, x[:3], x[3:]) - uv
        return np.nan_to_num(r, nan=1e3).ravel()

    sol = least_squares(resid, x0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    x = sol.x if np.all(np.isfinite(sol.x)) else x0
    r = _project(camera, obj, x[:3], x[3:]) - uv
    return x[:3].copy(), x[3:].copy(), float(np.sqrt(np.nanmean(np.sum(r * r, axis=1))))


def _view_rms(camera: Camera, obj: np.ndarray, uv: np.ndarray, rvec: np.ndarray,
              tvec: np.ndarray) -> tuple[float, np.ndarray]:
    res = uv - _project(camera, obj, rvec, tvec)
    d2 = np.sum(res * res, axis=1)
    rms = float(np.sqrt(np.mean(d2))) if np.all(np.isfinite(d2)) else float("inf")
    return rms, res


def _folds(n: int, k: int) -> list[np.ndarray]:
    k = min(k, n)
    idx = np.arange(n)
    return [idx[idx % k == f] for f in range(k)]


def _heldout(models: Sequence[str], obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
             options: CameraCalibOptions, names: Sequence[str] | None = None,
             circle: tuple[float, float, float] | None = None) -> tuple[dict[str, float], dict[str, str]]:
    """Held-out reprojection RMS of each model, k-fold over the views.

    For each fold the intrinsics are fitted on the other views; each held-out view gets its own pose
    (PnP on the undistorted corners, refined in pixels) and its corners' residuals are pooled.
    Returns (RMS by model, failure reason by model).
    """
    sse = {m: 0.0 for m in models}
    npts = {m: 0 for m in models}
    failed: dict[str, list[str]] = {m: [] for m in models}
    folds = _folds(len(obj), options.folds)
    for test in folds:
        train = np.setdiff1d(np.arange(len(obj)), test)
        o_tr = [obj[i] for i in train]
        p_tr = [img[i] for i in train]
        n_tr = [names[i] for i in train] if names is not None else None
        radtan = _fit("radtan", o_tr, p_tr, size, options, circle=circle)
        fits = {"radtan": radtan}
        if "fisheye" in models:
            fits["fisheye"] = _fit("fisheye", o_tr, p_tr, size, options, radtan=radtan, names=n_tr, circle=circle)
        for m in models:
            fit = fits[m]
            if fit.camera is None:
                failed[m].append(fit.reason or f"{m}: the fit failed")
                continue
            for i in test:
                _, _, rms = board_pose(fit.camera, obj[i], img[i])
                rms = rms if math.isfinite(rms) else 1e3
                sse[m] += rms * rms * len(obj[i])
                npts[m] += len(obj[i])
    out: dict[str, float] = {}
    why: dict[str, str] = {}
    for m in models:
        if len(failed[m]) > len(folds) // 2 or npts[m] == 0:
            why[m] = (f"{failed[m][0]} (in {len(failed[m])} of {len(folds)} cross-validation folds)"
                      if failed[m] else f"{m}: no held-out view could be evaluated")
            continue
        out[m] = float(math.sqrt(sse[m] / npts[m]))
    return out, why


# ---------------------------------------------------------------------------------------------- the stage
def _category(reason: str) -> str:
    return reason.split(" (")[0].split(":")[0].strip()


def _too_few(n_ok: int, n_total: int, rejected: list[tuple[str, str]], board: Board,
             options: CameraCalibOptions) -> CameraCalibError:
    counts = Counter(_category(r) for _, r in rejected)
    why = ", ".join(f"{c} in {k}" for c, k in counts.most_common())
    what = "of the whole board" if board.type == "chessboard" else "of the board"
    return CameraCalibError(
        f"only {n_ok} usable view{'s' if n_ok != 1 else ''} of {n_total}" + (f" ({why})" if why else "")
        + ": " + CAPTURE_ADVICE.format(n=options.min_views).replace("of the whole board", what))


_CELL_NAMES_3 = (("top-left", "top", "top-right"), ("left", "centre", "right"),
                 ("bottom-left", "bottom", "bottom-right"))


def _cell_name(r: int, c: int, g: int) -> str:
    if g == 3:
        return _CELL_NAMES_3[r][c]
    return f"cell (row {r + 1}, column {c + 1}) of a {g}x{g} grid"


def coverage_cells(points: Sequence[np.ndarray], image_size: tuple[int, int], grid: int = 3) -> np.ndarray:
    """Number of corners in each cell of a ``grid`` x ``grid`` split of the image, (grid, grid) int.

    Examples
    --------
    >>> import numpy as np
    >>> coverage_cells([np.array([[10.0, 10.0], [630.0, 470.0]])], (640, 480)).tolist()
    [[1, 0, 0], [0, 0, 0], [0, 0, 1]]
    """
    w, h = image_size
    counts = np.zeros((grid, grid), np.int64)
    for uv in points:
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        c = np.clip(((uv[:, 0] + 0.5) / w * grid).astype(int), 0, grid - 1)
        r = np.clip(((uv[:, 1] + 0.5) / h * grid).astype(int), 0, grid - 1)
        np.add.at(counts, (r, c), 1)
    return counts


def imaged_cells(image_size: tuple[int, int], grid: int = 3, circle: tuple[float, float, float] | None = None,
                 min_share: float = 0.25) -> np.ndarray:
    """Which cells of a ``grid`` x ``grid`` split of the image hold image, (grid, grid) bool.

    Every cell without an image circle; with one (u, v, radius px), the cells of which at least
    ``min_share`` of the area lies inside it (the rest images nothing: no board corner can be seen
    there, so no warning asks for one).

    Examples
    --------
    >>> imaged_cells((900, 900), 3, (449.5, 449.5, 300.0)).astype(int).tolist()
    [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    """
    w, h = image_size
    if circle is None:
        return np.ones((grid, grid), bool)
    u0, v0, rad = circle
    k = 32  # samples a side of a cell
    out = np.zeros((grid, grid), bool)
    for r in range(grid):
        for c in range(grid):
            us = (c + (np.arange(k) + 0.5) / k) * w / grid - 0.5
            vs = (r + (np.arange(k) + 0.5) / k) * h / grid - 0.5
            U, V = np.meshgrid(us, vs)
            out[r, c] = np.mean(np.hypot(U - u0, V - v0) <= rad) >= min_share
    return out


_RIM_DIRECTIONS = (("right", 0), ("bottom-right", 45), ("bottom", 90), ("bottom-left", 135), ("left", 180),
                   ("top-left", 225), ("top", 270), ("top-right", 315))


def _rim_points(image_size: tuple[int, int], circle: tuple[float, float, float]) -> list[tuple[str, np.ndarray]]:
    """The farthest imaged point from the circle's centre in eight directions (v down): on the rim, or
    where the frame cuts the circle off before it."""
    w, h = image_size
    u0, v0, rad = circle
    out = []
    for label, deg in _RIM_DIRECTIONS:
        d = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        reach = rad
        for k in range(2):  # distance along d to the frame's edges
            if d[k] > 1e-12:
                reach = min(reach, ((w, h)[k] - 0.5 - (u0, v0)[k]) / d[k])
            elif d[k] < -1e-12:
                reach = min(reach, (-0.5 - (u0, v0)[k]) / d[k])
        if reach > 0:
            out.append((label, np.array([u0, v0]) + reach * d))
    return out


def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _capture_warnings(image_points: dict[str, np.ndarray], object_points: dict[str, np.ndarray],
                      poses: dict[str, tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int],
                      options: CameraCalibOptions, circle: tuple[float, float, float] | None = None) -> list[str]:
    out = []
    g = options.coverage_grid
    counts = coverage_cells(list(image_points.values()), image_size, g)
    imaged = imaged_cells(image_size, g, circle, options.coverage_inside_share)
    empty = [_cell_name(r, c, g) for r in range(g) for c in range(g) if counts[r, c] == 0 and imaged[r, c]]
    if empty:
        where = "of the image" if circle is None else "of the image circle"
        out.append(f"no board corners in the {_join(empty)} {where}: add views there "
                   "(the lens model is extrapolated where no corner was seen)")
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in image_points.values()])
    w, h = image_size
    far = []
    if circle is None:
        reach = options.corner_reach * 0.5 * math.hypot(w, h)
        ends = [("top-left", np.array([-0.5, -0.5])), ("top-right", np.array([w - 0.5, -0.5])),
                ("bottom-left", np.array([-0.5, h - 0.5])), ("bottom-right", np.array([w - 0.5, h - 0.5]))]
    else:  # the image ends at the circle's rim: the frame's corners image nothing
        reach = options.corner_reach * circle[2]
        ends = _rim_points(image_size, circle)
    for label, c in ends:
        dmin = float(np.min(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])))
        if dmin > reach:
            far.append(f"{label} ({dmin:.0f} px)")
    if far and circle is None:
        out.append(f"the nearest board corners are far from the image corners {_join(far)}: the lens model is "
                   "extrapolated there; add views with the board reaching into the corners of the image")
    elif far:
        out.append(f"the nearest board corners are far from the rim of the image circle at the {_join(far)}: the "
                   "lens model is extrapolated there; add views with the board reaching toward the rim")
    dists, tilts = [], []
    for name, (rvec, tvec) in poses.items():
        R = _rodrigues(rvec)
        centre = R @ object_points[name].mean(axis=0) + tvec
        dists.append(float(np.linalg.norm(centre)))
        cosang = abs(float(R[:, 2] @ centre)) / max(float(np.linalg.norm(centre)), 1e-12)
        tilts.append(math.degrees(math.acos(min(1.0, cosang))))
    if dists:
        lo, hi = min(dists), max(dists)
        if hi < options.min_depth_ratio * lo:
            out.append(f"the board distances span only {lo:.3g}-{hi:.3g} mm (a factor {hi / lo:.2f}): add views nearer "
                       f"and farther, over the working range (a factor {options.min_depth_ratio:g} or more)")
        if max(tilts) < options.min_tilt_deg:
            out.append(f"every board faces the camera (tilt at most {max(tilts):.0f} degrees): tilt the board by "
                       "20-45 degrees in some views (the focal length is poorly determined otherwise)")
    return out


def calibrate_detections(detections: Sequence[tuple[str, BoardDetection]], board: Board, image_size: tuple[int, int],
                         options: CameraCalibOptions = CameraCalibOptions(),
                         image_circle: tuple[float, float, float] | None = None) -> CameraCalibResult:
    """Calibrate the camera from board detections (the second half of :func:`calibrate_camera`).

    Parameters
    ----------
    detections : list of (name, BoardDetection)
        One per view, in order; failed detections are reported as rejected.
    board : Board
    image_size : (width, height)
    options : CameraCalibOptions
    image_circle : (u, v, radius) px, optional
        The lens's image circle (:func:`endo3d.calib.circle.find_image_circle`): the camera is then
        checked for fold-over inside it only, the fisheye fit starts from a lens matched to it, and
        the coverage and reach warnings look inside it.

    Returns
    -------
    CameraCalibResult

    Raises
    ------
    CameraCalibError (an InputError)
        Fewer than ``options.min_views`` usable views (the message says what to capture), or no
        candidate model could be fitted (the message gives each model's reason).
    """
    size = (int(image_size[0]), int(image_size[1]))
    items = list(detections)
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise InputError(f"views: names must be unique, got {len(names) - len(set(names))} repeated")
    det_map = dict(items)
    rejected: list[tuple[str, str]] = []
    found = [(n, d) for n, d in items if d.ok]
    # set-relative blur: boards that were found, then views where none was found but that look blurred
    widths = [d.edge_width_px for _, d in found if math.isfinite(d.edge_width_px)]
    if widths:
        med = float(np.median(widths))
        limit = max(options.blur_min_px, options.blur_rel * med)
        keep = []
        for n, d in found:
            if math.isfinite(d.edge_width_px) and d.edge_width_px > limit:
                rejected.append((n, f"blurred (edge width {d.edge_width_px:.1f} px > {options.blur_rel:g} x the "
                                    f"median {med:.1f} px of the views)"))
            else:
                keep.append((n, d))
        found = keep
    img_w = [d.image_edge_width_px for _, d in found if math.isfinite(d.image_edge_width_px)]
    img_detail = [d.fine_detail for _, d in found if math.isfinite(d.fine_detail)]
    med_w = float(np.median(img_w)) if img_w else float("nan")
    med_detail = float(np.median(img_detail)) if img_detail else float("nan")
    found_names = {n for n, _ in found}
    for n, d in items:
        if d.ok:
            continue
        reason = d.reason or "board not found"
        if (reason == "board not found" and math.isfinite(med_w) and math.isfinite(d.image_edge_width_px)
                and d.image_edge_width_px > max(options.blur_min_px, options.blur_rel * med_w)
                and math.isfinite(d.fine_detail) and d.fine_detail < 0.1 * med_detail):
            reason = (f"blurred (edge width {d.image_edge_width_px:.1f} px, the sharp views have {med_w:.1f} px): "
                      "the board could not be found")
        rejected.append((n, reason))
    current = [n for n in names if n in found_names]
    if len(current) < options.min_views:
        raise _too_few(len(current), len(items), rejected, board, options)

    def arrays(sel: list[str]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        return [det_map[n].object_points for n in sel], [det_map[n].image_points for n in sel]

    circle = None if image_circle is None else tuple(float(x) for x in image_circle)
    failures: dict[str, str] = {}
    fits: dict[str, _Fit] = {}
    fitted_on: list[str] = []
    notes: dict[str, None] = {}  # what OpenCV could not use, in plain words (kept in order, once each)
    for _round in range(options.max_outlier_rounds + 1):
        obj, img = arrays(current)
        fits = _fit_all(options.models, obj, img, size, options, current, circle)
        fitted_on = list(current)
        valid = [f for f in fits.values() if f.camera is not None]
        if not valid:
            raise CameraCalibError("the camera could not be calibrated: "
                                   + "; ".join(f.reason or f"{f.model}: fit failed" for f in fits.values()))
        best = min(valid, key=lambda f: f.rms)
        notes.update(dict.fromkeys(best.notes))
        rms = np.array([_view_rms(best.camera, obj[i], img[i], best.rvecs[i], best.tvecs[i])[0]
                        for i in range(len(current))])
        med = float(np.median(rms))
        bad = [i for i in range(len(current))
               if rms[i] > options.outlier_factor * med and rms[i] > options.outlier_min_px]
        if not bad or _round == options.max_outlier_rounds:
            break
        for i in bad:
            if math.isfinite(rms[i]):
                rejected.append((current[i], f"outlier residuals (RMS {rms[i]:.2f} px > {options.outlier_factor:g} x "
                                             f"the median {med:.2f} px of the views)"))
            else:
                rejected.append((current[i], "outlier residuals (the fitted lens does not reach some of its corners): "
                                             "retake it with the board nearer the middle of the image"))
        current = [n for i, n in enumerate(current) if i not in set(bad)]
        if len(current) < options.min_views:
            raise _too_few(len(current), len(items), rejected, board, options)

    obj, img = arrays(current)
    heldout: dict[str, float] = {}
    if len(options.models) > 1:
        heldout, why = _heldout(options.models, obj, img, size, options, current, circle)
        failures.update(why)
        order = sorted(heldout, key=lambda m: heldout[m])
    else:
        order = list(options.models)
    final: _Fit | None = None
    if fitted_on != current:
        fits = _fit_all(options.models, obj, img, size, options, current, circle)
    for m in order:
        f = fits[m]
        if f.camera is None:
            failures[m] = f.reason or f"{m}: the fit failed"
            continue
        final = f
        break
    for m in options.models:
        if fits[m].camera is None and m not in failures:
            failures[m] = fits[m].reason or f"{m}: the fit failed"
    if final is None:
        raise CameraCalibError("the camera could not be calibrated: " + "; ".join(failures.values()))
    cam = final.camera
    per_view, residuals, poses, ips, ops, idss = {}, {}, {}, {}, {}, {}
    sse, npts = 0.0, 0
    for i, n in enumerate(current):
        r, res = _view_rms(cam, obj[i], img[i], final.rvecs[i], final.tvecs[i])
        per_view[n] = r
        residuals[n] = res
        poses[n] = (final.rvecs[i].copy(), final.tvecs[i].copy())
        ips[n] = img[i]
        ops[n] = obj[i]
        idss[n] = det_map[n].ids
        sse += float(np.sum(res * res))
        npts += len(res)
    warnings = _capture_warnings(ips, ops, poses, size, options, circle)
    if circle is not None and cam.circle is not None and cam.circle[2] < circle[2] - 0.5:
        lim = float(np.degrees(np.max(np.arccos(np.clip(cam.unproject(
            np.array([[cam.circle[0] + cam.circle[2] * math.cos(a), cam.circle[1] + cam.circle[2] * math.sin(a)]
                      for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)]))[:, 2], -1, 1)))))
        warnings.append(f"the fitted lens model is one-to-one only out to {cam.circle[2]:.0f} px from the centre of "
                        f"the {circle[2]:.0f} px image circle (about {lim:.0f} degrees from the lens axis): beyond, "
                        "where no board corner was seen, its polynomial folds over and the image is not used; add "
                        "views with the board reaching toward the rim")
    if final.model == "fisheye":
        notes.update(dict.fromkeys(final.notes))
        warnings += list(notes)
    if final.model == "fisheye" and options.fix_aspect_ratio:
        warnings.append("fix_aspect_ratio: OpenCV's fisheye calibration cannot fix the aspect ratio; fx and fy were "
                        "fitted separately")
    med_width = np.median([det_map[n].edge_width_px for n in current])
    if math.isfinite(med_width) and med_width > 2 * options.blur_min_px:
        warnings.append(f"the views are soft (median edge width {med_width:.1f} px): focus on the board or add light")
    order_rejected = {n: i for i, n in enumerate(names)}
    rejected.sort(key=lambda nr: order_rejected[nr[0]])
    return CameraCalibResult(
        camera=cam, model=final.model, rms_px=float(math.sqrt(sse / max(npts, 1))), per_view_rms_px=per_view,
        heldout_rms_px=heldout, model_failures=failures, rejected=rejected, accepted=current, poses=poses,
        image_points=ips, object_points=ops, ids=idss, residuals=residuals, detections=det_map,
        warnings=warnings, image_size=size, board=board, options=options, image_circle=circle)


def _fit_all(models: Sequence[str], obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
             options: CameraCalibOptions, names: Sequence[str] | None = None,
             circle: tuple[float, float, float] | None = None) -> dict[str, _Fit]:
    radtan = _fit("radtan", obj, img, size, options, circle=circle)
    out = {}
    for m in models:
        out[m] = radtan if m == "radtan" else _fit(m, obj, img, size, options, radtan=radtan, names=names,
                                                   circle=circle)
    return out


def calibrate_camera(views: Sequence[tuple[str, np.ndarray]], board: Board,
                     options: CameraCalibOptions = CameraCalibOptions()) -> CameraCalibResult:
    """Calibrate the camera from views of the board.

    Parameters
    ----------
    views : list of (name, image)
        The views, e.g. from :func:`load_camera_views`; images (H, W) or (H, W, 3), uint8 or uint16,
        all of one size.
    board : Board
        The target (``calib/board.json``).
    options : CameraCalibOptions

    Returns
    -------
    CameraCalibResult
        The camera of the model with the lowest held-out reprojection error, refitted on all the
        accepted views; every rejected view with its reason; warnings on the capture; the image
        circle when the lens images a disc smaller than the frame (found in the views themselves).

    Raises
    ------
    InputError
        Views of different sizes (naming the view), or (:class:`CameraCalibError`) fewer than
        ``options.min_views`` usable views, with what to capture.
    """
    views = list(views)
    if not views:
        raise CameraCalibError("no views: " + CAPTURE_ADVICE.format(n=options.min_views))
    size = None
    dets = []
    for name, image in views:
        arr = np.asarray(image)
        s = (int(arr.shape[1]), int(arr.shape[0])) if arr.ndim >= 2 else (0, 0)
        if size is None:
            size = s
        elif s != size:
            raise InputError(f"{name}: image is {s[0]}x{s[1]}, the other views are {size[0]}x{size[1]} "
                             "(all views must come from the same camera mode)")
        dets.append((name, detect_board(arr, board, options)))
    circle = find_image_circle([np.asarray(im) for _, im in views]) if options.find_circle else None
    return calibrate_detections(dets, board, size, options, circle)


def calibrate_camera_folder(folder: str | Path, options: CameraCalibOptions = CameraCalibOptions(),
                            board: Board | None = None) -> CameraCalibResult:
    """:func:`calibrate_camera` on a folder of views (``SET/calib/camera``).

    The board is read from ``board.json`` in the folder itself (``calib/camera_charuco/``) or in its
    parent (``calib/``) unless given.
    """
    folder = Path(folder)
    if board is None:
        for cand in (folder / "board.json", folder.parent / "board.json"):
            if cand.is_file():
                board = load_board(cand)
                break
        else:
            raise InputError(f"{folder}: no board.json beside the views or in {folder.parent} "
                             "(it describes the calibration target)")
    return calibrate_camera(load_camera_views(folder), board, options)


# ---------------------------------------------------------------------------------------------- checks
def reprojection_difference(a: Camera, b: Camera, step_px: float = 4.0, within: np.ndarray | None = None,
                            align_rotation: bool = False) -> tuple[float, float, np.ndarray]:
    """How far apart two cameras put the same rays, over the image of ``a``.

    A grid of pixels of ``a`` (every ``step_px``, borders included) is unprojected by ``a`` and
    projected by ``b``.

    Parameters
    ----------
    a, b : Camera
    step_px : float
        Grid spacing, px.
    within : (M, 2) float64, optional
        Pixels (e.g. all the detected corners): only the grid points inside their convex hull count,
        i.e. where the lens model was measured rather than extrapolated.
    align_rotation : bool
        Rotate the rays of ``a`` by the best-fitting rotation before projecting them with ``b``.
        What remains is the difference no rigid rotation of the camera frame explains; a rotation
        (e.g. a principal point traded against the board poses, a poorly determined pair) changes
        no distance measured with a projector calibrated against the same camera.

    Returns
    -------
    max_px, mean_px : float
        Largest and mean distance (px) over the grid points both cameras see.
    diff : (rows, cols) float64
        The distance at each grid point (NaN where one camera does not see, or outside ``within``).

    Examples
    --------
    >>> from endo3d.geometry.camera import Camera
    >>> a = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.2, 0.05, 0.0, 0.0, 0.0))
    >>> b = Camera("radtan", 640, 480, 500.0, 500.0, 320.5, 240.0, (-0.2, 0.05, 0.0, 0.0, 0.0))
    >>> mx, mean, _ = reprojection_difference(a, b)
    >>> round(mx, 6), round(mean, 6)
    (0.5, 0.5)
    """
    us = np.unique(np.append(np.arange(-0.5, a.width - 0.5, step_px), a.width - 0.5))
    vs = np.unique(np.append(np.arange(-0.5, a.height - 0.5, step_px), a.height - 0.5))
    U, V = np.meshgrid(us, vs)
    uv = np.column_stack([U.ravel(), V.ravel()])
    rays = a.unproject(uv)
    uv2, ok = b.project(rays)
    if align_rotation and np.count_nonzero(ok) >= 3:
        sel = np.nonzero(ok)[0][:: max(1, int(np.count_nonzero(ok) // 4000))]

        def resid(x: np.ndarray) -> np.ndarray:
            q, _ = b.project(rays[sel] @ _rodrigues(x).T)
            return np.nan_to_num(q - uv[sel], nan=1e3).ravel()

        x = least_squares(resid, np.zeros(3), method="lm", x_scale=1e-3).x
        uv2, ok = b.project(rays @ _rodrigues(x).T)
    d = np.linalg.norm(uv2 - uv, axis=1)
    d[~ok] = np.nan
    if within is not None:
        hull = cv2.convexHull(np.asarray(within, np.float32).reshape(-1, 1, 2)).reshape(-1, 2).astype(np.float64)
        # a convex polygon (OpenCV returns it in one orientation): inside = same side of every edge
        e = np.roll(hull, -1, axis=0) - hull
        cross = (e[None, :, 0] * (uv[:, None, 1] - hull[None, :, 1])
                 - e[None, :, 1] * (uv[:, None, 0] - hull[None, :, 0]))
        inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
        d[~inside] = np.nan
    d = d.reshape(U.shape)
    if not np.any(np.isfinite(d)):
        return float("nan"), float("nan"), d
    return float(np.nanmax(d)), float(np.nanmean(d)), d


def synthetic_detections(camera: Camera, board: Board, n_views: int = 10, seed: int = 0, noise_px: float = 0.0,
                         max_tilt_deg: float = 40.0, region: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
                         span: tuple[float, float] = (0.3, 0.7)) -> list[tuple[str, BoardDetection]]:
    """Exact (or noisy) board detections of random views, for tests and examples (no images).

    Parameters
    ----------
    camera : Camera
    board : Board
    n_views : int
    seed : int
    noise_px : float
        Standard deviation of the Gaussian noise added to each coordinate, px.
    max_tilt_deg : float
        Largest tilt of a board from facing the camera.
    region : (u0, v0, u1, v1)
        Part of the image the boards must stay in, as fractions of its width and height; the board
        centres are spread over a 3 x 3 grid of it.
    span : (min, max)
        Board width as a fraction of the region's width.

    Returns
    -------
    list of (name, BoardDetection)
        Names "00", "01", ...; every board wholly inside the region.
    """
    rng = np.random.default_rng(seed)
    obj = board.corner_points_mm()
    bw, bh = board.size_mm
    centre = np.array([bw / 2, bh / 2, 0.0])
    u0, v0, u1, v1 = (region[0] * camera.width, region[1] * camera.height, region[2] * camera.width,
                      region[3] * camera.height)
    out = []
    tries = 0
    while len(out) < n_views and tries < 1000 * n_views:
        tries += 1
        k = len(out)
        gx = (k % 3 + rng.uniform(0.2, 0.8)) / 3
        gy = ((k // 3) % 3 + rng.uniform(0.2, 0.8)) / 3
        ray = camera.unproject(np.array([[u0 + gx * (u1 - u0), v0 + gy * (v1 - v0)]]))[0]
        z = camera.fx * bw / (rng.uniform(*span) * (u1 - u0))
        tilt = math.radians(rng.uniform(10.0, max_tilt_deg))
        ax = rng.uniform(0, 2 * np.pi)
        rv_tilt = tilt * np.array([math.cos(ax), math.sin(ax), 0.0])
        R = _rodrigues(rv_tilt) @ _rodrigues(np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))
        t = ray / ray[2] * z - R @ centre
        uv = _project(camera, obj, cv2.Rodrigues(R)[0].ravel(), t)
        if not (np.all(np.isfinite(uv)) and np.all((uv[:, 0] >= u0 + 3) & (uv[:, 0] <= u1 - 4)
                                                   & (uv[:, 1] >= v0 + 3) & (uv[:, 1] <= v1 - 4))):
            continue
        uv = uv + rng.normal(0.0, noise_px, uv.shape) if noise_px > 0 else uv
        ids = np.arange(len(obj), dtype=np.int64)
        out.append((f"{k:02d}", BoardDetection(True, None, uv, obj.copy(), ids, 2.0, 2.0, 1.0, camera.size)))
    if len(out) < n_views:
        raise ValueError(f"could not place {n_views} board views in the image")
    return out
