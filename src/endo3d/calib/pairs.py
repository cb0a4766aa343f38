"""The board/pattern pairs of ``calib/projector/``, as real rigs and the simulator take them.

A pair is one board pose: ``NN_pattern`` (the pattern on), and ``NN_white`` (the same pose in white
light, pattern off) when the rig takes one. A rig without a laser-off frame gives ``NN_pattern``
alone, usually with the room light on; a copy of it given as ``NN_white`` counts as the same. Then:

* the board's pose comes from the laser-on photo itself: the line is found, painted out of the
  image (inpainted from its neighbourhood) and the board's corners near it are left out, so that
  the line cannot pull a corner;
* the laser's colour comes from the line against its own neighbourhood
  (:func:`endo3d.detect.line.laser_weights_from_frame`) instead of the difference with the
  laser-off frame (:func:`endo3d.detect.line.laser_weights_from_frames`).

Used by the ruler's calibration (:mod:`endo3d.calib.system`) and the coded pattern's
(:mod:`endo3d.calib.coded`) alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endo3d.calib.camera import CameraCalibOptions, board_pose, detect_board
from endo3d.detect.line import LineDetectOptions, detect_line, laser_weights_from_frame, laser_weights_from_frames
from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import rotation_from_rotvec
from endo3d.io.board import Board
from endo3d.io.errors import InputError
from endo3d.io.images import read_image

__all__ = ["CalibPair", "find_pairs", "load_pairs", "laser_colour", "pair_board_pose", "line_mask",
           "board_line_points", "flat_field"]

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class CalibPair:
    """One board pose of ``calib/projector/``.

    Attributes
    ----------
    name : str
        ``NN`` of ``NN_pattern`` / ``NN_white``.
    pattern_path, white_path : Path, Path or None
        The files; ``white_path`` None when the rig took no laser-off frame (or gave the same photo).
    pattern, white : arrays (H, W[, 3]) or None
        The frames as read (``white`` None: laser-on only).
    note : str
        How the pair was taken, for the report ("with its laser-off frame", "laser-on only (...)").
    """

    name: str
    pattern_path: Path
    white_path: Path | None
    pattern: np.ndarray | None = None
    white: np.ndarray | None = None
    note: str = ""

    @property
    def laser_on_only(self) -> bool:
        return self.white_path is None

    @property
    def label(self) -> str:
        """The pair as the user knows it: its pattern file's name."""
        return self.pattern_path.name


def _same_file(a: Path, b: Path) -> bool:
    return a.stat().st_size == b.stat().st_size and a.read_bytes() == b.read_bytes()


def find_pairs(folder: str | Path) -> list[CalibPair]:
    """The pairs of ``folder`` (``calib/projector/``), sorted by name; the frames are not read yet.

    Raises
    ------
    InputError
        The folder is missing, holds no ``NN_pattern`` image, or an ``NN_white`` without its
        ``NN_pattern``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder (the laser calibration needs NN_pattern images, with or "
                         "without their NN_white twins)")
    files = {p.name: p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES}
    stems = {}
    for p in files.values():
        stem = p.stem
        for kind in ("_pattern", "_white"):
            if stem.endswith(kind):
                stems.setdefault(stem[: -len(kind)], {})[kind] = p
    pairs = []
    for name in sorted(stems):
        got = stems[name]
        if "_pattern" not in got:
            raise InputError(f"{got['_white']}: no matching {name}_pattern image next to it")
        pat, white = got["_pattern"], got.get("_white")
        if white is None:
            pairs.append(CalibPair(name, pat, None, note="laser-on only (no laser-off frame)"))
        elif _same_file(pat, white):
            pairs.append(CalibPair(name, pat, None, note=f"laser-on only ({white.name} is the same photo)"))
        else:
            pairs.append(CalibPair(name, pat, white, note=f"with its laser-off frame {white.name}"))
    if not pairs:
        raise InputError(f"{folder}: no NN_pattern images (board photos with the laser on) found")
    return pairs


def load_pairs(folder: str | Path, size: tuple[int, int]) -> list[CalibPair]:
    """:func:`find_pairs` with the frames read and checked against the camera's ``size`` (width, height)."""
    pairs = find_pairs(folder)
    for p in pairs:
        p.pattern = read_image(p.pattern_path, expect_size=size)
        p.white = read_image(p.white_path, expect_size=size) if p.white_path is not None else None
    return pairs


def laser_colour(pairs: list[CalibPair], detect: LineDetectOptions = LineDetectOptions(),
                 many_lines: bool = False) -> np.ndarray:
    """(3,) the laser's colour as this camera sees it (sum of absolute values 1), median over the pairs.

    From the difference with the laser-off frame where there is one, else from the line against its
    own neighbourhood (``many_lines``: a coded pattern's stripes). Where some pairs show a coloured
    line and others a grey one (a narrow strip
    of paper reads like a line in a frame without laser), the coloured ones tell: a laser is
    coloured unless it is near-infrared, and then every pair reads grey. Grey frames give equal
    weights.

    Raises
    ------
    InputError
        No pair shows a line bright enough to tell its colour (naming the files).
    """
    weights, failed = [], []
    for p in pairs:
        if p.pattern.ndim != 3:
            continue
        try:
            if p.white is not None and p.white.ndim == 3:
                weights.append(laser_weights_from_frames(p.pattern, p.white))
            else:
                weights.append(laser_weights_from_frame(p.pattern, detect.line_sigma_px, detect.axis, many_lines))
        except ValueError:
            failed.append(p.label)
    if weights:
        W = np.array(weights)
        chroma = 1.0 - W.min(axis=1) / np.maximum(W.max(axis=1), 1e-12)
        if (chroma > 0.5).any():
            weights = list(W[chroma > 0.5])
    if not weights:
        if failed:
            raise InputError(f"{pairs[0].pattern_path.parent}: no laser line stands out in any pattern frame "
                             f"({', '.join(failed[:3])}{' ...' if len(failed) > 3 else ''}): check that the laser "
                             "was on and the line is on the board")
        return np.full(3, 1 / 3)
    w = np.median(np.array(weights), axis=0)
    return w / max(float(np.sum(np.abs(w))), 1e-12)


def _pose(camera: Camera, image_points: np.ndarray, object_points: np.ndarray, max_rms_px: float = np.inf):
    """(R_cam_from_board, t_cam_from_board) by :func:`endo3d.calib.camera.board_pose`, or why not (str)."""
    if image_points.shape[0] < 6:
        return "fewer than 6 board corners"
    rvec, tvec, rms = board_pose(camera, object_points, image_points)
    if not np.isfinite(rms):
        return "the board's pose could not be estimated (corners outside the lens' domain?)"
    if rms > max_rms_px:
        return f"the board's corners do not fit one pose (reprojection RMS {rms:.2f} px)"
    return rotation_from_rotvec(rvec), tvec


def line_mask(shape: tuple[int, int], uv: np.ndarray, width_px: np.ndarray, axis: str = "rows",
              extra_px: float = 2.0) -> np.ndarray:
    """(H, W) uint8 mask (255) of the pixels a detected line covers: ``extra_px`` beyond 3 of its sigmas.

    ``uv`` (M, 2) the line's centres (NaN where none), ``width_px`` (M,) their FWHM; each centre
    masks a run across the line (along the row for ``axis="rows"``), one pixel along it.
    """
    h, w = shape
    mask = np.zeros((h, w), np.uint8)
    ok = np.isfinite(uv).all(axis=1)
    wd = np.where(np.isfinite(width_px), width_px, 2.355 * 1.5)
    for (u, v), fwhm in zip(uv[ok], wd[ok]):
        r = 3.0 * max(fwhm / 2.355, 0.8) + extra_px
        if axis == "rows":
            row = int(round(v))
            if 0 <= row < h:
                mask[row, max(0, int(np.floor(u - r))):min(w, int(np.ceil(u + r)) + 1)] = 255
        else:
            col = int(round(u))
            if 0 <= col < w:
                mask[max(0, int(np.floor(v - r))):min(h, int(np.ceil(v + r)) + 1), col] = 255
    # close the gaps between scan lines the detector skipped
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (1, 5) if axis == "rows" else (5, 1))
    return cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)


def laser_free_view(image: np.ndarray, weights: np.ndarray, min_norm: float = 0.3) -> np.ndarray | None:
    """(H, W) float32: the frame as a grey view the laser does not light, or None.

    A coloured laser adds ``A * c`` to a pixel (``c``, its colour as this camera sees it); the
    pixel's projection on ``q``, the grey direction (1, 1, 1) made orthogonal to ``c``, does not see
    it, and still sees the board (for a red laser, q is about green + blue). None for a grey frame,
    or a laser too close to grey (``|q|`` below ``min_norm`` of the grey direction's): then the
    line has to be painted out instead.

    Examples
    --------
    >>> img = np.full((4, 6, 3), 100.0, np.float32); img[:, 2] += (150.0, 3.0, 0.0)  # a red line
    >>> v = laser_free_view(img, np.array([1.0, 0.02, 0.0]))
    >>> bool(np.allclose(v, v[0, 0], atol=1e-3))
    True
    """
    if image.ndim != 3 or image.shape[2] != 3:
        return None
    c = np.asarray(weights, np.float64)
    g = np.ones(3) / np.sqrt(3.0)
    q = g - (g @ c) / (c @ c) * c
    if np.linalg.norm(q) < min_norm:
        return None
    q = q / np.linalg.norm(q)
    return (np.asarray(image, np.float32) @ q.astype(np.float32)).astype(np.float32)


def _grey8(image: np.ndarray) -> np.ndarray:
    g = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    if g.dtype == np.uint16:
        g = (g >> 8).astype(np.uint8)
    return np.ascontiguousarray(g.astype(np.uint8))


def pair_board_pose(pair: CalibPair, board: Board, camera: Camera, weights: np.ndarray,
                    camera_options: CameraCalibOptions = CameraCalibOptions(),
                    detect: LineDetectOptions = LineDetectOptions(), centres: np.ndarray | None = None):
    """(R_cam_from_board, t_cam_from_board) of a pair's board, or the reason (str) it could not be had.

    From the laser-off frame when there is one. From the laser-on photo otherwise: in a colour
    frame, its view that the laser does not light (:func:`laser_free_view`: every corner counts,
    also under the line, and under every stripe of a coded pattern); in a grey frame, or for a laser
    the camera sees as grey, the line is painted out (:func:`line_mask`, OpenCV's Telea
    inpainting) before the corners are found, and the corners within the painted band or a corner
    window of it are left out. ``centres`` (N, 2) px: the light to paint out when it is more than
    one line (a coded pattern's stripe peaks); by default the line :func:`detect_line` finds.
    """
    if pair.white is not None:
        det_b = detect_board(pair.white, board, camera_options)
        if not det_b.ok:
            return f"{pair.white_path.name}: {det_b.reason}"
        pose = _pose(camera, det_b.image_points, det_b.object_points)
        return f"{pair.white_path.name}: {pose}" if isinstance(pose, str) else pose
    free = laser_free_view(pair.pattern, weights)
    if free is not None:
        lo, hi = np.percentile(free, [0.1, 99.9])
        view8 = np.clip((free - lo) / max(float(hi - lo), 1e-6) * 255.0, 0, 255).astype(np.uint8)
        det_b = detect_board(view8, board, camera_options)
        if det_b.ok:
            # a calibrated camera fits true corners to a fraction of a pixel: more is a poor detection,
            # and the painted-out frame below may do better
            pose = _pose(camera, det_b.image_points, det_b.object_points, max_rms_px=1.0)
            if not isinstance(pose, str):
                return pose
    view = pair.pattern
    if centres is None:
        det = detect_line(pair.pattern, weights, detect)
        centres = det.uv[det.valid()]
        widths = det.width_px[det.valid()]
    else:
        widths = np.full(len(centres), 2.355 * detect.line_sigma_px)
    mask = None
    if len(centres):
        mask = line_mask(view.shape[:2], centres, widths, detect.axis)
        view = cv2.inpaint(_grey8(view), mask, 3, cv2.INPAINT_TELEA)
    det_b = detect_board(view, board, camera_options)
    if not det_b.ok:
        return f"{pair.label}: {det_b.reason} (laser-on photo, the line painted out)"
    uv, obj = det_b.image_points, det_b.object_points
    if mask is not None:
        # a corner whose sub-pixel window reaches into the painted band saw the paint, not the board
        near = cv2.dilate(mask, np.ones((2 * camera_options.subpix_window + 1,) * 2, np.uint8))
        iu = np.clip(np.round(uv[:, 0]).astype(int), 0, mask.shape[1] - 1)
        iv = np.clip(np.round(uv[:, 1]).astype(int), 0, mask.shape[0] - 1)
        keep = near[iv, iu] == 0
        if keep.sum() < max(6, keep.size // 3):
            return (f"{pair.label}: the laser line covers most of the board's corners ({int((~keep).sum())} of "
                    f"{keep.size}): the pose cannot be had from this laser-on photo alone")
        uv, obj = uv[keep], obj[keep]
    pose = _pose(camera, uv, obj)
    return f"{pair.label}: {pose}" if isinstance(pose, str) else pose


def _on_trace(xy: np.ndarray, floor_mm: float) -> tuple[np.ndarray, float]:
    """(keep (N,) bool, scatter mm): the board-plane points (N, 2) mm that lie on one smooth trace.

    A light sheet meets the board's plane in a line (a plane) or a gentle conic (a DOE cone): a
    quadratic across the points' principal direction, fitted with the farthest points trimmed
    (residuals beyond 4 robust sigmas, at least ``floor_mm``), holds the trace; what lies off it is
    not on the board's plane (the table beyond the paper, a hand) or not the line. ``scatter`` is
    the kept points' robust sigma about the trace.
    """
    keep = np.ones(xy.shape[0], bool)
    if xy.shape[0] < 8:
        return keep, 0.0
    c = np.median(xy, axis=0)
    _, _, vt = np.linalg.svd(xy - c, full_matrices=False)
    x, y = (xy - c) @ vt[0], (xy - c) @ vt[1]
    for _ in range(4):
        A = np.c_[np.ones(keep.sum()), x[keep], x[keep] ** 2]
        coef, *_ = np.linalg.lstsq(A, y[keep], rcond=None)
        r = y - (coef[0] + coef[1] * x + coef[2] * x ** 2)
        s = 1.4826 * float(np.median(np.abs(r[keep])))
        new = np.abs(r) <= max(4.0 * s, floor_mm)
        if new.sum() < 8 or np.array_equal(new, keep):
            break
        keep = new
    return keep, s


def board_line_points(camera: Camera, board: Board, R: np.ndarray, t: np.ndarray, uv: np.ndarray,
                      margin_mm: float | None = None,
                      max_scatter_px: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lift line centres (N, 2) px onto the board's plane; keep every one on the board.

    For centres found in a flat-fielded frame (:func:`flat_field`), which reads the line the same on
    paper, on ink and across the squares' edges: all are kept, on the printed squares and on the
    paper around them out to ``margin_mm`` (default: one square), as long as they lie on the
    line's one smooth trace across the board (:func:`_on_trace`). Centres that scatter about
    their trace by more than ``max_scatter_px`` pixels' footprint are not a laser line (noise, the
    squares' edges): none is kept.

    Returns
    -------
    uv : (M, 2) px, points : (M, 3) mm (camera frame), index : (M,) int
        The kept centres, their 3D points and their positions in the input.
    """
    rays = camera.unproject(uv)
    n = R[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (n @ t) / (rays @ n)
    X = rays * s[:, None]
    Xb = (X - t) @ R
    w, h = board.size_mm
    m = board.square_mm if margin_mm is None else float(margin_mm)
    ok = (np.isfinite(Xb).all(axis=1) & (s > 0) & (Xb[:, 0] >= -m) & (Xb[:, 0] <= w + m)
          & (Xb[:, 1] >= -m) & (Xb[:, 1] <= h + m))
    idx = np.nonzero(ok)[0]
    if idx.size:
        # a pixel's footprint on the board, mm: the trace's tolerance cannot be finer than a fraction of it
        foot = float(np.median(np.linalg.norm(X[idx], axis=1))) / camera.fx
        keep, scatter = _on_trace(Xb[idx, :2], 0.5 * foot)
        idx = idx[keep] if scatter <= max_scatter_px * foot else idx[:0]
    return uv[idx], X[idx], idx


def flat_field(pair: CalibPair, line_sigma_px: float = 1.5, axis: str = "rows", floor: float = 0.02) -> np.ndarray:
    """(H, W, C) float32: the pattern frame's laser light over the light falling on the board there.

    The print of the board modulates the line: on ink it is a twentieth as bright, and across a
    square's edge its profile is lopsided, which pulls its centre toward the paper. Dividing by the
    board's own brightness takes the print out, so that the line reads the same on paper, on ink
    and across edges:

    * with a laser-off frame ``W``: ``(P - offset - share * W) / W`` (the white light's share in
      the pattern frame and the black level fitted per channel,
      :func:`endo3d.detect.line.estimate_ambient_share`);
    * laser-on only: the frame's opening across the line (a grey opening wider than the line
      removes it and keeps everything broader) is the board without the line: ``(P - O) / O``.

    Pixels whose denominator is below ``floor`` of the frame's 99th percentile (the dark background,
    the deepest ink) are 0.
    """
    from endo3d.detect.line import _ambient_fit, _as_float_image

    P = _as_float_image(pair.pattern, "pattern")
    if pair.white is not None:
        share, offset = _ambient_fit(pair.pattern, pair.white)
        W = _as_float_image(pair.white, "white")
        num = P - (offset.astype(np.float32) + share.astype(np.float32) * W)
        den = W
    else:
        k = 2 * int(np.ceil(4.0 * line_sigma_px)) + 1
        se = np.ones((1, k) if axis == "rows" else (k, 1), np.uint8)
        den = np.empty_like(P)
        for c in range(P.shape[2]):
            den[..., c] = cv2.morphologyEx(np.ascontiguousarray(P[..., c]), cv2.MORPH_OPEN, se)
        num = P - den
    lim = np.float32(floor) * np.percentile(den.max(axis=2), 99)
    out = np.where(den > lim, num / np.maximum(den, lim), 0.0).astype(np.float32)
    return out


#: What the board's print is under a point: the noise of a line's centre differs between them.
PRINT_CATEGORIES = ("paper", "ink", "edge", "margin")


def print_category(board: Board, board_xy: np.ndarray, foot_mm: np.ndarray, edge_px: float = 4.5) -> np.ndarray:
    """(N,) int: index in :data:`PRINT_CATEGORIES` of what lies under each board-plane point (N, 2) mm.

    ``edge``: within ``edge_px`` pixels' footprint (``foot_mm`` (N,)) of a square's edge; ``margin``:
    outside the printed squares.
    """
    sq = board.square_mm
    w, h = board.size_mm
    x, y = board_xy[:, 0], board_xy[:, 1]
    gx, gy = x / sq, y / sq
    edge = np.minimum(np.abs(gx - np.round(gx)), np.abs(gy - np.round(gy))) * sq < edge_px * foot_mm
    on = (x >= 0) & (x <= w) & (y >= 0) & (y <= h)
    paper = ((np.floor(gx).astype(np.int64) + np.floor(gy).astype(np.int64)) % 2 == 1) | (board.type != "chessboard")
    cat = np.where(paper, 0, 1)
    cat = np.where(edge, 2, cat)
    return np.where(on, cat, 3).astype(np.int64)


def print_weights(board: Board, camera: Camera, poses: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                  min_points: int = 30) -> list[np.ndarray]:
    """Inverse variances (1/mm^2) of light-sheet points by the board's print under them.

    A line's centre on ink is about twice as noisy as on paper (its light is a twentieth), and
    across a square's edge somewhat more: the points' scatter about one plane through all poses'
    points, per :data:`PRINT_CATEGORIES` and in units of each point's pixel footprint (robust:
    1.4826 x the median absolute residual), gives each kind its noise; a kind with fewer than
    ``min_points`` points takes the overall scatter.

    Parameters
    ----------
    poses : list of (points (M, 3) mm camera frame, R_cam_from_board (3, 3), t_cam_from_board (3,))

    Returns
    -------
    list of (M,) float64, one per pose
    """
    from endo3d.calib.laser import fit_plane

    P = np.concatenate([X for X, _, _ in poses])
    foot = [np.linalg.norm(X, axis=1) / camera.fx for X, _, _ in poses]
    cats = [print_category(board, ((X - t) @ R)[:, :2], f) for (X, R, t), f in zip(poses, foot)]
    pl = fit_plane(P)
    r = np.abs(P @ pl.normal - pl.offset) / np.concatenate(foot)
    c_all = np.concatenate(cats)
    overall = 1.4826 * float(np.median(r))
    sigma = np.array([1.4826 * float(np.median(r[c_all == k])) if (c_all == k).sum() >= min_points else overall
                      for k in range(len(PRINT_CATEGORIES))])
    sigma = np.maximum(sigma, 1e-3 * max(overall, 1e-9))
    return [1.0 / (sigma[c] * f) ** 2 for c, f in zip(cats, foot)]
