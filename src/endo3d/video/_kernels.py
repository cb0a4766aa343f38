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
