"""Board views for the camera stage: reading the views, their sharpness, and finding the board's
corners in one view (:func:`detect_board`: OpenCV's chessboard or ChArUco detector, refined to
sub-pixel and oriented to the board's frame).

The stage itself is :mod:`endo3d.calib.camera`; conventions there.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from endo3d.calib.camera_types import IMAGE_SUFFIXES, BoardDetection, CameraCalibOptions
from endo3d.io.board import Board
from endo3d.io.errors import InputError
from endo3d.io.images import read_image, to_gray_float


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
