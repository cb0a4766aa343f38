"""Numba kernels of :func:`endo3d.decode.stripes.decode_stripes`: the per-track and per-pair work.

Everything works on flat arrays, one entry per track, candidate, sampled row or element:

* track ``t``'s peaks are ``tidx[toff[t]:toff[t + 1]]`` (sorted by row);
* its sampled rows (every ``step``-th image row, on a grid shared by all tracks) are
  ``rows[roff[t]:roff[t + 1]]``, with ``u`` (px, interpolated across gaps) and ``lit`` alongside;
* of those, the sub-sampled rows where rays are intersected (every 8th, and the last) are
  ``soff[t]:soff[t + 1]``, and each sampled row's interpolation between them is
  ``sub_j``, ``sub_f`` (:func:`sub_weight`);
* its ``k`` candidate stripes are ``cand[coff[t]:coff[t + 1]]`` (pattern indices, ascending);
  candidate ``c`` has the projector beta and the depth (mm) of the sub-sampled rows in
  ``sub_beta[c_sub[c]:c_sub[c] + n_sub]`` and ``sub_z[...]``;
* its ``m k`` elements (candidate, sampled row) are ``eoff[t]:eoff[t + 1]`` in the element arrays
  (``state``, the soft-step arguments), candidate by candidate.

Rounding. The results are bit for bit those of the plain numpy decoder, :mod:`endo3d.decode.reference`:
the formulas are evaluated in the same order as its numpy expressions, without ``fastmath``. The cone
intersections are :mod:`endo3d.geometry._kernels`' (what ``CodedModel.cone_points`` uses), sums
along a track are added in numpy's order (:func:`_candidate_sums`,
:func:`endo3d.numerics.pairwise_sum`), remainders round as numpy's ``%``
(:func:`endo3d.numerics.py_mod`), medians and percentiles are numpy's (:mod:`endo3d.numerics`).
``exp`` and ``log`` of the per-row soft steps and likelihoods run in vectorised passes of their own
(:func:`endo3d.numerics.exp_inplace`, :func:`~endo3d.numerics.log_inplace`, within 2 ulp of numpy's,
which rounds differently from one CPU to another anyway). That the order of the decisions does not
depend on rounding noise keeps the identities the same; it is checked against the reference on
small frames in CI (``tests/decode/test_decode_reference.py``) and on a larger set by
``tools/decode_harness.py``.

Indices. Where a kernel indexes by indices it loaded (a track's peaks, a peak's segment), it
makes them unsigned first (:func:`uidx`): for a signed index numba adds a negative-index
wraparound to every access (a compare and a select), which in the gather-heavy loops here costs
~20 % of the time. The values are indices of their arrays, >= 0 by construction.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from endo3d.geometry._kernels import cone_hit, ray_terms
from endo3d.numerics import (block_extrema, exp_inplace, finite_median, interp_increasing, log_inplace, median,
                              pairwise_sum, percentile, py_mod, uidx)

# per-track state of the decoding (``Decoded.track_reason`` codes where they apply)
SKIPPED = 1  # too short to read a code
NO_STRIPE = 2  # no stripe fits within the depth range

# sub-sampling of a track's rows for the ray intersections (beta and depth vary smoothly along it)
SUB_STEP = 8

# the element states of the code score, see :func:`element_states`
_OUTSIDE = 0  # depth out of range or no intersection: the row says nothing
_OFF_STRIPE = 1  # beyond the stripe's ends: predicted dark
_CONTINUOUS = 2  # on a continuous stripe: predicted lit
_DASHED = 3  # on a dashed stripe: the prediction is a soft step (see ``arg``)


@numba.njit(cache=True, inline="always")
def longest_span(off):
    """The longest run ``off[i + 1] - off[i]`` of an offsets array ``off`` (n + 1,) int64 (0 if n = 0):
    the size of the scratch buffers a loop over the runs needs."""
    m = 0
    for i in range(off.shape[0] - 1):
        m = max(m, off[i + 1] - off[i])
    return m


@numba.njit(cache=True, nogil=True)
def _candidate_sums(vals, starts, m, out):
    """``out[j]``: the sum of candidate j's m row values ``vals[starts[j]:starts[j] + m]``, rounded
    as numpy sums the rows of the track's (candidates, rows) table: pairwise for one candidate (the
    table is then C-contiguous), one row after the other for several (the table is column-major:
    it comes from indexing the columns). Four candidates at a time, so that the additions do not
    wait on one another."""
    k = starts.shape[0]
    if k == 1:
        out[0] = pairwise_sum(vals, starts[0], m)
        return
    j = 0
    while j + 4 <= k:
        s0 = s1 = s2 = s3 = 0.0
        b0, b1, b2, b3 = starts[j], starts[j + 1], starts[j + 2], starts[j + 3]
        for i in range(m):
            s0 += vals[b0 + i]
            s1 += vals[b1 + i]
            s2 += vals[b2 + i]
            s3 += vals[b3 + i]
        out[j], out[j + 1], out[j + 2], out[j + 3] = s0, s1, s2, s3
        j += 4
    for jj in range(j, k):
        s0 = 0.0
        for i in range(m):
            s0 += vals[starts[jj] + i]
        out[jj] = s0


@numba.njit(cache=True, error_model="numpy", nogil=True)
def proj_beta(x0, x1, x2, apex, R):
    """Projector direction cosine beta of the camera-frame point x (mm), NaN behind the projector
    (as :meth:`endo3d.geometry.projector.Projector.dircos_from_cam`; ``apex`` the projector centre
    (mm), ``R`` = ``R_cam_from_proj``)."""
    x, y, z = x0 - apex[0], x1 - apex[1], x2 - apex[2]
    P0 = (R[0, 0] * x + R[1, 0] * y) + R[2, 0] * z
    P1 = (R[0, 1] * x + R[1, 1] * y) + R[2, 1] * z
    P2 = (R[0, 2] * x + R[1, 2] * y) + R[2, 2] * z
    return P1 / math.sqrt((P0 * P0 + P1 * P1) + P2 * P2) if P2 > 0 else np.nan


@numba.njit(cache=True, nogil=True)
def _camera_ray_terms(rays, i, apex, axis):
    """:func:`endo3d.geometry._kernels.ray_terms` of camera ray ``i`` (from the camera centre)."""
    return ray_terms(0.0 - apex[0], 0.0 - apex[1], 0.0 - apex[2], rays[i, 0], rays[i, 1], rays[i, 2],
                     axis[0], axis[1], axis[2])


@numba.njit(cache=True, error_model="numpy", inline="always")
def _camera_ray_hit(terms, al, rays, i, apex, axis, front, tols):
    """Ray parameter (mm along the unit ray) of camera ray ``i``'s hit with the cone of direction
    cosine ``al``, NaN if none: what :meth:`endo3d.decode.stripes.CodedModel.cone_points` gives."""
    return cone_hit(terms, al, 0.0 - apex[0], 0.0 - apex[1], 0.0 - apex[2], rays[i, 0], rays[i, 1], rays[i, 2],
                    axis[0], axis[1], axis[2], front[0], front[1], front[2], True, tols[0], tols[1])


# ------------------------------------------------------------------------------------------------
# sampling the tracks
# ------------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _above_running_median(a, ca, n, out, scratch):
    """``out[:n] = a >= rel * median_filter(a, size, mode="nearest")`` with
    ``size = min(41, 2 (n // 2) + 1)``, given ``ca = rel * a`` (``scratch``: (4, >= n) float64).

    ``m -> rel * m`` is increasing (``rel > 0``), so ``a[i] >= rel * median`` exactly when at
    least ``h + 1`` of the ``2 h + 1`` window values ``m`` (the ends repeated) have
    ``rel * m <= a[i]``. That is certain where ``a[i]`` is at least the window's largest ``ca``
    and impossible where it is below the smallest: only the peaks in between are counted. The
    window bounds come from running maxima and minima over blocks of the window's size (van Herk's
    algorithm; near the ends a block may reach beyond the window, which only widens the bounds).
    """
    h = min(41, 2 * (n // 2) + 1) // 2
    size = 2 * h + 1
    hi, lo, tails_hi, tails_lo = scratch[0], scratch[1], scratch[2], scratch[3]
    # the window [i - h, i + h] spans at most two blocks: its left part is a block's tail, its
    # right part the next block's head
    block_extrema(ca, n, size, hi, lo, tails_hi, tails_lo)
    for i in range(n):
        left, right = max(i - h, 0), min(i + h, n - 1)
        upper = max(tails_hi[left], hi[right])
        lower = min(tails_lo[left], lo[right])
        if a[i] >= upper:
            out[i] = True
        elif a[i] < lower:
            out[i] = False
        else:
            cnt = 0
            for k in range(i - h, i + h + 1):
                cnt += ca[min(max(k, 0), n - 1)] <= a[i]
            out[i] = cnt >= h + 1


@numba.njit(cache=True, nogil=True)
def sub_count(m):
    """Number of sub-sampled rows of a track of ``m`` sampled rows: 0, 8, 16, ... and the last."""
    return (m - 1) // SUB_STEP + (1 if (m - 1) % SUB_STEP else 0) + 1


@numba.njit(cache=True, error_model="numpy", nogil=True)
def sub_weight(rows, r_lo, m, n_sub, i):
    """Linear interpolation of sampled row ``i`` of a track between its sub-sampled rows: (j, f),
    the value there is ``s[j] (1 - f) + s[j + 1] f`` (j = -1: the one sub-sampled value).

    Sub-sampled row k is sampled row ``min(8 k, m - 1)``; row i lies in the interval of
    ``min(i // 8, n_sub - 2)`` (the last interval is closed).
    """
    if n_sub < 2:
        return -1, 0.0
    j = min(i // SUB_STEP, n_sub - 2)
    x0 = rows[r_lo + min(SUB_STEP * j, m - 1)]
    x1 = rows[r_lo + min(SUB_STEP * (j + 1), m - 1)]
    return j, (rows[r_lo + i] - x0) / (x1 - x0)


@numba.njit(cache=True, nogil=True)
def _at_row(sub_vals, base, j, f):
    """A candidate's value interpolated between its sub-sampled values ``sub_vals[base:]`` (see
    :func:`sub_weight` for ``j``, ``f``)."""
    if j < 0:
        return sub_vals[base]
    return sub_vals[base + j] * (1.0 - f) + sub_vals[base + j + 1] * f


@numba.njit(cache=True, error_model="numpy", nogil=True)
def sample_tracks(uv, amplitude, tidx, toff, min_rows, step, rel_lit):
    """The sampled rows of every track long enough to read, and the points to cast rays through.

    A track is read if it spans ``min_rows`` image rows and has ``min_rows // 2`` peaks. Its rows
    are the multiples of ``step`` within its span (a grid shared by all tracks, so that neighbours
    are compared in the same rows); its u there is interpolated across gaps; a row is lit where the
    track has a peak of at least ``rel_lit`` times the running median (41 peaks) of its amplitudes
    (blur and defocus leave a faint remnant in a short dash gap, which the noise threshold alone
    would count as lit).

    Parameters
    ----------
    uv : (P, 2) float64 — peak centres (px; u, row); amplitude : (P,) float32 — peak heights
    tidx, toff : (P_t,), (T + 1,) int64 — the tracks' peaks, sorted by row (module docstring)
    min_rows : int; step : int — row step of the sampling (px); rel_lit : float

    Returns
    -------
    sampled : (T,) bool
    roff : (T + 1,) int64 — sampled rows of track t: ``roff[t]:roff[t + 1]``
    rows, u, lit : (R,) float64, float64 (px), bool
    soff : (T + 1,) int64 — sub-sampled rows of track t
    sub_j, sub_f : (R,) int64, float64 — each sampled row's interpolation between its track's
        sub-sampled rows (:func:`sub_weight`)
    query_uv : (3 T + S, 2) float64 (px) — per track the peaks at a quarter, half and three
        quarters of its length (NaN if not read), then the sub-sampled rows of all tracks
    """
    T = toff.shape[0] - 1
    sampled = np.zeros(T, np.bool_)
    roff = np.zeros(T + 1, np.int64)
    soff = np.zeros(T + 1, np.int64)
    first = np.zeros(T, np.int64)
    for t in range(T):
        s, e = toff[t], toff[t + 1]
        m = 0
        if e > s:
            v0, v1 = uv[tidx[s], 1], uv[tidx[e - 1], 1]
            if not (v1 - v0 + 1 < min_rows or e - s < min_rows // 2):
                sampled[t] = True
                r0, r1 = int(v0), int(v1)
                first[t] = -(-r0 // step) * step
                m = max(0, (r1 + 1 - first[t] + step - 1) // step)
        roff[t + 1] = roff[t] + m
        soff[t + 1] = soff[t] + (sub_count(m) if m > 0 else 0)
    R = roff[T]
    rows = np.empty(R)
    u = np.empty(R)
    lit = np.zeros(R, np.bool_)
    sub_j = np.empty(R, np.int64)
    sub_f = np.empty(R)
    query_uv = np.full((3 * T + soff[T], 2), np.nan)
    max_n = longest_span(toff)
    a = np.empty(max_n)
    ca = np.empty(max_n)
    v = np.empty(max_n)
    uu = np.empty(max_n)
    strong = np.empty(max_n, np.bool_)
    scratch = np.empty((4, max_n))
    for t in range(T):
        if not sampled[t]:
            continue
        s, n = toff[t], toff[t + 1] - toff[t]
        lo, m = roff[t], roff[t + 1] - roff[t]
        for i in range(n):
            p = tidx[s + i]
            v[i] = uv[p, 1]
            uu[i] = uv[p, 0]
            a[i] = np.float64(amplitude[p])
        for i in range(n):
            ca[i] = rel_lit * a[i]
        for j in range(m):
            rows[lo + j] = first[t] + j * step
        interp_increasing(rows[lo:lo + m], m, v, uu, n, u[lo:lo + m])
        # a row is lit where a peak in it is strong (the peaks and the sampled rows are both by
        # row: a merge walk, not a division per peak)
        _above_running_median(a, ca, n, strong, scratch)
        j = 0
        row_j = first[t]
        for i in range(n):
            row = int(v[i])
            while j < m and row_j < row:
                j += 1
                row_j += step
            if j < m and row_j == row and strong[i]:
                lit[lo + j] = True
        for q in range(3):
            p = tidx[s + (q + 1) * n // 4]
            query_uv[3 * t + q, 0] = uv[p, 0]
            query_uv[3 * t + q, 1] = uv[p, 1]
        n_sub = soff[t + 1] - soff[t]
        for k in range(n_sub):
            i = min(SUB_STEP * k, m - 1)
            query_uv[3 * T + soff[t] + k, 0] = u[lo + i]
            query_uv[3 * T + soff[t] + k, 1] = rows[lo + i]
        for i in range(m):
            sub_j[lo + i], sub_f[lo + i] = sub_weight(rows, lo, m, n_sub, i)
    return sampled, roff, rows, u, lit, soff, sub_j, sub_f, query_uv


# ------------------------------------------------------------------------------------------------
# candidates and code scores
# ------------------------------------------------------------------------------------------------


@numba.njit(cache=True, error_model="numpy", nogil=True)
def candidates(rays, sampled, alphas, apex, axis, front, tols, zlo, zhi):
    """The candidate stripes of each sampled track: those whose cone the ray of the track's peak at
    a quarter, half or three quarters of its length meets at a depth in ``[zlo, zhi]`` (mm).

    Parameters
    ----------
    rays : (3 T + S, 3) float64 — unit camera rays of :func:`sample_tracks`' ``query_uv``
    sampled : (T,) bool
    alphas : (n_stripes,) float64 — stripe direction cosines
    apex, axis, front : (3,) float64 — projector centre (mm, camera frame), unit x and z axes
    tols : (2,) float64 — the parallel and planar tolerances of :mod:`endo3d.geometry.rays`
    zlo, zhi : float — depth range of the hypotheses, mm

    Returns
    -------
    coff : (T + 1,) int64; cand : (C,) int64 — track t's candidates ``cand[coff[t]:coff[t + 1]]``
        (pattern indices, ascending)
    """
    T = sampled.shape[0]
    n_str = alphas.shape[0]
    is_cand = np.zeros((T, n_str), np.bool_)
    coff = np.zeros(T + 1, np.int64)
    depth = np.empty(n_str)
    for t in range(T):
        if sampled[t]:
            for q in range(3):
                r = 3 * t + q
                terms = _camera_ray_terms(rays, r, apex, axis)
                for k in range(n_str):  # vectorises
                    depth[k] = rays[r, 2] * _camera_ray_hit(terms, alphas[k], rays, r, apex, axis, front, tols)
                for k in range(n_str):
                    is_cand[t, k] |= np.isfinite(depth[k]) & (depth[k] >= zlo) & (depth[k] <= zhi)
        coff[t + 1] = coff[t] + is_cand[t].sum()
    cand = np.empty(coff[T], np.int64)
    for t in range(T):
        c = coff[t]
        for k in range(n_str):
            if is_cand[t, k]:
                cand[c] = k
                c += 1
    return coff, cand


@numba.njit(cache=True, error_model="numpy", nogil=True)
def sub_geometry(rays, coff, cand, soff, alphas, apex, axis, front, R, tols):
    """Beta and depth of each candidate at its track's sub-sampled rows.

    Parameters
    ----------
    rays : (3 T + S, 3) float64 — unit camera rays of :func:`sample_tracks`' ``query_uv``
    coff, cand : see :func:`candidates`
    soff : (T + 1,) int64 — see :func:`sample_tracks`
    alphas, apex, axis, front, tols : see :func:`candidates`
    R : (3, 3) float64 — ``R_cam_from_proj``

    Returns
    -------
    c_sub : (C,) int64 — candidate c's value at sub-sampled row s is ``sub_beta[c_sub[c] + s]``
    sub_beta, sub_z : (sum n_sub n_cand,) float64 — beta and depth (mm); NaN where the ray misses
        the cone
    """
    T = coff.shape[0] - 1
    c_sub = np.empty(coff[T], np.int64)
    n_vals = 0
    for t in range(T):
        for c in range(coff[t], coff[t + 1]):
            c_sub[c] = n_vals
            n_vals += soff[t + 1] - soff[t]
    sub_beta = np.empty(n_vals)
    sub_z = np.empty(n_vals)
    max_k = longest_span(coff)
    # per candidate of a track: its alpha, and its ray parameter (mm) and beta in the current row
    al = np.empty(max_k)
    ray_t = np.empty(max_k)
    beta = np.empty(max_k)
    for t in range(T):
        c0, k = coff[t], coff[t + 1] - coff[t]
        if k == 0:
            continue
        for j in range(k):
            al[j] = alphas[cand[c0 + j]]
        q0 = 3 * T + soff[t]
        for s in range(soff[t + 1] - soff[t]):
            # the ray's terms once, shared by all candidates
            terms = _camera_ray_terms(rays, q0 + s, apex, axis)
            d0, d1, d2 = rays[q0 + s, 0], rays[q0 + s, 1], rays[q0 + s, 2]
            for j in range(k):  # vectorises
                ray_t[j] = _camera_ray_hit(terms, al[j], rays, q0 + s, apex, axis, front, tols)
            for j in range(k):
                beta[j] = proj_beta(d0 * ray_t[j], d1 * ray_t[j], d2 * ray_t[j], apex, R)
            for j in range(k):
                sub_z[c_sub[c0 + j] + s] = d2 * ray_t[j]
                sub_beta[c_sub[c0 + j] + s] = beta[j]
    return c_sub, sub_beta, sub_z


@numba.njit(cache=True, nogil=True)
def _span_in_range(b, state, m):
    """``max - min`` of ``b[:m]`` over the elements not ``_OUTSIDE`` (-inf if there are none).

    Four running maxima and minima, so that the comparisons do not wait on one another (max and
    min are exact in any order).
    """
    h0 = h1 = h2 = h3 = -np.inf
    l0 = l1 = l2 = l3 = np.inf
    m4 = m - m % 4
    for i in range(0, m4, 4):
        # NaN for the rows out of range: a comparison with NaN is False, they change nothing
        x0 = b[i] if state[i] != _OUTSIDE else np.nan
        x1 = b[i + 1] if state[i + 1] != _OUTSIDE else np.nan
        x2 = b[i + 2] if state[i + 2] != _OUTSIDE else np.nan
        x3 = b[i + 3] if state[i + 3] != _OUTSIDE else np.nan
        h0, l0 = (x0 if x0 > h0 else h0), (x0 if x0 < l0 else l0)
        h1, l1 = (x1 if x1 > h1 else h1), (x1 if x1 < l1 else l1)
        h2, l2 = (x2 if x2 > h2 else h2), (x2 if x2 < l2 else l2)
        h3, l3 = (x3 if x3 > h3 else h3), (x3 if x3 < l3 else l3)
    for i in range(m4, m):
        x = b[i] if state[i] != _OUTSIDE else np.nan
        h0, l0 = (x if x > h0 else h0), (x if x < l0 else l0)
    return max(max(h0, h1), max(h2, h3)) - min(min(l0, l1), min(l2, l3))


@numba.njit(cache=True, error_model="numpy", nogil=True)
def element_states(roff, soff, sub_j, sub_f, coff, cand, c_sub, sub_beta, sub_z, prm, zlo, zhi, need, half_tol):
    """The inputs of the code score: per (candidate, sampled row) element, its state and, for a
    dashed stripe, the argument of the soft step's exp.

    Beta and depth are interpolated between the sub-sampled rows. A candidate is readable
    (``good``) if at least 5 rows are in range and they span ``need`` in beta; an unreadable one
    has all its elements ``_OUTSIDE``.

    Parameters
    ----------
    roff, soff, sub_j, sub_f : see :func:`sample_tracks`
    coff, cand : see :func:`candidates`; c_sub, sub_beta, sub_z : see :func:`sub_geometry`
    prm : (n_stripes, 6) float64 — period, duty, phase, dashed (0/1), beta_min, beta_max
    zlo, zhi : float — depth range of the hypotheses, mm
    need : float — beta span a readable candidate covers
    half_tol : float — half the width (beta) of the soft step at a dash end

    Returns
    -------
    eoff : (T + 1,) int64 — track t's elements ``eoff[t]:eoff[t + 1]``, candidate by candidate:
        (candidate ``coff[t] + j``, row i) is element ``eoff[t] + j m + i``
    c_row : (C,) int64 — candidate c's row values are ``arg[c_row[c]:][:m]``: the dashed
        stripes' first, in ``arg[:n_dashed]``, then the continuous ones' (whose prediction is sharp)
    n_dashed : int
    state : (E,) int8 — per element: out of range, off the stripe, continuous, dashed
    arg : (E,) float64 — per row of a dashed candidate, on ``_DASHED`` elements the exp argument of
        the soft step (the predicted probability of a lit row is ``1 / (1 + exp(arg))``), else 0;
        0 for the continuous stripes
    good : (C,) bool
    """
    T = coff.shape[0] - 1
    eoff = np.zeros(T + 1, np.int64)
    c_row = np.empty(coff[T], np.int64)
    n_dashed = 0
    max_m = 0
    for t in range(T):
        k, m = coff[t + 1] - coff[t], roff[t + 1] - roff[t]
        eoff[t + 1] = eoff[t] + m * k
        max_m = max(max_m, m if k else 0)
        for c in range(coff[t], coff[t + 1]):
            if prm[cand[c], 3] > 0:
                c_row[c] = n_dashed
                n_dashed += m
    n_sharp = n_dashed
    for t in range(T):
        for c in range(coff[t], coff[t + 1]):
            if not prm[cand[c], 3] > 0:
                c_row[c] = n_sharp
                n_sharp += roff[t + 1] - roff[t]
    state = np.empty(eoff[T], np.int8)  # every element is set below
    arg = np.empty(eoff[T])  # the dashed rows are set below, the continuous ones by code_scores
    good = np.zeros(coff[T], np.bool_)
    # per sampled row of a track: the sub-sampled row before it and the interpolation weights
    j_lo = np.empty(max_m, np.int64)
    j_hi = np.empty(max_m, np.int64)
    w_lo = np.empty(max_m)
    w_hi = np.empty(max_m)
    # per sampled row of a candidate: beta, and whether the depth is in range
    bb = np.empty(max_m)
    in_range = np.empty(max_m, np.bool_)
    for t in range(T):
        c0, k = coff[t], coff[t + 1] - coff[t]
        if k == 0:
            continue
        lo, m, n_sub = roff[t], roff[t + 1] - roff[t], soff[t + 1] - soff[t]
        for i in range(m):
            j, w_hi[i] = sub_j[lo + i], sub_f[lo + i]
            w_lo[i] = 1.0 - w_hi[i]
            j_lo[i] = max(j, 0)
            j_hi[i] = j + 1 if j >= 0 else 0  # one sub-sampled row: its values throughout
        for c in range(c0, c0 + k):
            sb, sz = sub_beta[c_sub[c]:c_sub[c] + n_sub], sub_z[c_sub[c]:c_sub[c] + n_sub]
            for i in range(m):
                bb[i] = sb[j_lo[i]] * w_lo[i] + sb[j_hi[i]] * w_hi[i]
            # rows this stripe puts out of range say nothing. Interpolation stays between its two
            # values but for a few roundings: if all the sub-sampled depths are in range with a
            # margin, every row is
            z_lo, z_hi = np.inf, -np.inf
            for v in sz:
                z_lo, z_hi = min(z_lo, v), max(z_hi, v)
            if z_lo > zlo + 1e-9 * abs(zlo) and z_hi < zhi - 1e-9 * abs(zhi):  # False if a depth is NaN
                in_range[:m] = True
            else:
                for i in range(m):
                    z = sz[j_lo[i]] * w_lo[i] + sz[j_hi[i]] * w_hi[i]
                    in_range[i] = (z >= zlo) & (z <= zhi)
            st = prm[cand[c]]
            dashed = st[3] > 0
            per = st[0]
            half_per, half_dash, phase, bmin, bmax = 0.5 * per, 0.5 * st[1] * per, st[2], st[4], st[5]
            on_state = _DASHED if dashed else _CONTINUOUS
            e0 = eoff[t] + (c - c0) * m
            el_state = state[e0:e0 + m]
            for i in range(m):  # vectorises
                b = bb[i]
                on = (b >= bmin) & (b <= bmax)
                el_state[i] = (on_state if on else _OFF_STRIPE) if np.isfinite(b) & in_range[i] else _OUTSIDE
            if dashed:
                el_arg = arg[c_row[c]:c_row[c] + m]
                for i in range(m):  # vectorises
                    # 1 inside a dash, 0 in a gap, a soft step of width 2 half_tol at the dash ends
                    # (blur, and the calibration's error in beta)
                    dd = half_dash - abs(py_mod(bb[i] - phase + half_per, per) - half_per)
                    el_arg[i] = -dd / half_tol if el_state[i] == _DASHED else 0.0
            n_ok = 0
            for i in range(m):
                n_ok += el_state[i] != _OUTSIDE
            # the code needs about two of the longest periods to read: a shorter fragment fits several
            good[c] = n_ok >= 5 and _span_in_range(bb, el_state, m) >= need
            if not good[c]:
                el_state[:] = _OUTSIDE
                if dashed:
                    arg[c_row[c]:c_row[c] + m] = 0.0
    return eoff, c_row, n_dashed, state, arg, good


@numba.njit(cache=True, nogil=True)
def _max_elements(eoff):
    """The largest number of elements of a track."""
    n = 0
    for t in range(eoff.shape[0] - 1):
        n = max(n, eoff[t + 1] - eoff[t])
    return n


@numba.njit(cache=True, error_model="numpy", nogil=True)
def code_scores(step, state, lit, roff, coff, eoff, c_row, n_dashed, good, error_rate, log_disagree, log_agree,
                outside, log_outside):
    """Code score of each candidate, and the terms of its log-likelihood.

    A row agrees with the prediction by the predicted probability of being lit (or dark); the score
    is the sum of agreements over what a perfect observation would score (a row at a soft dash end
    counts half). A row's likelihood is ``error_rate + (1 - 2 error_rate) agreement``.

    Parameters
    ----------
    state, roff, coff, eoff, c_row, n_dashed, good : see :func:`element_states`
    lit : (R,) bool — see :func:`sample_tracks`; error_rate : float
    log_disagree, log_agree : float — numpy's logs of the likelihoods of agreement 0 and 1
    outside, log_outside : float — the likelihood of a row the candidate puts out of the depth range
        (``DecodeOptions.outside_likelihood``) and numpy's log of it
    step : (E,) float64 — :func:`element_states`' ``arg``. Overwritten with what
        :func:`code_loglik` sums: on a dashed row the log of its likelihood (``log_outside`` out of
        range); on a continuous row, whose agreement is 0 or 1, ``log_disagree`` or ``log_agree``
        (``log_outside`` out of range). The exp of the soft step and the log of the likelihood are taken candidate by
        candidate (:func:`exp_inplace`, :func:`log_inplace`), while its rows are in the cache.

    Returns
    -------
    score : (C,) float64 — 0 for unreadable candidates
    """
    T = roff.shape[0] - 1
    score = np.zeros(coff[T])
    n_tab = _max_elements(eoff)
    agree_tab = np.empty(n_tab)
    perfect_tab = np.empty(n_tab)
    # per candidate of a track (sized by the most candidates a track has: a frame of few tracks can
    # have more candidates per track than tracks)
    max_k = longest_span(coff)
    tab_rows = np.empty(max_k, np.int64)
    agree_sum = np.empty(max_k)
    perfect_sum = np.empty(max_k)
    gain = 1 - 2 * error_rate
    for t in range(T):
        lo, m = roff[t], roff[t + 1] - roff[t]
        c0, k = coff[t], coff[t + 1] - coff[t]
        el_lit = lit[lo:lo + m]
        for j in range(k):
            e0, r0 = eoff[t] + j * m, c_row[c0 + j]
            tab_rows[j] = j * m
            agree, perfect = agree_tab[j * m:(j + 1) * m], perfect_tab[j * m:(j + 1) * m]
            el_state, el_step = state[e0:e0 + m], step[r0:r0 + m]
            if r0 >= n_dashed:  # a continuous stripe: lit on the stripe, dark beyond its ends
                for i in range(m):
                    use = el_state[i] != _OUTSIDE
                    met = (el_state[i] == _CONTINUOUS) == el_lit[i]
                    agree[i] = (1.0 if met else 0.0) if use else 0.0
                    perfect[i] = 1.0 if use else 0.0
                    el_step[i] = (log_agree if met else log_disagree) if use else log_outside
                continue
            exp_inplace(el_step)  # (here, where the rows are in the cache)
            for i in range(m):  # vectorises
                st = el_state[i]
                x = 1.0 / (1.0 + el_step[i]) if st == _DASHED else 0.0
                use = st != _OUTSIDE
                agree[i] = (x if el_lit[i] else 1.0 - x) if use else 0.0
                perfect[i] = max(x, 1.0 - x) if use else 0.0
            # (a separate loop: LLVM vectorises a loop only while few arrays may overlap)
            for i in range(m):
                el_step[i] = error_rate + gain * agree[i] if el_state[i] != _OUTSIDE else outside
            log_inplace(el_step)
        _candidate_sums(agree_tab, tab_rows[:k], m, agree_sum)
        _candidate_sums(perfect_tab, tab_rows[:k], m, perfect_sum)
        for j in range(k):
            if good[c0 + j]:
                score[c0 + j] = agree_sum[j] / max(perfect_sum[j], 1e-12)
    return score


@numba.njit(cache=True, error_model="numpy", nogil=True)
def code_loglik(log_step, roff, coff, c_row, good, w_obs):
    """Log-likelihood of each candidate, and the candidates kept.

    ``w_obs`` times the sum of the logs of its rows' likelihoods (``log_step``: :func:`code_scores`'
    ``step`` with numpy's log applied to the dashed rows); ``-inf`` for
    unreadable candidates. Only candidates with a finite log-likelihood are kept; a track without
    any is not decoded.

    Parameters
    ----------
    log_step : (E,) float64; roff, coff, c_row, good : see :func:`element_states`
    w_obs : float — weight of a sampled row (independent observations per row)

    Returns
    -------
    decoded : (T,) bool — tracks with at least one kept candidate
    koff : (T + 1,) int64; kidx : (K,) int64 — the kept candidates of track t are
        ``kidx[koff[t]:koff[t + 1]]`` (indices into the candidate arrays)
    logl : (C,) float64
    """
    T = roff.shape[0] - 1
    C = coff[T]
    logl = np.full(C, -np.inf)
    sums = np.empty(longest_span(coff))  # per candidate of a track
    decoded = np.zeros(T, np.bool_)
    koff = np.zeros(T + 1, np.int64)
    kidx = np.empty(C, np.int64)
    n_kept = 0
    for t in range(T):
        c0, k = coff[t], coff[t + 1] - coff[t]
        _candidate_sums(log_step, c_row[c0:c0 + k], roff[t + 1] - roff[t], sums)
        for j in range(k):
            if good[c0 + j]:
                logl[c0 + j] = w_obs * sums[j]
            if np.isfinite(logl[c0 + j]):
                kidx[n_kept] = c0 + j
                n_kept += 1
        koff[t + 1] = n_kept
        decoded[t] = n_kept > koff[t]
    return decoded, koff, kidx[:n_kept].copy(), logl


# ------------------------------------------------------------------------------------------------
# neighbourhood
# ------------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _right_neighbours(decoded, roff, rows, u, step):
    """(R,) int64: per sampled row of each decoded track, the decoded track next to it toward +u in
    that row (-1 if none); ties in u go to the lower track index.

    The rows are swept in order with the tracks present sorted by u: tracks seldom change order from
    one row to the next, so an insertion sort of the previous order is nearly linear.
    """
    T = decoded.shape[0]
    right = np.full(rows.shape[0], -1, np.int64)
    g_lo = np.iinfo(np.int64).max
    g_hi = np.iinfo(np.int64).min
    for t in range(T):
        if decoded[t]:
            g_lo = min(g_lo, int(rows[roff[t]]))
            g_hi = max(g_hi, int(rows[roff[t + 1] - 1]))
    if g_lo > g_hi:
        return right
    n_grid = (g_hi - g_lo) // step + 1
    # decoded tracks by their first row (ascending index within a row)
    start_cnt = np.zeros(n_grid + 1, np.int64)
    for t in range(T):
        if decoded[t]:
            start_cnt[(int(rows[roff[t]]) - g_lo) // step + 1] += 1
    start_cnt = np.cumsum(start_cnt)
    starting = np.empty(start_cnt[n_grid], np.int64)
    fill = start_cnt[:n_grid].copy()
    for t in range(T):
        if decoded[t]:
            g = (int(rows[roff[t]]) - g_lo) // step
            starting[fill[g]] = t
            fill[g] += 1
    # the tracks present in the current row, by u: index and their sampled row there
    act = np.empty(T, np.int64)
    act_row = np.empty(T, np.int64)
    act_u = np.empty(T)
    n_act = 0
    for g in range(n_grid):
        k2 = 0
        for k in range(n_act):  # next row; drop the tracks that ended
            t, e = act[k], act_row[k] + 1
            if e < roff[t + 1]:
                act[k2], act_row[k2] = t, e
                k2 += 1
        n_act = k2
        for k in range(start_cnt[g], start_cnt[g + 1]):
            act[n_act], act_row[n_act] = starting[k], roff[starting[k]]
            n_act += 1
        for k in range(n_act):
            act_u[k] = u[act_row[k]]
        for k in range(1, n_act):
            t, e, x = act[k], act_row[k], act_u[k]
            j = k - 1
            while j >= 0 and (act_u[j] > x or (act_u[j] == x and act[j] > t)):
                act[j + 1], act_row[j + 1], act_u[j + 1] = act[j], act_row[j], act_u[j]
                j -= 1
            act[j + 1], act_row[j + 1], act_u[j + 1] = t, e, x
        for k in range(n_act - 1):
            right[act_row[k]] = act[k + 1]
    return right


@numba.njit(cache=True, nogil=True)
def neighbour_pairs(decoded, roff, rows, u, step):
    """Pairs (left, right) of decoded tracks that are immediate neighbours along image rows in at
    least 8 sampled rows, ascending by (left, right), and their shared rows (every other one of
    more than 40: plenty for medians of gaps and depths).

    Parameters
    ----------
    decoded : (T,) bool — the tracks to pair
    roff, rows, u : see :func:`sample_tracks`; step : int — row step of the sampling (px)

    Returns
    -------
    left, right : (N,) int64
    poff : (N + 1,) int64; prow : (M,) int64 — pair p's shared rows are ``prow[poff[p]:poff[p + 1]]``,
        as indices into the sampled-row arrays (rows of the left track)
    """
    T = decoded.shape[0]
    right_of = _right_neighbours(decoded, roff, rows, u, step)
    R = rows.shape[0]
    left = np.empty(R, np.int64)
    right = np.empty(R, np.int64)
    poff = np.zeros(R + 1, np.int64)
    prow = np.empty(R, np.int64)
    nbs = np.empty(T, np.int64)
    n_pairs = 0
    n_rows = 0
    for a in range(T):
        if not decoded[a]:
            continue
        lo, hi = roff[a], roff[a + 1]
        # the distinct right neighbours of a, ascending (a track has few)
        n_nb = 0
        for e in range(lo, hi):
            b = right_of[e]
            if b < 0 or (n_nb > 0 and nbs[n_nb - 1] == b):
                continue
            j = n_nb
            while j > 0 and nbs[j - 1] > b:
                j -= 1
            if j > 0 and nbs[j - 1] == b:
                continue
            nbs[j + 1:n_nb + 1] = nbs[j:n_nb].copy()
            nbs[j] = b
            n_nb += 1
        for q in range(n_nb):
            b = nbs[q]
            cnt = 0
            for e in range(lo, hi):
                cnt += right_of[e] == b
            if cnt < 8:
                continue
            keep_every = 2 if cnt > 40 else 1
            j = 0
            for e in range(lo, hi):
                if right_of[e] == b:
                    if j % keep_every == 0:
                        prow[n_rows] = e
                        n_rows += 1
                    j += 1
            left[n_pairs] = a
            right[n_pairs] = b
            n_pairs += 1
            poff[n_pairs] = n_rows
    return left[:n_pairs].copy(), right[:n_pairs].copy(), poff[:n_pairs + 1].copy(), prow[:n_rows].copy()


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _row_value(sub_vals, c_sub, c, sub_j, sub_f, e):
    """A candidate's beta or depth at sampled row ``e``, interpolated between its sub-sampled rows."""
    return _at_row(sub_vals, c_sub[c], sub_j[e], sub_f[e])


@numba.njit(cache=True, error_model="numpy", nogil=True)
def neighbour_links(decoded, roff, rows, u, sub_j, sub_f, step, cand, c_sub, sub_z, koff, kidx, logl,
                    near_px, depth_rel, order):
    """Links (left, right, stripe step, shared rows) between tracks that are immediate neighbours
    along rows, the step read from the image spacing and the depths agreeing under it.

    The step is the gap between the two tracks over the typical gap between neighbours around
    them (the 30th percentile of the median gaps of the pairs within ``near_px`` in row and u:
    most neighbours are one stripe apart, and the spacing changes smoothly over a surface); it
    must be within 0.3 of a whole number from 1 to 3; toward +u the stripe index changes by ``order``
    (+1 or -1: :func:`endo3d.decode.stripes.stripe_order`) per step, so the link's step in labels is
    ``order`` times it. The depths of the left track's best candidate
    and of the right track's candidate that step further must agree (median relative difference)
    within a third of the depth step one stripe more would make (at most ``depth_rel``, at least
    0.005; ``depth_rel / 3`` if there is no stripe further): a depth edge between them is no link.

    Parameters
    ----------
    decoded, step : see :func:`neighbour_pairs`; roff, rows, u, sub_j, sub_f : see :func:`sample_tracks`
    cand : see :func:`candidates`; c_sub, sub_z : see :func:`sub_geometry`
    koff, kidx, logl : see :func:`code_loglik`
    near_px : float — neighbourhood of the typical gap (px); depth_rel : float
    order : int — +1 if the stripe index grows with u in the image, -1 if it falls

    Returns
    -------
    links : (L, 4) int64 — left, right, step in stripe labels (label(right) - label(left)), shared
        rows; ascending by (left, right)
    """
    left, right, poff, prow = neighbour_pairs(decoded, roff, rows, u, step)
    n_pairs = left.shape[0]
    links = np.empty((n_pairs, 4), np.int64)
    if n_pairs == 0:
        return links
    max_n = longest_span(poff)
    buf = np.empty(max(max_n, n_pairs))
    buf2 = np.empty(max_n)
    # the median row, u and gap of each pair (shared rows as indices into the right track's rows)
    prow_b = np.empty(prow.shape[0], np.int64)
    med_r = np.empty(n_pairs)
    med_u = np.empty(n_pairs)
    gap = np.empty(n_pairs)
    for p in range(n_pairs):
        a, b = left[p], right[p]
        n = poff[p + 1] - poff[p]
        for k in range(n):
            ea = prow[poff[p] + k]
            eb = roff[b] + (int(rows[ea]) - int(rows[roff[b]])) // step
            prow_b[poff[p] + k] = eb
            buf[k] = u[eb] - u[ea]
            buf2[k] = u[ea]
        gap[p] = median(buf, n)
        med_u[p] = median(buf2, n)
        h = n // 2  # the rows are ascending
        r_hi = rows[prow[poff[p] + h]]
        med_r[p] = r_hi if n % 2 else (rows[prow[poff[p] + h - 1]] + r_hi) / 2.0
    by_row = np.argsort(med_r)
    rank = np.empty(n_pairs, np.int64)
    for k in range(n_pairs):
        rank[by_row[k]] = k
    # each track's most probable candidate (the first of equals)
    best = np.full(decoded.shape[0], -1, np.int64)
    for t in range(decoded.shape[0]):
        for kk in range(koff[t], koff[t + 1]):
            if best[t] < 0 or logl[kidx[kk]] > logl[best[t]]:
                best[t] = kidx[kk]
    n_links = 0
    for p in range(n_pairs):
        r0, u0 = med_r[p], med_u[p]
        # the pairs near this one: |row difference| grows monotonically away from it in row order
        n_near = 0
        for direction in (-1, 1):
            k = rank[p] if direction < 0 else rank[p] + 1
            while 0 <= k < n_pairs:
                o = by_row[k]
                if not abs(med_r[o] - r0) < near_px:
                    break
                if abs(med_u[o] - u0) < near_px:
                    buf[n_near] = gap[o]
                    n_near += 1
                k += direction
        typ = percentile(buf, n_near, 30.0)
        if typ <= 0:
            continue
        q = gap[p] / typ
        d = int(np.rint(q))
        if not (1 <= d <= 3) or abs(q - d) > 0.3:
            continue
        a, b = left[p], right[p]
        ca = best[a]
        ka = cand[ca]
        d = order * d  # in labels
        cb = -1
        cn = -1
        for kk in range(koff[b], koff[b + 1]):
            if cand[kidx[kk]] == ka + d and cb < 0:
                cb = kidx[kk]
            if cand[kidx[kk]] == ka + d + order and cn < 0:
                cn = kidx[kk]
        if cb < 0:
            continue
        n = poff[p + 1] - poff[p]
        for k in range(n):
            ea, eb = prow[poff[p] + k], prow_b[poff[p] + k]
            za = _row_value(sub_z, c_sub, ca, sub_j, sub_f, ea)
            buf[k] = abs(za - _row_value(sub_z, c_sub, cb, sub_j, sub_f, eb)) / za
            if cn >= 0:
                buf2[k] = abs(_row_value(sub_z, c_sub, cn, sub_j, sub_f, eb) - za) / za
        rel = finite_median(buf, n)
        if cn >= 0:
            # a third of the depth step that one stripe more would make (NaN: the largest)
            third = finite_median(buf2, n) / 3
            tol = 0.005 if 0.005 > third else third
            tol = tol if tol < depth_rel else depth_rel
        else:
            tol = depth_rel / 3
        if np.isfinite(rel) and rel <= tol:
            links[n_links, 0] = a
            links[n_links, 1] = b
            links[n_links, 2] = d
            links[n_links, 3] = n
            n_links += 1
    return links[:n_links].copy()


# ------------------------------------------------------------------------------------------------
# patches
# ------------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _find(parent, off, path, t):
    """(root, position of t relative to the root) in the union-find, compressing the path."""
    n = 0
    while parent[t] != t:
        path[n] = t
        n += 1
        t = parent[t]
    root = t
    acc = 0
    for k in range(n - 1, -1, -1):  # nearest to the root first
        x = path[k]
        acc += off[x]
        off[x] = acc
        parent[x] = root
    return root, (off[path[0]] if n > 0 else 0)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def patch_offsets(decoded, links, cand, koff, kidx, logl, skip_penalty):
    """Patches of linked tracks and, per patch, the summed code evidence of every offset.

    A union-find with offsets (the position of a track in stripes relative to its root), strongest
    links (most shared rows) first; a link within a patch is already decided. Offset ``o`` of a
    patch labels its track t with stripe ``o + pos[t]``; a label outside a track's candidates counts
    as its worst candidate less ``skip_penalty``.

    Parameters
    ----------
    decoded : (T,) bool; links : (L, 4) int64 — see :func:`neighbour_links`
    cand : see :func:`candidates`; koff, kidx, logl : see :func:`code_loglik`
    skip_penalty : float — log-odds

    Returns
    -------
    pos : (T,) int64
    moff : (n_patches + 1,) int64; members : (n_decoded,) int64 — each patch's tracks, ascending
    lo : (n_patches,) int64 — first offset of each patch
    ooff : (n_patches + 1,) int64; shifted : (n_offsets,) float64 — per patch and offset
        ``lo[i] + k``, the evidence minus the patch's best (what numpy's exp turns into odds)
    """
    T = decoded.shape[0]
    parent = np.arange(T)
    off = np.zeros(T, np.int64)
    path = np.empty(T, np.int64)
    for li in np.argsort(-links[:, 3], kind="mergesort"):
        a, b, d = links[li, 0], links[li, 1], links[li, 2]
        ra, pa = _find(parent, off, path, a)
        rb, pb = _find(parent, off, path, b)
        if ra != rb:  # position(b) = position(a) + d
            parent[rb] = ra
            off[rb] = pa + d - pb
    root = np.full(T, -1, np.int64)
    pos = np.zeros(T, np.int64)
    for t in range(T):
        if decoded[t]:
            root[t], pos[t] = _find(parent, off, path, t)
    # patches in ascending order of their roots, members in ascending order
    patch_of = np.full(T, -1, np.int64)
    n_patches = 0
    for t in range(T):
        if decoded[t] and root[t] == t:
            patch_of[t] = n_patches
            n_patches += 1
    moff = np.zeros(n_patches + 1, np.int64)
    for t in range(T):
        if decoded[t]:
            moff[patch_of[root[t]] + 1] += 1
    moff = np.cumsum(moff)
    members = np.empty(moff[n_patches], np.int64)
    fill = moff[:n_patches].copy()
    for t in range(T):
        if decoded[t]:
            i = patch_of[root[t]]
            members[fill[i]] = t
            fill[i] += 1
    lo = np.empty(n_patches, np.int64)
    ooff = np.zeros(n_patches + 1, np.int64)
    for i in range(n_patches):
        l_, h_ = np.iinfo(np.int64).max, np.iinfo(np.int64).min
        for k in range(moff[i], moff[i + 1]):
            t = members[k]
            l_ = min(l_, cand[kidx[koff[t]]] - pos[t])
            h_ = max(h_, cand[kidx[koff[t + 1] - 1]] - pos[t])
        lo[i] = l_
        ooff[i + 1] = ooff[i] + h_ - l_ + 1
    total = np.zeros(ooff[n_patches])
    for i in range(n_patches):
        e0, n_off = ooff[i], ooff[i + 1] - ooff[i]
        for k in range(moff[i], moff[i + 1]):
            t = members[k]
            worst = np.inf
            for kk in range(koff[t], koff[t + 1]):
                worst = min(worst, logl[kidx[kk]])
            worst -= skip_penalty
            kk = koff[t]
            for o in range(n_off):
                lab = lo[i] + o + pos[t]
                while kk < koff[t + 1] - 1 and cand[kidx[kk]] < lab:
                    kk += 1
                total[e0 + o] += logl[kidx[kk]] if cand[kidx[kk]] == lab else worst
        mx = -np.inf
        for o in range(n_off):
            mx = max(mx, total[e0 + o])
        for o in range(n_off):
            total[e0 + o] -= mx
    return pos, moff, members, lo, ooff, total


@numba.njit(cache=True, error_model="numpy", nogil=True)
def identify_patches(odds, pos, moff, members, lo, ooff, links, cand, koff, kidx, score, dashed,
                     min_posterior, min_score, track_label, track_score, track_post, track_reason,
                     track_best):
    """Identify each patch by its most probable offset, then leave out what the links contradict.

    ``odds`` (n_offsets,): the exp of :func:`patch_offsets`' ``shifted``. A track is identified if
    its patch's best offset has a posterior of at least ``min_posterior`` and its own code score
    under it is at least ``min_score``. Then both tracks of a link whose labels differ by another
    step than the link's are left out, and continuous stripes (not ``dashed``) that are not one step
    from an identified dashed stripe.

    Parameters
    ----------
    odds : (n_offsets,) float64; pos, moff, members, lo, ooff : see :func:`patch_offsets`
    links : see :func:`neighbour_links`; cand : see :func:`candidates`; koff, kidx : see
        :func:`code_loglik`; score : (C,) float64 — see :func:`code_scores`
    dashed : (n_stripes,) bool; min_posterior, min_score : float
    track_label, track_score, track_post, track_reason, track_best : (T,) — written in place, as
        ``Decoded``'s fields of the same names
    """
    n_str = dashed.shape[0]
    for i in range(lo.shape[0]):
        e0, n_off = ooff[i], ooff[i + 1] - ooff[i]
        s = pairwise_sum(odds, e0, n_off)
        best, p_best = 0, -1.0
        for o in range(n_off):
            pr = odds[e0 + o] / s
            if pr > p_best:
                best, p_best = o, pr
        for k in range(moff[i], moff[i + 1]):
            t = members[k]
            lab = lo[i] + best + pos[t]
            track_post[t] = p_best
            track_best[t] = lab if 0 <= lab < n_str else -1
            c = -1
            for kk in range(koff[t], koff[t + 1]):
                if cand[kidx[kk]] == lab:
                    c = kidx[kk]
                    break
            if c < 0:
                track_reason[t] = 5
                continue
            track_score[t] = score[c]
            if p_best < min_posterior:
                track_reason[t] = 3
            elif score[c] < min_score:
                track_reason[t] = 4
            else:
                track_label[t] = lab
                track_reason[t] = 0
    # a link whose labels differ by another step says that one of them is wrong: both are left out
    T = track_label.shape[0]
    bad = np.zeros(T, np.bool_)
    for li in range(links.shape[0]):
        a, b, d = links[li, 0], links[li, 1], links[li, 2]
        la, lb = track_label[a], track_label[b]
        if la >= 0 and lb >= 0 and lb - la != d:
            bad[a] = True
            bad[b] = True
    for t in range(T):
        if bad[t]:
            track_label[t] = -1
            track_reason[t] = 5
    if dashed.all():
        return
    # a continuous stripe has no code of its own: it needs an identified dashed neighbour
    supported = np.zeros(T, np.bool_)
    for li in range(links.shape[0]):
        a, b, d = links[li, 0], links[li, 1], links[li, 2]
        la, lb = track_label[a], track_label[b]
        if abs(d) == 1 and la >= 0 and lb == la + d:
            if dashed[la]:
                supported[b] = True
            if dashed[lb]:
                supported[a] = True
    for t in range(T):
        if track_label[t] >= 0 and not dashed[track_label[t]] and not supported[t]:
            track_label[t] = -1
            track_reason[t] = 5


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _candidate_of(coff, cand, t, k):
    """The candidate (index into the candidate arrays) of track t for stripe k, -1 if it has none."""
    for c in range(coff[t], coff[t + 1]):
        if cand[c] == k:
            return c
    return -1


@numba.njit(cache=True, error_model="numpy", nogil=True)
def own_agreement(t, c, roff, lit, sub_j, sub_f, c_sub, sub_beta, sub_z, prm, stripe, zlo, zhi, half_tol, buf_a,
                  buf_p):
    """(score, rows used): the code score of candidate ``c`` (stripe ``stripe``) of track t over all
    its sampled rows in range, however short the track (what :func:`code_scores` computes for a
    readable candidate: agreement over what a perfect observation would score)."""
    st = prm[stripe]
    dashed = st[3] > 0
    per = st[0]
    half_per, half_dash, phase, bmin, bmax = 0.5 * per, 0.5 * st[1] * per, st[2], st[4], st[5]
    n = 0
    for e in range(roff[t], roff[t + 1]):
        b = _row_value(sub_beta, c_sub, c, sub_j, sub_f, e)
        z = _row_value(sub_z, c_sub, c, sub_j, sub_f, e)
        if not (np.isfinite(b) and z >= zlo and z <= zhi):
            continue
        x = 0.0
        if b >= bmin and b <= bmax:
            if dashed:
                dd = half_dash - abs(py_mod(b - phase + half_per, per) - half_per)
                x = 1.0 / (1.0 + math.exp(-dd / half_tol))
            else:
                x = 1.0
        buf_a[n] = x if lit[e] else 1.0 - x
        buf_p[n] = max(x, 1.0 - x)
        n += 1
    if n == 0:
        return 0.0, 0
    return pairwise_sum(buf_a, 0, n) / max(pairwise_sum(buf_p, 0, n), 1e-12), n


@numba.njit(cache=True, error_model="numpy", nogil=True)
def _median_depth(t, c, roff, sub_j, sub_f, c_sub, sub_z, zlo, zhi, buf):
    """Median depth (mm) of candidate ``c`` of track t over its sampled rows in range (NaN if none)."""
    n = 0
    for e in range(roff[t], roff[t + 1]):
        z = _row_value(sub_z, c_sub, c, sub_j, sub_f, e)
        if z >= zlo and z <= zhi:
            buf[n] = z
            n += 1
    return finite_median(buf, n) if n else np.nan


@numba.njit(cache=True, error_model="numpy", nogil=True)
def neighbour_fill(sampled, roff, rows, u, lit, sub_j, sub_f, step, coff, cand, c_sub, sub_z, sub_beta, prm, zlo,
                   zhi, half_tol, depth_rel, min_shared, min_rows_used, min_score, prior, nearer_guard, track_label,
                   track_score, track_post, track_reason):
    """Identify the tracks their code cannot (too short to read, or ambiguous) from an identified
    neighbour: the stripe under which the track continues the neighbour's surface.

    For each such track next to an identified one along image rows (in at least ``min_shared``
    sampled rows), each of its candidates gives its depth in the shared rows; the one closest to the
    neighbour's depth (median relative difference) is proposed if it is 1 to 3 stripes from the
    neighbour's and within a third of the depth step that one stripe more or less would make (at
    least 0.005, at most ``depth_rel``): along a ray, the candidates' depths are a stripe step
    apart, so at most one can continue a surface. Neighbours on both sides must propose the same
    stripe. The track is then identified if its own dashes agree with the proposed stripe's code
    (:func:`own_agreement`, over at least ``min_rows_used`` rows, at least ``min_score``). The
    identities at the call are the neighbours (one round: those of the patches; the decoder calls it
    again for ``DecodeOptions.fill_rounds``, when the tracks filled before serve too).

    Parameters
    ----------
    sampled : (T,) bool; roff, rows, u, lit, sub_j, sub_f : see :func:`sample_tracks`; step : int
    coff, cand : see :func:`candidates`; c_sub, sub_z, sub_beta : see :func:`sub_geometry`
    prm : see :func:`element_states`; zlo, zhi : float — the hypotheses' depth range, mm
    half_tol : float; depth_rel : float; min_shared, min_rows_used : int; min_score : float
    prior : float — the probability that a track continues its neighbour's surface (and does not lie
        across an occlusion edge from it, where a code that happens to agree cannot tell)
    nearer_guard : bool — refuse the stripe when a candidate nearer by more than ``depth_rel / 3``
        (median depth over the track's rows in range) has dashes that agree too (``min_score``)
    track_label, track_score, track_post, track_reason : (T,) — written in place for the tracks
        identified here (reason 0, the posterior the smallest of their neighbours' times ``prior``)

    Returns
    -------
    via : (T,) bool — the tracks identified here
    """
    T = sampled.shape[0]
    ident = track_label >= 0
    open_ = np.zeros(T, np.bool_)
    for t in range(T):
        open_[t] = (sampled[t] and not ident[t] and coff[t + 1] > coff[t]
                    and (track_reason[t] == NO_STRIPE or track_reason[t] == 3))
    via = np.zeros(T, np.bool_)
    if not open_.any():
        return via
    mask = ident | open_
    right_of = _right_neighbours(mask, roff, rows, u, step)
    R = rows.shape[0]
    rec_w = np.empty(R, np.int64)
    rec_n = np.empty(R, np.int64)
    rec_ew = np.empty(R, np.int64)
    rec_en = np.empty(R, np.int64)
    n_rec = 0
    for a in range(T):
        if not mask[a]:
            continue
        for e in range(roff[a], roff[a + 1]):
            b = right_of[e]
            if b < 0:
                continue
            eb = roff[b] + (int(rows[e]) - int(rows[roff[b]])) // step
            if open_[a] and ident[b]:
                rec_w[n_rec], rec_n[n_rec], rec_ew[n_rec], rec_en[n_rec] = a, b, e, eb
                n_rec += 1
            elif open_[b] and ident[a]:
                rec_w[n_rec], rec_n[n_rec], rec_ew[n_rec], rec_en[n_rec] = b, a, eb, e
                n_rec += 1
    order = np.argsort(rec_w[:n_rec] * T + rec_n[:n_rec], kind="mergesort")
    prop = np.full(T, -1, np.int64)
    conflict = np.zeros(T, np.bool_)
    post = np.zeros(T)
    buf = np.empty(max(n_rec, 1))
    buf2 = np.empty(max(n_rec, 1))
    g0 = 0
    while g0 < n_rec:
        w, nb = rec_w[order[g0]], rec_n[order[g0]]
        g1 = g0
        while g1 < n_rec and rec_w[order[g1]] == w and rec_n[order[g1]] == nb:
            g1 += 1
        n = g1 - g0
        lab = track_label[nb]
        cn = _candidate_of(coff, cand, nb, lab)
        if n >= min_shared and cn >= 0:
            best, best_rel = -1, np.inf
            for c in range(coff[w], coff[w + 1]):
                for k in range(n):
                    q = order[g0 + k]
                    zn = _row_value(sub_z, c_sub, cn, sub_j, sub_f, rec_en[q])
                    buf[k] = abs(_row_value(sub_z, c_sub, c, sub_j, sub_f, rec_ew[q]) - zn) / zn
                rel = finite_median(buf, n)
                if rel < best_rel:
                    best, best_rel = c, rel
            if best >= 0 and 1 <= abs(cand[best] - lab) <= 3:
                k_best = cand[best]
                third = np.inf
                for dk in (-1, 1):
                    co = _candidate_of(coff, cand, w, k_best + dk)
                    if co < 0:
                        continue
                    for k in range(n):
                        ew = rec_ew[order[g0 + k]]
                        zb = _row_value(sub_z, c_sub, best, sub_j, sub_f, ew)
                        buf2[k] = abs(_row_value(sub_z, c_sub, co, sub_j, sub_f, ew) - zb) / zb
                    d3 = finite_median(buf2, n) / 3
                    if d3 < third:  # (False for NaN)
                        third = d3
                if third == np.inf:
                    tol = depth_rel / 3
                else:
                    tol = 0.005 if 0.005 > third else third
                    tol = tol if tol < depth_rel else depth_rel
                if best_rel <= tol:
                    if prop[w] < 0:
                        prop[w] = k_best
                        post[w] = track_post[nb]
                    elif prop[w] != k_best:
                        conflict[w] = True
                    else:
                        post[w] = min(post[w], track_post[nb])
        g0 = g1
    buf_a = np.empty(longest_span(roff))
    buf_p = np.empty(longest_span(roff))
    buf_z = np.empty(longest_span(roff))
    for w in range(T):
        if prop[w] < 0 or conflict[w]:
            continue
        c = _candidate_of(coff, cand, w, prop[w])
        sc, n_used = own_agreement(w, c, roff, lit, sub_j, sub_f, c_sub, sub_beta, sub_z, prm, prop[w], zlo, zhi,
                                   half_tol, buf_a, buf_p)
        if n_used >= min_rows_used and sc >= min_score and nearer_guard:
            # a nearer stripe whose dashes fit too: the track may lie on an object in front of
            # the neighbour's surface (an instrument), which continuity cannot tell
            zc = _median_depth(w, c, roff, sub_j, sub_f, c_sub, sub_z, zlo, zhi, buf_z)
            for c2 in range(coff[w], coff[w + 1]):
                if c2 == c:
                    continue
                z2 = _median_depth(w, c2, roff, sub_j, sub_f, c_sub, sub_z, zlo, zhi, buf_z)
                if not z2 < zc * (1.0 - depth_rel / 3):  # (False for NaN)
                    continue
                sc2, n2 = own_agreement(w, c2, roff, lit, sub_j, sub_f, c_sub, sub_beta, sub_z, prm, cand[c2], zlo,
                                        zhi, half_tol, buf_a, buf_p)
                if n2 >= min_rows_used and sc2 >= min_score:
                    sc = -1.0
                    break
        if n_used >= min_rows_used and sc >= min_score:
            track_label[w] = prop[w]
            track_score[w] = sc
            track_post[w] = post[w] * prior
            track_reason[w] = 0
            via[w] = True
    return via


@numba.njit(cache=True, error_model="numpy", nogil=True)
def segment_steps(uv, tidx, toff, roff, rows, sub_j, sub_f, coff, cand, c_sub, sub_beta, prm, track_label,
                  half_tol):
    """Per peak of an identified dashed track, the exp argument of the soft dash step of its
    stripe at the peak's row (beta interpolated along the track); 0 elsewhere.

    Parameters
    ----------
    uv, tidx, toff : see :func:`sample_tracks`; roff, rows, sub_j, sub_f : see :func:`sample_tracks`
    coff, cand : see :func:`candidates`; c_sub, sub_beta : see :func:`sub_geometry`; prm : see
        :func:`element_states`
    track_label : (T,) int32 — identified stripe of each track, -1 if none
    half_tol : float — half the width (beta) of the soft step at a dash end

    Returns
    -------
    step_arg : (P,) float64
    on_dash : (T,) bool — the identified dashed tracks
    """
    T = track_label.shape[0]
    step_arg = np.zeros(uv.shape[0])
    on_dash = np.zeros(T, np.bool_)
    max_m = longest_span(roff)
    max_n = longest_span(toff)
    row_beta = np.empty(max_m)
    v = np.empty(max_n)
    b = np.empty(max_n)
    for t in range(T):
        k = track_label[t]
        if k < 0 or not prm[k, 3] > 0:
            continue
        on_dash[t] = True
        # (among all its candidates: a track identified from a neighbour has no kept ones)
        c = _candidate_of(coff, cand, t, k)
        lo, m = roff[t], roff[t + 1] - roff[t]
        for i in range(m):
            row_beta[i] = _at_row(sub_beta, c_sub[c], sub_j[lo + i], sub_f[lo + i])
        s, n = toff[t], toff[t + 1] - toff[t]
        for i in range(n):
            v[i] = uv[tidx[s + i], 1]
        interp_increasing(v, n, rows[lo:lo + m], row_beta, m, b)
        per, duty, phase = prm[k, 0], prm[k, 1], prm[k, 2]
        for i in range(n):  # vectorises (the scatter in a loop of its own)
            d = 0.5 * duty * per - abs(py_mod(b[i] - phase + 0.5 * per, per) - 0.5 * per)
            b[i] = -d / half_tol
        for i in range(n):
            step_arg[tidx[s + i]] = b[i]
    return step_arg, on_dash


@numba.njit(cache=True, error_model="numpy", nogil=True)
def point_outputs(odds, tidx, toff, segment, on_dash, track_label, track_score, track_post, track_reason, ids):
    """Per peak: stripe index and id (``ids``: (n_stripes,) int32, the pattern's stripe ids),
    confidence and reason.

    The confidence is the track's posterior times its code score, times (on identified dashed
    tracks) its segment's agreement: the mean predicted probability of being lit (1 / (1 + odds))
    over the segment's peaks over 0.9 (what a correct dash scores), clipped to [0, 1].

    Parameters
    ----------
    odds : (P,) float64 — the exp of :func:`segment_steps`' ``step_arg``; on_dash : (T,) bool
    tidx, toff : see :func:`sample_tracks`; segment : (P,) int32 — each peak's segment
    track_label, track_score, track_post, track_reason : (T,) — see :func:`identify_patches`

    Returns
    -------
    stripe, stripe_id : (P,) int32 (-1: not identified); confidence : (P,) float64; reason : (P,) int8
    """
    P = segment.shape[0]
    stripe = np.full(P, -1, np.int32)
    stripe_id = np.full(P, -1, np.int32)
    conf = np.zeros(P)
    reason = np.full(P, 6, np.int8)
    T = track_label.shape[0]
    if P == 0:
        return stripe, stripe_id, conf, reason
    s_lo, s_hi = segment.min(), segment.max()
    seg_sum = np.zeros(s_hi - s_lo + 1)
    seg_cnt = np.zeros(s_hi - s_lo + 1, np.int64)
    # (the peak and segment indices unsigned: see the module docstring)
    for t in range(T):
        for i in range(toff[t], toff[t + 1]):
            reason[uidx(tidx[i])] = track_reason[t]
        if track_label[t] < 0:
            continue
        w = track_post[t] * track_score[t]
        if not on_dash[t]:
            for i in range(toff[t], toff[t + 1]):
                p = uidx(tidx[i])
                stripe[p] = track_label[t]
                stripe_id[p] = ids[track_label[t]]
                conf[p] = w * 1.0
            continue
        for i in range(toff[t], toff[t + 1]):
            g = uidx(segment[uidx(tidx[i])] - s_lo)
            seg_sum[g] = 0.0
            seg_cnt[g] = 0
        for i in range(toff[t], toff[t + 1]):
            p = uidx(tidx[i])
            g = uidx(segment[p] - s_lo)
            seg_sum[g] += 1.0 / (1.0 + odds[p])
            seg_cnt[g] += 1
        for i in range(toff[t], toff[t + 1]):
            p = uidx(tidx[i])
            g = uidx(segment[p] - s_lo)
            agree = (seg_sum[g] / seg_cnt[g]) / 0.9  # a correct dash scores about 0.9 or more
            agree = 0.0 if agree < 0.0 else (1.0 if agree > 1.0 else agree)
            stripe[p] = track_label[t]
            stripe_id[p] = ids[track_label[t]]
            conf[p] = w * agree
    return stripe, stripe_id, conf, reason
