"""Numba kernels of the live pipeline (whole-frame passes that NumPy would do in several sweeps)."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def contour_levels(depth_mm, step_mm, out):
    """out[r, c] = the multiple of ``step_mm`` that the depth crosses between pixel (r, c) and its left
    neighbour, or, overriding it, its upper neighbour (both known); NaN where none is crossed.

    ``depth_mm`` (H, W) float32 with NaN where unknown; ``out`` (H, W) float32.
    """
    h, w = depth_mm.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = np.nan
            z = depth_mm[r, c]
            if not math.isfinite(z):
                continue
            lv = math.floor(z / step_mm)
            if c > 0:
                zl = depth_mm[r, c - 1]
                if math.isfinite(zl):
                    ll = math.floor(zl / step_mm)
                    if ll != lv:
                        out[r, c] = max(lv, ll) * step_mm
            if r > 0:
                zu = depth_mm[r - 1, c]
                if math.isfinite(zu):
                    lu = math.floor(zu / step_mm)
                    if lu != lv:
                        out[r, c] = max(lv, lu) * step_mm
