"""The laser line detector in plain NumPy: what the kernels of :mod:`endo3d.detect._kernels` compute.

This is the reference the Numba kernels are tested against (``tests/detect/test_detect_reference.py``:
every output compared on small rendered frames and hand-made arrays). It is slow (~50 ms for a
320 x 180 frame, row by row in Python, against ~0.5 ms for the kernels) and meant to be read:
change a step here first, then in the kernels, and keep the two equal. It does not import the
kernels; it uses the detector's non-kernel helpers (:mod:`endo3d.detect.line`: the channel
weights, the kernel taps, the clutter level, the realised scatter). The stripe detector
(:mod:`endo3d.detect.stripes`) does not call these kernels (its compiled helpers live in its own
module); its reference is :mod:`endo3d.detect.stripes_reference`.

Conventions: images are (rows, cols) arrays (``(H, W, C)`` with channels); a point is (u, v) =
(column, row), px. The detector's scan axis is the rows (the line crosses each row once; the
``cols`` case is the same code on the transposed image). The signal is float32 where the kernels
compute it in float32 (the per-pixel signal, the smoothing along the line, the share of clipped
samples), so that those values agree to the last bit; everything after that is float64.

The steps, and the kernel each function mirrors:

1. the coarse pass: every ``step``-th pair of rows binned 2 x 2, its strongest ridge, the
   strongest one away from it and the frame's noise (:func:`coarse_pass` mirrors
   ``_kernels.coarse_pass`` with its helpers ``_coarse_row``, ``_trimmed_mean``, ``_ridge_max`` and
   ``_max_outside``);
2. the coarse peaks that are not much weaker than their neighbours (:func:`local_median`,
   ``_kernels.local_median``) and that lie on a track (:func:`coarse_track`,
   ``_kernels.coarse_track``);
3. each row's search window from the coarse track (:func:`row_windows`, ``_kernels.row_windows``);
4. the fine pass, row by row (:func:`fine_pass`, ``_kernels.fine_pass`` and ``_fine_rows``): the
   smoothing along the line (:func:`smooth_along`, ``_smooth_row``), the share of clipped samples
   (:func:`clipped_share`, ``_sat_row``), the local baseline (:func:`side_means`, ``_side_means``),
   the tests of the row, and the centre: centre of gravity, 3-point Gaussian or parabola, Steger's
   point (:func:`steger_point`, ``_steger``) with one Newton step (:func:`newton_refine`,
   ``_newton_refine``), or for a clipped peak a Gaussian on its flanks (:func:`flank_fit`,
   ``_flank_fit``); and the raw row's centre by the same method (:func:`raw_offset`,
   ``_raw_offset``);
5. along the line: weak peaks dropped, the uncertainty, the continuity check and the confidence
   (:func:`finish`, ``_kernels.finish``).

:func:`detect_line` runs the five steps as :func:`endo3d.detect.line.detect_line` does, with its
arguments and its result.

One place where the kernels' result depends on how they lay out their work, which this module
reproduces (see :func:`fine_pass`): with no smoothing along the line (``smooth_along_px=0``), the
tests on the raw rows v-1..v+1 see only the rows of the kernel's block of 64 rows. Steger's and the parabola's estimates need columns on either side of the peak; within
a few pixels of the row's evaluated range (the image's left or right edge) they fail, and the row
falls back to the middle of its half-level crossings (until 2026-12-20 the kernels read stale
buffer contents there).

Examples
--------
A synthetic red line at u = 40.3, found by the reference:

>>> from endo3d.detect.line import laser_weights_from_wavelength
>>> H, W = 48, 80
>>> prof = 180.0 * np.exp(-0.5 * ((np.arange(W) - 40.3) / 1.5) ** 2)
>>> img = np.zeros((H, W, 3), np.float32) + np.array([12.0, 8.0, 7.0], np.float32)
>>> img[..., 0] += prof
>>> det = detect_line(np.round(img).astype(np.uint8), laser_weights_from_wavelength(650.0))
>>> int(det.valid().sum()) > 40, bool(abs(np.nanmedian(det.uv[:, 0]) - 40.3) < 0.05)
(True, True)
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from endo3d.detect.line import (_FWHM, _SIGMA_FLOOR_PX, _SIGMA_GAIN, _SPECKLE_ROWS, LineDetection,
                                LineDetectOptions, _default_saturation, _kernel_set, clutter_level,
                                estimate_ambient_share, realised_scatter_px, search_columns, signal_coefficients)

# method codes (the order of line.METHODS) and reason codes (line.REASONS), as the kernels number them
STEGER, GAUSSIAN, PARABOLIC, COG = 0, 1, 2, 3
OK, NO_PEAK, TOO_WIDE, NOT_LASER, LOW_SNR, AMBIGUOUS = 0, 1, 2, 3, 4, 5
_METHOD_CODE = {"steger": STEGER, "gaussian": GAUSSIAN, "parabolic": PARABOLIC, "cog": COG}
#: what the kernels write for "no score" (they run with fastmath, which assumes no infinities)
NONE_SCORE = float(np.float32(-3.0e38))
#: rows per block of the kernels' fine pass (it matters only with no smoothing along the line)
BLOCK_ROWS = 64

#: The fine pass's outputs per row (H,), named as the kernels' ``RowOutputs``: centre u (px, NaN if
#: none), FWHM (px), peak above the local baseline, SNR, raw-row offset (px), reason (int8), clipped
#: (uint8).
FineRows = namedtuple("FineRows", "u width peak snr draw reason clipped")


# ---------------------------------------------------------------------- signal
def signal(img: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """(H, W) float32 weighted sum of the channels of ``img`` (H, W, C), C = 1 or 3.

    ``coef`` (3,): the channel weights (only the first is used for a grey image). Computed in
    float32 in the kernels' order, ``(c0 x0 + c1 x1) + c2 x2``, so the values agree to the bit.
    """
    x = img.astype(np.float32)
    c = np.asarray(coef, np.float64).astype(np.float32)
    if x.shape[2] == 3:
        return c[0] * x[..., 0] + c[1] * x[..., 1] + c[2] * x[..., 2]
    return c[0] * x[..., 0]


def _seq_dot(w, x) -> float:
    """sum_m w[m] x[m], added in index order in float64 (the kernels' order: no rounding differs)."""
    s = 0.0
    for a, b in zip(np.asarray(w, np.float64).tolist(), np.asarray(x, np.float64).tolist()):
        s += a * b
    return s


# ---------------------------------------------------------------------- coarse pass
def coarse_pass(img: np.ndarray, white: np.ndarray | None, p: np.ndarray, pw: np.ndarray, c0: int, c1: int,
                step: int, dbin: int, excl: int, n: int):
    """The coarse pass: per scan row ``step // 2 + i * step`` (i < n), its strongest ridge.

    Parameters
    ----------
    img : (H, W, C) array
        The frame (C = 1 or 3), any dtype the detector takes.
    white : (H, W, C) array or None
        The white frame; its signal (weights ``pw``) is taken out of the bins.
    p, pw : (3,) float
        Channel weights of the laser signal and of the white frame's share.
    c0, c1 : int
        Columns searched, [c0, c1).
    step, dbin, excl : int
        Row step, ridge distance (bins) and half-width (bins) of what is excluded around the best
        ridge when the second best is taken.
    n : int
        Number of coarse rows.

    Returns
    -------
    v : (n,) int64
        Row of each coarse row (the upper of its pair; clipped to the last row).
    u : (n,) float64
        Column (px) of the best ridge's bin centre, NaN when the row is too short for a ridge.
    score, second : (n,) float64
        The best ridge score, and the best score more than ``excl`` bins from it (:data:`NONE_SCORE`
        where there is none).
    noise : float
        Per-pixel noise of the signal: 0.92 times the median, over every 4th coarse row, of the
        mean |difference| of adjacent pixels below 3 times that mean (the line's flanks trimmed).
    """
    H = img.shape[0]
    nb = (c1 - c0) // 2
    S = signal(img, p)
    Sw = signal(white, pw) if white is not None else None
    v = np.minimum(step // 2 + step * np.arange(n, dtype=np.int64), H - 1)
    v2 = np.minimum(v + 1, H - 1)
    u = np.full(n, np.nan)
    score = np.full(n, NONE_SCORE)
    second = np.full(n, NONE_SCORE)
    row_noise = []
    q = np.float32(0.25)
    for i in range(n):
        a = S[v[i], c0:c0 + 2 * nb]
        b = S[v2[i], c0:c0 + 2 * nb]
        # 2 x 2 bins (float32, the kernels' order of the four terms)
        bins = q * (((a[0::2] + a[1::2]) + b[0::2]) + b[1::2])
        if Sw is not None:
            wa, wb = Sw[v[i], c0:c0 + 2 * nb], Sw[v2[i], c0:c0 + 2 * nb]
            bins = bins - q * (((wa[0::2] + wa[1::2]) + wb[0::2]) + wb[1::2])
        if i % 4 == 0:
            # |difference| of the two pixels of each bin in the upper row (of the frame alone)
            d = np.abs(a[1::2] - a[0::2]).astype(np.float64)
            m1 = d.mean() if d.size else 0.0
            keep = d < 3.0 * m1
            row_noise.append(d[keep].mean() if keep.any() else 0.0)
        ns = nb - 2 * dbin
        if ns <= 0:
            continue
        # ridge score: the bin minus the larger of the bins dbin away on either side
        sc = bins[dbin:dbin + ns] - np.maximum(bins[:ns], bins[2 * dbin:2 * dbin + ns])
        j = int(np.argmax(sc))  # the first of equal maxima
        u[i] = c0 + 2 * (j + dbin) + 0.5
        score[i] = float(sc[j])
        far = np.abs(np.arange(ns) - j) > excl
        if far.any():
            second[i] = float(sc[far].max())
    # |d| of N(0, 2 sigma^2) has mean 1.128 sigma; the trim keeps ~98 % of it
    noise = 0.92 * float(np.median(row_noise)) if n > 0 else 0.0
    return v, u, score, second, noise


def local_median(x: np.ndarray, ok: np.ndarray, half: int) -> np.ndarray:
    """(n,) median of ``x`` over the ``ok`` entries within +-``half`` of each entry (0 where none)."""
    n = x.shape[0]
    out = np.zeros(n)
    for i in range(n):
        sel = slice(max(i - half, 0), min(i + half + 1, n))
        vals = x[sel][ok[sel]]
        out[i] = np.median(vals) if vals.size else 0.0
    return out


def coarse_track(v: np.ndarray, u: np.ndarray, ok: np.ndarray, seed: np.ndarray, max_span: float,
                 min_extent: float, max_skip: int) -> np.ndarray:
    """(n,) bool: the ``ok`` coarse peaks on a track whose ``seed`` peaks span ``min_extent`` rows.

    Each accepted peak links to the nearest following accepted peak that is at most ``1 + max_skip``
    coarse rows on and at most ``max_span`` px away in u; following the links gives the tracks (a
    peak with several predecessors joins their tracks). ``v`` (n,) int: the coarse rows' rows.
    (The same rule as :func:`endo3d.detect.line.coarse_track`, seeds given.)
    """
    idx = np.nonzero(ok)[0]
    out = np.zeros(ok.shape[0], bool)
    m = idx.size
    if m < 2:
        return out
    # the links: for each accepted peak a, the first of the next max_skip + 1 accepted peaks that is
    # close enough in rows and in u (the accepted peaks are in row order)
    a = np.arange(m)[:, None]
    b = a + np.arange(1, max_skip + 2)[None, :]
    inside = b < m
    bb = np.minimum(b, m - 1)
    near = inside & (idx[bb] - idx[a] <= 1 + max_skip) & (np.abs(u[idx[bb]] - u[idx[a]]) <= max_span)
    nxt = np.where(near.any(axis=1), bb[np.arange(m), np.argmax(near, axis=1)], -1)
    # each peak's track: the last peak its chain of links reaches (pointer jumping; links go forward)
    track = np.where(nxt >= 0, nxt, np.arange(m))
    while True:
        jumped = track[track]
        if np.array_equal(jumped, track):
            break
        track = jumped
    for t in np.unique(track):
        members = idx[track == t]
        seeded = v[members[seed[members]]]
        if seeded.size and seeded.max() - seeded.min() >= min_extent:
            out[members] = True
    return out


def row_windows(H: int, W: int, cv: np.ndarray, cu: np.ndarray, ok: np.ndarray, score: np.ndarray, half: int,
                max_span: float) -> tuple[np.ndarray, np.ndarray]:
    """Per image row (H,), the column window [lo, hi] (int64) to search; lo > hi: none.

    The window spans the ``ok`` coarse peaks ``cu`` of the coarse rows ``cv`` just above (at or
    above) and below the row, +- ``half`` px; when neither is ok, the next ones out (up to two
    levels). Peaks farther apart than ``max_span`` px are not one line: the best-scoring one alone
    is taken. Clipped to the image's columns [0, W - 1].
    """
    n = cv.shape[0]
    lo = np.ones(H, np.int64)
    hi = np.zeros(H, np.int64)
    for v in range(H):
        above = np.nonzero(cv <= v)[0]
        i0 = int(above[-1]) if above.size else -1
        picked = []
        for level in range(3):
            picked = [i for i in (i0 - level, i0 + 1 + level) if 0 <= i < n and ok[i]]
            if picked:
                break
        if not picked:
            continue
        us = cu[picked]
        umin, umax = us.min(), us.max()
        if umax - umin > max_span:
            # the first of equal best scores, in the order (above, below), level by level
            umin = umax = cu[picked[int(np.argmax(score[picked]))]]
        lo[v] = max(int(math.floor(umin)) - half, 0)
        hi[v] = min(int(math.ceil(umax)) + half, W - 1)
    return lo, hi


# ---------------------------------------------------------------------- fine pass: row helpers
def _truncated_taps(ga: np.ndarray, v: int, H: int) -> tuple[int, np.float32]:
    """(Kv, 1 / sum of the taps used): the along-line kernel truncated symmetrically at the
    image's ends (so that the smoothing stays unbiased on a slanted line); the sum in float32, in
    order, as the kernels add it."""
    Ka = (ga.shape[0] - 1) // 2
    Kv = min(Ka, v, H - 1 - v)
    wsum = np.float32(0.0)
    for k in range(-Kv, Kv + 1):
        wsum += np.float32(ga[k + Ka])
    return Kv, np.float32(1.0) / wsum


def smooth_along(S: np.ndarray, v: int, ga: np.ndarray) -> np.ndarray:
    """(W,) float32: row ``v`` of the signal ``S`` (H, W) smoothed along the line by ``ga``.

    ``ga`` (2 Ka + 1,) float32: the along-line Gaussian; near the image's first and last rows it
    is truncated to the same reach on both sides and renormalised. Mirrors ``_smooth_row`` (the
    same float32 sum, tap by tap).
    """
    Ka = (ga.shape[0] - 1) // 2
    Kv, inv = _truncated_taps(ga, v, S.shape[0])
    out = np.zeros(S.shape[1], np.float32)
    for k in range(-Kv, Kv + 1):
        out += (np.float32(ga[k + Ka]) * inv) * S[v + k]
    return out


def clipped_share(flags: np.ndarray, v: int, ga: np.ndarray) -> np.ndarray:
    """(W,) float32: per column of row ``v``, the share of the smoothing weight (:func:`smooth_along`)
    that falls on clipped raw samples (``flags`` (H, W) > 0). Mirrors ``_sat_row``."""
    Ka = (ga.shape[0] - 1) // 2
    Kv, inv = _truncated_taps(ga, v, flags.shape[0])
    out = np.zeros(flags.shape[1], np.float32)
    for k in range(-Kv, Kv + 1):
        out += (np.float32(ga[k + Ka]) * inv) * (flags[v + k] > 0).astype(np.float32)
    return out


def side_means(row: np.ndarray, lref: int, rref: int, b0: int, b1: int, wl: int, wh: int) -> tuple[float, float]:
    """Means (float64) of ``row`` (indexed by column) over columns lref-b1..lref-b0 (left) and
    rref+b0..rref+b1 (right), within [wl, wh]: the local baseline's two sides. A missing side
    takes the other's mean; (NaN, NaN) when both are missing. Mirrors ``_side_means``."""
    d = np.arange(b0, b1 + 1)
    left = [float(row[lref - x]) for x in d if lref - x >= wl]
    right = [float(row[rref + x]) for x in d if rref + x <= wh]
    # sums in the kernels' order (d = b0..b1), so that the means agree to the bit
    ml = sum_in_order(left) / len(left) if left else math.nan
    mr = sum_in_order(right) / len(right) if right else math.nan
    if not left and not right:
        return math.nan, math.nan
    if not left:
        return mr, mr
    if not right:
        return ml, ml
    return ml, mr


def sum_in_order(x) -> float:
    """Sum of the numbers ``x``, added one by one from the first (not pairwise, not compensated)."""
    s = 0.0
    for t in x:
        s += float(t)
    return s


def flank_fit(y: np.ndarray, share: np.ndarray, wl: int, wh: int, k: int, xl: float, xr: float, A: float,
              line_sigma: float) -> float:
    """Centre (px) of a clipped peak: a Gaussian fitted to its unclipped flanks; NaN if none fits.

    A parabola in u is fitted to log y by least squares with weights y^2, over the columns within
    2.5 line sigmas (+1) of the half-level crossings ``xl``, ``xr`` (and within [wl, wh]), leaving
    out the columns with more than 10 % clipped weight (``share``) or below 8 % of the peak ``A``.
    It needs samples on both sides of the peak column ``k`` and a width within 0.4 - 2.5 line
    sigmas, and a centre within [xl, xr]. ``y`` (W,): the row above its baseline. Mirrors
    ``_flank_fit``.
    """
    reach = int(math.ceil(2.5 * line_sigma)) + 1
    cols = [u for u in range(max(int(math.floor(xl)) - reach, wl), min(int(math.ceil(xr)) + reach, wh) + 1)
            if not share[u] > 0.1 and not y[u] < 0.08 * A]
    if not any(u < k for u in cols) or not any(u >= k for u in cols) or len(cols) < 3:
        return math.nan
    # log y = c0 + c1 x + c2 x^2 with weights y^2 (least squares on rows scaled by y); the kernel
    # solves the same normal equations by Cramer's rule, so the centres agree to rounding
    yc = y[cols].astype(np.float64)
    x = np.asarray(cols, np.float64) - k
    V = np.vander(x, 3, increasing=True)
    (c0, c1, c2), _, rank, _ = np.linalg.lstsq(V * yc[:, None], np.log(yc) * yc, rcond=None)
    if rank < 3:
        return math.nan
    if not c2 < 0:
        return math.nan
    sig = math.sqrt(-0.5 / c2)
    if sig > 2.5 * line_sigma or sig < 0.4 * line_sigma:
        return math.nan
    uc = k - 0.5 * c1 / c2
    return uc if xl <= uc <= xr else math.nan


def steger_point(S: np.ndarray, sm: np.ndarray, v: int, k: int, slope: float, kernels, wl: int, wh: int) -> float:
    """Steger's sub-pixel line point near the peak column ``k`` of row ``v``, intersected with the row.

    At the pixels k-1, k, k+1: the gradient (r_u, r_v) and Hessian of the signal smoothed along the
    line (``kernels.ga1``, ``ga2``: the along-line Gaussian's derivatives, on the raw rows ``S``)
    and across it (``gs0``, ``gs1``, ``gs2`` on the smoothed row ``sm``, and on the v derivatives).
    The normal n is the eigenvector of the most negative eigenvalue; the line point p + t n,
    t = -(n . grad) / (n^T H n), belongs to the pixel when |t n_u|, |t n_v| <= 0.5; the line
    through it meets the row at u = p_u + t / n_u. Of the pixels that hold their point, the one
    with the strongest curvature wins; when none does, the 1D Newton step from k (r_uu < 0), else
    NaN. The baseline's ``slope`` is taken out of r_u. Mirrors ``_steger``; NaN (the caller's
    fallback) when the columns it needs, k-1-Rs..k+1+Rs, leave [wl, wh].
    """
    ga1, ga2, gs0, gs1, gs2 = kernels.ga1, kernels.ga2, kernels.gs0, kernels.gs1, kernels.gs2
    Ka = (ga1.shape[0] - 1) // 2
    Rs = (gs0.shape[0] - 1) // 2
    H = S.shape[0]
    c_lo, c_hi = k - 1 - Rs, k + 1 + Rs
    if c_lo < wl or c_hi > wh:
        return math.nan
    # v derivatives of the raw rows at columns c_lo..c_hi (the along-line kernel truncated at the ends,
    # not renormalised: a derivative kernel)
    Kv = min(Ka, v, H - 1 - v)
    dv = np.zeros(c_hi - c_lo + 1)
    dvv = np.zeros(c_hi - c_lo + 1)
    for kk in range(-Kv, Kv + 1):
        r = S[v + kk, c_lo:c_hi + 1].astype(np.float64)
        dv += ga1[kk + Ka] * r
        dvv += ga2[kk + Ka] * r
    best_u, best_l, fallback = math.nan, 0.0, math.nan
    for j in range(k - 1, k + 2):
        across = sm[j - Rs:j + Rs + 1]
        at = slice(j - Rs - c_lo, j + Rs + 1 - c_lo)
        ru = _seq_dot(gs1, across) - slope
        ruu = _seq_dot(gs2, across)
        rv = _seq_dot(gs0, dv[at])
        rvv = _seq_dot(gs0, dvv[at])
        ruv = _seq_dot(gs1, dv[at])
        if j == k and ruu < 0:
            fallback = j - ru / ruu
        # the most negative eigenvalue of [[ruu, ruv], [ruv, rvv]] and its eigenvector
        tr, df = 0.5 * (ruu + rvv), 0.5 * (ruu - rvv)
        lam = tr - math.sqrt(df * df + ruv * ruv)
        if not lam < 0:
            continue
        # of the two forms of the eigenvector, the longer one (the other may vanish)
        ax, ay = ruv, lam - ruu
        bx, by = lam - rvv, ruv
        nu, nv = (ax, ay) if ax * ax + ay * ay >= bx * bx + by * by else (bx, by)
        nrm = math.sqrt(nu * nu + nv * nv)
        nu, nv = (1.0, 0.0) if nrm == 0 else (nu / nrm, nv / nrm)
        if abs(nu) < 0.5:
            continue  # the line runs along the row here: not this axis' case
        den = ruu * nu * nu + 2.0 * ruv * nu * nv + rvv * nv * nv
        if den >= 0:
            continue
        t = -(ru * nu + rv * nv) / den
        if abs(t * nu) <= 0.5 + 1e-9 and abs(t * nv) <= 0.5 + 1e-9 and -lam > best_l:
            best_l, best_u = -lam, j + t / nu
    return best_u if best_u == best_u else fallback


def newton_refine(sm: np.ndarray, uc: float, wl: int, wh: int, slope: float, tab1: np.ndarray,
                  tab2: np.ndarray) -> float:
    """One Newton step along u from ``uc`` on the row's continuous Gaussian interpolant.

    F(x) = sum_m sm[m] G(x - m); ``tab1``, ``tab2`` (nt, 2 Rs + 1) hold G' and G'' at nt shifts in
    [-0.5, 0.5] about a pixel. The step starts from the tabulated shift nearest ``uc`` (less the
    baseline's ``slope`` from F'). ``uc`` unchanged when the row lacks the columns, F'' >= 0 or the
    step is longer than 0.5 px. Mirrors ``_newton_refine``.
    """
    nt, nm = tab1.shape
    Rs = (nm - 1) // 2
    j = int(math.floor(uc + 0.5))
    if j - Rs < wl or j + Rs > wh:
        return uc
    i = min(max(int(math.floor((uc - j + 0.5) * (nt - 1) + 0.5)), 0), nt - 1)
    x = j - 0.5 + i / (nt - 1)
    row = sm[j - Rs:j + Rs + 1]
    f1 = _seq_dot(tab1[i], row) - slope
    f2 = _seq_dot(tab2[i], row)
    if not f2 < 0:
        return uc
    xn = x - f1 / f2
    return uc if abs(xn - uc) > 0.5 else xn


def raw_offset(raw: np.ndarray, wl: int, wh: int, uc: float, xlb: float, xrb: float, rbl: float, rbr: float,
               method: int, clipped: bool, cog_half: float, gs1: np.ndarray, gs2: np.ndarray) -> float:
    """Offset (px) from ``uc`` of the centre of the raw (unsmoothed) row ``raw`` (W,), by the method.

    The raw row's baseline runs through (xlb, rbl) and (xrb, rbr). A clipped peak, and the COG
    method, take the centre of gravity over uc +- ``cog_half``; Steger the 1D Newton step from the
    nearest pixel; the parabola and the Gaussian their 3-point fits (the parabola on the profile
    smoothed by [1, 2, 1] / 4; the Gaussian falls back to a parabola where a sample is <= 0).
    Clipped to +-``cog_half``; a failed estimate gives +``cog_half``. Mirrors ``_raw_offset``.
    """
    bsl = (rbr - rbl) / (xrb - xlb)
    base0 = rbl - bsl * xlb

    def yr(u: int) -> float:  # the raw row above its baseline
        return float(raw[u]) - (base0 + bsl * u)

    j = int(math.floor(uc + 0.5))
    d = math.nan
    if method == COG or clipped:
        a0, a1 = uc - cog_half, uc + cog_half
        sw = swx = 0.0
        for u in range(int(math.floor(a0 + 0.5)), int(math.ceil(a1 - 0.5)) + 1):
            wgt = min(u + 0.5, a1) - max(u - 0.5, a0)  # the share of the pixel within the window
            if wl <= u <= wh and wgt > 0:
                sw += wgt * yr(u)
                swx += wgt * yr(u) * (u - uc)
        if sw > 0:
            d = swx / sw
    elif method == STEGER:
        Rs = (gs1.shape[0] - 1) // 2
        if j - Rs >= wl and j + Rs <= wh:
            ru = _seq_dot(gs1, raw[j - Rs:j + Rs + 1]) - bsl
            ruu = _seq_dot(gs2, raw[j - Rs:j + Rs + 1])
            if ruu < 0:
                d = j - ru / ruu - uc
    elif j - 3 >= wl and j + 3 <= wh:
        ym, y0, yp = yr(j - 1), yr(j), yr(j + 1)
        if method == PARABOLIC:
            ymm, ypp = yr(j - 2), yr(j + 2)
            ym, y0, yp = (0.25 * ymm + 0.5 * ym + 0.25 * y0, 0.25 * ym + 0.5 * y0 + 0.25 * yp,
                          0.25 * y0 + 0.5 * yp + 0.25 * ypp)
        elif ym > 0 and y0 > 0 and yp > 0:
            ym, y0, yp = math.log(ym), math.log(y0), math.log(yp)
        den = ym - 2.0 * y0 + yp
        if den < 0:
            d = j + 0.5 * (ym - yp) / den - uc
    if not d == d:
        return cog_half
    return min(max(d, -cog_half), cog_half)


def _centre(method: int, y: np.ndarray, k: int, wl: int, wh: int, cog_half: float) -> float:
    """Sub-pixel centre (px) of the peak at column ``k`` of ``y`` (the row above its baseline) by
    the COG, 3-point Gaussian or parabolic method; NaN where the method fails."""
    if method == PARABOLIC:
        if k - 2 < wl or k + 2 > wh:
            return math.nan  # its columns leave the evaluated range
        # on the profile smoothed by [1, 2, 1] / 4 across: less bias on a Gaussian of sigma 1.5 px
        ym = 0.25 * y[k - 2] + 0.5 * y[k - 1] + 0.25 * y[k]
        y0 = 0.25 * y[k - 1] + 0.5 * y[k] + 0.25 * y[k + 1]
        yp = 0.25 * y[k] + 0.5 * y[k + 1] + 0.25 * y[k + 2]
        den = ym - 2.0 * y0 + yp
        return k + 0.5 * (ym - yp) / den if den < 0 else math.nan
    if method == GAUSSIAN:
        ym, y0, yp = y[k - 1], y[k], y[k + 1]
        if ym > 0 and yp > 0 and y0 > 0:
            lm, l0, lp = math.log(ym), math.log(y0), math.log(yp)
            den = lm - 2.0 * l0 + lp
            if den < 0:
                return k + 0.5 * (lm - lp) / den
        # a sample <= 0, or no maximum of the log: the plain parabola
        den = ym - 2.0 * y0 + yp
        return k + 0.5 * (ym - yp) / den if den < 0 else math.nan
    # COG: over c +- cog_half (edge pixels by their share), three times from the peak column
    c = float(k)
    for _ in range(3):
        a0, a1 = c - cog_half, c + cog_half
        sw = swx = 0.0
        for u in range(int(math.floor(a0 + 0.5)), int(math.ceil(a1 - 0.5)) + 1):
            wgt = min(u + 0.5, a1) - max(u - 0.5, a0)
            if wl <= u <= wh and wgt > 0:
                sw += y[u] * wgt
                swx += y[u] * wgt * u
        if sw <= 0:
            break
        cn = swx / sw
        if abs(cn - k) > 2.0:
            break
        c = cn
    return c


# ---------------------------------------------------------------------- fine pass
def fine_pass(img: np.ndarray, white: np.ndarray | None, colour, sat_level: float, lo: np.ndarray, hi: np.ndarray,
              margin: int, kernels, settings) -> FineRows:
    """The fine pass: the sub-pixel line centre of every row within its window [lo[v], hi[v]].

    Parameters
    ----------
    img, white : (H, W, C) arrays (C = 1 or 3); ``white`` None without a white frame
    colour
        The channel weights, with attributes ``p`` (laser signal), ``cw`` (plain signal), ``pw``,
        ``qw`` (the white frame's share of each), (3,) float (``_kernels.FineColour``).
    sat_level : float
        Raw value from which a channel counts as clipped.
    lo, hi : (H,) int
        Each row's search window (lo > hi: none).
    margin : int
        Columns around the peak that the baseline and the estimators use (px).
    kernels
        The smoothing and derivative taps ``ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2``
        (``_kernels.FineKernels``; see :func:`endo3d.detect.line._kernel_set`).
    settings
        ``method, line_sigma, min_snr, noise_px, max_width_fwhm, min_purity, ambiguity_ratio,
        cog_half`` (``_kernels.FineSettings``; px and signal units).

    Returns
    -------
    FineRows
        Per row (H,): u, width, peak, snr, draw (float64, NaN where not reached), reason (int8),
        clipped (uint8), as ``_kernels.fine_pass`` fills them.

    Notes
    -----
    Per row, in order (the first test that fails sets the reason): the largest local maximum of
    the smoothed signal in the window (else reason 1); for a clipped peak, its plateau (wider than
    the widest line: reason 3 if mostly clipped in all channels, else 2); the baseline from both
    sides; the SNR (too low: reason 3 if the plain signal has a clear peak or a clipped column
    there, 4 if above half the threshold, else 1); clipped samples on the baseline's sides (3 or
    2); a baseline step larger than the peak (5); the laser colour of the peak (3); the half-level
    crossings (none: 2) and the width (2); the centre; the line in the raw rows themselves (1); and
    a competing peak (5).

    The kernels work in blocks of 64 rows with ``Ka`` rows of halo; the tests on the raw rows
    v-1..v+1 see only the block's rows, which matters only when ``Ka`` = 0 (no smoothing along
    the line): then rows 63 and 64, 127 and 128, ... miss their neighbour across the block's edge.
    Reproduced here.
    """
    nch = img.shape[2]
    H, W = img.shape[:2]
    ga = kernels.ga
    Ka = (ga.shape[0] - 1) // 2
    st = settings
    # the raw signals: the laser signal S (grey suppressed), the plain laser amplitude R, clipped flags
    if nch == 3:
        S, R = signal(img, colour.p), signal(img, colour.cw)
        x = img.astype(np.float32)
        sat = np.float32(sat_level)
        flags = (x.max(axis=2) >= sat).astype(np.uint8) + (x.min(axis=2) >= sat)  # 2: clipped in all channels
        if white is not None:
            S = S - signal(white, colour.pw)
            R = R - signal(white, colour.qw)
    else:
        S = img[..., 0].astype(np.float32)  # a grey image is its own signal
        flags = (S >= np.float32(sat_level)).astype(np.uint8)
        if white is not None:
            S = S - np.float32(colour.pw[0]) * white[..., 0].astype(np.float32)
        R = S
    out = FineRows(np.full(H, np.nan), np.full(H, np.nan), np.full(H, np.nan), np.full(H, np.nan),
                   np.full(H, np.nan), np.full(H, NO_PEAK, np.int8), np.zeros(H, np.uint8))
    # room beyond the margin for the plateau of a clipped peak (up to the widest accepted)
    extra = int(math.ceil(0.5 * st.max_width_fwhm)) + 1
    for v in range(H):
        if lo[v] > hi[v]:
            continue
        el, eh = max(lo[v] - margin - extra, 0), min(hi[v] + margin + extra, W - 1)
        r0 = BLOCK_ROWS * (v // BLOCK_ROWS)
        rows = range(max(v - 1, r0 - Ka, 0), min(v + 1, r0 + BLOCK_ROWS - 1 + Ka, H - 1) + 1)
        res = _fine_row(S, R, flags, v, int(lo[v]), int(hi[v]), el, eh, margin, extra, rows, kernels, st)
        for name, val in res.items():
            getattr(out, name)[v] = val
    return out


def _fine_row(S, R, flags, v, lo_v, hi_v, el, eh, margin, extra, rows, kernels, st) -> dict:
    """One row of :func:`fine_pass`: the outputs it sets (a dict by :class:`FineRows` field).

    ``S``, ``R`` (H, W) float32: laser and plain signal; ``flags`` (H, W): 1 clipped, 2 clipped in
    all channels; [el, eh]: the columns the row may use; ``rows``: the raw rows of the tests on
    v-1..v+1."""
    ga = kernels.ga
    out: dict = {}
    b0 = int(math.ceil(2.5 * st.line_sigma)) + 1  # the baseline's sides: columns b0..b1 off the peak
    b1 = b0 + 3
    bm = 0.5 * (b0 + b1)
    m2 = margin - 1
    sm = smooth_along(S, v, ga)
    # compared with float64 thresholds, as the kernels compare it (numpy would compare in float32)
    share = clipped_share(flags, v, ga).astype(np.float64)
    # the peak: the largest local maximum of the smoothed signal in the window
    k, best = -1, -math.inf
    for u in range(max(lo_v, el + 1), min(hi_v, eh - 1) + 1):
        if sm[u] > best and sm[u] >= sm[u - 1] and sm[u] >= sm[u + 1]:
            k, best = u, sm[u]
    if k < 0:
        return out
    # the columns the baseline and the estimators use: the window +- 1 and +-m2 around the peak
    wl = min(max(k - m2, el), max(lo_v - 1, el))
    wh = max(min(k + m2, eh), min(hi_v + 1, eh))
    # a clipped peak: its plateau (columns mostly made of clipped samples) anchors the baseline
    lref = rref = k
    plateau = False
    if share[k] >= 0.5:
        wl = min(wl, max(k - m2 - extra, el))
        wh = max(wh, min(k + m2 + extra, eh))
        while lref - 1 >= wl and share[lref - 1] >= 0.5:
            lref -= 1
        while rref + 1 <= wh and share[rref + 1] >= 0.5:
            rref += 1
        if rref - lref + 1 > st.max_width_fwhm:
            # a saturated blob much wider than the line: white (grey) if mostly clipped in all channels
            n_white = int(np.count_nonzero(flags[v, lref:rref + 1] == 2))
            out["reason"] = NOT_LASER if 2 * n_white > rref - lref + 1 else TOO_WIDE
            return out
        plateau = rref > lref
    # local linear baseline through the means of both sides of the peak (of its plateau)
    sl, sr = side_means(sm, lref, rref, b0, b1, wl, wh)
    if not sl == sl:
        return out
    xlb, xrb = lref - bm, rref + bm
    slope = (sr - sl) / (xrb - xlb)
    y = np.full(S.shape[1], np.nan)  # the smoothed row above its baseline, on [wl, wh]
    cols = np.arange(wl, wh + 1)
    y[wl:wh + 1] = sm[wl:wh + 1] - (sl + slope * (cols - xlb))
    A = float(y[k])
    snr = A / st.noise_px if st.noise_px > 0 else math.inf
    out["peak"], out["snr"] = A, snr
    search = range(max(lo_v, wl), min(hi_v, wh) + 1)
    if not snr >= st.min_snr:
        # a bright peak of the plain signal where the laser signal has none: a grey highlight
        smr = smooth_along(R, v, ga)
        rl, rr = side_means(smr, k, k, b0, b1, wl, wh)
        r_best = -math.inf
        for u in search:
            val = float(smr[u]) - (0.5 * (rl + rr) + (rr - rl) / (2.0 * bm) * (u - k))
            if val > r_best:
                r_best = val
        clipped_there = any(share[u] >= 0.5 for u in search)
        if (r_best > 2.0 * st.min_snr * st.noise_px and (A <= 0 or r_best > 3.0 * A)) or clipped_there:
            out["reason"] = NOT_LASER
        elif snr >= 0.5 * st.min_snr:
            out["reason"] = LOW_SNR
        return out
    # clipped samples where the baseline is taken: the line runs along a saturated blob
    blob = 0
    for d in range(b0, b1 + 1):
        for u in (lref - d, rref + d):
            if wl <= u <= wh and share[u] > 0.1:
                blob = 2 if (blob == 2 or flags[v, u] == 2) else 1
    if blob > 0:
        out["reason"] = NOT_LASER if blob == 2 else TOO_WIDE  # a white highlight, or a coloured blob
        return out
    # much brighter on one side than the peak is high: the line on an edge
    if abs(sr - sl) > A:
        out["reason"] = AMBIGUOUS
        return out
    # colour: the light the peak adds over its baseline (on the raw rows v-1..v+1) must be mostly
    # the laser's: grey light raises the plain amplitude Ar over the laser amplitude As (a
    # highlight), and a colour contrast of the tissue (a vessel) adds little plain light (Ar < As / 2)
    As = Ar = 0.0
    f = (k - xlb) / (xrb - xlb)
    for vv in rows:
        sl3, sr3 = side_means(S[vv], lref, rref, b0, b1, wl, wh)
        rl3, rr3 = side_means(R[vv], lref, rref, b0, b1, wl, wh)
        As += float(S[vv, k]) - (sl3 + (sr3 - sl3) * f)
        Ar += float(R[vv, k]) - (rl3 + (rr3 - rl3) * f)
    if Ar < 0.5 * As or As < st.min_purity * Ar:
        out["reason"] = NOT_LASER
        return out
    # width: the half-level crossings, linearly interpolated
    half = 0.5 * A
    below_l = [u for u in range(k - 1, wl - 1, -1) if y[u] < half]
    below_r = [u for u in range(k + 1, wh + 1) if y[u] < half]
    if not below_l or not below_r:
        out["reason"] = TOO_WIDE
        return out
    ul, ur_ = below_l[0], below_r[0]
    xl = ul + (half - y[ul]) / (y[ul + 1] - y[ul])
    xr = ur_ - 1 + (y[ur_ - 1] - half) / (y[ur_ - 1] - y[ur_])
    if not (xl == xl and xr == xr):
        out["reason"] = TOO_WIDE
        return out
    fwhm = xr - xl
    out["width"] = fwhm
    # (a clipped peak is wider at half its clipped height than the line; its plateau was tested)
    if fwhm > st.max_width_fwhm and not plateau:
        out["reason"] = TOO_WIDE
        return out
    # clipped: at least two columns within the crossings mostly made of clipped samples
    clipped = sum(1 for u in range(int(math.floor(xl)), int(math.ceil(xr)) + 1)
                  if wl <= u <= wh and share[u] >= 0.5) >= 2
    # ambiguity: another local maximum in the window, well away from the peak, almost as strong
    sig2 = st.line_sigma * 2.3548200450309493
    amb = False
    for u in range(max(lo_v, wl + 1), min(hi_v, wh - 1) + 1):
        if int(math.floor(xl)) - sig2 < u < int(math.ceil(xr)) + sig2:
            continue
        if y[u] >= st.ambiguity_ratio * A and y[u] >= y[u - 1] and y[u] >= y[u + 1]:
            amb = True
            break
    # the sub-pixel centre
    if clipped:
        # a Gaussian on the unclipped flanks, else the middle of the half-level crossings: never the
        # method on the clipped top, which is not the line's
        out["clipped"] = 1
        uc = flank_fit(y, share, wl, wh, k, xl, xr, A, st.line_sigma)
        if not uc == uc:
            uc = 0.5 * (xl + xr)
    elif st.method == STEGER:
        uc = steger_point(S, sm, v, k, slope, kernels, wl, wh)
        if uc == uc:
            uc = newton_refine(sm, uc, wl, wh, slope, kernels.tab1, kernels.tab2)
    else:
        uc = _centre(st.method, y, k, wl, wh, st.cog_half)
    if not uc == uc or abs(uc - 0.5 * (lref + rref)) > 1.5 + 0.5 * (rref - lref):
        uc = 0.5 * (xl + xr)  # the estimator failed on this profile: the middle of the crossings
    # the raw rows' baseline (same columns)
    rbl, rbr = side_means(S[v], lref, rref, b0, b1, wl, wh)

    def raw_above(vv: int, u: int) -> float:
        return float(S[vv, u]) - (rbl + (rbr - rbl) * (u - xlb) / (xrb - xlb))

    # the line must be in this row itself (rows v-1..v+1 at the centre), not only in the rows the
    # smoothing along the line reaches (the edge of an occluder)
    ur = int(math.floor(uc + 0.5))
    num = den = 0.0
    for vv in rows:
        for u in range(max(ur - 1, wl), min(ur + 1, wh) + 1):
            num += raw_above(vv, u)
            den += y[u]
    if den > 0 and num < 0.25 * den:
        out["reason"] = NO_PEAK
        return out
    # and the raw row must not hold a clearly stronger peak elsewhere in the window
    r_at = r_far = -math.inf
    for u in range(max(lo_v, wl + 1), min(hi_v, wh - 1) + 1):
        if abs(u - uc) <= 1.5 + 0.5 * (rref - lref):
            r_at = max(r_at, raw_above(v, u))
        elif abs(u - uc) > fwhm and S[v, u] >= S[v, u - 1] and S[v, u] >= S[v, u + 1]:
            r_far = max(r_far, raw_above(v, u))
    if r_far > 2.0 * max(r_at, 0.0) and r_far > st.min_snr * st.noise_px:
        amb = True
    out["u"] = uc
    # the raw row's centre by the same method: its offset measures the speckle and the noise
    out["draw"] = raw_offset(S[v], wl, wh, uc, xlb, xrb, rbl, rbr, st.method, clipped, st.cog_half,
                             kernels.gs1, kernels.gs2)
    out["reason"] = AMBIGUOUS if amb else OK
    return out


# ---------------------------------------------------------------------- along the line
def finish(u: np.ndarray, reason: np.ndarray, peak: np.ndarray, snr: np.ndarray, width: np.ndarray,
           draw: np.ndarray, line_sigma: float, ga: np.ndarray, gain: float, floor_px: float, speckle_rows: int,
           do_cont: bool, half: int, outlier_px: float, min_snr: float, min_rel_peak: float):
    """Weak peaks, uncertainty, continuity and confidence of the per-row centres (H,).

    Parameters
    ----------
    u, reason, peak, snr, width, draw : (H,)
        The fine pass's outputs (:class:`FineRows`); not changed.
    line_sigma : float
        The line's sigma (px): the confidence's reference width.
    ga : (2 Ka + 1,) float64
        The along-line smoothing kernel.
    gain, floor_px : float
        The method's calibration of the scatter term, and the floor of sigma (px).
    speckle_rows : int
        Half-window (rows) of the local means (peak, scatter).
    do_cont, half, outlier_px : bool, int, float
        The continuity check: against the median of the valid rows within +-``half``, outlier
        beyond max(``outlier_px``, 4 sigma).
    min_snr, min_rel_peak : float
        The SNR threshold (the confidence's scale) and the share of the local mean peak below
        which a peak is dropped.

    Returns
    -------
    u, reason, sigma, conf : (H,)
        The centres (NaN where dropped), the updated reasons, sigma_px and the confidence, as
        ``_kernels.finish`` leaves them (it works in place on ``u`` and ``reason``).

    Notes
    -----
    With d the raw rows' offsets ``draw`` (clipped at 4 robust sigmas), rho their correlation along
    the line (up to its first zero, lags up to 2 Ka), F = sum_kl g_k g_l rho(k - l) and G = sum_k
    g_k rho(k): sigma^2 = floor^2 + gain^2 mean_loc(d^2) F / (1 - 2 G + F) (denominator at least
    0.05), F of the truncated kernel near the image's ends.
    """
    u = np.array(u, np.float64)
    reason = np.array(reason, np.int8)
    H = u.shape[0]
    Ka = (ga.shape[0] - 1) // 2
    R = speckle_rows
    lo_r = np.clip(np.arange(H) - R, 0, H)  # the local windows [lo_r, hi_r) of +-R rows
    hi_r = np.clip(np.arange(H) + R + 1, 0, H)
    # peaks much weaker than the line's around them (+-R rows): texture or noise, not the line
    if min_rel_peak > 0:
        good = (reason == OK) & (peak > 0)
        # prefix sums (as the kernel takes them: the window means agree to the bit)
        pp = np.r_[0.0, np.cumsum(np.where(good, peak, 0.0))]
        pc = np.r_[0.0, np.cumsum(good.astype(np.float64))]
        mean = (pp[hi_r] - pp[lo_r]) / np.maximum(pc[hi_r] - pc[lo_r], 1.0)
        weak = (reason == OK) & ~(peak >= min_rel_peak * mean)
        reason[weak] = LOW_SNR
        u[weak] = np.nan
    okr = (reason == OK) & ~np.isnan(draw)
    # the raw offsets clipped at 4 robust sigmas
    lim2 = math.inf
    if okr.any():
        sc = 1.4826 * float(np.median(np.abs(draw[okr])))
        lim2 = (4.0 * sc) ** 2 if sc > 0 else math.inf
    dc = np.zeros(H)
    dc[okr] = draw[okr]
    big = dc * dc > lim2
    dc[big] = np.copysign(math.sqrt(lim2), dc[big])
    pd = np.r_[0.0, np.cumsum(dc * dc)]
    pn = np.r_[0.0, np.cumsum(okr.astype(np.float64))]
    # their correlation along the line, up to its first zero
    corr = np.zeros(2 * Ka + 1)
    corr[0] = 1.0
    s00 = pd[H] / max(pn[H], 1.0)
    for lag in range(1, 2 * Ka + 1):
        both = okr[:H - lag] & okr[lag:]
        cnt = float(both.sum())
        sxy = sum_in_order((dc[:H - lag] * dc[lag:])[both])
        c = (sxy / cnt) / s00 if cnt > 10 and s00 > 0 else 0.0
        if not c > 0:
            break
        corr[lag] = min(c, 1.0)

    def f_of(Kv: int) -> float:
        """F of the kernel truncated to +-Kv (renormalised), with the correlation rho."""
        g = ga[Ka - Kv:Ka + Kv + 1]
        kk = np.arange(-Kv, Kv + 1)
        return float(g @ corr[np.abs(kk[:, None] - kk[None, :])] @ g) / float(g.sum()) ** 2

    kk = np.arange(-Ka, Ka + 1)
    F = float(ga @ corr[np.abs(kk[:, None] - kk[None, :])] @ ga)
    G = float(ga @ corr[np.abs(kk)])
    den = max(1.0 - 2.0 * G + F, 0.05)
    sigma = np.full(H, np.nan)
    for v in np.nonzero(~np.isnan(u))[0]:
        n = pn[hi_r[v]] - pn[lo_r[v]]
        vd = (pd[hi_r[v]] - pd[lo_r[v]]) / n if n > 0 else 0.0
        Kv = min(Ka, v, H - 1 - v)
        Fv = F if Kv == Ka else f_of(Kv)  # near the ends the smoothing is truncated: it averages less
        sigma[v] = math.sqrt(floor_px * floor_px + gain * gain * vd * Fv / den)
    # continuity along the line: against the median of the valid neighbours within +-half
    cont = np.ones(H)
    if do_cont:
        valid = (reason == OK) & ~np.isnan(u)
        bad = np.zeros(H, bool)
        for v in np.nonzero(valid)[0]:
            nb = [vv for vv in range(max(v - half, 0), min(v + half, H - 1) + 1) if vv != v and valid[vv]]
            if not nb:
                bad[v], cont[v] = True, 0.5
                continue
            lim = max(outlier_px, 4.0 * sigma[v])
            dev = abs(u[v] - float(np.median(u[nb])))
            bad[v] = dev > lim
            cont[v] = math.exp(-0.5 * (dev / lim) ** 2)
        reason[bad] = AMBIGUOUS
    # confidence: SNR, width, agreement with the neighbours (a quarter of it when ambiguous)
    kept = (reason == OK) | (reason == AMBIGUOUS)
    u[~kept] = np.nan
    sigma[~kept] = np.nan
    s2 = 2.0 * min_snr
    q = np.where(np.isnan(snr), 0.0, snr)
    c_snr = np.where(np.isnan(snr), 0.0, q * q / (q * q + s2 * s2))
    wr = np.where(np.isnan(width), 1.0, width / (2.3548200450309493 * line_sigma))
    c_w = np.maximum(np.exp(-0.5 * ((wr - 1.0) / 0.6) ** 2), 0.2)
    c = c_snr * c_w * cont * np.where(reason == AMBIGUOUS, 0.25, 1.0)
    conf = np.where(kept, np.clip(c, 0.0, 1.0), 0.0)
    return u, reason, sigma, conf


# ---------------------------------------------------------------------- the detector
def detect_line(image: np.ndarray, weights: np.ndarray | None, options: LineDetectOptions = LineDetectOptions(),
                white: np.ndarray | None = None, ambient_share: np.ndarray | None = None) -> LineDetection:
    """What :func:`endo3d.detect.line.detect_line` returns, computed by this module's steps.

    The same arguments (an (H, W, 3) or (H, W) frame, the laser colour (3,), the options, a white
    frame and its ambient share) and the same :class:`~endo3d.detect.line.LineDetection` (uv in
    (u, v) = (column, row) px).
    """
    opt = options
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.dtype == np.float64:
        arr = arr.astype(np.float32)
    nch = arr.shape[2]
    p, cw = signal_coefficients(weights, opt.purity) if nch == 3 else (np.array([1.0, 0, 0]),) * 2
    sat_level = float(opt.saturation_level) if opt.saturation_level is not None else _default_saturation(arr.dtype)
    lsb = 1.0 if arr.dtype in (np.uint8, np.uint16) else 1e-6
    wa = None
    pw = qw = np.zeros(3)
    if white is not None:
        wa = np.asarray(white)
        wa = wa[..., None] if wa.ndim == 2 else wa
        if wa.dtype != arr.dtype:
            wa = wa.astype(arr.dtype)
        share = (np.broadcast_to(np.asarray(ambient_share, float), (nch,)) if ambient_share is not None
                 else estimate_ambient_share(arr, wa))
        share3 = np.zeros(3)
        share3[:nch] = share
        pw, qw = p * share3, cw * share3
    if opt.axis == "cols":  # the same detector on the transposed frame
        arr = arr.transpose(1, 0, 2)
        wa = wa.transpose(1, 0, 2) if wa is not None else None
    M, L = arr.shape[:2]
    sig = float(opt.line_sigma_px)
    ssig = float(opt.steger_sigma_px) if opt.steger_sigma_px is not None else sig
    ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2, ga64 = _kernel_set(sig, float(opt.smooth_along_px), ssig)
    kernels = namedtuple("Kernels", "ga ga1 ga2 gs0 gs1 gs2 tab1 tab2")(ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2)
    Rs = (gs0.shape[0] - 1) // 2

    # coarse pass, and the coarse peaks that make the line's track
    c0, c1 = search_columns(opt, L)
    step = int(opt.coarse_step)
    n_c = max((M - step // 2 + step - 1) // step, 1)
    dbin = max(1, int(round(1.3 * sig)))
    excl = 2 * dbin + (int(opt.window_px) + 1) // 2
    cv, cu, cs, second, noise = coarse_pass(arr, wa, p, pw, c0, c1, step, dbin, excl, n_c)
    noise = max(noise, 0.3 * lsb * float(np.linalg.norm(p)))
    clutter = clutter_level(second, opt.clutter_quantile)
    coarse_thr = 0.5 * max(opt.min_peak_snr, 3.0) * noise / math.sqrt(2.0)
    ok_c = np.isfinite(cu) & (cs > coarse_thr)
    if ok_c.sum() > 2 and opt.min_rel_peak > 0:
        loc = local_median(cs, ok_c, max(1, int(round(40 / step))))
        ok_c &= cs > 0.5 * opt.min_rel_peak * loc
    max_span = 4.0 * opt.window_px + 2.0 * step
    clear = ok_c & (cs > opt.min_clutter_ratio * clutter)
    clear = coarse_track(cv, cu, clear, clear, float(opt.window_px + step), float(opt.min_track_px), 0)
    ok_c = coarse_track(cv, cu, ok_c, clear, max_span, 0.0, 2)
    lo, hi = row_windows(M, L, cv, cu, ok_c, cs, int(opt.window_px), max_span)

    # fine pass
    cog_half = float(opt.cog_half_px) if opt.cog_half_px is not None else 3.0 * sig
    margin = max(int(math.ceil(2.5 * sig)) + 4, Rs + 2, int(math.ceil(cog_half)) + 2) + 1
    settings = namedtuple("Settings", "method line_sigma min_snr noise_px max_width_fwhm min_purity "
                                      "ambiguity_ratio cog_half")(
        _METHOD_CODE[opt.method], sig, float(opt.min_peak_snr), float(noise),
        float(opt.max_width_factor) * _FWHM * sig, float(opt.min_purity), float(opt.ambiguity_ratio), cog_half)
    colour = namedtuple("Colour", "p cw pw qw")(p, cw, pw, qw)
    rows = fine_pass(arr, wa, colour, sat_level, lo, hi, margin, kernels, settings)

    # along the line
    u, reason, sigma_px, conf = finish(rows.u, rows.reason, rows.peak, rows.snr, rows.width, rows.draw, sig, ga64,
                                       _SIGMA_GAIN[opt.method], _SIGMA_FLOOR_PX, _SPECKLE_ROWS, bool(opt.continuity),
                                       int(opt.continuity_rows), float(opt.outlier_px), float(opt.min_peak_snr),
                                       float(opt.min_rel_peak))
    sigma_px = np.maximum(sigma_px, realised_scatter_px(u, reason == OK))
    idx = np.arange(M, dtype=float)
    uv = np.stack([u, idx], axis=1) if opt.axis == "rows" else np.stack([idx, u], axis=1)
    uv[~np.isfinite(u)] = np.nan
    return LineDetection(uv=uv, sigma_px=sigma_px, confidence=conf, width_px=rows.width, peak=rows.peak,
                         snr=rows.snr, reason=reason, noise=float(noise), clutter=clutter,
                         corr_rows=float(opt.smooth_along_px), axis=opt.axis, method=opt.method,
                         clipped=rows.clipped.astype(bool),
                         diag={"draw": rows.draw, "u_all": rows.u.copy(), "coarse_v": cv, "coarse_score": cs,
                               "coarse_second": second})
