"""The 3D-aware virtual scale drawn on the white-light frame, and the flat scale it replaces.

Ticks are placed at steps of *true 3D distance along the surface* (the profile smoothed at the scale
of its noise, :func:`endo3d.measure.profile.along_coordinates`), so on a tilted or curved wall they
bunch up where the wall recedes, unlike a flat virtual scale that assumes the wall faces the camera
at one depth. The step follows the image scale (1, 2, 5 or 10 mm, so that ticks stay apart on the
image), the labels have a dark outline (legible on a white board) and sit beside the line, and each
size is printed once with the digits its uncertainty supports (:func:`format_length`).
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from endo3d.geometry.camera import Camera
from endo3d.measure.profile import LineProfile, along_coordinates, profile_runs
from endo3d.measure.ruler import Measurement, PolypProposal, format_length

SCALE_RGB = (80, 255, 120)
MEASURE_RGB = (255, 230, 60)
POLYP_RGB = (90, 200, 255)
#: The labels' outline: near black, never black (the live overlay tells drawn pixels by their
#: change on a black canvas, :func:`endo3d.video.overlay.overlay_from_drawing`).
OUTLINE_RGB = (24, 24, 24)


@dataclass(frozen=True)
class ScaleOptions:
    """How the scale is drawn (lengths in pixels of a 960 px wide frame; scaled with the frame).

    Parameters
    ----------
    steps_mm : tuple of float
        Tick spacings to choose from, increasing: the first whose ticks stay ``min_tick_px`` apart.
    min_tick_px : float
        Ticks at least this far apart on the image (on 95 % of the line: the scale shrinks where
        the wall recedes).
    label_steps_mm : tuple of float
        Label spacings to choose from (multiples of the tick step): the first whose labels stay
        ``min_label_px`` apart.
    min_label_px : float
        Labels' anchors at least this far apart on the image.
    tick_px, major_tick_px : float
        Half-lengths of a tick and of a labelled tick across the line.
    max_gap_px : float
        The scale does not continue across a longer gap in the line.
    """

    steps_mm: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0)
    min_tick_px: float = 6.0
    label_steps_mm: tuple[float, ...] = (5.0, 10.0, 20.0, 50.0, 100.0)
    min_label_px: float = 40.0
    tick_px: float = 5.0
    major_tick_px: float = 9.0
    max_gap_px: float = 25.0

    def __post_init__(self) -> None:
        for name, steps in (("steps_mm", self.steps_mm), ("label_steps_mm", self.label_steps_mm)):
            if not (len(steps) > 0 and all(isinstance(s, (int, float)) and s > 0 for s in steps)
                    and list(steps) == sorted(steps)):
                raise ValueError(f"{name}: must be positive and increasing, got {steps!r}")
        for name, val in (("min_tick_px", self.min_tick_px), ("min_label_px", self.min_label_px),
                          ("tick_px", self.tick_px), ("major_tick_px", self.major_tick_px),
                          ("max_gap_px", self.max_gap_px)):
            if not (isinstance(val, (int, float)) and 0 < float(val) <= 1e4):
                raise ValueError(f"{name}: must be within 0-1e4 (exclusive of 0), got {val!r}")


def _runs(profile: LineProfile, max_gap_px: float) -> list[np.ndarray]:
    """Index runs of the line along which the scale is counted: no image gap over ``max_gap_px``."""
    return [r for r in profile_runs(profile, max_gap_px, split_jumps=False) if r.size >= 2]


def _run_coordinates(profile: LineProfile, run: np.ndarray, pieces: list[np.ndarray]) -> np.ndarray:
    """Distance along the surface (n,) mm of each point of a run from its first: each of its
    ``pieces`` (the stretches between jumps in depth: an occlusion, a shadow) by
    :func:`along_coordinates`, a jump by its 3D chord (the hidden surface is at least that long)."""
    s = np.zeros(len(run))
    off, prev = 0.0, None
    for piece in pieces:
        if piece[0] < run[0] or piece[-1] > run[-1]:
            continue
        k0 = int(np.searchsorted(run, piece[0]))
        if prev is not None:
            off += float(np.linalg.norm(profile.points[piece[0]] - profile.points[prev]))
        c = along_coordinates(profile, piece)
        s[k0:k0 + len(piece)] = off + c
        off += float(c[-1])
        prev = piece[-1]
    return s


def _spread_px(s: np.ndarray, c_px: np.ndarray, step: float) -> float:
    """The image distance (px) that ``step`` mm along the surface spans, on the tight 5 % of the
    line: ``s`` (n,) mm and ``c_px`` (n,) px are cumulative along the same points."""
    marks = np.arange(math.ceil(s[0] / step), math.floor(s[-1] / step) + 1) * step
    if marks.size < 2:
        return math.inf
    d = np.diff(np.interp(marks, s, c_px))
    q = 0.05 * (d.size - 1)  # the 5 % quantile, as np.quantile has it, from a partial sort
    k = int(q)
    part = np.partition(d, [k, min(k + 1, d.size - 1)])
    return float(part[k] + (q - k) * (part[min(k + 1, d.size - 1)] - part[k]))


def _ticks(s: np.ndarray, uv: np.ndarray, step_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each multiple of ``step_mm`` of a run's along-surface coordinates ``s`` (n,) mm, its pixels
    ``uv`` (n, 2): (mm (K,), uv (K, 2), unit tangent in the image (K, 2))."""
    sk = np.arange(np.ceil(s[0] / step_mm), np.floor(s[-1] / step_mm) + 1) * step_mm
    n = len(s)
    j = np.clip(np.searchsorted(s, sk), 1, n - 1)
    f = (sk - s[j - 1]) / np.maximum(s[j] - s[j - 1], 1e-12)
    p = uv[j - 1] + f[:, None] * (uv[j] - uv[j - 1])
    t = uv[np.minimum(j + 2, n - 1)] - uv[np.maximum(j - 3, 0)]
    return sk, p, t / np.maximum(np.linalg.norm(t, axis=1), 1e-9)[:, None]


def _scale_run(profile: LineProfile, max_gap_px: float, origin_index: int | None):
    """(run, along-surface coordinates (n,) mm from the origin) of the run the scale is drawn on:
    the one holding ``origin_index``, else the longest (counted from its first point)."""
    runs = _runs(profile, max_gap_px)
    if not runs:
        return None, None
    run = next((r for r in runs if origin_index in r), None) if origin_index is not None else None
    run = run if run is not None else max(runs, key=len)
    s = _run_coordinates(profile, run, profile_runs(profile, max_gap_px))
    if origin_index is not None and origin_index in run:
        s = s - s[int(np.nonzero(run == origin_index)[0][0])]
    return run, s


def tick_positions(profile: LineProfile, step_mm: float | None = 1.0, max_gap_px: float = 25.0,
                   origin_index: int | None = None, options: ScaleOptions | None = None,
                   px_scale: float = 1.0) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Where the scale's ticks go: (distance along the surface in mm, uv (2,), unit normal in the image (2,)).

    Distances are counted from ``origin_index`` (default: the first valid point of the longest run),
    positive one way and negative the other, along the 3D profile smoothed at the scale of its noise.
    ``step_mm`` None: the step of ``options`` that keeps the ticks ``min_tick_px * px_scale`` apart.
    """
    run, s = _scale_run(profile, max_gap_px, origin_index)
    if run is None:
        return []
    uv = profile.uv[run]
    if step_mm is None:
        step_mm = choose_steps(s, uv, options or ScaleOptions(), px_scale)[0]
    sk, p, t = _ticks(s, uv, step_mm)
    return [(float(a), b, np.array([-c[1], c[0]])) for a, b, c in zip(sk, p, t)]


def choose_steps(s: np.ndarray, uv: np.ndarray, options: ScaleOptions, px_scale: float = 1.0) -> tuple[float, float]:
    """(tick step, label step) in mm for a run with along-surface coordinates ``s`` (n,) mm and
    pixels ``uv`` (n, 2): the first steps of ``options`` that keep ticks and labels apart on the
    image (their largest when none does).

    Examples
    --------
    >>> s = np.linspace(0.0, 40.0, 401)             # 40 mm along the line ...
    >>> uv = np.c_[np.full(401, 100.0), np.linspace(0.0, 200.0, 401)]   # ... over 200 px: 5 px/mm
    >>> choose_steps(s, uv, ScaleOptions())
    (2.0, 10.0)
    """
    c_px = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))]
    step = next((st for st in options.steps_mm if _spread_px(s, c_px, st) >= options.min_tick_px * px_scale),
                options.steps_mm[-1])
    labels = [L for L in options.label_steps_mm if L >= 2 * step and abs(L / step - round(L / step)) < 1e-9]
    label = next((L for L in labels if _spread_px(s, c_px, L) >= options.min_label_px * px_scale),
                 labels[-1] if labels else 5 * step)
    return float(step), float(label)


# ------------------------------------------------------------------------------------ text
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@lru_cache(maxsize=512)
def _text_size(text: str, fs: float, th: int) -> tuple[int, int]:
    """(width, height above the baseline) of a text as :func:`_put_text` draws it (± as one glyph)."""
    w = 0
    for k, part in enumerate(text.split("±")):
        if k:
            w += cv2.getTextSize("+", _FONT, fs, th)[0][0]
        if part:
            w += cv2.getTextSize(part, _FONT, fs, th)[0][0]
    return w, cv2.getTextSize("0", _FONT, fs, th)[0][1]


def _put_text(ops: list, text: str, org: tuple[int, int], fs: float, colour, th: int) -> None:
    """Drawing calls for a text with a dark outline (legible on white and on dark tissue); the
    Hershey fonts have no ±, drawn as a + over a bar."""
    aa = cv2.LINE_AA
    x, y = org
    pieces = []
    for k, part in enumerate(text.split("±")):
        if k:
            gw = cv2.getTextSize("+", _FONT, fs, th)[0][0]
            pieces.append(("+", x, y - max(1, int(round(2 * fs)))))
            pieces.append(("bar", x, y, gw))
            x += gw
        if part:
            pieces.append((part, x, y))
            x += cv2.getTextSize(part, _FONT, fs, th)[0][0]
    for colour_, thick in ((OUTLINE_RGB, th + 2), (colour, th)):
        for pc in pieces:
            if pc[0] == "bar":
                _, bx, by, gw = pc
                pad = max(1, gw // 6)
                ops.append((cv2.line, ((bx + pad, by), (bx + gw - pad, by), colour_, thick, aa), {}))
            else:
                ops.append((cv2.putText, (pc[0], (pc[1], pc[2]), _FONT, fs, colour_, thick, aa), {}))


def _beside(p: np.ndarray, n: np.ndarray, gap: float, size: tuple[int, int], shape: tuple[int, int]) -> tuple[int, int]:
    """Origin (bottom left) of a text box of ``size`` (w, h) set ``gap`` px from point ``p`` along
    the unit normal ``n``, clear of the line (the box's extent along n is added), and inside the
    frame where it fits (else on the other side)."""
    w, h = size
    H, W = shape
    for side in (1.0, -1.0):
        m = side * n
        reach = gap + 0.5 * (abs(m[0]) * w + abs(m[1]) * h)
        cx, cy = p + m * reach
        x0, y0 = cx - 0.5 * w, cy + 0.5 * h
        if 0 <= x0 and x0 + w < W and 0 <= y0 - h and y0 < H:
            break
    return int(round(x0)), int(round(y0))


def _side_normals(t: np.ndarray, major_vertical: bool) -> np.ndarray:
    """Unit normals (K, 2) of directions t (K, 2) on the labels' side: right of a line that runs
    down the image, below one that runs across it."""
    n = np.c_[-t[:, 1], t[:, 0]] / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    flip = (n[:, 0] < 0) if major_vertical else (n[:, 1] < 0)
    n[flip] = -n[flip]
    return n


def _side_normal(t: np.ndarray, major_vertical: bool) -> np.ndarray:
    """:func:`_side_normals` of one direction t (2,)."""
    return _side_normals(np.asarray(t, dtype=np.float64)[None], major_vertical)[0]


def scale_primitives(shape: tuple[int, int], profile: LineProfile, measurement: Measurement | None = None,
                     polyp: PolypProposal | None = None, step_mm: float | None = None,
                     label_every: int | None = None, options: ScaleOptions = ScaleOptions()) -> list[tuple]:
    """What :func:`draw_scale` draws on a frame of ``shape`` (rows, cols): the 3D-aware scale, the
    measurement and the proposed polyp base, as OpenCV drawing calls (:func:`draw_primitives`).

    The tick step (``step_mm``) and the labels (every ``label_every`` ticks) follow the image
    scale unless given. The tick labels sit on one side of the line, the measurement's and the
    polyp's on the other; a measurement between the polyp's own base points is the polyp's size,
    printed once (as the polyp's). The geometry (runs, ticks, texts) is computed here once; the
    live overlay draws the same primitives on two canvases
    (:func:`endo3d.video.overlay.ruler_overlay`).
    """
    scale = max(1.0, shape[1] / 960.0)
    th = max(1, int(round(scale)))
    aa = cv2.LINE_AA
    ops: list[tuple] = []
    for r in profile_runs(profile, options.max_gap_px, split_jumps=False):
        if r.size >= 2:
            pts = np.round(profile.uv[r] * 16).astype(np.int32).reshape(-1, 1, 2)
            ops.append((cv2.polylines, ([pts], False, SCALE_RGB, th, aa), {"shift": 4}))
    is_polyp = (measurement is not None and polyp is not None and polyp.found
                and measurement.from_px == polyp.base_from_px and measurement.to_px == polyp.base_to_px)
    if is_polyp:
        measurement = None  # the polyp's size: printed once, as the polyp's
    valid_uv = profile.uv[profile.valid]
    major_vertical = bool(valid_uv.shape[0] < 2 or np.ptp(valid_uv[:, 1]) >= np.ptp(valid_uv[:, 0]))
    origin = None
    if measurement is not None and measurement.from_px is not None:
        d = np.linalg.norm(profile.uv - np.array(measurement.from_px), axis=1)
        origin = int(np.nanargmin(np.where(profile.valid, d, np.inf)))
    run, s = _scale_run(profile, options.max_gap_px, origin)
    if run is not None:
        uv = profile.uv[run]
        step, label_mm = choose_steps(s, uv, options, scale)
        if step_mm is not None:
            step, label_mm = float(step_mm), float(step_mm) * (label_every or 5)
        elif label_every is not None:
            label_mm = step * label_every
        fs = 0.4 * scale
        sk, P, T = _ticks(s, uv, step)
        N = _side_normals(T, major_vertical)
        major = np.abs(sk / label_mm - np.round(sk / label_mm)) < 1e-6
        L = np.where(major, options.major_tick_px, options.tick_px) * scale
        A = np.round((P - N * L[:, None]) * 16).astype(int)
        Bq = np.round((P + N * L[:, None]) * 16).astype(int)
        first_label = True
        for k in range(sk.size):
            ops.append((cv2.line, ((int(A[k, 0]), int(A[k, 1])), (int(Bq[k, 0]), int(Bq[k, 1])), SCALE_RGB, th, aa),
                        {"shift": 4}))
            if major[k] and abs(sk[k]) > 1e-9:
                txt = f"{abs(sk[k]):g}" + (" mm" if first_label else "")
                first_label = False
                _put_text(ops, txt, _beside(P[k], N[k], L[k] + 3 * scale, _text_size(txt, fs, th), shape), fs,
                          SCALE_RGB, th)
    fs = 0.5 * scale
    if measurement is not None and measurement.from_px is not None and measurement.to_px is not None:
        a, b = np.array(measurement.from_px), np.array(measurement.to_px)
        for q in (a, b):
            ops.append((cv2.circle, ((int(round(q[0])), int(round(q[1]))), int(5 * scale), MEASURE_RGB, th, aa), {}))
        if measurement.refused is None:
            texts = [format_length(measurement.distance_mm, measurement.uncertainty_mm)]
            al, sa = measurement.along_surface_mm, measurement.along_uncertainty_mm
            # the length along the surface is news only where it is clearly longer than the chord
            if al is not None and al - measurement.distance_mm > 2.0 * math.hypot(sa, measurement.uncertainty_mm):
                texts.append("surface " + format_length(al, sa))
        else:
            texts = textwrap.wrap(f"refused: {measurement.refused}", 48)[:3]
        _label_block(ops, texts, (a + b) / 2, b - a, major_vertical, shape, fs, MEASURE_RGB, th, scale)
    if polyp is not None and polyp.found:
        for q in (polyp.base_from_px, polyp.base_to_px):
            c = (int(round(q[0])), int(round(q[1])))
            ops.append((cv2.drawMarker, (c, POLYP_RGB, cv2.MARKER_TILTED_CROSS, int(12 * scale), th, aa), {}))
        t = np.array(polyp.base_to_px) - np.array(polyp.base_from_px)
        _label_block(ops, ["polyp " + format_length(polyp.size_mm, polyp.uncertainty_mm)], np.array(polyp.apex_px), t,
                     major_vertical, shape, fs, POLYP_RGB, th, scale)
    return ops


def _label_block(ops: list, texts: list[str], p: np.ndarray, t: np.ndarray, major_vertical: bool,
                 shape: tuple[int, int], fs: float, colour, th: int, scale: float) -> None:
    """Lines of text beside point ``p`` of the line (direction ``t``), on the side away from the
    tick labels."""
    sizes = [_text_size(x, fs, th) for x in texts]
    lh = max(h for _, h in sizes)
    gapl = int(round(0.6 * lh))
    block = (max(w for w, _ in sizes), len(texts) * lh + (len(texts) - 1) * gapl)
    n = -_side_normal(t if np.any(t) else np.array([0.0, 1.0]), major_vertical)
    x0, y0 = _beside(p, n, 12 * scale, block, shape)
    top = y0 - block[1]
    for k, x in enumerate(texts):
        _put_text(ops, x, (x0, top + (k + 1) * lh + k * gapl), fs, colour, th)


def draw_primitives(img: np.ndarray, ops: list[tuple]) -> np.ndarray:
    """Draw :func:`scale_primitives` on ``img`` (a C-contiguous (H, W, 3) uint8 array), in place;
    returns it."""
    for fn, args, kw in ops:
        fn(img, *args, **kw)
    return img


def draw_scale(white_rgb: np.ndarray, profile: LineProfile, measurement: Measurement | None = None,
               polyp: PolypProposal | None = None, step_mm: float | None = None,
               label_every: int | None = None) -> np.ndarray:
    """The white-light frame with the 3D-aware scale, the measurement and the proposed polyp base.

    Returns a new (H, W, 3) uint8 RGB image and leaves the input as it is (the live overlay draws
    :func:`scale_primitives` on its own canvases).
    """
    img = np.ascontiguousarray(white_rgb.copy())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = (img >> 8).astype(np.uint8)
    return draw_primitives(img, scale_primitives(img.shape[:2], profile, measurement, polyp, step_mm, label_every))


def flat_scale_distance_mm(camera: Camera, a_uv, b_uv, reference_depth_mm: float) -> float:
    """The flat virtual scale's distance: both points taken on a wall facing the camera at one depth.

    This is what a laser virtual-scale endoscope shows (the scale is sized by the depth of a
    reference spot); on tilted or curved walls it is wrong, which the bench quantifies.
    """
    xy = camera.undistort_points(np.array([a_uv, b_uv], dtype=np.float64))
    return float(reference_depth_mm * np.linalg.norm(xy[1] - xy[0]))
