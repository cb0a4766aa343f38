"""The live pipeline's kernels in plain NumPy: depth contours, sparse overlays and the laser line's
contrast, readably.

This is the reference the Numba kernels of :mod:`endo3d.video._kernels` are tested against
(``tests/video/test_video_reference.py`` and ``test_overlay.py``). Each function is one kernel,
vectorised over the pixels, with the kernel's arguments (less the frame it writes in place, whose
new value it returns). It does not import the kernels.

The steps of an overlaid frame (:mod:`endo3d.video.overlay`):

1. a drawing's touched pixels, premultiplied colours and kept share, from the drawing done on a
   black and on a white canvas (:func:`touched_pixels`, mirrors ``touched_pixels``);
2. the iso-depth contours of a (strided) depth map as the frame pixels they cover
   (:func:`contour_pixels`, mirrors ``contour_pixels``);
3. two sparse overlays merged into one (:func:`merge_overlays`, mirrors ``merge_overlays``) and an
   overlay composited on the frame (:func:`composite`, mirrors ``composite``).

And of the alternation detector (:mod:`endo3d.video.alternation`): the laser signal's contrast along
sampled lines (:func:`line_contrast`, mirrors ``line_contrast``).

Units: depths in mm, pixels (u, v) = (column, row); images are (rows, cols, 3) uint8; flat pixel
indices are ``row * cols + column``.
"""

from __future__ import annotations

import numpy as np


def contour_pixels(depth_mm, step_mm, stride: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """The iso-depth contours of a depth map as the pixels of an (h, w) frame they cover.

    A map pixel is on a contour where its depth and its left or its upper neighbour's (both
    known) lie in different multiples of ``step_mm`` (levels ``floor(depth / step)``, in float32
    as the map is); its level is the far one of the levels met (the larger). It covers its
    ``stride`` x ``stride`` block of the frame.

    Parameters
    ----------
    depth_mm : (H, W) float32
        Depth, mm, of every ``stride``-th row and column of the frame; not finite: unknown.
    step_mm : float32
        Contour spacing, mm.
    stride : int
        Frame pixels per map pixel, along each axis.
    h, w : int
        The frame's shape (rows, cols); blocks past it are cut, frame pixels past the map are
        on no contour.

    Returns
    -------
    index : (K,) int64
        Flat frame indices of the contour pixels, in raster order.
    level : (K,) float32
        Their contour depths, mm.

    Examples
    --------
    >>> d = np.array([[1.0, 1.0, 2.5, 2.5]], np.float32)
    >>> index, level = contour_pixels(d, np.float32(1.0), 2, 2, 7)
    >>> index.tolist(), level.tolist()
    ([4, 5, 11, 12], [2.0, 2.0, 2.0, 2.0])
    """
    depth = np.asarray(depth_mm)
    step = depth.dtype.type(step_mm)  # the map's precision (float32)
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.floor(depth / step)
    q = np.where(np.isfinite(q), q, np.nan).astype(depth.dtype)
    best = np.full(q.shape, np.nan, q.dtype)
    # the level crossed towards the left neighbour, then towards the upper one (the larger wins);
    # a NaN comparison is false, so unknown pixels cross nothing
    with np.errstate(invalid="ignore"):
        left = q[:, 1:] != q[:, :-1]
        left &= ~np.isnan(q[:, 1:]) & ~np.isnan(q[:, :-1])
        best[:, 1:] = np.where(left, np.maximum(q[:, 1:], q[:, :-1]), np.nan)
        up = (q[1:] != q[:-1]) & ~np.isnan(q[1:]) & ~np.isnan(q[:-1])
        best[1:] = np.where(up, np.fmax(best[1:], np.maximum(q[1:], q[:-1])), best[1:])
    level_map = best * step
    # each map pixel's block of the frame (cut at the frame's edge; none past the map)
    frame = np.full((h, w), np.nan, q.dtype)
    blocks = np.repeat(np.repeat(level_map, stride, axis=0), stride, axis=1)[:h, :w]
    frame[:blocks.shape[0], :blocks.shape[1]] = blocks
    index = np.flatnonzero(~np.isnan(frame)).astype(np.int64)
    return index, frame.ravel()[index]


def composite(flat, index, keep, colour) -> np.ndarray:
    """A frame with a sparse overlay composited: ``uint8(min(255, x keep + colour + 0.5))`` at its pixels.

    Parameters
    ----------
    flat : (H*W, 3) uint8
        The frame's pixels (not changed: the result is a copy).
    index : (K,) int
        The overlay's pixels, distinct (the kernel, blending in place, would blend a repeated
        pixel twice).
    keep : (K, 1) float32
        The share of the frame kept, in [0, 1].
    colour : (K, 3) float32
        The premultiplied colour added, >= 0.

    Returns
    -------
    out : (H*W, 3) uint8

    Examples
    --------
    >>> composite(np.full((2, 3), 100, np.uint8), np.array([1]), np.array([[0.5]], np.float32),
    ...           np.array([[10.0, 200.0, 0.0]], np.float32)).tolist()
    [[100, 100, 100], [60, 250, 50]]
    """
    out = np.array(flat, np.uint8)
    index = np.asarray(index)
    # x keep + colour in float32 (the kernel's uint8 x float32), the rounding offset in float64
    v = out[index].astype(np.float32) * np.asarray(keep, np.float32) + np.asarray(colour, np.float32)
    out[index] = np.minimum(255.0, v.astype(np.float64) + 0.5).astype(np.uint8)  # truncation: rounds
    return out


def line_contrast(lines, p0: float, p1: float, p2: float) -> tuple[float, float]:
    """The laser signal's contrast along sampled lines of a frame.

    The signal is ``max(0, p . rgb)`` per pixel; per line, its maximum less its mean.

    Parameters
    ----------
    lines : (L, N, 3) uint8
        L lines of N pixels each (N >= 1; the kernel divides by N).
    p0, p1, p2 : float
        The laser's colour weights of the three channels.

    Returns
    -------
    peak : float
        The sum over the lines of (max - mean).
    mean : float
        The sum over the lines of the mean.

    Examples
    --------
    >>> lines = np.array([[[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]]], np.uint8)
    >>> line_contrast(lines, 1.0, 0.0, 0.0)
    (15.0, 15.0)
    """
    x = np.asarray(lines).astype(np.float64)
    if x.shape[0] and x.shape[1] == 0:
        raise ZeroDivisionError("line_contrast: lines of no pixels have no mean")
    v = p0 * x[..., 0] + p1 * x[..., 1] + p2 * x[..., 2]
    v = np.maximum(v, 0.0)  # the signal is never negative
    mx = v.max(axis=1, initial=0.0)
    m = v.sum(axis=1) / x.shape[1] if x.shape[0] else np.zeros(0)
    return float((mx - m).sum()), float(m.sum())


def merge_overlays(ia, ka, ca, ib, kb, cb) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sparse overlay ``b`` drawn over ``a``, as one overlay.

    Parameters
    ----------
    ia, ib : (K,), (L,) int
        The overlays' pixels, sorted and distinct.
    ka, kb : (K, 1), (L, 1) float32
        Their kept shares of the frame.
    ca, cb : (K, 3), (L, 3) float32
        Their premultiplied colours.

    Returns
    -------
    index : (M,) int
        The union of the pixels, sorted (``ia``'s dtype).
    keep : (M, 1) float32
        ``ka kb`` where both overlays touch a pixel, each one's own elsewhere.
    colour : (M, 3) float32
        ``ca kb + cb`` where both touch it (b blends over a's result), each one's own elsewhere.

    Examples
    --------
    >>> i, k, c = merge_overlays(np.array([0, 1]), np.full((2, 1), 0.5, np.float32), np.full((2, 3), 50, np.float32),
    ...                          np.array([1, 2]), np.zeros((2, 1), np.float32), np.full((2, 3), 200, np.float32))
    >>> i.tolist(), k.ravel().tolist(), c[:, 0].tolist()
    ([0, 1, 2], [0.5, 0.0, 0.0], [50.0, 200.0, 200.0])
    """
    ia, ib = np.asarray(ia), np.asarray(ib)
    index = np.union1d(ia, ib).astype(ia.dtype)
    pa, pb = np.searchsorted(index, ia), np.searchsorted(index, ib)
    keep = np.empty((index.size, 1), np.float32)
    colour = np.empty((index.size, 3), np.float32)
    keep[pa], colour[pa] = ka, ca
    kb, cb = np.asarray(kb, np.float32), np.asarray(cb, np.float32)
    both = np.isin(ib, ia)
    only, pboth = pb[~both], pb[both]
    keep[only], colour[only] = kb[~both], cb[~both]
    # where a is there too, b blends over a's result: keep ka kb, colour ca kb + cb (float32)
    keep[pboth] = keep[pboth] * kb[both]
    colour[pboth] = colour[pboth] * kb[both] + cb[both]
    return index, keep, colour


def touched_pixels(nz, black, white):
    """The pixels a drawing touched, from the nonzero channel values of its black canvas.

    Parameters
    ----------
    nz : (M, 2) int
        (x, y) of the nonzero values of ``black`` seen as (h, 3 w), in raster order
        (``cv2.findNonZero``): x // 3 is the pixel's column.
    black, white : (h, w, 3) uint8
        The drawing on a black and on a white canvas.

    Returns
    -------
    idx : (K,) intp
        The touched pixels' flat indices, in raster order, each once.
    b : (K, 3) float32
        Their black values: the premultiplied colour.
    keep : (K, 1) float32
        The mean over the channels of white minus black: 255 times the share of the frame kept.
    c_lo, c_hi : int
        The first and last touched column (w and -1 when none is).

    Examples
    --------
    >>> black = np.zeros((2, 3, 3), np.uint8); white = np.full((2, 3, 3), 255, np.uint8)
    >>> black[1, 2] = (30, 0, 60); white[1, 2] = (30, 0, 60)
    >>> idx, b, keep, c_lo, c_hi = touched_pixels(np.array([[6, 1], [8, 1]]), black, white)
    >>> idx.tolist(), b.tolist(), keep.tolist(), c_lo, c_hi
    ([5], [[30.0, 0.0, 60.0]], [[0.0]], 2, 2)
    """
    nz = np.asarray(nz).reshape(-1, 2)
    w = black.shape[1]
    x, y = nz[:, 0].astype(np.intp) // 3, nz[:, 1].astype(np.intp)
    flat = y * w + x
    # the channels of one pixel are adjacent in raster order: keep the first of each run
    first = np.r_[True, flat[1:] != flat[:-1]] if flat.size else np.zeros(0, bool)
    idx, xs, ys = flat[first], x[first], y[first]
    b = black[ys, xs].astype(np.float32)
    # a sum of three integers, exact in float32, then divided by 3 in float32
    keep = (white[ys, xs].astype(np.float32) - b).sum(axis=1, keepdims=True) / np.float32(3.0)
    c_lo = int(xs.min()) if xs.size else w
    c_hi = int(xs.max()) if xs.size else -1
    return idx, b, keep.astype(np.float32), c_lo, c_hi
