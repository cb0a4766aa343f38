"""Numba kernels of the dense depth map (single-threaded, compiled once and cached on disk).

The stripe points are bucketed by image row with a counting sort (O(N); the decoder's output is
stripe by stripe, so each row's bucket is already nearly sorted by u and an insertion sort finishes
it in ~linear time). Each output row is then written exactly once, left to right, so the three
output arrays are touched in memory order. The column pass sweeps the rows top to bottom, keeping
for every column the last row that holds a depth, so it also reads the map in memory order instead
of walking down strided columns.

All kernels use ``error_model="numpy"``: numba's default checks every divisor for zero, which keeps
LLVM from vectorising the per-pixel divisions (3x slower); the divisors here are inverse depths,
positive by construction.

Interpolation is linear in inverse depth: for a plane seen by a pinhole camera 1/z is affine in
(u, v), so the fill is exact on planes and close to it on smooth surfaces.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always", error_model="numpy")
def _bridge(w0, w1, span, max_span, max_jump100):
    """True when two samples of inverse depth ``w0``, ``w1``, ``span`` px apart may be joined.

    |z1 - z0| / min(z0, z1) == |w1 - w0| / min(w0, w1); divided by the span, per 100 px.
    """
    if span > max_span:
        return False
    return abs(w1 - w0) * 100.0 <= max_jump100 * min(w0, w1) * span


@numba.njit(cache=True, inline="always", error_model="numpy")
def _fill_segment(dseg, iseg, w_first, dw):
    """dseg[k] = 1 / (w_first + k dw), iseg[k] = True.

    0-based views and float32 arithmetic (the map is float32) let LLVM vectorise the division;
    the error of w is ~1e-7 relative.
    """
    a = np.float32(w_first)
    b = np.float32(dw)
    one = np.float32(1.0)
    for k in range(dseg.shape[0]):
        dseg[k] = one / (a + np.float32(k) * b)
    for k in range(iseg.shape[0]):
        iseg[k] = True


@numba.njit(cache=True, error_model="numpy", nogil=True)
def fill_rows(u, v, z, max_gap, max_jump100, depth, measured, interp):
    """Write every row of ``depth`` / ``measured`` / ``interp`` (H, W) from stripe points.

    Points (``u``, ``v``, ``z`` > 0, finite) are rounded to the nearest pixel; points landing on
    the same pixel are merged (mean u, mean inverse depth). Consecutive points of a row (by u) are
    joined when ``_bridge`` allows it. Returns the number of points used.
    """
    H, W = depth.shape
    n = u.shape[0]
    row_of = np.empty(n, np.int64)
    start = np.zeros(H + 1, np.int64)
    for i in range(n):
        ui = u[i]
        vi = v[i]
        zi = z[i]
        row_of[i] = -1
        # NaN fails every comparison: missing points drop out here
        if not (zi > 0.0 and zi < np.inf and ui >= -0.5 and ui < W - 0.5 and vi >= -0.5 and vi < H - 0.5):
            continue
        r = math.floor(vi + 0.5)
        row_of[i] = r
        start[r + 1] += 1
    for r in range(H):
        start[r + 1] += start[r]
    used = start[H]
    fill = start[:H].copy()
    order = np.empty(used, np.int64)
    for i in range(n):
        r = row_of[i]
        if r >= 0:
            order[fill[r]] = i
            fill[r] += 1
    longest = 0
    for r in range(H):
        longest = max(longest, start[r + 1] - start[r])
    bu = np.empty(longest, np.float64)
    bw = np.empty(longest, np.float64)
    bc = np.empty(longest, np.int64)
    nan32 = np.float32(np.nan)
    for r in range(H):
        drow = depth[r]
        mrow = measured[r]
        irow = interp[r]
        for c in range(W):
            drow[c] = nan32
            mrow[c] = False
            irow[c] = False
        s = start[r]
        k = start[r + 1] - s
        if k == 0:
            continue
        for j in range(k):
            idx = order[s + j]
            bu[j] = u[idx]
            bw[j] = 1.0 / z[idx]
        for j in range(1, k):  # insertion sort by u
            uj = bu[j]
            wj = bw[j]
            m = j - 1
            while m >= 0 and bu[m] > uj:
                bu[m + 1] = bu[m]
                bw[m + 1] = bw[m]
                m -= 1
            bu[m + 1] = uj
            bw[m + 1] = wj
        # merge the points of one pixel (in place: the write index never passes the read index)
        m = 0
        j = 0
        while j < k:
            c = math.floor(bu[j] + 0.5)
            su = bu[j]
            sw = bw[j]
            cnt = 1
            j += 1
            while j < k and math.floor(bu[j] + 0.5) == c:
                su += bu[j]
                sw += bw[j]
                cnt += 1
                j += 1
            bu[m] = su / cnt
            bw[m] = sw / cnt
            bc[m] = c
            m += 1
        for j in range(m):
            drow[bc[j]] = np.float32(1.0 / bw[j])
            mrow[bc[j]] = True
        for j in range(m - 1):
            c0 = bc[j]
            c1 = bc[j + 1]
            if c1 - c0 < 2:
                continue
            u0 = bu[j]
            w0 = bw[j]
            w1 = bw[j + 1]
            span = bu[j + 1] - u0
            if not _bridge(w0, w1, span, max_gap, max_jump100):
                continue
            dw = (w1 - w0) / span
            _fill_segment(drow[c0 + 1:c1], irow[c0 + 1:c1], w0 + (c0 + 1 - u0) * dw, dw)
    return used


@numba.njit(cache=True, error_model="numpy", nogil=True)
def fill_columns(depth, interp, max_gap, max_jump100):
    """Bridge short gaps along the columns of ``depth`` (in place), between any two known pixels.

    Returns the number of pixels filled. Per row, a branch-free (vectorised) pass flags the columns
    where a gap ends; only those are looked at one by one, and ``last`` is updated branch-free.
    """
    H, W = depth.shape
    last = np.full(W, -1, np.int32)  # -1: no known pixel yet in this column
    ends = np.empty(W, np.uint8)
    filled = 0
    for r in range(H):
        drow = depth[r]
        r32 = np.int32(r)
        n_ends = 0
        for c in range(W):
            lc = last[c]
            e = (drow[c] == drow[c]) & (lc >= 0) & (r32 - lc >= 2) & (r32 - lc <= max_gap)
            ends[c] = e
            n_ends += e
        if n_ends:
            for c in range(W):
                if not ends[c]:
                    continue
                r0 = last[c]
                w0 = 1.0 / np.float64(depth[r0, c])
                w1 = 1.0 / np.float64(drow[c])
                span = np.float64(r - r0)
                if not _bridge(w0, w1, span, max_gap, max_jump100):
                    continue
                dw = (w1 - w0) / span
                a = np.float32(w0)
                b = np.float32(dw)
                for rr in range(r0 + 1, r):
                    depth[rr, c] = np.float32(1.0) / (a + np.float32(rr - r0) * b)
                    interp[rr, c] = True
                filled += r - r0 - 1
        for c in range(W):
            last[c] = r32 if drow[c] == drow[c] else last[c]
    return filled
