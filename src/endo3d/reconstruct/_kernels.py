"""Numba kernels of reconstruction: the triangulation of the identified stripe points on the
projector's cones (:func:`cone_points`) and the dense depth map (single-threaded, compiled once and
cached on disk).

The dense depth map:

The stripe points are bucketed by image row with a counting sort (O(N); the decoder's output is
stripe by stripe, so each row's bucket is already nearly sorted by u and an insertion sort finishes
it in ~linear time). Each output row is then written exactly once, left to right, so the three
output arrays are touched in memory order. The column pass sweeps the rows top to bottom with the
row pass, from each row's runs of known pixels (which the row pass knows): only the columns whose
state changes from one row to the next are visited (a column that stops being known keeps its
last known row, one that becomes known again ends a gap), a few per stripe and dash end instead of
every pixel, and the gaps are filled along the rows.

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

from endo3d.numerics import block_extrema, uidx
from endo3d.detect.stripes import running_median
from endo3d.geometry._kernels import cone_hit, grid_ray_raw, grid_steps, ray_terms, unit_ray


@numba.njit(cache=True, inline="always", error_model="numpy")
def _bridge(w0, w1, span, max_span, max_jump100):
    """True when two samples of inverse depth ``w0``, ``w1``, ``span`` px apart may be joined.

    |z1 - z0| / min(z0, z1) == |w1 - w0| / min(w0, w1); divided by the span, per 100 px. Without
    branches (the spans are finite), so that a loop over many gaps does not stall on them.
    """
    return (span <= max_span) & (abs(w1 - w0) * 100.0 <= max_jump100 * min(w0, w1) * span)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _fill_segment(dseg, iseg, w_first, dw):
    """dseg[k] = 1 / (w_first + k dw), iseg[k] = True.

    0-based views and float32 arithmetic (the map is float32) let LLVM vectorise the division;
    the error of w is ~1e-7 relative. The index goes through int32 on its way to float32: x86
    has a vector conversion from int32 only, and from the int64 loop index LLVM converted lane by
    lane (twice as slow on the whole row pass).
    """
    a = np.float32(w_first)
    b = np.float32(dw)
    one = np.float32(1.0)
    for k in range(dseg.shape[0]):
        dseg[k] = one / (a + np.float32(np.int32(k)) * b)
    for k in range(iseg.shape[0]):
        iseg[k] = True


@numba.njit(cache=True, error_model="numpy", nogil=True)
def fill_rows(u, v, z, max_gap, max_jump100, depth, measured, interp, columns=False, max_vgap=0.0):
    """Write every row of ``depth`` / ``measured`` / ``interp`` (H, W) from stripe points.

    Points (``u``, ``v``, ``z`` > 0, finite) are rounded to the nearest pixel; points landing on
    the same pixel are merged (mean u, mean inverse depth). Consecutive points of a row (by u) are
    joined when ``_bridge`` allows it. Returns the number of points used.

    With ``columns``, the column pass (:func:`fill_columns`, gaps up to ``max_vgap``) runs in the
    same sweep, each row right after its row pass: the row pass knows the runs of known pixels it
    wrote, so the column step needs no scan of the row (:func:`_column_step`), and the result is
    the same as the two passes one after the other (a column fill only writes the rows above the
    one it ends at, which the row pass has finished).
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
    col = columns
    cs = _column_state(W if col else 0, longest + 1)
    runs = cs[1]  # the previous row's runs of known pixels, then room for this row's (_column_state)
    cur_lo, cur_hi = runs[2], runs[3]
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
        # the row's runs of known pixels [lo, hi), for the column step: a run goes on across
        # adjacent pixels and bridged gaps
        n_cur = 0
        run_lo = bc[0] if m > 0 else 0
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
                cur_lo[n_cur] = run_lo
                cur_hi[n_cur] = c0 + 1
                n_cur += 1
                run_lo = c1
                continue
            dw = (w1 - w0) / span
            _fill_segment(drow[c0 + 1:c1], irow[c0 + 1:c1], w0 + (c0 + 1 - u0) * dw, dw)
        if m > 0:
            cur_lo[n_cur] = run_lo
            cur_hi[n_cur] = bc[m - 1] + 1
            n_cur += 1
        if col:
            _column_step(depth, interp, r, cs, n_cur, max_vgap, max_jump100)
    return used


NO_ROW = -(1 << 30)  # the column pass's "no known pixel yet in this column"


@numba.njit(cache=True, inline="always")
def _column_state(W, max_runs):
    """The column pass's state between rows: each column's last known row (int32; ``NO_ROW``:
    none yet); ``runs`` (4, max_runs) int64: the previous row's runs of known pixels
    ``[runs[0], runs[1])`` (``n_prev[0]`` of them) and room for the current row's in ``runs[2:]``;
    room ``diff`` (2, 2 max_runs) for the runs' differences; the scratch of the gaps that end
    (column, last known row, 1 / z there and its step per row, bridged)."""
    R = max_runs
    last = np.full(W, NO_ROW, np.int32)
    runs = np.empty((4, R), np.int64)
    diff = np.empty((2, 2 * R), np.int64)
    n_prev = np.zeros(1, np.int64)
    return (last, runs, diff, n_prev, np.empty(W, np.int64), np.empty(W, np.int32), np.empty(W, np.float32),
            np.empty(W, np.float32), np.empty(W, np.bool_))


@numba.njit(cache=True, inline="always")
def _runs_minus(a_lo, a_hi, na, b_lo, b_hi, nb, out_lo, out_hi):
    """The columns of the runs ``a`` that are in no run of ``b``, as runs (all sorted, disjoint,
    half-open ``[lo, hi)``) into ``out``; returns their number (at most ``na + nb``)."""
    n = 0
    j = 0
    for i in range(na):
        lo, hi = a_lo[i], a_hi[i]
        while j < nb and b_hi[j] <= lo:  # (runs of b before this one are before the next ones too)
            j += 1
        cur = lo
        q = j
        while q < nb and b_lo[q] < hi:
            if b_lo[q] > cur:
                out_lo[n] = cur
                out_hi[n] = b_lo[q]
                n += 1
            cur = max(cur, b_hi[q])
            q += 1
        if cur < hi:
            out_lo[n] = cur
            out_hi[n] = hi
            n += 1
    return n


@numba.njit(cache=True, inline="always", error_model="numpy")
def _column_step(depth, interp, r, cs, n_cur, max_gap, max_jump100):
    """Row ``r`` of the column pass, from its runs of known pixels (``cs``: :func:`_column_state`;
    ``n_cur`` runs in its ``runs[2:]``) and the previous row's: bridge the gaps along the columns
    that end at this row, update each column's last known row, and keep this row's runs as the
    previous ones. Returns the number of pixels filled.

    Only the columns whose state changes from the previous row are visited (a few per stripe and
    dash end, not the whole row): a column that stops being known has its last known row
    ``r - 1``; one that becomes known again ends a gap from that row, which is bridged when it is
    at most ``max_gap`` rows long (and ``_bridge`` allows it).
    """
    last, runs, diff, n_prev, gc, g0, ga, gb, gok = cs
    prev_lo, prev_hi, cur_lo, cur_hi = runs[0], runs[1], runs[2], runs[3]
    d_lo, d_hi = diff[0], diff[1]
    # columns known in row r - 1 and not in row r: their gap starts
    n_d = _runs_minus(prev_lo, prev_hi, n_prev[0], cur_lo, cur_hi, n_cur, d_lo, d_hi)
    r1 = np.int32(r - 1)
    for q in range(n_d):
        for c in range(d_lo[q], d_hi[q]):
            last[c] = r1
    # columns known in row r and not in row r - 1: their gaps end here, listed in column order
    n_d = _runs_minus(cur_lo, cur_hi, n_cur, prev_lo, prev_hi, n_prev[0], d_lo, d_hi)
    gap = min(math.floor(max_gap), 2 ** 30)
    n = 0
    for q in range(n_d):
        for c in range(d_lo[q], d_hi[q]):
            lc = last[c]
            gc[n] = c
            g0[n] = lc
            n += (lc != NO_ROW) & (r - lc >= 2) & (r - lc <= gap)
    for q in range(n_cur):
        prev_lo[q] = cur_lo[q]
        prev_hi[q] = cur_hi[q]
    n_prev[0] = n_cur
    if n == 0:
        return 0
    # the bridged gaps, in column order: first row, 1 / z there and its step per row (float32)
    # (the bridging computed in a loop of its own and the bridged ones then kept: the divisions
    # of successive ends overlap instead of queueing behind branches)
    drow = depth[r]
    for k in range(n):
        c = gc[k]
        r0 = g0[k]
        w0 = 1.0 / np.float64(depth[r0, c])
        w1 = 1.0 / np.float64(drow[c])
        span = np.float64(r - r0)
        ga[k] = np.float32(w0)
        gb[k] = np.float32((w1 - w0) / span)
        gok[k] = _bridge(w0, w1, span, max_gap, max_jump100)
    m = 0
    for k in range(n):
        gc[m] = gc[k]
        g0[m] = g0[k]
        ga[m] = ga[k]
        gb[m] = gb[k]
        m += gok[k]
    n = m
    filled = 0
    for k in range(n):
        filled += r - g0[k] - 1
    # filled row by row over runs of adjacent columns (a dash gap ends in many columns at once),
    # so that the writes go along the rows and vectorise; a column whose gap starts lower keeps its
    # pixel (the select), so every pixel gets what the column-by-column fill would write
    k0 = 0
    while k0 < n:
        k1 = k0 + 1
        top = g0[k0]
        while k1 < n and gc[k1] == gc[k1 - 1] + 1:
            top = min(top, g0[k1])
            k1 += 1
        c0 = gc[k0]
        m = k1 - k0
        # 0-based views, so that LLVM sees no negative index (its wraparound test stops vectorising)
        r0s, a_s, b_s = g0[k0:k1], ga[k0:k1], gb[k0:k1]
        # (numba widens int32 - int32 to int64, which x86 converts to float32 lane by lane: back to int32)
        for rr in range(top + 1, r):
            dseg = depth[rr, c0:c0 + m]
            iseg = interp[rr, c0:c0 + m]
            rr32 = np.int32(rr)
            for k in range(m):
                on = rr32 > r0s[k]
                val = np.float32(1.0) / (a_s[k] + np.float32(np.int32(rr32 - r0s[k])) * b_s[k])
                dseg[k] = val if on else dseg[k]
                iseg[k] = iseg[k] | on
        k0 = k1
    return filled


@numba.njit(cache=True, error_model="numpy", nogil=True)
def fill_columns(depth, interp, max_gap, max_jump100):
    """Bridge short gaps along the columns of ``depth`` (in place), between any two known pixels.

    Returns the number of pixels filled. The rows are swept top to bottom, each row's runs of
    known pixels found by a scan and handed to :func:`_column_step` (which :func:`fill_rows` calls
    with the runs it wrote).
    """
    H, W = depth.shape
    cs = _column_state(W, W // 2 + 1)
    runs = cs[1]  # the previous row's runs of known pixels, then room for this row's (_column_state)
    cur_lo, cur_hi = runs[2], runs[3]
    filled = 0
    for r in range(H):
        drow = depth[r]
        n_cur = 0
        c = 0
        while c < W:
            if drow[c] == drow[c]:
                cur_lo[n_cur] = c
                while c < W and drow[c] == drow[c]:
                    c += 1
                cur_hi[n_cur] = c
                n_cur += 1
            else:
                c += 1
        filled += _column_step(depth, interp, r, cs, n_cur, max_gap, max_jump100)
    return filled


# --------------------------------------------------------------------------------------------
# triangulation of the identified stripe points on the projector's cones
# --------------------------------------------------------------------------------------------

CONE_BLOCK = 512  # points per block of cone_points' passes (19 doubles each: 78 kB of scratch)

@numba.njit(cache=True, error_model="numpy", nogil=True)
def cone_points(grid, nu, nv, step, uv, alpha, apex, axis, front, parallel_tol, plane_tol, pts, dX):
    """Points of stripe centres on their cones and the points' derivative along the image row.

    For each i: the camera ray at ``uv[i]`` (N, 2) px (interpolated in the ray grid ``grid``, ``nu``,
    ``nv``, ``step``: :meth:`endo3d.geometry.camera.Camera.ray_grid`) meets the cone of direction cosine
    ``alpha[i]`` (apex (3,) mm, unit axis and front (3,), the projector's) at ``pts[i]`` (mm; NaN
    when it misses); ``dX[i]`` = dX/du (mm/px) is the derivative of that point along the image row,
    by implicit differentiation of the cone equation F(X) = (X - apex).axis - alpha |X - apex| = 0
    with X = t d(u): t' = -t (grad F . d') / (grad F . d), X' = t' d + t d' (inf at a grazing ray).

    Returns (N,) bool: True where ``uv[i]`` is outside the grid's hull (the pixel centres') (``pts[i]`` and
    ``dX[i]`` left untouched for the caller's exact lens inversion).

    Passes over the points, each over contiguous per-point arrays: the rays (gathers from the grid,
    then their normalisation), the hits (the branch-free :func:`~endo3d.geometry._kernels.cone_hit`, which vectorises),
    and the points with their derivative (into scratch, then copied out: the strided stores and
    the skip of the rays outside would stop it vectorising). One fused loop was latency-bound (a
    chain of square roots and divisions per point) and 2-3x slower.
    """
    N = uv.shape[0]
    outside = np.zeros(N, np.bool_)
    inv_step, inv_du, inv_dv = 1.0 / step, grid_steps(nu), grid_steps(nv)
    w0, w1, w2 = -apex[0], -apex[1], -apex[2]
    a0, a1, a2 = axis[0], axis[1], axis[2]
    f0, f1, f2 = front[0], front[1], front[2]
    # the passes run block by block, so that their scratch stays in the L1/L2 cache (between
    # passes over the whole frame, 13 arrays of N doubles go through memory)
    B = CONE_BLOCK
    raw = np.empty((6, B))
    rays = np.empty((6, B))
    t = np.empty(B)
    X0, X1, X2, G0, G1, G2 = raw[0], raw[1], raw[2], raw[3], raw[4], raw[5]
    D0, D1, D2, E0, E1, E2 = rays[0], rays[1], rays[2], rays[3], rays[4], rays[5]
    out = np.empty((6, B))  # the last pass's points and derivatives
    P0, P1, P2, Q0, Q1, Q2 = out[0], out[1], out[2], out[3], out[4], out[5]
    c0, c1, c2 = apex[0], apex[1], apex[2]
    for b0 in range(0, N, B):
        n = min(B, N - b0)
        for k in range(n):
            i = b0 + k
            x0, x1, x2, g0, g1, g2, ok = grid_ray_raw(grid, nu, nv, inv_step, inv_du, inv_dv, uv[i, 0], uv[i, 1])
            outside[i] = not ok
            X0[k] = x0
            X1[k] = x1
            X2[k] = x2
            G0[k] = g0
            G1[k] = g1
            G2[k] = g2
        for k in range(n):  # vectorises (rays outside the grid are zero: NaN here, never used)
            D0[k], D1[k], D2[k], E0[k], E1[k], E2[k] = unit_ray(X0[k], X1[k], X2[k], G0[k], G1[k], G2[k])
        al_b = alpha[b0:b0 + n]
        for k in range(n):  # vectorises (rays outside the grid: their t is NaN and never used)
            d0, d1, d2 = D0[k], D1[k], D2[k]
            terms = ray_terms(w0, w1, w2, d0, d1, d2, a0, a1, a2)
            t[k] = cone_hit(terms, al_b[k], w0, w1, w2, d0, d1, d2, a0, a1, a2, f0, f1, f2, True, parallel_tol,
                            plane_tol)
        for k in range(n):  # vectorises (into the block's scratch: the rays outside give NaN there)
            al = al_b[k]
            ti = t[k]
            d0, d1, d2, e0, e1, e2 = D0[k], D1[k], D2[k], E0[k], E1[k], E2[k]
            p0, p1, p2 = ti * d0, ti * d1, ti * d2
            P0[k] = p0
            P1[k] = p1
            P2[k] = p2
            q0, q1, q2 = p0 - c0, p1 - c1, p2 - c2
            qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            n0 = a0 - al * q0 / qn
            n1 = a1 - al * q1 / qn
            n2 = a2 - al * q2 / qn
            tu = -ti * (n0 * e0 + n1 * e1 + n2 * e2) / (n0 * d0 + n1 * d1 + n2 * d2)
            Q0[k] = tu * d0 + ti * e0
            Q1[k] = tu * d1 + ti * e1
            Q2[k] = tu * d2 + ti * e2
        for k in range(n):
            i = b0 + k
            if outside[i]:
                continue
            pts[i, 0] = P0[k]
            pts[i, 1] = P1[k]
            pts[i, 2] = P2[k]
            dX[i, 0] = Q0[k]
            dX[i, 1] = Q1[k]
            dX[i, 2] = Q2[k]
    return outside


# status codes of point_checks
POINT_OK, POINT_OUT_OF_RANGE, POINT_DEPTH_JUMP, POINT_VAGUE = 0, 1, 2, 3


@numba.njit(cache=True, inline="always")
def _sort3(a, b, c):
    """(min, middle, max) of three values by min/max only (branch-free)."""
    s1 = min(a, b)
    s2 = max(a, b)
    s3 = min(s2, c)
    return min(s1, s3), max(s1, s3), max(s2, c)


@numba.njit(cache=True, inline="always")
def _median9(x, s):
    """Median of x[s:s + 9]: sort the three triples, then it is the median of the largest of their
    minima, the median of their middles and the smallest of their maxima (a 3 x 3 grid sorted by
    rows and columns has the median on its anti-diagonal). min/max only, so exact and branch-free."""
    l0, m0, h0 = _sort3(x[s], x[s + 1], x[s + 2])
    l1, m1, h1 = _sort3(x[s + 3], x[s + 4], x[s + 5])
    l2, m2, h2 = _sort3(x[s + 6], x[s + 7], x[s + 8])
    return _sort3(max(max(l0, l1), l2), _sort3(m0, m1, m2)[1], min(min(h0, h1), h2))[1]


@numba.njit(cache=True, nogil=True)
def running_median9(x, order, cuts):
    """:func:`endo3d.detect.stripes.running_median` with a window of 9 and ``shift_ends``, for
    groups of 9 samples or more (shorter groups keep NaN): each sample's median of the 9 samples
    around it, the window shifted inwards at the ends. By a median network (:func:`_median9`)
    instead of a sorted sliding window: no data-dependent branches."""
    out = np.full(x.shape[0], np.nan)
    longest = 0
    for g in range(cuts.shape[0] - 1):
        longest = max(longest, cuts[g + 1] - cuts[g])
    buf = np.empty(longest)
    for g in range(cuts.shape[0] - 1):
        lo, n = cuts[g], cuts[g + 1] - cuts[g]
        if n < 9:
            continue
        for k in range(n):
            buf[k] = x[order[lo + k]]
        for k in range(n):
            out[order[lo + k]] = _median9(buf, min(max(k - 4, 0), n - 9))
    return out


@numba.njit(cache=True, error_model="numpy", nogil=True)
def point_checks(idx, track, n_tracks, pts, dX, sigma_px, conf_id, z_lo, z_hi, tol_mm, min_conf, window,
                 status, conf, sig_z):
    """The checks of the triangulated stripe points, in one pass over them (the selected points only,
    not the frame's P peaks).

    Parameters
    ----------
    idx : (N,) int64 — the points' peak indices, ascending; track : (P,) int — each peak's track
        (-1: none), ``n_tracks`` of them
    pts, dX : (N, 3) float64 — points (mm) and their derivative along the row (mm/px), NaN: no hit
    sigma_px : (P,) float64 — each peak's centre uncertainty; conf_id : (P,) float64 — its identity's
    z_lo, z_hi : depths (mm) a point must lie within
    tol_mm, min_conf : the confidence is ``conf_id`` times the probability of being within ``tol_mm``
        of the surface (Gaussian, sigma = |dX| sigma_px); below ``min_conf`` the point is vague
    window : the depth-jump test's running median window (samples along the track)

    Outputs (written in place)
    --------------------------
    status : (N,) int8 — POINT_OK, POINT_OUT_OF_RANGE (no hit, not finite, out of range),
        POINT_DEPTH_JUMP (its depth leaves its track's running median (the window shifted inwards
        at the track ends) by more than 0.3 mm or 2 %; tracks with fewer than ``window`` points in
        range are not judged), POINT_VAGUE (confidence below ``min_conf``)
    conf, sig_z : (N,) float64 — the confidence and the 1-sigma depth uncertainty (mm)
    """
    N = idx.shape[0]
    counts = np.zeros(n_tracks + 1, np.int64)
    # three loops: the gathers by peak index, the arithmetic (which vectorises: its square roots
    # and division then overlap), and libm's erf with the track counts
    s_pt = np.empty(N)
    trk = np.empty(N, np.int64)
    for i in range(N):
        p = uidx(idx[i])  # (unsigned: no negative-index wraparound on the gathers)
        s_pt[i] = sigma_px[p]
        conf[i] = conf_id[p]
        trk[i] = track[p]
    xs = np.empty(N)
    for i in range(N):
        x0, x1, x2 = pts[i, 0], pts[i, 1], pts[i, 2]
        e0, e1, e2 = dX[i, 0], dX[i, 1], dX[i, 2]
        good = (math.isfinite(x0) & math.isfinite(x1) & math.isfinite(x2) & math.isfinite(e0)
                & math.isfinite(e1) & math.isfinite(e2) & (x2 >= z_lo) & (x2 <= z_hi))
        status[i] = POINT_OK if good else POINT_OUT_OF_RANGE
        s = s_pt[i]
        sig_z[i] = abs(e2) * s
        xs[i] = tol_mm / (math.sqrt(2.0) * math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) * s)
    for i in range(N):
        x = xs[i]
        # erf is 1.0 to the bit from 5.9216 on: most points are that sure, and skip libm's erf
        conf[i] = conf[i] * (1.0 if x >= 6.0 else math.erf(x))
        t = trk[i]
        if status[i] == POINT_OK and t >= 0:
            counts[t + 1] += 1
    # the points in range, grouped by track (stable: along the track), long tracks only
    for t in range(n_tracks):
        if counts[t + 1] < window:
            counts[t + 1] = 0
    cuts = np.cumsum(counts)
    fill = cuts[:-1].copy()
    order = np.empty(cuts[-1], np.int64)
    for i in range(N):
        t = track[uidx(idx[i])]
        if status[i] == POINT_OK and t >= 0 and counts[t + 1] > 0:
            order[fill[t]] = i
            fill[t] += 1
    z = np.ascontiguousarray(pts[:, 2])
    med = running_median9(z, order, cuts) if window == 9 else running_median(z, order, cuts, window, True)
    for i in range(N):
        if status[i] != POINT_OK:
            continue
        m = med[i]
        if m == m and abs(z[i] - m) > max(0.3, 0.02 * m):
            status[i] = POINT_DEPTH_JUMP
        elif conf[i] < min_conf:
            status[i] = POINT_VAGUE


@numba.njit(cache=True, nogil=True)
def faint_segments(amplitude, order, cuts, segment, n_seg, window, share):
    """(P,) True for the peaks of segments all of whose peaks are fainter than ``share`` times
    their track's running median amplitude (``window`` samples along the track, the window
    shifted inwards at the track ends, all of a shorter track, the lower middle of an even count:
    :func:`endo3d.detect.stripes.running_median` with ``shift_ends``). Peaks on no track are
    never faint, nor are the segments that hold one. ``order``, ``cuts``: the peaks of each track, by
    row (:meth:`endo3d.detect.stripes.StripeDetection.track_groups`).

    The median is not computed: ``a < share * median`` exactly when at most ``(w - 1) // 2`` of
    the ``w`` window values ``m`` have ``share * m <= a``, which is certain where ``a`` is below
    the window's smallest ``share * m`` and impossible where it is at least the largest; those
    bounds are running minima and maxima (van Herk's blocks of the window's size), so only the
    few peaks between them are counted. On stripe frames nearly every peak is above its window's
    ``share`` times maximum.
    """
    P = amplitude.shape[0]
    n_tracks = cuts.shape[0] - 1
    below = np.zeros(P, np.bool_)
    ca = np.empty(P)
    hi = np.empty(P)
    lo = np.empty(P)
    thi = np.empty(P)
    tlo = np.empty(P)
    for g in range(n_tracks):
        b0, b1 = cuts[g], cuts[g + 1]
        n = b1 - b0
        if n == 0:
            continue
        w = min(window, n)
        h = w // 2
        for k in range(n):
            ca[k] = share * amplitude[uidx(order[b0 + k])]
        block_extrema(ca, n, w, hi, lo, thi, tlo)
        for k in range(n):
            s = min(max(k - h, 0), n - w)  # the window [s, s + w): two blocks at most
            e = s + w - 1
            p = uidx(order[b0 + k])
            a = amplitude[p]
            upper = max(thi[s], hi[e])  # (one whole block when s starts one)
            lower = min(tlo[s], lo[e])
            if a >= upper:
                continue
            if a < lower:
                below[p] = True
                continue
            win = ca[s:s + w]  # a 0-based view: no negative-index test, so the count vectorises
            cnt = 0
            for j in range(w):
                cnt += win[j] <= a
            below[p] = cnt <= (w - 1) // 2
    seg_faint = np.ones(n_seg, np.bool_)
    for p in range(P):
        if not below[p]:
            seg_faint[uidx(segment[p])] = False
    out = np.empty(P, np.bool_)
    for p in range(P):
        out[p] = seg_faint[uidx(segment[p])]
    return out


@numba.njit(cache=True, nogil=True)
def select_points(stripe, conf_id, sigma_px, faint, max_sigma, min_conf):
    """The peaks to triangulate, in one pass: identified (``stripe`` >= 0) with an identity
    confidence >= ``min_conf``, a centre sigma <= ``max_sigma`` px and not in a faint segment.

    Returns (idx, n_vague, n_faint): idx (N,) int64 the selected peaks, ascending; n_vague the
    identified peaks below ``min_conf``; n_faint the identified, confident ones left out as faint
    (sigma or ``faint``). NaN fails every comparison, as in numpy's masks.
    """
    P = stripe.shape[0]
    idx = np.empty(P, np.int64)
    n = 0
    n_vague = 0
    n_faint = 0
    for p in range(P):
        if stripe[p] < 0:
            continue
        c = conf_id[p]
        if c < min_conf:
            n_vague += 1
        if not c >= min_conf:
            continue
        if sigma_px[p] <= max_sigma and not faint[p]:
            idx[n] = p
            n += 1
        else:
            n_faint += 1
    return idx[:n], n_vague, n_faint


@numba.njit(cache=True, nogil=True)
def kept_points(idx, status, reason, n_reasons):
    """(rows, n_left, n_status): ``rows`` (K,) int64 the positions in ``idx`` (N,) whose ``status``
    is POINT_OK; ``n_left`` (n_reasons,) the decode ``reason`` (P,) codes of every other peak;
    ``n_status`` (4,) the count of each status among the N."""
    N = idx.shape[0]
    rows = np.empty(N, np.int64)
    n_status = np.zeros(4, np.int64)
    n_left = np.zeros(n_reasons, np.int64)
    for p in range(reason.shape[0]):
        n_left[reason[p]] += 1
    k = 0
    for i in range(N):
        s = status[i]
        n_status[s] += 1
        if s == POINT_OK:
            rows[k] = i
            k += 1
            n_left[reason[idx[i]]] -= 1
    return rows[:k], n_left, n_status
