"""Overlays as sparse pixels: drawn once per pattern frame by the processing worker, composited on
every white-light frame in a fraction of a millisecond.

An overlay is drawn twice, on a black and on a white canvas (of the frame's size, or of a small
region of it for a label). OpenCV's anti-aliased drawing blends
each primitive linearly (``dst = dst (1 - a) + colour a``), so for any stack of primitives a pixel of
the result is ``frame * keep / 255 + premultiplied colour``: the black canvas gives the premultiplied
colour, the difference of the two gives ``keep``. Only the touched pixels are kept, so compositing
touches a few tens of thousands of pixels, not the whole frame, and gives what drawing directly on
the frame would have given (to the rounding of 8-bit values). Overlays stack
(:meth:`SparseOverlay.under`); opaque pixels (the depth contours) need no drawing at all.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from endo3d.measure.profile import LineProfile
from endo3d.video import _kernels as _k
from endo3d.measure.ruler import Measurement, PolypProposal

LABEL_RGB = (255, 255, 255)


@dataclass(frozen=True)
class SparseOverlay:
    """A pre-rendered overlay: the pixels it touches and how it blends with the frame there.

    Attributes
    ----------
    shape : (H, W)
        Size of the frames it applies to.
    index : (K,) intp
        Flat pixel indices (``row * W + col``) of the touched pixels.
    keep : (K, 1) float32
        Share of the frame that stays at each pixel, ``1 - coverage``, in [0, 1].
    colour : (K, 3) float32
        Premultiplied colour (coverage times the colour), 0-255.
    """

    shape: tuple[int, int]
    index: np.ndarray
    keep: np.ndarray
    colour: np.ndarray

    @classmethod
    def empty(cls, shape: tuple[int, int]) -> SparseOverlay:
        """An overlay that draws nothing."""
        return cls(tuple(shape), np.zeros(0, np.intp), np.zeros((0, 1), np.float32), np.zeros((0, 3), np.float32))

    @property
    def n_pixels(self) -> int:
        return int(self.index.size)

    def composite(self, image: np.ndarray) -> np.ndarray:
        """Draw the overlay on ``image`` (H, W, 3) uint8, in place; returns it."""
        if image.shape[:2] != tuple(self.shape) or image.ndim != 3 or image.dtype != np.uint8:
            raise ValueError(f"image: expected ({self.shape[0]}, {self.shape[1]}, 3) uint8, "
                             f"got {image.shape} {image.dtype}")
        if self.index.size == 0:
            return image
        if not image.flags.c_contiguous:
            raise ValueError("image: must be C-contiguous (frames from the sources are)")
        _k.composite(image.reshape(-1, 3), self.index, self.keep, self.colour)
        return image

    def under(self, top: SparseOverlay) -> SparseOverlay:
        """This overlay with ``top`` drawn over it (one overlay that composites like both in turn).

        Examples
        --------
        >>> a = SparseOverlay((1, 4), np.array([0, 1]), np.full((2, 1), 0.5, np.float32), np.full((2, 3), 50, np.float32))
        >>> b = SparseOverlay((1, 4), np.array([1, 2]), np.zeros((2, 1), np.float32), np.full((2, 3), 200, np.float32))
        >>> img = np.full((1, 4, 3), 100, np.uint8)
        >>> a.under(b).composite(img.copy())[0, :, 0].tolist()
        [100, 200, 200, 100]
        """
        if tuple(top.shape) != tuple(self.shape):
            raise ValueError(f"top: overlays of {top.shape} and {self.shape} frames")
        index, keep, colour = _k.merge_overlays(self.index, np.ascontiguousarray(self.keep, np.float32),
                                                np.ascontiguousarray(self.colour, np.float32), top.index,
                                                np.ascontiguousarray(top.keep, np.float32),
                                                np.ascontiguousarray(top.colour, np.float32))
        return SparseOverlay(self.shape, index, keep, colour)


_canvases = threading.local()  # per thread: {(H, W): (black, white)}, restored after each use


def _blank_canvases(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    cache = getattr(_canvases, "by_shape", None)
    if cache is None:
        cache = _canvases.by_shape = {}
    if (h, w) not in cache:
        if len(cache) >= 4:  # a frame and a few label regions: memory stays flat
            cache.pop(next(iter(cache)))
        cache[h, w] = (np.zeros((h, w, 3), np.uint8), np.full((h, w, 3), 255, np.uint8))
    return cache[h, w]


def overlay_from_drawing(draw: Callable[[np.ndarray], np.ndarray], shape: tuple[int, int],
                         frame_shape: tuple[int, int] | None = None, origin: tuple[int, int] = (0, 0)) -> SparseOverlay:
    """The sparse overlay of a drawing function.

    Parameters
    ----------
    draw : callable((h, w, 3) uint8) -> (h, w, 3) uint8
        Draws on (or on a copy of) the canvas it is given and returns the result; it must not depend
        on the canvas's content (only OpenCV-style blending on top of it), and never draws black.
    shape : (h, w)
        The canvas: the whole frame, or a region of it (a label: drawing a small canvas is fast).
    frame_shape : (H, W), optional
        The frames the overlay applies to, when ``shape`` is a region of them.
    origin : (x0, y0)
        Where the region's top left pixel is in the frame.
    """
    h, w = shape
    H, W = frame_shape if frame_shape is not None else shape
    x0, y0 = origin
    if not (0 <= x0 and 0 <= y0 and x0 + w <= W and y0 + h <= H):
        raise ValueError(f"origin: a {w}x{h} region at {origin} does not fit in a {W}x{H} frame")
    black0, white0 = _blank_canvases(h, w)
    black = draw(black0)
    white = draw(white0)
    # touched pixels are where the black canvas changed (the colours are never black; a pixel whose
    # coverage rounds to 0 there would change the frame by less than one level). An overlay covers a
    # few per cent of the frame: OpenCV's sparse search on the channels laid out as columns is the
    # fast way to find them (in raster order), a whole-frame NumPy pass costs tens of ms at HD
    nz = cv2.findNonZero(black.reshape(h, w * 3))
    if nz is None:
        return SparseOverlay.empty((H, W))
    nz = nz.reshape(-1, 2)
    touched, b, keep, c_lo, c_hi = _k.touched_pixels(nz, black, white)
    # a drawing done in place on the cached canvases is undone, over the box of the pixels it
    # touched (and a margin for anti-aliased fringes that round to 0 on black)
    r0, r1 = max(0, int(nz[0, 1]) - 2), min(h, int(nz[-1, 1]) + 3)
    q0, q1 = max(0, c_lo - 2), min(w, c_hi + 3)
    black0[r0:r1, q0:q1] = 0
    white0[r0:r1, q0:q1] = 255
    index = (touched // w + y0) * W + touched % w + x0
    return SparseOverlay((H, W), index, np.clip(keep / 255.0, 0.0, 1.0).astype(np.float32), b)


def ruler_overlay(shape: tuple[int, int], profile: LineProfile, measurement: Measurement | None = None,
                  polyp: PolypProposal | None = None) -> SparseOverlay:
    """The ruler's 3D-aware scale, measurement and polyp base (:func:`endo3d.measure.overlay.draw_scale`)."""
    from endo3d.measure.overlay import draw_primitives, scale_primitives

    # the geometry once, drawn on both canvases
    ops = scale_primitives(shape, profile, measurement, polyp)
    return overlay_from_drawing(lambda canvas: draw_primitives(canvas, ops), shape)


def contour_mask(depth_mm: np.ndarray, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Iso-depth contours of a depth map: pixels where the depth crosses a multiple of ``step_mm``.

    Parameters
    ----------
    depth_mm : (H, W) float, mm, NaN where unknown
    step_mm : float
        Spacing of the contours in depth.

    Returns
    -------
    mask : (H, W) bool
        The right (or lower) pixel of each crossing between known horizontal (or vertical) neighbours.
    level_mm : (H, W) float32
        At the mask, the contour's depth (the multiple of ``step_mm`` crossed; where two meet, the
        far one); NaN elsewhere.

    Examples
    --------
    >>> mask, lev = contour_mask(np.array([[9.0, 9.5, 10.2, 10.8, 11.5]]), 1.0)
    >>> mask.astype(int).tolist(), lev[mask].tolist()
    ([[0, 0, 1, 0, 1]], [10.0, 11.0])
    """
    d = _depth_map(depth_mm, step_mm)
    index, level = _k.contour_pixels(d, np.float32(step_mm), 1, d.shape[0], d.shape[1])
    lev = np.full(d.shape, np.nan, np.float32)
    lev.ravel()[index] = level
    return ~np.isnan(lev), lev


def _depth_map(depth_mm: np.ndarray, step_mm: float) -> np.ndarray:
    if not step_mm > 0:
        raise ValueError(f"step_mm: must be > 0, got {step_mm}")
    d = np.asarray(depth_mm, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth_mm: must be (H, W), got shape {d.shape}")
    return np.ascontiguousarray(d)


def contour_stride(shape: tuple[int, int]) -> int:
    """Width (px) of the live overlays' lines on frames of ``shape`` (rows, cols), as thick as the
    ruler's: the stride of the depth map :func:`depth_overlay` traces its contours on.

    >>> contour_stride((1080, 1920)), contour_stride((720, 1280))
    (2, 1)
    """
    return max(1, int(round(max(1.0, shape[1] / 960.0))))


@functools.lru_cache(maxsize=4)
def _colour_bar(h: int, w: int, near_mm: float, far_mm: float) -> SparseOverlay | None:
    """The colour bar with its near and far depths (the same on every frame of a stream: drawn once)."""
    from endo3d.reconstruct.dense import depth_picture

    scale = max(1.0, w / 960.0)
    th = contour_stride((h, w))
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale
    bar_w, bar_h = int(16 * scale), int(min(h * 0.4, 160 * scale))
    x0, y0 = int(12 * scale), h - bar_h - int(24 * scale)
    if y0 <= int(12 * scale):
        return None
    bar = depth_picture(np.linspace(near_mm, far_mm, bar_h)[:, None].repeat(bar_w, axis=1), (near_mm, far_mm))
    # the region: the bar and its two depths to its right, with room above and below for the text
    pad = int(10 * scale)
    rw, rh = min(w - x0, bar_w + int(60 * scale)), min(h - (y0 - pad), bar_h + 2 * pad)

    def draw_bar(canvas: np.ndarray) -> np.ndarray:
        canvas[pad:pad + bar_h, :bar_w] = bar
        for y, z in ((pad, near_mm), (pad + bar_h, far_mm)):
            cv2.putText(canvas, f"{z:.0f} mm", (bar_w + int(4 * scale), y + int(4 * scale)), font, fs,
                        LABEL_RGB, th, cv2.LINE_AA)
        return canvas

    return overlay_from_drawing(draw_bar, (rh, rw), (h, w), (x0, y0 - pad))


def depth_overlay(depth_mm: np.ndarray, range_mm: tuple[float, float], step_mm: float = 2.0,
                  label: str | None = None, image_shape: tuple[int, int] | None = None) -> SparseOverlay:
    """Iso-depth contours coloured by depth (the colours of ``endo3d reconstruct``'s depth pictures),
    a colour bar with its near and far depths, and a label; the white-light image stays visible between.

    The contours are opaque pixels (no drawing needed); the bar and the texts are drawn on canvases of
    their own regions, so a frame-sized canvas is never drawn.

    Parameters
    ----------
    depth_mm : (H, W) float, mm
        Dense depth map, NaN where unknown: of the frame, or (with ``image_shape``) of every
        ``contour_stride(image_shape)``-th row and column of it (``dense_depth(..., stride_px=...)``).
    range_mm : (near, far)
        Depths at the two ends of the colour map.
    step_mm : float
        Contour spacing.
    label : str, optional
        Text drawn at the top left.
    image_shape : (rows, cols), optional
        The frame's size, when ``depth_mm`` is the strided map.
    """
    from endo3d.reconstruct.dense import depth_picture

    h, w = depth_mm.shape if image_shape is None else (int(image_shape[0]), int(image_shape[1]))
    th = contour_stride((h, w))  # as thick as the ruler's lines at this size
    if image_shape is None:
        sub_map = depth_mm[::th, ::th]
    elif depth_mm.shape == (-(-h // th), -(-w // th)):
        sub_map = depth_mm
    else:
        raise ValueError(f"depth_mm: expected the map of every {th}-th pixel of a {w}x{h} frame, "
                         f"shape {(-(-h // th), -(-w // th))}, got {depth_mm.shape}")
    # contours th pixels wide are traced on the depth map taken every th pixels, each crossing then
    # filling its th x th block: the same lines at a th^2 smaller cost (the dense depth is an
    # interpolation between stripes tens of pixels apart: it has no finer detail to lose)
    index, level = _k.contour_pixels(_depth_map(sub_map, step_mm), np.float32(step_mm), th, h, w)
    # the contours hold a few distinct depths (multiples of step_mm): each coloured once
    if index.size:
        k = np.rint(level / np.float32(step_mm)).astype(np.int64)
        k0 = int(k.min())
        table = depth_picture((np.arange(k0, int(k.max()) + 1, dtype=np.float64) * np.float32(step_mm))[None, :].astype(
            np.float32).astype(np.float64), range_mm)[0]
        colours = table[k - k0]
    else:
        colours = np.zeros((0, 3))
    ov = SparseOverlay((h, w), index.astype(np.intp), np.zeros((index.size, 1), np.float32),
                       colours.astype(np.float32))
    bar = _colour_bar(h, w, float(range_mm[0]), float(range_mm[1]))
    if bar is not None:
        ov = ov.under(bar)
    if label:
        scale = max(1.0, w / 960.0)
        font = cv2.FONT_HERSHEY_SIMPLEX
        (tw, tht), base = cv2.getTextSize(label, font, 0.5 * scale, th)
        lx, ly = int(12 * scale), int(22 * scale)
        rx, ry = max(0, lx - 2), max(0, ly - tht - 2)
        rw, rh = min(w - rx, tw + 6), min(h - ry, tht + base + 6)

        def draw_label(canvas: np.ndarray) -> np.ndarray:
            cv2.putText(canvas, label, (lx - rx, ly - ry), font, 0.5 * scale, LABEL_RGB, th, cv2.LINE_AA)
            return canvas

        ov = ov.under(overlay_from_drawing(draw_label, (rh, rw), (h, w), (rx, ry)))
    return ov
