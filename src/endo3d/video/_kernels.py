"""Numba kernels of the live pipeline (whole-frame passes that NumPy would do in several sweeps)."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _mark(out, r, c, level, thick):
    h, w = out.shape
    for rr in range(r, min(h, r + thick)):
        for cc in range(c, min(w, c + thick)):
            cur = out[rr, cc]
            if math.isnan(cur) or level > cur:  # where contours meet, the far one wins
                out[rr, cc] = level


@numba.njit(cache=True, nogil=True)
def contour_levels(depth_mm, step_mm, thick, out):
    """out[r, c] = the multiple of ``step_mm`` that the depth crosses between pixel (r, c) and its left
    neighbour, or its upper neighbour (both known; the larger of the two); NaN where none is crossed.
    Each crossing also marks the ``thick - 1`` pixels right of and below it.

    ``depth_mm`` (H, W) float32 with NaN where unknown; ``out`` (H, W) float32.
    """
    h, w = depth_mm.shape
    out[:, :] = np.nan
    # the levels of the row above and of this one (an unknown pixel: the sentinel, never crossed)
    unknown = np.iinfo(np.int64).min
    up = np.full(w, unknown, np.int64)
    cur = np.empty(w, np.int64)
    for r in range(h):
        for c in range(w):
            z = depth_mm[r, c]
            cur[c] = math.floor(z / step_mm) if math.isfinite(z) else unknown
        for c in range(w):
            lv = cur[c]
            if lv == unknown:
                continue
            if c > 0 and cur[c - 1] != unknown and cur[c - 1] != lv:
                _mark(out, r, c, np.float32(max(lv, cur[c - 1]) * step_mm), thick)
            if up[c] != unknown and up[c] != lv:
                _mark(out, r, c, np.float32(max(lv, up[c]) * step_mm), thick)
        up, cur = cur, up


@numba.njit(cache=True, nogil=True)
def finite_pixels(values):
    """(flat indices (K,) int64, values (K,) float32) of the finite pixels of ``values`` (H, W) float32,
    in raster order."""
    flat = values.ravel()
    n = 0
    for i in range(flat.size):
        if math.isfinite(flat[i]):
            n += 1
    index = np.empty(n, np.int64)
    out = np.empty(n, np.float32)
    k = 0
    for i in range(flat.size):
        if math.isfinite(flat[i]):
            index[k] = i
            out[k] = flat[i]
            k += 1
    return index, out


@numba.njit(cache=True, nogil=True)
def composite(flat, index, keep, colour):
    """flat[index[k]] = uint8(flat[index[k]] * keep[k] + colour[k] + 0.5), in place.

    ``flat`` (H*W, 3) uint8 (the frame), ``index`` (K,) intp, ``keep`` (K, 1) and ``colour`` (K, 3)
    float32: one pass over the overlay's pixels, without NumPy's gather/scatter temporaries.
    """
    for k in range(index.size):
        i = index[k]
        a = keep[k, 0]
        for ch in range(3):
            flat[i, ch] = np.uint8(min(255.0, flat[i, ch] * a + colour[k, ch] + 0.5))


@numba.njit(cache=True, nogil=True)
def line_contrast(lines, p0, p1, p2):
    """(sum over lines of (max - mean), sum over lines of mean) of the laser signal
    ``max(0, p . rgb)`` along each line of ``lines`` (L, N, 3) uint8."""
    peak = 0.0
    mean = 0.0
    n_lines, n = lines.shape[0], lines.shape[1]
    for j in range(n_lines):
        mx = 0.0
        s = 0.0
        for i in range(n):
            v = p0 * lines[j, i, 0] + p1 * lines[j, i, 1] + p2 * lines[j, i, 2]
            if v > 0:
                s += v
                if v > mx:
                    mx = v
        m = s / n
        peak += mx - m
        mean += m
    return peak, mean


@numba.njit(cache=True, nogil=True)
def merge_overlays(ia, ka, ca, ib, kb, cb):
    """Sparse overlay ``b`` drawn over ``a`` as one: (index, keep, colour) of the union of their
    sorted pixel indices ``ia`` (K,), ``ib`` (L,) in one merge pass. Where both touch a pixel, ``b``
    blends over ``a``'s result (keep ka kb, colour ca kb + cb); elsewhere each keeps its own."""
    n, m = ia.shape[0], ib.shape[0]
    index = np.empty(n + m, ia.dtype)
    keep = np.empty((n + m, 1), np.float32)
    colour = np.empty((n + m, 3), np.float32)
    i = 0
    j = 0
    k = 0
    while i < n or j < m:
        if j >= m or (i < n and ia[i] < ib[j]):
            index[k] = ia[i]
            keep[k, 0] = ka[i, 0]
            for c in range(3):
                colour[k, c] = ca[i, c]
            i += 1
        elif i >= n or ib[j] < ia[i]:
            index[k] = ib[j]
            keep[k, 0] = kb[j, 0]
            for c in range(3):
                colour[k, c] = cb[j, c]
            j += 1
        else:
            t = kb[j, 0]
            index[k] = ia[i]
            keep[k, 0] = ka[i, 0] * t
            for c in range(3):
                colour[k, c] = ca[i, c] * t + cb[j, c]
            i += 1
            j += 1
        k += 1
    return index[:k].copy(), keep[:k].copy(), colour[:k].copy()
