"""Overlays as sparse pixels: drawn once per pattern frame by the processing worker, composited on
every white-light frame in a fraction of a millisecond.

An overlay is drawn twice, on a black and on a white canvas. OpenCV's anti-aliased drawing blends
each primitive linearly (``dst = dst (1 - a) + colour a``), so for any stack of primitives a pixel of
the result is ``frame * keep / 255 + premultiplied colour``: the black canvas gives the premultiplied
colour, the difference of the two gives ``keep``. Only the touched pixels are kept, so compositing
touches a few tens of thousands of pixels, not the whole frame, and gives what drawing directly on
the frame would have given (to the rounding of 8-bit values).
"""

from __future__ import annotations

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
        Premultiplied colour (coverage times the colour), 0-255, plus 0.5 so that truncation rounds.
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
        flat = image.reshape(-1, 3)  # a view: frames are C-contiguous
        flat[self.index] = (flat[self.index] * self.keep + self.colour).astype(np.uint8)
        return image


_canvases = threading.local()  # per thread: {(H, W): (black, white)}, restored after each use


def _blank_canvases(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    cache = getattr(_canvases, "by_shape", None)
    if cache is None:
        cache = _canvases.by_shape = {}
    if (h, w) not in cache:
        cache.clear()  # one frame size at a time: memory stays flat
        cache[h, w] = (np.zeros((h, w, 3), np.uint8), np.full((h, w, 3), 255, np.uint8))
    return cache[h, w]


def overlay_from_drawing(draw: Callable[[np.ndarray], np.ndarray], shape: tuple[int, int]) -> SparseOverlay:
    """The sparse overlay of a drawing function.

    Parameters
    ----------
    draw : callable((H, W, 3) uint8) -> (H, W, 3) uint8
        Draws on (or on a copy of) the frame it is given and returns the result; it must not depend
        on the frame's content (only OpenCV-style blending on top of it), and never draws black.
    shape : (H, W)
    """
    h, w = shape
    black0, white0 = _blank_canvases(h, w)
    black = draw(black0)
    white = draw(white0)
    # touched pixels are where the black canvas changed (the colours are never black; a pixel whose
    # coverage rounds to 0 there would change the frame by less than one level). An overlay covers a
    # few per cent of the frame: OpenCV's sparse search on the channels laid out as columns is the
    # fast way to find them (in raster order), a whole-frame NumPy pass costs tens of ms at HD
    nz = cv2.findNonZero(black.reshape(h, w * 3))
    if nz is None:
        return SparseOverlay.empty((h, w))
    nz = nz.reshape(-1, 2)
    flat = nz[:, 1].astype(np.intp) * w + nz[:, 0] // 3
    touched = flat[np.r_[True, flat[1:] != flat[:-1]]]
    black, white = black.reshape(-1, 3), white.reshape(-1, 3)
    b = black[touched].astype(np.float32)
    keep = (white[touched].astype(np.float32) - b).mean(axis=1, keepdims=True)
    # a drawing done in place on the cached canvases is undone, over the rows it touched (and a
    # margin for anti-aliased fringes that round to 0 on black)
    r0, r1 = max(0, int(nz[0, 1]) - 2), min(h, int(nz[-1, 1]) + 3)
    black0[r0:r1] = 0
    white0[r0:r1] = 255
    return SparseOverlay((h, w), touched, np.clip(keep / 255.0, 0.0, 1.0).astype(np.float32), b + np.float32(0.5))


def ruler_overlay(shape: tuple[int, int], profile: LineProfile, measurement: Measurement | None = None,
                  polyp: PolypProposal | None = None) -> SparseOverlay:
    """The ruler's 3D-aware scale, measurement and polyp base (:func:`endo3d.measure.overlay.draw_scale`)."""
    from endo3d.measure.overlay import draw_scale

    return overlay_from_drawing(lambda canvas: draw_scale(canvas, profile, measurement, polyp, inplace=True), shape)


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
        At the mask, the contour's depth (the multiple of ``step_mm`` crossed); NaN elsewhere.

    Examples
    --------
    >>> mask, lev = contour_mask(np.array([[9.0, 9.5, 10.2, 10.8, 11.5]]), 1.0)
    >>> mask.astype(int).tolist(), lev[mask].tolist()
    ([[0, 0, 1, 0, 1]], [10.0, 11.0])
    """
    if not step_mm > 0:
        raise ValueError(f"step_mm: must be > 0, got {step_mm}")
    d = np.asarray(depth_mm, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth_mm: must be (H, W), got shape {d.shape}")
    lev = np.empty(d.shape, np.float32)
    _k.contour_levels(np.ascontiguousarray(d), np.float32(step_mm), lev)
    return ~np.isnan(lev), lev


def depth_overlay(depth_mm: np.ndarray, range_mm: tuple[float, float], step_mm: float = 2.0,
                  label: str | None = None) -> SparseOverlay:
    """Iso-depth contours coloured by depth (the colours of ``endo3d reconstruct``'s depth pictures),
    a colour bar with its near and far depths, and a label; the white-light image stays visible between.

    Parameters
    ----------
    depth_mm : (H, W) float, mm
        Dense depth map, NaN where unknown.
    range_mm : (near, far)
        Depths at the two ends of the colour map.
    step_mm : float
        Contour spacing.
    label : str, optional
        Text drawn at the top left.
    """
    from endo3d.reconstruct.dense import depth_picture

    h, w = depth_mm.shape
    mask, lev = contour_mask(depth_mm, step_mm)
    scale = max(1.0, w / 960.0)
    th = max(1, int(round(scale)))
    if th > 1:  # as thick as the ruler's lines at this size; the far side's level wins where they meet
        k = np.ones((th, th), np.uint8)
        mask = cv2.dilate(mask.astype(np.uint8), k).astype(bool)
        lev = cv2.dilate(np.nan_to_num(lev, nan=-1.0), k)
    rows, cols = np.nonzero(mask)
    colours = depth_picture(lev[rows, cols][None, :], range_mm)[0] if rows.size else np.zeros((0, 3), np.uint8)
    bar_w, bar_h = int(16 * scale), int(min(h * 0.4, 160 * scale))
    x0, y0 = int(12 * scale), h - bar_h - int(24 * scale)
    bar = depth_picture(np.linspace(range_mm[0], range_mm[1], bar_h)[:, None].repeat(bar_w, axis=1), range_mm)
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.4 * scale

    def draw(canvas: np.ndarray) -> np.ndarray:
        canvas[rows, cols] = colours
        if y0 > 0:
            canvas[y0:y0 + bar_h, x0:x0 + bar_w] = bar
            for y, z in ((y0, range_mm[0]), (y0 + bar_h, range_mm[1])):
                cv2.putText(canvas, f"{z:.0f} mm", (x0 + bar_w + int(4 * scale), y + int(4 * scale)), font, fs,
                            LABEL_RGB, th, cv2.LINE_AA)
        if label:
            cv2.putText(canvas, label, (int(12 * scale), int(22 * scale)), font, 0.5 * scale, LABEL_RGB, th,
                        cv2.LINE_AA)
        return canvas

    return overlay_from_drawing(draw, (h, w))
