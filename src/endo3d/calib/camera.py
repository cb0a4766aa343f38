"""Camera calibration from views of a chessboard or ChArUco board (issue 3, part 1).

The stage takes white-light views of the calibration board (``calib/camera/*.png``), finds the board
in each, rejects the views that would spoil the fit (board not found, blurred, too few corners,
outlier residuals) with a reason each, fits every candidate lens model with OpenCV
(``cv2.calibrateCamera`` for ``"radtan"``, ``cv2.fisheye.calibrate`` for ``"fisheye"``), picks the
model by its **held-out** reprojection error (k-fold over the views: a model that only fits the views
it was fitted on loses) and refits the chosen one on all the accepted views.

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
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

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
        any accepted view is named in a warning.
    corner_reach : float
        A warning is given when no board corner comes within this share of the half-diagonal of an
        image corner (the lens model is extrapolated there; it matters most for wide-angle lenses).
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
    corner_reach: float = 0.15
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


def _radtan_flags(options: CameraCalibOptions) -> int:
    flags = 0
    if options.fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if options.zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if options.fix_k3:
        flags |= cv2.CALIB_FIX_K3
    return flags


def _camera_or_reason(model: str, K: np.ndarray, D: np.ndarray,
                      size: tuple[int, int]) -> tuple[Camera | None, str | None]:
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(D))):
        return None, f"{model}: the fit diverged (non-finite parameters)"
    try:
        return Camera.from_opencv(model, K, D, size), None
    except ValueError as err:
        return None, f"{model}: the fitted camera is not valid over the image ({err})"


def _fit_radtan(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                options: CameraCalibOptions) -> _Fit:
    K0 = np.eye(3)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, np.finfo(float).eps)
    try:
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera([o.astype(np.float32) for o in obj],
                                                      [p.astype(np.float32) for p in img], size, K0, None,
                                                      flags=_radtan_flags(options), criteria=crit)
    except cv2.error as err:
        return _Fit("radtan", None, float("nan"), [], [], f"radtan: OpenCV's calibration failed ({_cv_msg(err)})")
    cam, reason = _camera_or_reason("radtan", K, D, size)
    return _Fit("radtan", cam, float(rms), [np.asarray(r, float).ravel() for r in rvecs],
                [np.asarray(t, float).ravel() for t in tvecs], reason)


def _cv_msg(err: cv2.error) -> str:
    text = str(err).strip().splitlines()
    return text[-1].strip() if text else "cv2.error"


def _fit_fisheye(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                 K_guesses: Sequence[np.ndarray | None], good_rms: float = float("inf")) -> _Fit:
    """cv2.fisheye.calibrate from the initial K's in turn (None: OpenCV's own start).

    The first valid fit with an RMS at most ``good_rms`` is taken; otherwise the best valid one.
    """
    base = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    o = [x.reshape(1, -1, 3).astype(np.float64) for x in obj]
    p = [x.reshape(1, -1, 2).astype(np.float64) for x in img]
    best: _Fit | None = None
    reasons = []
    for K0 in K_guesses:
        flags = base | (cv2.fisheye.CALIB_USE_INTRINSIC_GUESS if K0 is not None else 0)
        K = np.array(K0, np.float64) if K0 is not None else np.zeros((3, 3))
        try:
            rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(o, p, size, K, np.zeros((4, 1)), flags=flags,
                                                            criteria=crit)
        except cv2.error as err:
            reasons.append(f"OpenCV's fisheye calibration failed ({_cv_msg(err)})")
            continue
        cam, reason = _camera_or_reason("fisheye", K, D, size)
        if cam is None:
            reasons.append(reason.removeprefix("fisheye: "))
            continue
        if best is None or rms < best.rms:
            best = _Fit("fisheye", cam, float(rms), [np.asarray(r, float).ravel() for r in rvecs],
                        [np.asarray(t, float).ravel() for t in tvecs])
        if best.rms <= good_rms:
            break
    if best is None:
        return _Fit("fisheye", None, float("nan"), [], [], "fisheye: " + "; ".join(dict.fromkeys(reasons)))
    return best


def _fit(model: str, obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
         options: CameraCalibOptions, radtan: _Fit | None = None) -> _Fit:
    if model == "radtan":
        return _fit_radtan(obj, img, size, options)
    w, h = size
    guesses: list[np.ndarray | None] = []
    if radtan is not None and radtan.camera is not None:
        guesses.append(radtan.camera.K)
    elif radtan is None:
        rt = _fit_radtan(obj, img, size, CameraCalibOptions(models=("radtan",), fix_k3=True))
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
    return _fit_fisheye(obj, img, size, guesses, good)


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
             options: CameraCalibOptions) -> tuple[dict[str, float], dict[str, str]]:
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
        radtan = _fit("radtan", o_tr, p_tr, size, options)
        fits = {"radtan": radtan}
        if "fisheye" in models:
            fits["fisheye"] = _fit("fisheye", o_tr, p_tr, size, options, radtan=radtan)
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


def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _capture_warnings(image_points: dict[str, np.ndarray], object_points: dict[str, np.ndarray],
                      poses: dict[str, tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int],
                      options: CameraCalibOptions) -> list[str]:
    out = []
    counts = coverage_cells(list(image_points.values()), image_size, options.coverage_grid)
    empty = [_cell_name(r, c, options.coverage_grid) for r in range(counts.shape[0]) for c in range(counts.shape[1])
             if counts[r, c] == 0]
    if empty:
        out.append(f"no board corners in the {_join(empty)} of the image: add views there "
                   "(the lens model is extrapolated where no corner was seen)")
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in image_points.values()])
    w, h = image_size
    half_diag = 0.5 * math.hypot(w, h)
    far = []
    for label, c in (("top-left", (-0.5, -0.5)), ("top-right", (w - 0.5, -0.5)), ("bottom-left", (-0.5, h - 0.5)),
                     ("bottom-right", (w - 0.5, h - 0.5))):
        dmin = float(np.min(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])))
        if dmin > options.corner_reach * half_diag:
            far.append(f"{label} ({dmin:.0f} px)")
    if far:
        out.append(f"the nearest board corners are far from the image corners {_join(far)}: the lens model is "
                   "extrapolated there; add views with the board reaching into the corners of the image")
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
                         options: CameraCalibOptions = CameraCalibOptions()) -> CameraCalibResult:
    """Calibrate the camera from board detections (the second half of :func:`calibrate_camera`).

    Parameters
    ----------
    detections : list of (name, BoardDetection)
        One per view, in order; failed detections are reported as rejected.
    board : Board
    image_size : (width, height)
    options : CameraCalibOptions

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

    failures: dict[str, str] = {}
    fits: dict[str, _Fit] = {}
    fitted_on: list[str] = []
    for _round in range(options.max_outlier_rounds + 1):
        obj, img = arrays(current)
        fits = _fit_all(options.models, obj, img, size, options)
        fitted_on = list(current)
        valid = [f for f in fits.values() if f.camera is not None]
        if not valid:
            raise CameraCalibError("the camera could not be calibrated: "
                                   + "; ".join(f.reason or f"{f.model}: fit failed" for f in fits.values()))
        best = min(valid, key=lambda f: f.rms)
        rms = np.array([_view_rms(best.camera, obj[i], img[i], best.rvecs[i], best.tvecs[i])[0]
                        for i in range(len(current))])
        med = float(np.median(rms))
        bad = [i for i in range(len(current))
               if rms[i] > options.outlier_factor * med and rms[i] > options.outlier_min_px]
        if not bad or _round == options.max_outlier_rounds:
            break
        for i in bad:
            rejected.append((current[i], f"outlier residuals (RMS {rms[i]:.2f} px > {options.outlier_factor:g} x the "
                                         f"median {med:.2f} px of the views)"))
        current = [n for i, n in enumerate(current) if i not in set(bad)]
        if len(current) < options.min_views:
            raise _too_few(len(current), len(items), rejected, board, options)

    obj, img = arrays(current)
    heldout: dict[str, float] = {}
    if len(options.models) > 1:
        heldout, why = _heldout(options.models, obj, img, size, options)
        failures.update(why)
        order = sorted(heldout, key=lambda m: heldout[m])
    else:
        order = list(options.models)
    final: _Fit | None = None
    if fitted_on != current:
        fits = _fit_all(options.models, obj, img, size, options)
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
    warnings = _capture_warnings(ips, ops, poses, size, options)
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
        warnings=warnings, image_size=size, board=board, options=options)


def _fit_all(models: Sequence[str], obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
             options: CameraCalibOptions) -> dict[str, _Fit]:
    radtan = _fit("radtan", obj, img, size, options)
    out = {}
    for m in models:
        out[m] = radtan if m == "radtan" else _fit(m, obj, img, size, options, radtan=radtan)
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
        accepted views; every rejected view with its reason; warnings on the capture.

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
    return calibrate_detections(dets, board, size, options)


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
