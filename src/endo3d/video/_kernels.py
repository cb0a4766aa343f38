"""Numba kernels of the live pipeline (whole-frame passes that NumPy would do in several sweeps)."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def contour_pixels(depth_mm, step_mm, stride, h, w):
    """The iso-depth contours of a depth map as the pixels of an (h, w) frame they cover, in raster
    order: (flat indices (K,) int64, contour depths (K,) float32).

    ``depth_mm`` (H, W) float32, NaN where unknown, is the map of every ``stride``-th row and column
    of the frame (H = ceil(h / stride), W = ceil(w / stride)). A map pixel is on a contour where the
    depth crosses a multiple of ``step_mm`` between it and its left or its upper neighbour (both
    known); its level is the multiple crossed (where two are, the far one). Each such pixel covers
    its ``stride`` x ``stride`` block of the frame: lines ``stride`` pixels wide at the cost of the
    strided map. One sweep finds the crossings row by row; a second writes the blocks in raster
    order (the order compositing reads the frame in).
    """
    hs, ws = depth_mm.shape
    # levels as integer-valued float32 (NaN: unknown): x86 has no vector conversion to int64 short
    # of AVX-512, and the floor of the float32 quotient is the same integer either way
    up = np.full(ws, np.nan, np.float32)
    cur = np.empty(ws, np.float32)
    best_row = np.empty(ws, np.float32)
    cols = np.empty(hs * ws, np.int64)  # the crossings, in raster order of the map
    levs = np.empty(hs * ws, np.float32)
    row_end = np.empty(hs, np.int64)
    nan32 = np.float32(np.nan)
    n = 0
    for r in range(hs):
        for c in range(ws):
            q = np.floor(depth_mm[r, c] / step_mm)
            cur[c] = q if q - q == 0 else nan32  # not finite: unknown
        # the far level crossed towards the left or the upper neighbour (NaN: none); branch-free,
        # so that it vectorises (a comparison with NaN is false)
        if ws > 0:  # (a map 0 columns wide: nothing to write)
            best_row[0] = nan32
        for c in range(1, ws):
            lv = cur[c]
            lf = cur[c - 1]
            best_row[c] = max(lv, lf) if (lv == lv) & (lf == lf) & (lf != lv) else nan32
        for c in range(ws):
            lv = cur[c]
            u = up[c]
            b = best_row[c]
            cross_up = (lv == lv) & (u == u) & (u != lv)
            m_up = max(lv, u)
            best_row[c] = (max(b, m_up) if b == b else m_up) if cross_up else b
        for c in range(ws):
            b = best_row[c]
            if b == b:
                cols[n] = c
                levs[n] = b * step_mm
                n += 1
        row_end[r] = n
        up, cur = cur, up
    total = 0
    start = 0
    for r in range(hs):
        nr = max(0, min(stride, h - r * stride))  # (a map larger than the frame: its excess is cut)
        for k in range(start, row_end[r]):
            total += nr * max(0, min(stride, w - cols[k] * stride))
        start = row_end[r]
    index = np.empty(total, np.int64)
    level = np.empty(total, np.float32)
    m = 0
    start = 0
    for r in range(hs):
        for dr in range(min(stride, h - r * stride)):
            base = (r * stride + dr) * w
            for k in range(start, row_end[r]):
                c0 = cols[k] * stride
                for dc in range(min(stride, w - c0)):
                    index[m] = base + c0 + dc
                    level[m] = levs[k]
                    m += 1
        start = row_end[r]
    return index, level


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


@numba.njit(cache=True, nogil=True)
def touched_pixels(nz, black, white):
    """The pixels a drawing touched, from the nonzero channel values of its black canvas.

    ``nz`` (M, 2) int32: (x, y) of the nonzero values of ``black`` (h, w, 3) uint8 seen as (h, 3 w),
    in raster order (``cv2.findNonZero``), so the channels of one pixel are adjacent. Returns the
    pixels' flat indices (K,) intp, their black values (K, 3) float32 (the premultiplied colour),
    the mean over the channels of white minus black (K, 1) float32 (255 times what is kept of the
    frame; the sum of three integers, exact in float32, then divided by 3 as NumPy's mean does), and
    the first and last touched column.
    """
    M = nz.shape[0]
    w = black.shape[1]
    idx = np.empty(M, np.intp)
    b = np.empty((M, 3), np.float32)
    keep = np.empty((M, 1), np.float32)
    n = 0
    last = -1
    c_lo = w
    c_hi = -1
    three = np.float32(3.0)
    for k in range(M):
        x = nz[k, 0] // 3
        y = nz[k, 1]
        flat = y * w + x
        if flat == last:
            continue
        last = flat
        idx[n] = flat
        s = np.float32(0.0)
        for c in range(3):
            bv = np.float32(black[y, x, c])
            b[n, c] = bv
            s += np.float32(white[y, x, c]) - bv
        keep[n, 0] = s / three
        c_lo = min(c_lo, x)
        c_hi = max(c_hi, x)
        n += 1
    return idx[:n], b[:n], keep[:n], c_lo, c_hi
