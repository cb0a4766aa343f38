"""Numba kernels of the laser line detector (single-threaded, compiled once and cached on disk).

The detector never touches the whole frame at full resolution: a coarse pass scans every
``step``-th pair of rows binned 2 x 2, then the fine pass reads only a band of a few tens of
pixels around the coarse track, row by row (axis ``rows``: the line crosses each image row once;
the ``cols`` case is the same code on a transposed view). Loops that matter run along contiguous
0-based views (so that LLVM drops numpy's negative-index wraparound and vectorises them), and
helpers are called once per block of rows, not per row (each array argument costs reference
counting on every call).

Signal of a pixel x (its channels): ``s = p . x`` (minus ``pw . white`` when a white frame is
given, ``pw = p * ambient share``), ``p`` the laser-amplitude row of the unmixing of x into laser
colour and grey (see :func:`endo3d.detect.line.signal_coefficients`). ``r = cw . x`` is the plain
laser amplitude (no grey suppression), used to tell a specular (grey) highlight or a colour
contrast of the tissue from the laser.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba
import numpy as np

# method codes (the order of line.METHODS)
STEGER, GAUSSIAN, PARABOLIC, COG = 0, 1, 2, 3
# reason codes (see line.REASONS)
OK, NO_PEAK, TOO_WIDE, NOT_LASER, LOW_SNR, AMBIGUOUS = 0, 1, 2, 3, 4, 5


@numba.njit(cache=True, nogil=True)
def _coarse_row(img, v, v2, c0, nb, p0, p1, p2, buf, dbuf):
    """One coarse row: 2 x 2 bins of the signal into ``buf``, |adjacent differences| into ``dbuf``."""
    q = np.float32(0.25)
    # views indexed from 0: no negative-index wraparound in the loop
    ra = img[v, c0:c0 + 2 * nb]
    rb = img[v2, c0:c0 + 2 * nb]
    if img.shape[2] == 3:
        for b in range(nb):
            i = 2 * b
            s00 = p0 * np.float32(ra[i, 0]) + p1 * np.float32(ra[i, 1]) + p2 * np.float32(ra[i, 2])
            s01 = p0 * np.float32(ra[i + 1, 0]) + p1 * np.float32(ra[i + 1, 1]) + p2 * np.float32(ra[i + 1, 2])
            s10 = p0 * np.float32(rb[i, 0]) + p1 * np.float32(rb[i, 1]) + p2 * np.float32(rb[i, 2])
            s11 = p0 * np.float32(rb[i + 1, 0]) + p1 * np.float32(rb[i + 1, 1]) + p2 * np.float32(rb[i + 1, 2])
            buf[b] = q * (s00 + s01 + s10 + s11)
            dbuf[b] = abs(s01 - s00)
    else:
        for b in range(nb):
            i = 2 * b
            s00 = p0 * np.float32(ra[i, 0])
            s01 = p0 * np.float32(ra[i + 1, 0])
            buf[b] = q * (s00 + s01 + p0 * np.float32(rb[i, 0]) + p0 * np.float32(rb[i + 1, 0]))
            dbuf[b] = abs(s01 - s00)


@numba.njit(cache=True, fastmath=True, nogil=True)
def _trimmed_mean(d, n):
    """Mean of d[:n] below 3 times its mean (the line's flanks and edges are trimmed off)."""
    m1 = np.float32(0.0)
    for b in range(n):
        m1 += d[b]
    m1 /= max(n, 1)
    lim = np.float32(3.0) * m1
    s2 = np.float32(0.0)
    c2 = np.float32(0.0)
    for b in range(n):
        x = d[b]
        keep = np.float32(1.0) if x < lim else np.float32(0.0)
        s2 += keep * x
        c2 += keep
    return s2 / c2 if c2 > 0 else 0.0


@numba.njit(cache=True, fastmath=True, nogil=True)
def _ridge_max(buf, nb, dbin, scb, blk_max):
    """(index, value) of the largest ridge score buf[b] - max(buf[b - dbin], buf[b + dbin]).

    Vectorised: the scores (into ``scb``), then the maxima of blocks of 16 (into ``blk_max``),
    then the best block's element."""
    ns_ = nb - 2 * dbin
    if ns_ <= 0:
        return -1, np.float32(-3.0e38)
    bl = buf[0:ns_]
    bc = buf[dbin:dbin + ns_]
    br = buf[2 * dbin:2 * dbin + ns_]
    for b in range(ns_):
        scb[b] = bc[b] - max(bl[b], br[b])
    nblk = ns_ // 16
    best = np.float32(-3.0e38)
    bb = -1
    for k in range(nblk):
        m = np.float32(-3.0e38)
        blk = scb[16 * k:16 * k + 16]
        for j in range(16):
            m = max(m, blk[j])
        blk_max[k] = m
        if m > best:
            best = m
            bb = k
    bi = -1
    if bb >= 0:
        for j in range(16 * bb, 16 * bb + 16):
            if scb[j] >= best:
                bi = j
                break
    for j in range(16 * nblk, ns_):
        if scb[j] > best:
            best = scb[j]
            bi = j
    if bi < 0:
        return -1, best
    return bi + dbin, best


@numba.njit(cache=True, fastmath=True, nogil=True)
def _max_outside(scb, n, blk_max, a, b):
    """Largest of the scores scb[:n] outside the index range [a, b] (-3e38 when there is none),
    from the blocks of 16 that :func:`_ridge_max` took the maxima of, and the elements of the blocks
    the range cuts and of the tail (fastmath vectorises the maxima but assumes no infinities)."""
    m = np.float32(-3.0e38)
    nblk = n // 16 if n > 0 else 0
    for k in range(nblk):
        lo = 16 * k
        hi = lo + 15
        if hi < a or lo > b:
            m = max(m, blk_max[k])
        elif lo < a or hi > b:
            for j in range(lo, hi + 1):
                if j < a or j > b:
                    m = max(m, scb[j])
    for j in range(16 * nblk, max(n, 0)):
        if j < a or j > b:
            m = max(m, scb[j])
    return m


@numba.njit(cache=True, nogil=True)
def coarse_pass(img, white, has_white, p, pw, c0, c1, step, dbin, excl, out_v, out_u, out_score, out_second):
    """Scan rows ``step // 2 + i * step`` (2 x 2 bins) for the strongest ridge of the signal.

    The ridge score of a bin is its value minus the larger of the bins ``dbin`` away on either side,
    so a line scores its amplitude while the inside and the edges of a wide plateau score ~0.
    Fills, per coarse row i: ``out_v[i]`` (row), ``out_u[i]`` (column of the best ridge, px),
    ``out_score[i]`` (its score) and ``out_second[i]`` (the best score farther than ``excl`` bins
    from it: what the row holds besides the line, the frame's clutter; -3e38 where there is none).
    Returns the robust per-pixel noise of the signal: the median over every 4th coarse row of the
    trimmed mean |difference| of adjacent pixels (the line's flanks and edges are trimmed off).
    """
    H = img.shape[0]
    nch = img.shape[2]
    p0 = np.float32(p[0])
    p1 = np.float32(p[1]) if nch == 3 else np.float32(0.0)
    p2 = np.float32(p[2]) if nch == 3 else np.float32(0.0)
    w0 = np.float32(pw[0])
    w1 = np.float32(pw[1]) if nch == 3 else np.float32(0.0)
    w2 = np.float32(pw[2]) if nch == 3 else np.float32(0.0)
    nb = (c1 - c0) // 2
    n = out_v.shape[0]
    buf = np.empty(max(nb, 1), np.float32)
    dbuf = np.empty(max(nb, 1), np.float32)
    wbuf = np.empty(max(nb, 1), np.float32)
    wdbuf = np.empty(max(nb, 1), np.float32)
    scb = np.empty(max(nb, 1), np.float32)
    blk_max = np.empty(max(nb // 16, 1), np.float32)
    rown = np.empty((n + 3) // 4, np.float64)
    for i in range(n):
        v = step // 2 + i * step
        if v > H - 1:
            v = H - 1
        v2 = v + 1 if v + 1 < H else v
        out_v[i] = v
        _coarse_row(img, v, v2, c0, nb, p0, p1, p2, buf, dbuf)
        if has_white:
            _coarse_row(white, v, v2, c0, nb, w0, w1, w2, wbuf, wdbuf)
            for b in range(nb):
                buf[b] -= wbuf[b]
        # noise of every 4th coarse row: trimmed mean of |d|
        if i % 4 == 0:
            rown[i // 4] = _trimmed_mean(dbuf, nb)
        # ridge score, then its maximum, and the best one away from it
        bi, best = _ridge_max(buf, nb, dbin, scb, blk_max)
        out_u[i] = c0 + 2 * bi + 0.5 if bi >= 0 else np.nan
        out_score[i] = best
        out_second[i] = (_max_outside(scb, nb - 2 * dbin, blk_max, bi - dbin - excl, bi - dbin + excl) if bi >= 0
                         else np.float32(-3.0e38))
    if n == 0:
        return 0.0
    # |d| of N(0, 2 sigma^2) has mean 1.128 sigma; the trim keeps ~98 % of it
    return 0.92 * np.median(rown)


@numba.njit(cache=True, nogil=True)
def coarse_track(v, u, ok, seed, max_span, min_extent, max_skip):
    """:func:`endo3d.detect.line.coarse_track` compiled: (n,) bool, the ``ok`` coarse peaks on a track
    whose ``seed`` peaks span at least ``min_extent`` rows."""
    n = v.shape[0]
    idx = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        if ok[i]:
            idx[m] = i
            m += 1
    out = np.zeros(n, np.bool_)
    if m < 2:
        return out
    # links to the nearest agreeing accepted peak within reach, then tracks from the last one back
    nxt = np.full(m, -1, np.int64)
    for a in range(m):
        for b in range(a + 1, min(a + max_skip + 2, m)):
            if idx[b] - idx[a] > 1 + max_skip:
                break
            if abs(u[idx[b]] - u[idx[a]]) <= max_span:
                nxt[a] = b
                break
    track = np.arange(m)
    for k in range(m - 1, -1, -1):
        if nxt[k] >= 0:
            track[k] = track[nxt[k]]
    big = np.iinfo(np.int64).max
    first = np.full(m, big, np.int64)
    last = np.full(m, -big, np.int64)
    for k in range(m):
        i = idx[k]
        if seed[i]:
            t = track[k]
            first[t] = min(first[t], v[i])
            last[t] = max(last[t], v[i])
    for k in range(m):
        t = track[k]
        if first[t] != big and last[t] - first[t] >= min_extent:
            out[idx[k]] = True
    return out


@numba.njit(cache=True, nogil=True)
def local_median(x, ok, half, out):
    """Median of x over the ``ok`` entries within +-half (0 where there are none)."""
    n = x.shape[0]
    buf = np.empty(2 * half + 1)
    for i in range(n):
        m = 0
        for j in range(max(i - half, 0), min(i + half + 1, n)):
            if ok[j]:
                buf[m] = x[j]
                m += 1
        out[i] = np.median(buf[:m]) if m > 0 else 0.0


@numba.njit(cache=True, nogil=True)
def row_windows(H, W, cv, cu, ok, score, half, max_span, lo, hi):
    """Per image row, the column window [lo, hi] to search: the coarse peaks of the bracketing
    coarse rows (or of the next ones out, up to two levels, when those are not valid) +- ``half``.
    Rows with no valid coarse peak nearby get an empty window (lo > hi)."""
    n = cv.shape[0]
    for v in range(H):
        # i0: last coarse row at or above v
        i0 = -1
        for i in range(n):
            if cv[i] <= v:
                i0 = i
        found = False
        umin = np.inf
        umax = -np.inf
        bs = -np.inf
        ubest = 0.0
        for level in range(3):
            a = i0 - level
            b = i0 + 1 + level
            for i in (a, b):
                if 0 <= i < n and ok[i]:
                    found = True
                    if cu[i] < umin:
                        umin = cu[i]
                    if cu[i] > umax:
                        umax = cu[i]
                    if score[i] > bs:
                        bs = score[i]
                        ubest = cu[i]
            if found:
                break
        if not found:
            lo[v] = 1
            hi[v] = 0
            continue
        if umax - umin > max_span:
            umin = ubest
            umax = ubest
        l = int(math.floor(umin)) - half
        h = int(math.ceil(umax)) + half
        lo[v] = max(l, 0)
        hi[v] = min(h, W - 1)


@numba.njit(cache=True, inline="always")
def _smooth_row(src, vi, Kv, ga, Ka, inv, j_from, j_to, out):
    """Along-line smoothing of block row ``vi`` (block columns [j_from, j_to]) into ``out``
    (same column index). The inner loops run along contiguous columns (SIMD)."""
    # 1D views indexed from 0 let LLVM drop the negative-index wraparound and vectorise
    o = out[j_from:j_to + 1]
    n = o.shape[0]
    for j in range(n):
        o[j] = np.float32(0.0)
    for k in range(-Kv, Kv + 1):
        g = ga[k + Ka] * inv
        r = src[vi + k, j_from:j_to + 1]
        for j in range(n):
            o[j] += g * r[j]


@numba.njit(cache=True, inline="always")
def _sat_row(rsat, vi, Kv, ga, Ka, inv, j_from, j_to, out):
    """Share of the smoothing weight that falls on clipped raw samples, per column of the row."""
    o = out[j_from:j_to + 1]
    n = o.shape[0]
    for j in range(n):
        o[j] = np.float32(0.0)
    for k in range(-Kv, Kv + 1):
        g = ga[k + Ka] * inv
        r = rsat[vi + k, j_from:j_to + 1]
        for j in range(n):
            o[j] += g * np.float32(r[j] > 0)


# The fine pass's inputs and outputs, bundled by what they are (numba takes named tuples as they are).
#: The laser signal's channel weights ``p`` and the plain signal's ``cw`` (3,) float; the white
#: frame's share to take out of each, ``pw`` and ``qw`` (3,) (zeros without a white frame).
FineColour = namedtuple("FineColour", "p cw pw qw")
#: ``ga`` (2 Ka + 1): the along-line (vertical) smoothing kernel, ``ga1``, ``ga2`` its first and
#: second derivatives (Steger's v derivatives); ``gs0``, ``gs1``, ``gs2`` (2 Rs + 1): Steger's Gaussian
#: smoothing / derivative kernels along u, exact on polynomials up to degree 2; ``tab1``, ``tab2``:
#: G' and G'' at fractional shifts (Newton refinement).
FineKernels = namedtuple("FineKernels", "ga ga1 ga2 gs0 gs1 gs2 tab1 tab2")
#: The estimator (``method``: COG, GAUSSIAN, PARABOLIC or STEGER), the line's sigma (px), the
#: smallest SNR, the signal's per-pixel noise, the widest accepted FWHM (px), the smallest purity,
#: the ambiguity ratio and the centre-of-gravity half width (px).
FineSettings = namedtuple("FineSettings", "method line_sigma min_snr noise_px max_width_fwhm min_purity "
                                          "ambiguity_ratio cog_half")
#: Per row (H,): centre u, FWHM, peak, SNR, raw-row offset (float64), reason (int8), clipped (uint8).
RowOutputs = namedtuple("RowOutputs", "u width peak snr draw reason clipped")


@numba.njit(cache=True, nogil=True)
def fine_pass(img, white, has_white, colour, sat_level, lo, hi, margin, kernels, settings, out):
    """Sub-pixel line centre per row within [lo[v], hi[v]] (see the module docstring).

    Rows are processed in blocks of 64: each block reads the signal of its rows (and ``Ka`` rows
    of halo) over the union of their evaluation ranges (the search window +- ``margin``, and room
    for a clipped plateau) into a small buffer with a fixed column layout, so that the smoothing
    along the line is a vectorised sum of buffer rows (:func:`_fine_rows` does the rows).

    ``colour``: :class:`FineColour`, the channel weights; ``kernels``: :class:`FineKernels`, the
    smoothing and derivative kernels; ``settings``: :class:`FineSettings`; ``out``:
    :class:`RowOutputs`, filled per row: centre u (NaN if none), FWHM (px), peak amplitude above
    the local baseline, SNR (peak over the per-pixel noise ``settings.noise_px`` of the signal: the
    smoothing along the line averages the noise but not the clutter of the tissue's texture), the
    offset of the raw (unsmoothed) row's centre by the same method from the centre (for the
    uncertainty: it measures the speckle and the noise), reason code, and whether the peak is
    clipped.
    """
    p, cw, pw, qw = colour
    max_width_fwhm = settings.max_width_fwhm
    ga, gs0 = kernels.ga, kernels.gs0
    H = img.shape[0]
    W = img.shape[1]
    nch = img.shape[2]
    Ka = (ga.shape[0] - 1) // 2
    Rs = (gs0.shape[0] - 1) // 2
    BR = 64
    # room beyond the margin for the plateau of a clipped peak (up to the widest accepted)
    extra = int(math.ceil(0.5 * max_width_fwhm)) + 1
    p0 = np.float32(p[0])
    p1 = np.float32(p[1]) if nch == 3 else np.float32(0.0)
    p2 = np.float32(p[2]) if nch == 3 else np.float32(0.0)
    q0 = np.float32(cw[0])
    q1 = np.float32(cw[1]) if nch == 3 else np.float32(0.0)
    q2 = np.float32(cw[2]) if nch == 3 else np.float32(0.0)
    w0 = np.float32(pw[0])
    w1 = np.float32(pw[1]) if nch == 3 else np.float32(0.0)
    w2 = np.float32(pw[2]) if nch == 3 else np.float32(0.0)
    e0 = np.float32(qw[0])
    e1 = np.float32(qw[1]) if nch == 3 else np.float32(0.0)
    e2 = np.float32(qw[2]) if nch == 3 else np.float32(0.0)
    sat = np.float32(sat_level)
    # evaluation range per row; the column span of every block
    elo = np.empty(H, np.int64)
    ehi = np.empty(H, np.int64)
    for v in range(H):
        if lo[v] <= hi[v]:
            elo[v] = max(lo[v] - margin - extra, 0)
            ehi[v] = min(hi[v] + margin + extra, W - 1)
        else:
            elo[v] = 1
            ehi[v] = 0
    nblk = (H + BR - 1) // BR
    bclo = np.empty(nblk, np.int64)
    bchi = np.empty(nblk, np.int64)
    wmax = 1
    for bi in range(nblk):
        a = W
        b = -1
        for v in range(bi * BR, min((bi + 1) * BR, H)):
            if elo[v] <= ehi[v]:
                a = min(a, elo[v])
                b = max(b, ehi[v])
        bclo[bi] = a
        bchi[bi] = b
        if b - a + 1 > wmax:
            wmax = b - a + 1
    nrb = BR + 2 * Ka
    rs_ = np.empty((nrb, wmax), np.float32)
    rr_ = np.empty((nrb, wmax), np.float32)
    rsat = np.zeros((nrb, wmax), np.uint8)
    rowsat = np.zeros(nrb, np.uint8)
    sm = np.empty(wmax, np.float32)
    smr = np.empty(wmax, np.float32)
    ssat = np.zeros(wmax, np.float32)
    y = np.empty(wmax, np.float64)
    dvb = np.empty(2 * Rs + 3, np.float64)
    dvvb = np.empty(2 * Rs + 3, np.float64)
    for v in range(H):
        out.u[v] = np.nan
        out.width[v] = np.nan
        out.peak[v] = np.nan
        out.snr[v] = np.nan
        out.draw[v] = np.nan
        out.clipped[v] = 0
        out.reason[v] = NO_PEAK
    for bi in range(nblk):
        r0 = bi * BR
        r1 = min(r0 + BR, H)
        cl = bclo[bi]
        ch = bchi[bi]
        if ch < cl:
            continue
        va = max(r0 - Ka, 0)
        vb = min(r1 + Ka, H)
        nw = ch - cl + 1
        # raw block: laser signal, plain signal, saturation flag
        for v in range(va, vb):
            vi = v - va
            anys = 0
            src = img[v, cl:cl + nw]  # views indexed from 0 (no negative-index wraparound)
            ds = rs_[vi, :nw]
            dr = rr_[vi, :nw]
            dt = rsat[vi, :nw]
            if nch == 3:
                for j in range(nw):
                    x0 = np.float32(src[j, 0])
                    x1 = np.float32(src[j, 1])
                    x2 = np.float32(src[j, 2])
                    ds[j] = p0 * x0 + p1 * x1 + p2 * x2
                    dr[j] = q0 * x0 + q1 * x1 + q2 * x2
                    f = max(x0, max(x1, x2)) >= sat
                    dt[j] = f + (min(x0, min(x1, x2)) >= sat)  # 2: white (all channels) clipped
                    anys |= f
            else:
                for j in range(nw):
                    x0 = np.float32(src[j, 0])
                    ds[j] = x0
                    dr[j] = x0
                    f = x0 >= sat
                    dt[j] = f
                    anys |= f
            rowsat[vi] = anys
            if has_white:
                wsrc = white[v, cl:cl + nw]
                for j in range(nw):
                    if nch == 3:
                        y0 = np.float32(wsrc[j, 0])
                        y1 = np.float32(wsrc[j, 1])
                        y2 = np.float32(wsrc[j, 2])
                        ds[j] -= w0 * y0 + w1 * y1 + w2 * y2
                        dr[j] -= e0 * y0 + e1 * y1 + e2 * y2
                    else:
                        ds[j] -= w0 * np.float32(wsrc[j, 0])
                        dr[j] = ds[j]
        _fine_rows(r0, r1, va, vb, cl, (lo, hi, elo, ehi, margin, extra), (rs_, rr_, rsat, rowsat),
                   (sm, smr, ssat, y, dvb, dvvb), kernels, settings, out)


@numba.njit(cache=True, inline="always")
def _side_means(buf, cl, lref, rref, b0, b1, wl, wh):
    """Means of ``buf`` over columns lref-b1..lref-b0 and rref+b0..rref+b1 (within [wl, wh]);
    one side stands in for a missing other; NaN if both are missing."""
    sl_ = 0.0
    nl = 0
    sr_ = 0.0
    nr = 0
    for d in range(b0, b1 + 1):
        if lref - d >= wl:
            sl_ += buf[lref - d - cl]
            nl += 1
        if rref + d <= wh:
            sr_ += buf[rref + d - cl]
            nr += 1
    if nl == 0 and nr == 0:
        return np.nan, np.nan
    if nl == 0:
        return sr_ / nr, sr_ / nr
    if nr == 0:
        return sl_ / nl, sl_ / nl
    return sl_ / nl, sr_ / nr


@numba.njit(cache=True, inline="always")
def _cog_sums(y, cl, a0, a1, wl, wh, base0, bsl, x0):
    """Sums of the centre of gravity over the window ``[a0, a1]`` (columns, fractional ends):
    ``(sum w p, sum w p (u - x0))`` with ``p = y[u - cl] - (base0 + bsl u)`` (the samples above a
    linear baseline) and ``w`` the share of pixel ``u`` inside the window, for columns ``wl..wh``.
    The peak's centre is ``x0 + swx / sw`` where ``sw > 0``; the fine pass and the raw-row offset
    (:func:`_raw_offset`) both use it.
    """
    sw = 0.0
    swx = 0.0
    for u in range(int(math.floor(a0 + 0.5)), int(math.ceil(a1 - 0.5)) + 1):
        if u < wl or u > wh:
            continue
        wgt = min(u + 0.5, a1) - max(u - 0.5, a0)
        if wgt <= 0:
            continue
        p = wgt * (y[u - cl] - (base0 + bsl * u))
        sw += p
        swx += p * (u - x0)
    return sw, swx


@numba.njit(cache=True, nogil=True)
def _fine_rows(r0, r1, va, vb, cl, window, block, scratch, kernels, settings, out):
    """Rows r0..r1-1 of :func:`fine_pass` (one block: block rows from ``va``, columns from ``cl``).

    ``window``: each row's search window ``lo``, ``hi`` and evaluation range ``elo``, ``ehi`` (H,),
    the margin and the extra room for a clipped plateau (px); ``block``: the block's laser signal,
    plain signal, saturation flags and per-row saturation; ``scratch``: row buffers. One call per
    block, not per row: every array passed to a compiled function costs reference counting on each
    call."""
    lo, hi, elo, ehi, margin, extra = window
    rs_, rr_, rsat, rowsat = block
    sm, smr, ssat, y, dvb, dvvb = scratch
    ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2 = kernels
    method, line_sigma, min_snr, noise_px, max_width_fwhm, min_purity, ambiguity_ratio, cog_half = settings
    out_u, out_width, out_peak, out_snr, out_draw, out_reason, out_clipped = out
    H = lo.shape[0]
    Ka = (ga.shape[0] - 1) // 2
    Rs = (gs0.shape[0] - 1) // 2
    nrows = vb - va
    for v in range(r0, r1):
        if lo[v] > hi[v]:
            continue
        vi = v - va
        lo_v = lo[v]
        hi_v = hi[v]
        el = elo[v]
        eh = ehi[v]
        sig2 = line_sigma * 2.3548200450309493
        b0 = int(math.ceil(2.5 * line_sigma)) + 1
        b1 = b0 + 3
        bm = 0.5 * (b0 + b1)
        m2 = margin - 1
        # symmetric truncation at the image's ends keeps the smoothing unbiased on a slanted line
        Kv = min(Ka, v, H - 1 - v)
        wsum = np.float32(0.0)
        for k in range(-Kv, Kv + 1):
            wsum += ga[k + Ka]
        inv = np.float32(1.0) / wsum
        # stage 1: the search window (and one column each side); the peak is its largest local maximum
        c_a = max(lo_v - 1, el)
        c_b = min(hi_v + 1, eh)
        _smooth_row(rs_, vi, Kv, ga, Ka, inv, c_a - cl, c_b - cl, sm)
        k = -1
        best = -np.inf
        for u in range(max(lo_v, el + 1), min(hi_v, eh - 1) + 1):
            j = u - cl
            val = sm[j]
            if val > best and val >= sm[j - 1] and val >= sm[j + 1]:
                best = val
                k = u
        if k < 0:
            continue
        # stage 2: the columns around the peak that the baseline and the estimators need
        wl = max(k - m2, el)
        wh = min(k + m2, eh)
        if wl < c_a:
            _smooth_row(rs_, vi, Kv, ga, Ka, inv, wl - cl, c_a - 1 - cl, sm)
        if wh > c_b:
            _smooth_row(rs_, vi, Kv, ga, Ka, inv, c_b + 1 - cl, wh - cl, sm)
        wl = min(wl, c_a)
        wh = max(wh, c_b)
        any_sat = False
        for kk in range(-Kv, Kv + 1):
            if rowsat[vi + kk]:
                any_sat = True
                break
        # a clipped peak: its plateau (columns mostly made of clipped samples) anchors the baseline
        lref = k
        rref = k
        plateau = False
        if any_sat:
            _sat_row(rsat, vi, Kv, ga, Ka, inv, wl - cl, wh - cl, ssat)
            if ssat[k - cl] >= 0.5:
                xa = max(k - m2 - extra, el)
                xb = min(k + m2 + extra, eh)
                if xa < wl:
                    _smooth_row(rs_, vi, Kv, ga, Ka, inv, xa - cl, wl - 1 - cl, sm)
                    _sat_row(rsat, vi, Kv, ga, Ka, inv, xa - cl, wl - 1 - cl, ssat)
                if xb > wh:
                    _smooth_row(rs_, vi, Kv, ga, Ka, inv, wh + 1 - cl, xb - cl, sm)
                    _sat_row(rsat, vi, Kv, ga, Ka, inv, wh + 1 - cl, xb - cl, ssat)
                wl = min(wl, xa)
                wh = max(wh, xb)
                while lref - 1 >= wl and ssat[lref - 1 - cl] >= 0.5:
                    lref -= 1
                while rref + 1 <= wh and ssat[rref + 1 - cl] >= 0.5:
                    rref += 1
                if rref - lref + 1 > max_width_fwhm:
                    # a saturated blob much wider than the line: a white (grey) clipped highlight
                    # if most of it is clipped in all channels, else a coloured blob
                    nw_ = 0
                    for u in range(lref, rref + 1):
                        if rsat[vi, u - cl] == 2:
                            nw_ += 1
                    out_reason[v] = NOT_LASER if 2 * nw_ > rref - lref + 1 else TOO_WIDE
                    continue
                plateau = rref > lref
        # local linear baseline from both sides of the peak (of its plateau)
        sl_, sr_ = _side_means(sm, cl, lref, rref, b0, b1, wl, wh)
        if not sl_ == sl_:
            continue
        xlb = lref - bm
        xrb = rref + bm
        slope = (sr_ - sl_) / (xrb - xlb)
        for u in range(wl, wh + 1):
            y[u - cl] = sm[u - cl] - (sl_ + slope * (u - xlb))
        A = y[k - cl]
        snr = A / noise_px if noise_px > 0 else np.inf
        out_peak[v] = A
        out_snr[v] = snr
        if not snr >= min_snr:
            # a bright peak of the plain signal where the laser signal has none: a grey highlight
            _smooth_row(rr_, vi, Kv, ga, Ka, inv, wl - cl, wh - cl, smr)
            rl, rr2 = _side_means(smr, cl, k, k, b0, b1, wl, wh)
            rbest = -np.inf
            for u in range(max(lo_v, wl), min(hi_v, wh) + 1):
                val = smr[u - cl] - (0.5 * (rl + rr2) + (rr2 - rl) / (2.0 * bm) * (u - k))
                if val > rbest:
                    rbest = val
            nsat = False
            if any_sat:
                for u in range(max(lo_v, wl), min(hi_v, wh) + 1):
                    if ssat[u - cl] >= 0.5:
                        nsat = True
                        break
            if (rbest > 2.0 * min_snr * noise_px and (A <= 0 or rbest > 3.0 * A)) or nsat:
                out_reason[v] = NOT_LASER
            elif snr >= 0.5 * min_snr:
                out_reason[v] = LOW_SNR
            continue
        # something clipped, or much brighter on one side, where the baseline is taken: the line runs
        # along a saturated blob or an edge; its centre cannot be trusted
        if any_sat:
            blob = 0
            for d in range(b0, b1 + 1):
                for u in (lref - d, rref + d):
                    if wl <= u <= wh and ssat[u - cl] > 0.1:
                        blob = max(blob, 1)
                        if rsat[vi, u - cl] == 2:
                            blob = 2
            if blob > 0:
                # a white (grey) clipped highlight, or a clipped coloured blob
                out_reason[v] = NOT_LASER if blob == 2 else TOO_WIDE
                continue
        if abs(sr_ - sl_) > A:
            out_reason[v] = AMBIGUOUS
            continue
        # colour at the peak: the light the peak adds over its baseline must be mostly of the laser's
        # colour. The plain (no grey suppression) amplitude Ar of a laser peak equals its laser
        # amplitude As; grey light under the peak raises Ar (As / Ar < min_purity: a highlight), and a
        # peak that the grey suppression makes of a colour contrast (a vessel: darker in green and
        # blue than around it) adds little or no plain light (Ar < As / 2). Both on the raw rows
        # v-1..v+1, at the peak and at the baseline columns.
        As = 0.0
        Ar = 0.0
        for vv in range(max(vi - 1, 0), min(vi + 1, nrows - 1) + 1):
            sl3, sr3 = _side_means(rs_[vv], cl, lref, rref, b0, b1, wl, wh)
            rl3, rr3 = _side_means(rr_[vv], cl, lref, rref, b0, b1, wl, wh)
            f = (k - xlb) / (xrb - xlb)
            As += rs_[vv, k - cl] - (sl3 + (sr3 - sl3) * f)
            Ar += rr_[vv, k - cl] - (rl3 + (rr3 - rl3) * f)
        if Ar < 0.5 * As or As < min_purity * Ar:
            out_reason[v] = NOT_LASER
            continue
        # width: half-level crossings
        half_ = 0.5 * A
        xl = np.nan
        for u in range(k - 1, wl - 1, -1):
            if y[u - cl] < half_:
                xl = u + (half_ - y[u - cl]) / (y[u + 1 - cl] - y[u - cl])
                break
        xr = np.nan
        for u in range(k + 1, wh + 1):
            if y[u - cl] < half_:
                xr = u - 1 + (y[u - 1 - cl] - half_) / (y[u - 1 - cl] - y[u - cl])
                break
        if not (xl == xl and xr == xr):
            out_reason[v] = TOO_WIDE
            continue
        fwhm = xr - xl
        out_width[v] = fwhm
        # (a clipped peak is wider at half its clipped height than the line; its plateau was tested)
        if fwhm > max_width_fwhm and not plateau:
            out_reason[v] = TOO_WIDE
            continue
        # clipped peak: a plateau of at least two columns within the half-level crossings that are
        # mostly made of clipped samples (a few clipped speckle grains do not count)
        clipped = False
        if any_sat:
            nplat = 0
            for u in range(int(math.floor(xl)), int(math.ceil(xr)) + 1):
                if wl <= u <= wh and ssat[u - cl] >= 0.5:
                    nplat += 1
            clipped = nplat >= 2
        # ambiguity: another local maximum in the window, well away from the peak, almost as strong
        amb = False
        for u in range(max(lo_v, wl + 1), min(hi_v, wh - 1) + 1):
            if u > int(math.floor(xl)) - sig2 and u < int(math.ceil(xr)) + sig2:
                continue
            yy = y[u - cl]
            if yy >= ambiguity_ratio * A and yy >= y[u - 1 - cl] and yy >= y[u + 1 - cl]:
                amb = True
                break
        # sub-pixel centre
        uc = np.nan
        if clipped:
            # a Gaussian fitted to the unclipped flanks, else the middle of the plateau (of the
            # half-level crossings): never the method on the clipped top, which is not the line's
            out_clipped[v] = 1
            uc = _flank_fit(y, ssat, cl, wl, wh, k, xl, xr, A, line_sigma)
            if not uc == uc:
                uc = 0.5 * (xl + xr)
        elif method == PARABOLIC:
            # on the profile smoothed by [1, 2, 1] / 4 across: a 3-point parabola's bias on a
            # Gaussian of sigma 1.5 px drops from 0.021 to 0.017 px (and the noise with it)
            # (it needs columns k-2..k+2: nearer the window's ends, the fallback below takes the row)
            if k - 2 >= wl and k + 2 <= wh:
                j = k - cl
                ym = 0.25 * y[j - 2] + 0.5 * y[j - 1] + 0.25 * y[j]
                y0 = 0.25 * y[j - 1] + 0.5 * y[j] + 0.25 * y[j + 1]
                yp = 0.25 * y[j] + 0.5 * y[j + 1] + 0.25 * y[j + 2]
                den = ym - 2.0 * y0 + yp
                if den < 0:
                    uc = k + 0.5 * (ym - yp) / den
        elif method == GAUSSIAN:
            j = k - cl
            ym = y[j - 1]
            y0 = y[j]
            yp = y[j + 1]
            if ym > 0 and yp > 0 and y0 > 0:
                lm = math.log(ym)
                l0 = math.log(y0)
                lp = math.log(yp)
                den = lm - 2.0 * l0 + lp
                if den < 0:
                    uc = k + 0.5 * (lm - lp) / den
            if not uc == uc:
                den = ym - 2.0 * y0 + yp
                if den < 0:
                    uc = k + 0.5 * (ym - yp) / den
        elif method == COG:
            c = float(k)
            for _ in range(3):
                sw, swx = _cog_sums(y, cl, c - cog_half, c + cog_half, wl, wh, 0.0, 0.0, 0.0)
                if sw <= 0:
                    break
                cn = swx / sw
                if abs(cn - k) > 2.0:
                    break
                c = cn
            uc = c
        else:  # STEGER
            # its derivative windows need columns k-1-Rs..k+1+Rs: nearer the window's ends (the
            # image's edges) it fails, and the fallback below takes the row
            uc = np.nan
            if k - 1 - Rs >= wl and k + 1 + Rs <= wh:
                uc = _steger(sm, rs_, vi, v, H, cl, k, slope, ga1, ga2, gs0, gs1, gs2, Ka, Rs, dvb, dvvb)
            if uc == uc:
                uc = _newton_refine(sm, cl, uc, wl, wh, slope, tab1, tab2, Rs)
        lim = 1.5 + 0.5 * (rref - lref)
        if not uc == uc or abs(uc - 0.5 * (lref + rref)) > lim:
            # the estimator failed on this profile: the centre of the half-level crossings
            uc = 0.5 * (xl + xr)
        # the raw rows' baseline (same columns)
        rbl, rbr = _side_means(rs_[vi], cl, lref, rref, b0, b1, wl, wh)
        # the line must be in this row itself (rows v-1..v+1 at the centre), not only in the rows the
        # along-line smoothing reaches (the edge of an occluder)
        ur = int(math.floor(uc + 0.5))
        num = 0.0
        den = 0.0
        for vv in range(max(vi - 1, 0), min(vi + 1, nrows - 1) + 1):
            for u in range(max(ur - 1, wl), min(ur + 1, wh) + 1):
                num += rs_[vv, u - cl] - (rbl + (rbr - rbl) * (u - xlb) / (xrb - xlb))
                den += y[u - cl]
        if den > 0 and num < 0.25 * den:
            out_reason[v] = NO_PEAK
            continue
        # and the raw row must not hold a clearly stronger peak elsewhere in the window (where the
        # line jumps, the smoothing can bring in the other side's line)
        r_at = -np.inf
        r_far = -np.inf
        for u in range(max(lo_v, wl + 1), min(hi_v, wh - 1) + 1):
            yr = rs_[vi, u - cl] - (rbl + (rbr - rbl) * (u - xlb) / (xrb - xlb))
            if abs(u - uc) <= 1.5 + 0.5 * (rref - lref):
                r_at = max(r_at, yr)
            elif abs(u - uc) > fwhm and rs_[vi, u - cl] >= rs_[vi, u - 1 - cl] and rs_[vi, u - cl] >= rs_[vi, u + 1 - cl]:
                r_far = max(r_far, yr)
        if r_far > 2.0 * max(r_at, 0.0) and r_far > min_snr * noise_px:
            amb = True
        out_u[v] = uc
        # the centre of the raw (unsmoothed) row by the same method: its deviation from the smoothed
        # centre measures the speckle and the noise that the smoothing averages
        out_draw[v] = _raw_offset(rs_, vi, cl, wl, wh, uc, xlb, xrb, rbl, rbr, method, clipped, cog_half, gs1, gs2, Rs)
        out_reason[v] = AMBIGUOUS if amb else OK


@numba.njit(cache=True, nogil=True)
def _raw_offset(rs_, vi, cl, wl, wh, uc, xlb, xrb, rbl, rbr, method, clipped, cog_half, gs1, gs2, Rs):
    """Offset from ``uc`` of the centre of the raw row (block row ``vi``, local linear baseline
    through (xlb, rbl) and (xrb, rbr)) by the detector's method (COG for clipped peaks), clipped
    to +-cog_half."""
    bsl = (rbr - rbl) / (xrb - xlb)
    base0 = rbl - bsl * xlb
    k = 0
    j = int(math.floor(uc + 0.5))
    d = np.nan
    if method == COG or clipped:
        sw, swx = _cog_sums(rs_[vi], cl, uc - cog_half, uc + cog_half, wl, wh, base0, bsl, uc)
        if sw > 0:
            d = swx / sw
    elif method == STEGER:
        if j - Rs >= wl and j + Rs <= wh:
            ru = 0.0
            ruu = 0.0
            for m in range(-Rs, Rs + 1):
                x = rs_[vi, j + m - cl]
                ru += gs1[m + Rs] * x
                ruu += gs2[m + Rs] * x
            ru -= bsl
            if ruu < 0:
                d = j - ru / ruu - uc
    else:
        if j - 3 >= wl and j + 3 <= wh:
            ym = rs_[vi, j - 1 - cl] - (base0 + bsl * (j - 1 - k))
            y0 = rs_[vi, j - cl] - (base0 + bsl * (j - k))
            yp = rs_[vi, j + 1 - cl] - (base0 + bsl * (j + 1 - k))
            if method == PARABOLIC:
                ymm = rs_[vi, j - 2 - cl] - (base0 + bsl * (j - 2 - k))
                ypp = rs_[vi, j + 2 - cl] - (base0 + bsl * (j + 2 - k))
                ym, y0, yp = (0.25 * ymm + 0.5 * ym + 0.25 * y0, 0.25 * ym + 0.5 * y0 + 0.25 * yp,
                              0.25 * y0 + 0.5 * yp + 0.25 * ypp)
            elif ym > 0 and y0 > 0 and yp > 0:
                ym = math.log(ym)
                y0 = math.log(y0)
                yp = math.log(yp)
            den = ym - 2.0 * y0 + yp
            if den < 0:
                d = j + 0.5 * (ym - yp) / den - uc
    if not d == d:
        return cog_half
    return min(max(d, -cog_half), cog_half)


@numba.njit(cache=True, nogil=True)
def _flank_fit(y, ssat, cl, wl, wh, k, xl, xr, A, line_sigma):
    """Centre of a clipped peak: weighted least-squares parabola on the log of the unsaturated
    flank samples (weights y^2), i.e. a Gaussian fitted to the flanks (columns with more than 10 %
    of clipped weight are left out). NaN when the flanks do not make a Gaussian of about the
    line's width (then the caller's method runs on the clipped profile)."""
    reach = int(math.ceil(2.5 * line_sigma)) + 1
    a = int(math.floor(xl)) - reach
    b = int(math.ceil(xr)) + reach
    s0 = s1 = s2 = s3 = s4 = 0.0
    t0 = t1 = t2 = 0.0
    nl = 0
    nr = 0
    for u in range(max(a, wl), min(b, wh) + 1):
        if ssat[u - cl] > 0.1:
            continue
        yy = y[u - cl]
        if yy < 0.08 * A:
            continue
        x = float(u - k)
        w = yy * yy
        ly = math.log(yy)
        s0 += w
        s1 += w * x
        s2 += w * x * x
        s3 += w * x * x * x
        s4 += w * x * x * x * x
        t0 += w * ly
        t1 += w * ly * x
        t2 += w * ly * x * x
        if u < k:
            nl += 1
        else:
            nr += 1
    if nl == 0 or nr == 0 or nl + nr < 3:
        return np.nan
    # solve [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]] c = [t0 t1 t2] (Cramer's rule)
    det = (s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2))
    if det == 0:
        return np.nan
    c1 = (s0 * (t1 * s4 - s3 * t2) - t0 * (s1 * s4 - s3 * s2) + s2 * (s1 * t2 - t1 * s2)) / det
    c2 = (s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * (s1 * s3 - s2 * s2)) / det
    if not c2 < 0:
        return np.nan
    sig = math.sqrt(-0.5 / c2)
    if sig > 2.5 * line_sigma or sig < 0.4 * line_sigma:
        return np.nan
    uc = k - 0.5 * c1 / c2
    if uc < xl or uc > xr:
        return np.nan
    return uc


@numba.njit(cache=True, nogil=True)
def _steger(sm, rs_, vi, v, H, cl, k, slope, ga1, ga2, gs0, gs1, gs2, Ka, Rs, dvb, dvvb):
    """Steger's sub-pixel line point, intersected with row v (block row ``vi``).

    At the candidate pixels k-1, k, k+1: gradient and Hessian of the signal smoothed by the
    along-line kernel (v) and by ``gs0`` (u); the normal n is the eigenvector of the most negative
    eigenvalue (a bright line); the line point is p + t n with t = -(n . grad) / (n^T H n); it
    belongs to the pixel when |t n_u|, |t n_v| <= 0.5. The line through it (perpendicular to n)
    meets row v at u = p_u + t / n_u. The gradient of the local baseline is taken out of r_u.
    """
    # v derivatives of the raw block at columns k-1-Rs .. k+1+Rs (symmetric truncation at the ends)
    c_lo = k - 1 - Rs
    nc = 2 * Rs + 3
    Kv = min(Ka, v, H - 1 - v)
    for ci in range(nc):
        dvb[ci] = 0.0
        dvvb[ci] = 0.0
    b = c_lo - cl
    for kk in range(-Kv, Kv + 1):
        g1 = ga1[kk + Ka]
        g2 = ga2[kk + Ka]
        r = rs_[vi + kk, b:b + nc]  # a view indexed from 0 (vectorises)
        for ci in range(nc):
            x = r[ci]
            dvb[ci] += g1 * x
            dvvb[ci] += g2 * x
    best_u = np.nan
    best_l = 0.0
    fb_u = np.nan
    for j in range(k - 1, k + 2):
        ru = 0.0
        ruu = 0.0
        rv = 0.0
        rvv = 0.0
        ruv = 0.0
        for m in range(-Rs, Rs + 1):
            x = sm[j + m - cl]
            ru += gs1[m + Rs] * x
            ruu += gs2[m + Rs] * x
            ci = j + m - c_lo
            rv += gs0[m + Rs] * dvb[ci]
            rvv += gs0[m + Rs] * dvvb[ci]
            ruv += gs1[m + Rs] * dvb[ci]
        ru -= slope
        if j == k and ruu < 0:
            fb_u = j - ru / ruu
        # most negative eigenvalue of [[ruu, ruv], [ruv, rvv]] and its eigenvector
        tr = 0.5 * (ruu + rvv)
        df = 0.5 * (ruu - rvv)
        rad = math.sqrt(df * df + ruv * ruv)
        lam = tr - rad
        if not lam < 0:
            continue
        # eigenvector: (ruv, lam - ruu) or (lam - rvv, ruv), whichever is longer
        ax, ay = ruv, lam - ruu
        bx, by = lam - rvv, ruv
        if ax * ax + ay * ay >= bx * bx + by * by:
            nu, nv = ax, ay
        else:
            nu, nv = bx, by
        nrm = math.sqrt(nu * nu + nv * nv)
        if nrm == 0:
            nu, nv = 1.0, 0.0
        else:
            nu /= nrm
            nv /= nrm
        if abs(nu) < 0.5:
            continue  # the line runs along the row here: not this axis' case
        den = ruu * nu * nu + 2.0 * ruv * nu * nv + rvv * nv * nv
        if den >= 0:
            continue
        t = -(ru * nu + rv * nv) / den
        if abs(t * nu) <= 0.5 + 1e-9 and abs(t * nv) <= 0.5 + 1e-9:
            if -lam > best_l:
                best_l = -lam
                best_u = j + t / nu
    if best_u == best_u:
        return best_u
    return fb_u


@numba.njit(cache=True, nogil=True)
def _newton_refine(sm, cl, uc, wl, wh, slope, tab1, tab2, Rs):
    """One Newton step along u on the continuous Gaussian interpolant F(x) = sum_m f[m] G(x - m)
    of the row (the kernel tables hold G' and G'' at fractional shifts in [-0.5, 0.5]): removes
    the O(t^3 / sigma^2) bias of a single Taylor step taken from a pixel centre."""
    nt = tab1.shape[0]
    j = int(math.floor(uc + 0.5))
    if j - Rs < wl or j + Rs > wh:
        return uc
    i = int(math.floor((uc - j + 0.5) * (nt - 1) + 0.5))
    if i < 0:
        i = 0
    elif i > nt - 1:
        i = nt - 1
    x = j - 0.5 + i / (nt - 1)
    f1 = 0.0
    f2 = 0.0
    for m in range(-Rs, Rs + 1):
        val = sm[j + m - cl]
        f1 += tab1[i, m + Rs] * val
        f2 += tab2[i, m + Rs] * val
    f1 -= slope
    if not f2 < 0:
        return uc
    xn = x - f1 / f2
    if abs(xn - uc) > 0.5:
        return uc
    return xn


@numba.njit(cache=True, nogil=True)
def finish(u, reason, peak, snr, width, draw, line_sigma, ga, gain,
           floor_px, speckle_rows, do_cont, half, outlier_px, min_snr, min_rel_peak, out_sigma, out_conf):
    """Uncertainty, continuity check and confidence of the per-row centres (in place on ``reason``).

    First, a peak below ``min_rel_peak`` times the mean peak of the valid rows within +-``speckle_rows``
    is dropped (reason 4): a texture or noise bump found where the line itself is hidden.
    The raw rows' centres e(v) scatter about the truth (speckle, noise); the detector's centre is
    their average by the along-line kernel g, with error variance var(e) F, F = sum_kl g_k g_l
    rho(k - l) (rho: the correlation of e along the line, the speckle grain). The offsets
    d = e - g * e of the raw rows from the smoothed centre (``draw``) are observed: var(d) =
    var(e) (1 - 2 G + F), G = sum_k g_k rho(k), and rho is read off the correlation of d at small
    lags (up to its first zero; the grain is shorter than the smoothing). So

        sigma_px^2 = floor^2 + gain^2 var_loc(d) F / (1 - 2 G + F)

    with var_loc(d) the mean of d^2 over the valid rows within +-``speckle_rows`` (clipped at 4
    robust sigmas) and ``gain`` the method's calibration (F of the truncated kernel near the
    image's ends).
    Continuity: a point farther than max(outlier_px, 4 sigma) from the median of its valid
    neighbours within +-``half`` rows, or with none, gets reason 5.
    """
    H = u.shape[0]
    Ka = (ga.shape[0] - 1) // 2
    R = speckle_rows
    # peaks much weaker than the line's around them (+-R rows): texture or noise, not the line
    if min_rel_peak > 0:
        pp = np.zeros(H + 1)
        pc = np.zeros(H + 1)
        for v in range(H):
            ok_ = reason[v] == OK and peak[v] > 0
            pp[v + 1] = pp[v] + (peak[v] if ok_ else 0.0)
            pc[v + 1] = pc[v] + (1.0 if ok_ else 0.0)
        for v in range(H):
            if reason[v] != OK:
                continue
            a = max(v - R, 0)
            b = min(v + R + 1, H)
            mean_ = (pp[b] - pp[a]) / max(pc[b] - pc[a], 1.0)
            if not peak[v] >= min_rel_peak * mean_:
                reason[v] = LOW_SNR
                u[v] = np.nan
    okr = np.zeros(H, np.bool_)
    nv = 0
    for v in range(H):
        if reason[v] == OK and draw[v] == draw[v]:
            okr[v] = True
            nv += 1
    # robust scale of d, then the running mean of the clipped d^2
    dd = np.empty(max(nv, 1))
    i = 0
    for v in range(H):
        if okr[v]:
            dd[i] = abs(draw[v])
            i += 1
    lim2 = np.inf
    if nv > 0:
        sc = 1.4826 * np.median(dd[:nv])
        lim2 = (4.0 * sc) ** 2 if sc > 0 else np.inf
    dc = np.zeros(H)
    pd = np.zeros(H + 1)
    pn = np.zeros(H + 1)
    for v in range(H):
        x = 0.0
        c = 0.0
        if okr[v]:
            dv = draw[v]
            if dv * dv > lim2:
                dv = math.copysign(math.sqrt(lim2), dv)
            dc[v] = dv
            x = dv * dv
            c = 1.0
        pd[v + 1] = pd[v] + x
        pn[v + 1] = pn[v] + c
    # correlation of d along the line up to its first zero
    nl = 2 * Ka
    corr = np.zeros(nl + 1)
    corr[0] = 1.0
    s00 = pd[H] / max(pn[H], 1.0)
    for dl in range(1, nl + 1):
        sxy = 0.0
        cnt = 0.0
        for v in range(H - dl):
            if okr[v] and okr[v + dl]:
                sxy += dc[v] * dc[v + dl]
                cnt += 1.0
        c = (sxy / cnt) / s00 if cnt > 10 and s00 > 0 else 0.0
        if not c > 0:
            break
        corr[dl] = min(c, 1.0)
    F = 0.0
    G = 0.0
    for k in range(2 * Ka + 1):
        G += ga[k] * corr[abs(k - Ka)]
        for l in range(2 * Ka + 1):
            F += ga[k] * ga[l] * corr[abs(k - l)]
    den = 1.0 - 2.0 * G + F
    den = den if den > 0.05 else 0.05
    for v in range(H):
        if not u[v] == u[v]:
            out_sigma[v] = np.nan
            continue
        a = max(v - R, 0)
        b = min(v + R + 1, H)
        n = pn[b] - pn[a]
        vd = (pd[b] - pd[a]) / n if n > 0 else 0.0
        Fv = F
        Kv = min(Ka, v, H - 1 - v)
        if Kv < Ka:
            # near the image's ends the smoothing is truncated (symmetrically): it averages less
            gs = 0.0
            for k in range(-Kv, Kv + 1):
                gs += ga[k + Ka]
            Fv = 0.0
            for k in range(-Kv, Kv + 1):
                for l in range(-Kv, Kv + 1):
                    Fv += ga[k + Ka] * ga[l + Ka] * corr[abs(k - l)]
            Fv /= gs * gs
        out_sigma[v] = math.sqrt(floor_px * floor_px + gain * gain * vd * Fv / den)
    # continuity along the line
    buf = np.empty(2 * half + 1, np.float64)
    cont = np.ones(H)
    if do_cont:
        bad = np.zeros(H, np.bool_)
        for v in range(H):
            if reason[v] != OK or not u[v] == u[v]:
                continue
            n = 0
            for k in range(-half, half + 1):
                vv = v + k
                if k != 0 and 0 <= vv < H and reason[vv] == OK and u[vv] == u[vv]:
                    x = u[vv]
                    i = n
                    while i > 0 and buf[i - 1] > x:
                        buf[i] = buf[i - 1]
                        i -= 1
                    buf[i] = x
                    n += 1
            if n == 0:
                bad[v] = True
                cont[v] = 0.5
                continue
            med = buf[n // 2] if n % 2 == 1 else 0.5 * (buf[n // 2 - 1] + buf[n // 2])
            lim = max(outlier_px, 4.0 * out_sigma[v])
            dev = abs(u[v] - med)
            if dev > lim:
                bad[v] = True
            cont[v] = math.exp(-0.5 * (dev / lim) ** 2)
        for v in range(H):
            if bad[v]:
                reason[v] = AMBIGUOUS
    # confidence: SNR, width, agreement with the neighbours
    s2 = 2.0 * min_snr
    fw = 2.3548200450309493 * line_sigma
    for v in range(H):
        if reason[v] != OK and reason[v] != AMBIGUOUS:
            out_conf[v] = 0.0
            out_sigma[v] = np.nan
            u[v] = np.nan
            continue
        q = snr[v]
        c_snr = q * q / (q * q + s2 * s2) if q == q else 0.0
        wr = width[v] / fw if width[v] == width[v] else 1.0
        c_w = math.exp(-0.5 * ((wr - 1.0) / 0.6) ** 2)
        if c_w < 0.2:
            c_w = 0.2
        c = c_snr * c_w * cont[v]
        if reason[v] == AMBIGUOUS:
            c *= 0.25
        out_conf[v] = min(max(c, 0.0), 1.0)
