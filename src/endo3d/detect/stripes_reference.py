"""The coded-stripe detector in plain NumPy/SciPy: what :mod:`endo3d.detect.stripes` computes.

This is the reference the Numba kernels of :mod:`endo3d.detect.stripes` are tested against
(``tests/detect/test_stripes_reference.py``: every output compared on small rendered frames of both
coded patterns and on hand-made arrays). It is slow (whole rows and arrays at a time where that is
plain, Python loops over peaks and segments where the kernels walk them) and meant to be read:
change a step here first, then in the kernels, and keep the two equal. It does not import the
kernels; it uses the options and result dataclasses and the colour unmixing
(:func:`endo3d.detect.line.signal_coefficients`).

Conventions: images are (rows, cols) arrays (``(H, W, C)`` with channels); a point is (u, v) =
(column, row), px. The stripes run along the columns, so each row crosses every stripe once. The
signal is float32 as in the kernels; the peak moments and everything after them are float64,
summed in the kernels' order where a decision depends on them (the segments' end fits), so that
those values agree to the bit.

The width test of the peaks (:func:`all_peaks`) leaves nothing out at the default settings: the RMS
width of a top within its +-half window is at most sqrt(2 half^2 / 3) (2.45 px at half = 3, the
top being the window's highest pixel), below ``max_width_factor * line_sigma_px`` = 3.3 px. The
zero order, blobs and specular spots are then left out by the opening (what is wider than
``background_px``), not by their width.

The steps, and the kernel each function mirrors:

1. the signal (:func:`stripe_signal`, ``stripes._stripe_signal`` with ``_fill_row``, ``_open_row``,
   ``_open9_row`` and ``_window_min``): the colour unmixing (:func:`unmix`), a Gaussian along the
   columns (:func:`along_taps`, ``stripes._along_taps``) with the rows replicated at the borders
   (:func:`smooth_along`), minus the grey opening across them (:func:`minus_opening`);
2. the noise per tile (:func:`noise_map`, ``stripes.noise_map`` with ``_tile_noise`` and
   ``_robust_sigma``: :func:`noise_sigma` of each tile, at least :func:`quantisation_sigma`);
3. the peaks (:func:`all_peaks`, ``stripes._all_peaks`` with ``_top_flags`` and ``_top_peak``), each
   held to ``min_snr`` times the noise at its pixel (:func:`noise_image`);
4. the segments: mutual nearest peaks of successive rows (:func:`segments`, ``stripes._segments``
   with ``_advance_nearest``);
5. the tracks: each segment's ends and the slope field of the long segments
   (:func:`segment_field`, ``stripes._segment_field`` with ``_segment_ends``, ``_line_fit`` and
   ``_cell_medians``; :func:`fill_field`, ``stripes._fill_field``), then the gaps bridged
   (:func:`link_tracks`, ``stripes._link_tracks`` with ``_gap_candidates`` and ``_chain``);
6. the scatter about each track's local trace (:func:`track_scatter_px`,
   ``stripes.track_scatter_px`` with ``_track_residuals``, ``_local_quadratic_residuals``,
   ``_windowed_rms`` and ``_track_scatter``).

:func:`detect_stripes` runs the six steps as :func:`endo3d.detect.stripes.detect_stripes` does, with
its arguments and its result. Also here: :func:`group_by_label` (``stripes.group_by_label``),
:func:`running_median` (``stripes.running_median``), :func:`relative_amplitude` and
:func:`find_zero_order` (their namesakes in :mod:`endo3d.detect.stripes`).

Where the two may differ (see the test module for the tolerances): the kernels of step 1 run with
fastmath (their float32 sums may be fused or reordered: the signal agrees to float32 rounding);
the kernels' quadratic fits of step 6 slide power sums along the track (within ~1e-7 px of the
direct fits made here); the greedy chaining of step 5 takes equal costs in the order of Numba's
(unstable) quicksort, here in candidate order (stable); :func:`find_zero_order` sums its boxes in
float64 here, in OpenCV's way there.

Examples
--------
Two vertical stripes on a dark frame, found by the reference:

>>> H, W = 40, 48
>>> u = np.arange(W)
>>> prof = 200.0 * (np.exp(-0.5 * ((u - 15.3) / 1.5) ** 2) + np.exp(-0.5 * ((u - 31.6) / 1.5) ** 2))
>>> img = np.round(np.tile(prof, (H, 1)) + 5.0 + np.random.default_rng(0).normal(0, 1, (H, W)))
>>> det = detect_stripes(img.clip(0, 255).astype(np.uint8), None)
>>> det.n_tracks, [round(float(np.median(det.uv[det.track == t, 0])), 1) for t in range(det.n_tracks)]
(2, [15.3, 31.6])
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import (
    distance_transform_edt,
    median_filter,
    maximum_filter1d,
    minimum_filter1d,
    uniform_filter,
)

from endo3d.detect.line import signal_coefficients
from endo3d.detect.stripes import NoiseMap, StripeDetection, StripeDetectOptions, ZeroOrder, peak_window

#: the cells (px) of the slope field that short segments borrow their end slopes from
FIELD_CELL = 64
#: segments of this many rows or more have slopes of their own (and make the slope field)
LONG_ROWS = 40
#: peaks fitted at each end of a segment for its end position and slope
END_FIT = 12


def _seq_sum(x) -> float:
    """sum of ``x`` added in index order in float64 (the kernels' loops; numpy's sum is pairwise)."""
    x = np.asarray(x, np.float64)
    return float(np.cumsum(x)[-1]) if x.size else 0.0


# ---------------------------------------------------------------------- 1. the signal
def unmix(image: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """(H, W) float32 laser signal of a frame: the ruler's colour unmixing, per pixel.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) array
        Any dtype; uint8, uint16 and float32 are read as they are, others cast to float32 first.
    weights : (3,) laser colour, or None for a grey frame (the signal is then the grey value)

    Returns
    -------
    (H, W) float32, ``(p0 x0 + p1 x1) + p2 x2`` with ``p`` the laser row of
    :func:`~endo3d.detect.line.signal_coefficients` (float32 products and sums).
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 3):
        raise ValueError(f"image: must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
    if img.shape[2] == 3:
        if weights is None:
            raise ValueError("weights: a colour frame needs the laser colour weights")
        p = signal_coefficients(np.asarray(weights, float))[0].astype(np.float32)
    else:
        p = np.ones(1, np.float32)
    x = img.astype(np.float32)  # (exact for uint8 and uint16)
    if x.shape[2] == 3:
        return (p[0] * x[..., 0] + p[1] * x[..., 1]) + p[2] * x[..., 2]
    return p[0] * x[..., 0]


def along_taps(sigma: float) -> np.ndarray:
    """(K,) float32 Gaussian taps of 1-sigma ``sigma`` px along the stripes, K = 2 ceil(3 sigma) + 1
    (``[1]`` for no smoothing): OpenCV's ``getGaussianKernel``, which the detector takes
    (``stripes._along_taps``), computed the same way (exp in float64, normalised by the reciprocal
    of the sum), so the taps agree to the bit."""
    if sigma <= 0:
        return np.ones(1, np.float32)
    k = int(2 * np.ceil(3 * sigma) + 1)
    x = np.arange(k) - (k - 1) / 2
    t = np.exp((-0.5 / (sigma * sigma)) * x * x)
    return (t * (1.0 / _seq_sum(t))).astype(np.float32)


def smooth_along(sig: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """(H, W) float32 ``sig`` smoothed along the columns (along the stripes) by the symmetric ``taps``.

    Rows beyond the image are the border rows repeated. With 7 taps (the default smoothing of 1 px)
    the kernel applies the symmetric taps to sums of row pairs, ``t0 (s0 + s6) + t1 (s1 + s5) +
    t2 (s2 + s4) + t3 s3``; with other counts it adds ``t_k s_k`` in tap order. Both are done here
    in the same order, in float32.
    """
    H = sig.shape[0]
    K = taps.shape[0]
    R = K // 2
    rows = np.arange(H)
    # s[k]: the rows k - R away, clipped to the image (the border rows replicated)
    s = [sig[np.clip(rows + k - R, 0, H - 1)] for k in range(K)]
    t = taps.astype(np.float32)
    if K == 7:
        return t[0] * (s[0] + s[6]) + t[1] * (s[1] + s[5]) + t[2] * (s[2] + s[4]) + t[3] * s[3]
    out = t[0] * s[0]
    for k in range(1, K):
        out = out + t[k] * s[k]
    return out


def minus_opening(sm: np.ndarray, width: int) -> np.ndarray:
    """(H, W) float32 ``sm`` minus its grey opening along the rows (flat element of ``width``, odd).

    The opening (erosion, then dilation) keeps what is at least ``width`` wide: the background under
    the stripes; what is narrower (the stripes) is left after the subtraction. The windows are
    clipped at the row ends (SciPy's ``nearest`` mode repeats the end pixel, which changes neither a
    minimum nor a maximum). Minima are exact, so this agrees with the kernel to the bit.
    """
    ero = minimum_filter1d(sm, width, axis=1, mode="nearest")
    opened = maximum_filter1d(ero, width, axis=1, mode="nearest")
    return sm - opened


def stripe_signal(image: np.ndarray, weights: np.ndarray | None, options: StripeDetectOptions) -> np.ndarray:
    """(H, W) float32 background-free laser signal, the input of the peak search.

    Mirrors :func:`endo3d.detect.stripes.stripe_signal` (kernel ``_stripe_signal``): the unmixing
    (:func:`unmix`), a Gaussian of ``smooth_along_px`` along the stripes (:func:`smooth_along`),
    minus the opening of ``2 (background_px // 2) + 1`` px across them (:func:`minus_opening`).
    """
    sig = unmix(image, weights)
    sm = smooth_along(sig, along_taps(float(options.smooth_along_px)))
    return minus_opening(sm, 2 * (int(options.background_px) // 2) + 1)


# ---------------------------------------------------------------------- 2. the noise
def abs_second_differences(sig: np.ndarray, row_step: int = 8) -> np.ndarray:
    """(n,) float32 ``|s[u + 2] - 2 s[u + 1] + s[u]|`` along rows 0, row_step, 2 row_step, ... of
    ``sig`` (H, W), flattened row by row (computed in float64 from the float32 signal, then rounded
    to float32, as the kernel ``_abs_second_differences`` does)."""
    s = sig[::row_step].astype(np.float64)
    d = np.abs(s[:, 2:] - 2.0 * s[:, 1:-1] + s[:, :-2])
    return d.astype(np.float32).ravel()


def noise_sigma(sig: np.ndarray, row_step: int = 8) -> float:
    """Robust noise sigma of a background-free signal ``sig`` (H, W), signal units.

    The MAD of the horizontal second differences (:func:`abs_second_differences`), leaving out those
    beyond 5 times their median (stripe flanks), over sqrt(6) (the second difference of white noise
    has 6 times its variance), plus 1e-6; 1e-6 when there is nothing to measure. The medians are
    numpy's of the float32 values (the middle pair averaged in float32), the cut compared in
    float32: the same numbers as the detector's selections.
    """
    d = abs_second_differences(sig, int(row_step))
    if d.size == 0:
        return 1e-6
    med = float(np.median(d))
    low = d[d < 5 * (med + 1e-6)]  # (a Python float against float32: compared in float32)
    if low.size == 0:
        return 1e-6
    return 1.4826 * float(np.median(low)) / math.sqrt(6.0) + 1e-6


def tile_edges(n: int, tile_px: int) -> np.ndarray:
    """(k + 1,) int64 edges of k = max(1, round(n / tile_px)) near-equal tiles over n px (one tile for
    ``tile_px`` 0): tile i spans [round(i n / k), round((i + 1) n / k)) (mirrors ``stripes.tile_edges``)."""
    k = max(1, (n + tile_px // 2) // tile_px) if tile_px > 0 else 1
    return np.array([(i * n + k // 2) // k for i in range(k + 1)], dtype=np.int64)


def noise_map(sig: np.ndarray, tile_px: int = 128, row_step: int = 16, floor: float = 0.0) -> NoiseMap:
    """The noise sigma per tile of ``sig`` (H, W): :func:`noise_sigma` of each tile (its every
    ``row_step``-th row from its first), at least ``floor``, then the median of each tile's 3 x 3
    tiles, the outer ones repeated beyond the edges (mirrors ``stripes.noise_map``)."""
    H, W = sig.shape
    re, ce = tile_edges(H, int(tile_px)), tile_edges(W, int(tile_px))
    sigma = np.empty((re.size - 1, ce.size - 1))
    for i in range(re.size - 1):
        for j in range(ce.size - 1):
            tile = sig[re[i]:re[i + 1], ce[j]:ce[j + 1]]
            sigma[i, j] = max(noise_sigma(tile, row_step) if tile.shape[1] > 2 else 1e-6, floor)
    return NoiseMap(median_filter(sigma, size=3, mode="nearest"), re, ce)


def quantisation_sigma(image: np.ndarray, weights: np.ndarray | None, options: StripeDetectOptions) -> float:
    """The noise that rounding to integer pixels puts in the signal: sqrt(sum p^2 / 12 * sum g^2) for
    the unmixing coefficients p and the taps g along the stripes; 0 for a float image (mirrors
    ``stripes.quantisation_sigma``)."""
    img = np.asarray(image)
    if not (np.issubdtype(img.dtype, np.integer) or img.dtype == np.bool_):
        return 0.0
    p = (signal_coefficients(np.asarray(weights, float))[0].astype(np.float64)
         if img.ndim == 3 and img.shape[2] == 3 and weights is not None else np.ones(1))
    g = along_taps(float(options.smooth_along_px)).astype(np.float64)
    return math.sqrt(float(np.sum(p ** 2)) / 12.0 * float(np.sum(g ** 2)))


def _tile_place(x: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per coordinate x (px), the tiles i, i + 1 between whose centres it lies and its fraction f
    there (clamped to [0, 1] beyond the outer centres; i = i + 1 = 0, f = 0 for one tile)."""
    c = 0.5 * (edges[:-1] + edges[1:] - 1).astype(np.float64)
    if c.size == 1:
        z = np.zeros(x.size, np.int64)
        return z, z, np.zeros(x.size)
    i = np.clip(np.searchsorted(c, x, side="right") - 1, 0, c.size - 2)
    f = np.clip((x - c[i]) / (c[i + 1] - c[i]), 0.0, 1.0)
    return i, i + 1, f


def noise_image(nmap: NoiseMap, H: int, W: int) -> np.ndarray:
    """(H, W) float64 the noise at every pixel: bilinear between the tiles' centres, along the rows
    first and then across the columns (the kernels' order of operations)."""
    i, i1, fr = _tile_place(np.arange(H, dtype=np.float64), nmap.row_edges)
    j, j1, fc = _tile_place(np.arange(W, dtype=np.float64), nmap.col_edges)
    rows = nmap.sigma[i] * (1.0 - fr)[:, None] + nmap.sigma[i1] * fr[:, None]  # (H, TC)
    return rows[:, j] * (1.0 - fc) + rows[:, j1] * fc


# ---------------------------------------------------------------------- 3. the peaks
def top_flags(sig: np.ndarray, thr, half: int) -> np.ndarray:
    """(H, W) bool: the stripe tops, pixels ``>= thr`` (float32, or (H, W) float32) that are the highest within +-``half`` (``>=``
    those before, ``>`` those after: of a flat top the rightmost pixel), for columns
    ``half < u < W - half - 1`` (mirrors ``_top_flags``: columns ``half`` and ``W - 1 - half``, whose
    windows would fit in the row, are not looked at either)."""
    H, W = sig.shape
    f = np.zeros((H, W), bool)
    lo, hi = half + 1, W - half - 1
    if hi <= lo:
        return f
    x = sig[:, lo:hi]
    thr = np.broadcast_to(thr, sig.shape)[:, lo:hi]
    left = np.max([sig[:, lo - k:hi - k] for k in range(1, half + 1)], axis=0)
    right = np.max([sig[:, lo + k:hi + k] for k in range(1, half + 1)], axis=0)
    f[:, lo:hi] = (x >= thr) & (x >= left) & (x > right)
    return f


def all_peaks(sig: np.ndarray, min_snr: float, half: int, max_w2: float, sigma: np.ndarray,
              row_edges: np.ndarray, col_edges: np.ndarray, cap: int):
    """The peaks of the background-free signal, in row order then u (mirrors ``_all_peaks``).

    Parameters
    ----------
    sig : (H, W) float32
    min_snr : float
        A top must be at least this many local noise sigmas high (the threshold in the signal's
        float32: ``float32(min_snr * noise)``).
    half : int
        Half-width (px) of the top's neighbourhood and of the centre-of-gravity window.
    max_w2 : float
        Largest squared RMS width (px^2) of a stripe; wider tops are left out.
    sigma, row_edges, col_edges : the noise map (:class:`~endo3d.detect.stripes.NoiseMap`): the
        noise at each pixel (:func:`noise_image`) sets its threshold and the centre's uncertainty.
    cap : int
        At most this many peaks (the first ones in row order).

    Returns
    -------
    u : (P,) float64, px — centre of gravity of the positive signal over +-half
    v : (P,) int32 — row
    amp : (P,) float32 — the top's signal
    width : (P,) float32, px — RMS width about the centre
    sigma : (P,) float64, px — the centre's sigma for white noise: noise sqrt(sum (k - c)^2) / m0
    """
    W = sig.shape[1]
    empty = (np.zeros(0), np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros(0))
    if W < 2 * half + 3:
        return empty
    H = sig.shape[0]
    noise = noise_image(NoiseMap(sigma, row_edges, col_edges), H, W)
    rows, cols = np.nonzero(top_flags(sig, (min_snr * noise).astype(np.float32), half))  # row order, then u
    # the moments, added from k = -half to half in float64 as the kernel's loop does (float32 values
    # times small integers: these sums are exact, so they agree to the bit)
    m0 = np.zeros(rows.size)
    m1 = np.zeros(rows.size)
    s2 = np.zeros(rows.size)
    for k in range(-half, half + 1):
        y = np.maximum(sig[rows, cols + k].astype(np.float64), 0.0)
        m0 += y
        m1 += y * k
        s2 += y * k * k
    with np.errstate(divide="ignore", invalid="ignore"):
        c = m1 / m0
        m2 = np.maximum(s2 - c * m1, 0.0)  # sum y (k - c)^2
        e2 = half * (half + 1) * (2 * half + 1) / 3.0 + (2 * half + 1) * c * c  # sum (k - c)^2
        w2 = m2 / m0
        ok = (m0 > 0) & ~(w2 > max_w2)  # (too wide: a blob, the zero order, a specular spot)
    idx = np.flatnonzero(ok)[:cap]
    c, w2, e2, m0 = c[idx], w2[idx], e2[idx], m0[idx]
    width = np.where(w2 > 0, np.sqrt(np.maximum(w2, 0.0)), 0.0)
    return (cols[idx] + c, rows[idx].astype(np.int32), sig[rows[idx], cols[idx]].astype(np.float32),
            width.astype(np.float32), noise[rows[idx], cols[idx]] * np.sqrt(e2) / m0)


# ---------------------------------------------------------------------- 4. the segments
def _last_at_most(x: np.ndarray, value: float) -> int:
    """The last index of sorted ``x`` with x <= value (0 if none)."""
    return max(int(np.searchsorted(x, value, side="right")) - 1, 0)


def _nearest(x: np.ndarray, value: float) -> int:
    """Index of the element of sorted ``x`` nearest ``value``: the last one <= value, or the next one
    when that is strictly nearer (ties go to the left; as ``_advance_nearest`` walks)."""
    a = _last_at_most(x, value)
    if a + 1 < x.size and abs(x[a + 1] - value) < abs(x[a] - value):
        return a + 1
    return a


def segments(u: np.ndarray, v: np.ndarray, link_px: float) -> tuple[np.ndarray, int]:
    """Segment label (P,) int32 of each peak, and the number of segments (mirrors ``_segments``).

    ``u``, ``v`` (P,): peaks sorted by row, then u. A peak continues the segment of its nearest peak
    in the previous row (the row just above, when it has peaks) when that is within ``link_px``
    and no peak of this row is nearer to it (mutual nearest; a tie joins both); else it starts a
    new segment. Labels are numbered in peak order, as the kernel numbers them (so they compare
    exactly).
    """
    P = u.shape[0]
    seg = np.full(P, -1, np.int32)
    n_seg = 0
    starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]]) if P else np.zeros(0, int)
    bounds = list(zip(starts.tolist(), np.r_[starts[1:], P].astype(int).tolist()))
    prev = None  # (lo, hi) of the previous row's peaks, None when the row above has none
    for n, (i, j) in enumerate(bounds):
        if n == 0 or v[i] != v[bounds[n - 1][0]] + 1:
            prev = None
        for k in range(i, j):
            if prev is not None:
                best = prev[0] + _nearest(u[prev[0]:prev[1]], u[k])
                bd = abs(u[best] - u[k])
                q = i + _nearest(u[i:j], u[best])
                if bd <= link_px and abs(u[q] - u[best]) >= bd:
                    seg[k] = seg[best]
                    continue
            seg[k] = n_seg
            n_seg += 1
        prev = (i, j)
    return seg, n_seg


# ---------------------------------------------------------------------- 5. the tracks
def group_by_label(labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(order (Q,) int64, cuts (n + 1,) int64): the indices with label i are order[cuts[i]:cuts[i + 1]],
    in their original order; label -1 is left out (mirrors ``stripes.group_by_label``)."""
    labels = np.asarray(labels)
    keep = np.flatnonzero(labels >= 0)
    order = keep[np.argsort(labels[keep], kind="stable")].astype(np.int64)
    cuts = np.r_[0, np.cumsum(np.bincount(labels[keep], minlength=n)[:n])].astype(np.int64)
    return order, cuts


def line_fit(v: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """Least-squares ``u = a v + b`` (a = 0 when all v are equal), sums in index order (``_line_fit``)."""
    n = v.size
    mv = _seq_sum(v) / n
    mu = _seq_sum(u) / n
    dv = v - mv
    svv = _seq_sum(dv * dv)
    svu = _seq_sum(dv * (u - mu))
    a = svu / svv if svv > 0 else 0.0
    return a, mu - a * mv


def segment_ends(u: np.ndarray, v: np.ndarray, seg: np.ndarray, n_seg: int) -> np.ndarray:
    """(S, 7) per segment: first row r0, u0 and du/dv there, last row r1, u1 and du/dv there, count.

    The position and slope at each end are those of a line fitted to the first (last) 12 peaks
    (``_segment_ends``); ``u``, ``v`` in row order, so each segment's peaks are in row order.
    """
    order, cuts = group_by_label(seg, n_seg)
    out = np.empty((n_seg, 7))
    for s in range(n_seg):
        idx = order[cuts[s]:cuts[s + 1]]
        vs = v[idx].astype(np.float64)
        us = u[idx].astype(np.float64)
        m = min(END_FIT, idx.size)
        a0, b0 = line_fit(vs[:m], us[:m])
        a1, b1 = line_fit(vs[-m:], us[-m:])
        out[s] = (vs[0], a0 * vs[0] + b0, a0, vs[-1], a1 * vs[-1] + b1, a1, idx.size)
    return out


def field_cell(x: float, n: int) -> int:
    """The slope field's cell (of ``n`` along that axis) holding coordinate ``x`` px (clipped)."""
    return min(max(int(x // FIELD_CELL), 0), n - 1)


def segment_field(u: np.ndarray, v: np.ndarray, seg: np.ndarray, n_seg: int, H: int, W: int):
    """(ends, field): :func:`segment_ends`, and the slope field (ceil(H / 64), ceil(W / 64)): the median
    du/dv (end to end) of the segments of 40 rows or more whose middle is in each 64 x 64 px cell
    (NaN where there are none; mirrors ``_segment_field``)."""
    ends = segment_ends(u, v, seg, n_seg)
    gh, gw = -(-H // FIELD_CELL), -(-W // FIELD_CELL)
    slopes = [[[] for _ in range(gw)] for _ in range(gh)]
    for r0, u0, _, r1, u1, _, n in ends:
        if n >= LONG_ROWS:
            vm, um = 0.5 * (r0 + r1), 0.5 * (u0 + u1)
            slopes[field_cell(vm, gh)][field_cell(um, gw)].append((u1 - u0) / max(r1 - r0, 1.0))
    field = np.array([[np.median(c) if c else np.nan for c in row] for row in slopes]).reshape(gh, gw)
    return ends, field


def fill_field(f: np.ndarray) -> np.ndarray:
    """The slope field without NaN: an empty cell takes the nearest filled one (SciPy's Euclidean
    distance transform picks it), all 0 when none is filled (``stripes._fill_field``)."""
    empty = np.isnan(f)
    if empty.all():
        return np.zeros(f.shape)
    if not empty.any():
        return f
    _, (ii, jj) = distance_transform_edt(empty, return_indices=True)
    return f[ii, jj]


def gap_candidates(ends: np.ndarray, ok: np.ndarray, max_gap: float, tol0: float, tol_rel: float):
    """(cost, a, b): segment a's end continues into segment b's start across a gap (``_gap_candidates``).

    For each usable segment a (in index order) and each usable b starting 1 .. ``max_gap`` rows after
    a ends (by start row, ties in index order): b's start must lie within ``tol0 + tol_rel gap`` of
    a's end extrapolated along a's end slope, and a's end within that of b's start extrapolated back
    along b's start slope. Only the nearest continuations count: the b starting more than 3 rows
    after the first accepted one are not looked at (a link must not jump over a dash). The cost is
    the forward error plus 0.01 px a row of gap. At most ``16 S + 16`` pairs (as the kernel).
    """
    S = ends.shape[0]
    st_order = np.argsort(ends[:, 0], kind="stable")
    st_rows = ends[st_order, 0]
    cap = 16 * S + 16
    out = []
    for a in range(S):
        if not ok[a]:
            continue
        r, ua, du = ends[a, 3], ends[a, 4], ends[a, 5]
        lo = np.searchsorted(st_rows, r + 0.5)
        hi = np.searchsorted(st_rows, r + max_gap + 0.5)
        first_gap = None
        for b in st_order[lo:hi]:
            if first_gap is not None and ends[b, 0] - r > first_gap + 3:
                break
            if b == a or not ok[b]:
                continue
            gap = ends[b, 0] - r
            tol = tol0 + tol_rel * gap
            err = abs(ends[b, 1] - (ua + du * gap))
            if err > tol or abs(ends[b, 1] - ends[b, 2] * gap - ua) > tol:
                continue
            if first_gap is None:
                first_gap = gap
            if len(out) < cap:
                out.append((err + 0.01 * gap, a, int(b)))
    if not out:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64)
    cost, ca, cb = zip(*out)
    return np.array(cost), np.array(ca, np.int64), np.array(cb, np.int64)


def chain(S: int, ok: np.ndarray, cost: np.ndarray, ca: np.ndarray, cb: np.ndarray) -> tuple[np.ndarray, int]:
    """(track (S,) int32, n): greedy chaining, cheapest link first, one successor and one predecessor per
    segment (``_chain``). Tracks are numbered in the order of their first segment's index (usable
    segments only; the others get -1). Equal costs are taken in candidate order here; the kernel's
    quicksort is unstable, so with equal costs competing for one segment the two may differ."""
    nxt = np.full(S, -1)
    prv = np.full(S, -1)
    for i in np.argsort(cost, kind="stable"):
        if nxt[ca[i]] < 0 and prv[cb[i]] < 0:
            nxt[ca[i]] = cb[i]
            prv[cb[i]] = ca[i]
    track = np.full(S, -1, np.int32)
    n = 0
    for s in range(S):
        if ok[s] and prv[s] < 0 and track[s] < 0:
            c = s
            while c >= 0:
                track[c] = n
                c = nxt[c]
            n += 1
    return track, n


def link_tracks(ends: np.ndarray, field: np.ndarray, seg: np.ndarray, min_rows: int, max_gap: float,
                tol0: float, tol_rel: float) -> tuple[np.ndarray, int]:
    """(track (P,) int32, n_tracks): the segments chained into tracks across gaps (``_link_tracks``).

    ``ends`` (S, 7) from :func:`segment_ends` (not modified here), ``field`` NaN-free
    (:func:`fill_field`), ``seg`` (P,) the peaks' segments. Segments of fewer than ``min_rows``
    peaks are on no track (-1). A short segment (< 40 rows) takes the field's slope at each of its
    ends instead of its own: its own is too noisy to bridge a long gap.
    """
    ends = ends.copy()
    gh, gw = field.shape
    ok = ends[:, 6] >= min_rows
    for s in np.flatnonzero(ends[:, 6] < LONG_ROWS):
        ends[s, 2] = field[field_cell(ends[s, 0], gh), field_cell(ends[s, 1], gw)]
        ends[s, 5] = field[field_cell(ends[s, 3], gh), field_cell(ends[s, 4], gw)]
    cost, ca, cb = gap_candidates(ends, ok, max_gap, tol0, tol_rel)
    seg_track, n = chain(ends.shape[0], ok, cost, ca, cb)
    return seg_track[seg].astype(np.int32), n


# ---------------------------------------------------------------------- 6. the scatter
def local_quadratic_residuals(u: np.ndarray, v: np.ndarray, cuts: np.ndarray, half: float) -> np.ndarray:
    """(Q,) residual u - q(v) of each peak about the least-squares quadratic q through the peaks of its
    group within +-``half`` rows (NaN with fewer than 5 there, or a singular fit).

    ``u``, ``v`` (Q,) in group order (group g is [cuts[g], cuts[g + 1]), by row). The fit is direct
    here, in x = (v - v_i) / half (the kernel's conditioning, and its singularity test |det| < 1e-12
    on that system); the kernel slides the power sums along the group (``_local_quadratic_residuals``,
    within ~1e-7 px of these).
    """
    out = np.full(u.shape[0], np.nan)
    for g in range(cuts.shape[0] - 1):
        lo, hi = cuts[g], cuts[g + 1]
        if hi - lo < 5:
            continue
        vg, ug = v[lo:hi], u[lo:hi]
        for i in range(hi - lo):
            w = (vg >= vg[i] - half) & (vg <= vg[i] + half)
            if w.sum() < 5:
                continue
            x = (vg[w] - vg[i]) / half
            y = ug[w] - ug[i]
            s = [np.sum(x ** k) for k in range(5)]
            M = np.array([[s[0], s[1], s[2]], [s[1], s[2], s[3]], [s[2], s[3], s[4]]])
            if abs(np.linalg.det(M)) < 1e-12:
                continue
            t = np.array([np.sum(y), np.sum(y * x), np.sum(y * x * x)])
            out[lo + i] = -np.linalg.solve(M, t)[0]  # the fit's value at v_i is u_i + c0
    return out


def windowed_mean(r2: np.ndarray, v: np.ndarray, cuts: np.ndarray, rows: float) -> np.ndarray:
    """(Q,) mean of the finite ``r2`` of each group's peaks within +-``rows`` rows (NaN where none;
    ``_windowed_rms``)."""
    out = np.full(r2.shape[0], np.nan)
    for g in range(cuts.shape[0] - 1):
        lo, hi = cuts[g], cuts[g + 1]
        for i in range(lo, hi):
            w = r2[lo:hi][np.abs(v[lo:hi] - v[i]) <= rows]
            w = w[np.isfinite(w)]
            if w.size:
                out[i] = max(w.mean(), 0.0)
    return out


def track_scatter_px(u: np.ndarray, v: np.ndarray, track: np.ndarray, n_tracks: int, half: int = 20,
                     rows: int = 20) -> np.ndarray:
    """Local RMS scatter (P,) px of the peak centres about a smooth trace of their track.

    The residuals about the local quadratic of each track within +-``half`` rows
    (:func:`local_quadratic_residuals`), their squares clipped at (4 x 1.4826 x the upper median of
    all |residuals| + 1e-9)^2 (a few outliers must not make a track's scatter), averaged over
    +-``rows`` rows (:func:`windowed_mean`) and divided by the fit's degrees of freedom
    ``1 - 3 / (2 half + 1)``: the square of the scatter. 0 for peaks on no track or without a fit
    (mirrors ``stripes.track_scatter_px``).
    """
    order, cuts = group_by_label(track, int(n_tracks))
    u_t = np.asarray(u, np.float64)[order]
    v_t = np.asarray(v, np.float64)[order]
    r = local_quadratic_residuals(u_t, v_t, cuts, float(half))
    a = np.abs(r[np.isfinite(r)])
    out = np.zeros(u.shape[0])
    if a.size == 0:
        return out
    clip = 4.0 * 1.4826 * float(np.sort(a)[a.size // 2]) + 1e-9
    r2 = np.where(np.isfinite(r), np.minimum(r * r, clip * clip), np.nan)
    var = windowed_mean(r2, v_t, cuts, float(rows))
    fin = np.isfinite(var)
    out[order[fin]] = np.sqrt(var[fin] / (1.0 - 3.0 / (2 * half + 1)))
    return out


# ---------------------------------------------------------------------- the whole detector
def detect_stripes(image: np.ndarray, weights: np.ndarray | None,
                   options: StripeDetectOptions = StripeDetectOptions()) -> StripeDetection:
    """Detect the stripe centres of a pattern frame and link them into segments and tracks.

    The reference of :func:`endo3d.detect.stripes.detect_stripes`, with its arguments (the pattern
    frame, the laser colour or None for a grey frame, the options) and its result, a
    :class:`~endo3d.detect.stripes.StripeDetection`.
    """
    opt = options
    sig = stripe_signal(image, weights, opt)
    nmap = noise_map(sig, opt.noise_tile_px, 16, quantisation_sigma(image, weights, opt))
    noise = float(np.median(nmap.sigma))
    half, max_w2 = peak_window(opt)
    H, W = sig.shape
    u, v, amp, wid, sgm = all_peaks(sig, float(opt.min_snr), half, float(max_w2), *nmap, H * max(W // 6, 1))
    sgm = np.sqrt(sgm ** 2 + 0.02 ** 2)  # a floor: the sub-pixel estimator's own bias
    seg, n_seg = segments(u, v, float(opt.link_px))
    if n_seg:
        ends, field = segment_field(u, v, seg, n_seg, H, W)
        track, n_tracks = link_tracks(ends, fill_field(field), seg, opt.min_segment_rows,
                                      float(opt.max_gap_rows), float(opt.gap_tol_px), 0.02)
        scatter = track_scatter_px(u, v, track, n_tracks)
    else:
        track, n_tracks, scatter = np.zeros(0, np.int32), 0, np.zeros(0)
    return StripeDetection(uv=np.column_stack([u, v.astype(np.float64)]).reshape(-1, 2), sigma_px=sgm,
                           amplitude=amp, width_px=wid, segment=seg, track=track, noise=noise,
                           n_tracks=int(n_tracks), scatter_px=scatter, noise_map=nmap)


# ---------------------------------------------------------------------- along the tracks
def running_median(x: np.ndarray, order: np.ndarray, cuts: np.ndarray, window: int,
                   shift_ends: bool = False) -> np.ndarray:
    """(P,) median of ``x`` over a window of ``window`` (odd) samples along each group
    (order[cuts[g]:cuts[g + 1]]); NaN for samples in no group (mirrors ``stripes.running_median``).

    Centred windows with the end samples repeated (a group of n < window samples: a window of
    2 (n // 2) + 1); with ``shift_ends`` the window is shifted inwards at the ends instead, so that
    it holds min(window, n) samples of the group (the lower middle one for an even count).
    """
    out = np.full(x.shape[0], np.nan)
    for g in range(cuts.shape[0] - 1):
        idx = order[cuts[g]:cuts[g + 1]]
        n = idx.size
        if n == 0:
            continue
        xs = x[idx]
        w = min(window, n) if shift_ends else min(window, 2 * (n // 2) + 1)
        h = w // 2
        for i in range(n):
            if shift_ends:
                start = min(max(i - h, 0), n - w)
                out[idx[i]] = np.sort(xs[start:start + w])[(w - 1) // 2]
            else:
                out[idx[i]] = np.sort(xs[np.clip(np.arange(i - h, i + h + 1), 0, n - 1)])[h]
    return out


def relative_amplitude(det: StripeDetection, window: int = 41, shift_ends: bool = False) -> np.ndarray:
    """(P,) each peak's amplitude over the running median amplitude of its track (1 on no track)."""
    order, cuts = group_by_label(det.track, det.n_tracks)
    a = det.amplitude.astype(np.float64)
    ref = running_median(a, order, cuts, window, shift_ends)
    out = np.ones(a.shape[0])
    fin = np.isfinite(ref)
    out[fin] = a[fin] / np.maximum(ref[fin], 1e-12)
    return out


# ---------------------------------------------------------------------- the zero order
def find_zero_order(image: np.ndarray, weights: np.ndarray | None, box_px: int = 13,
                    min_ratio: float = 2.0) -> ZeroOrder:
    """The zero-order spot of a DOE pattern: the brightest compact blob of the laser signal.

    The score of a pixel is the signal (clipped at 0) in the k x k box around it (k = ``box_px``
    made odd) minus the mean of the boxes k rows above and below it: about 0 along a stripe, a
    dash's energy on a dashed one, the whole spot's at the zero order; 0 within k + 2 px of the
    border. The best must be ``min_ratio`` times the best more than 30 px (in u or v) away; its
    position is the centre of gravity of the signal in its box. Box sums in float64 here (OpenCV's
    in the detector).
    """
    w = np.asarray(weights if weights is not None else (1.0, 1.0, 1.0), float)
    if image.ndim == 3:
        p = signal_coefficients(w)[0]
        sig = (image.astype(np.float64) @ p).astype(np.float32)
    else:
        sig = image.astype(np.float32)
    sig = np.clip(sig, 0, None)
    k = int(box_px) | 1
    # the box sums with zeros outside the image
    e = (uniform_filter(sig.astype(np.float64), k, mode="constant", cval=0.0) * (k * k)).astype(np.float32)
    score = np.zeros_like(e)
    score[k:-k] = e[k:-k] - 0.5 * (e[:-2 * k] + e[2 * k:])
    b = k + 2
    score[:b] = 0
    score[-b:] = 0
    score[:, :b] = 0
    score[:, -b:] = 0
    v0, u0 = np.unravel_index(int(np.argmax(score)), score.shape)
    best = float(score[v0, u0])
    if best <= 0:
        return ZeroOrder(False, "no bright spot in the frame")
    masked = score.copy()
    masked[max(0, v0 - 30):v0 + 31, max(0, u0 - 30):u0 + 31] = 0
    ratio = best / max(float(masked.max()), 1e-12)
    if ratio < min_ratio:
        return ZeroOrder(False, f"no clear zero-order spot (the brightest spot is only {ratio:.1f}x the next)",
                         strength=best, ratio=ratio)
    r = k // 2
    patch = sig[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(np.float64)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    m = patch.sum()
    du, dv = (float((patch * xx).sum() / m), float((patch * yy).sum() / m)) if m > 0 else (0.0, 0.0)
    return ZeroOrder(True, None, (int(u0) + du, int(v0) + dv), best, ratio)
