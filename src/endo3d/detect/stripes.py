"""Centres of many stripes in one frame, linked into segments and tracks.

The stripes of a coded pattern run roughly along the image columns (the camera-projector baseline
is across them), so each image row crosses every stripe once. Per row, the laser signal (the
ruler's colour unmixing, :func:`endo3d.detect.line.laser_signal`), smoothed a little along the
stripes and with its local background taken out, has one peak per stripe; each peak's centre is
the centre of gravity over +-2 line sigmas, with an uncertainty from the noise.

Peaks in successive rows within ``link_px`` of each other (mutual nearest) form a **segment**: a
lit dash or an unbroken run of a continuous stripe. Segments that continue each other across a gap
(a dash gap, an occluder, a dark spot) along their extrapolated path form a **track**: all of one
stripe as far as continuity can tell. Decoding (:mod:`endo3d.decode`) identifies tracks.

What is not a stripe is left out: peaks wider than a stripe can be (the zero order, a liquid
blob, a saturated specular spot), and segments shorter than ``min_segment_rows``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import cv2
import numba
import numpy as np
from numba.cpython.unsafe.numbers import trailing_zeros

from endo3d.detect.line import laser_signal, signal_coefficients
from endo3d.numerics import median, select


@dataclass(frozen=True)
class StripeDetectOptions:
    """Settings of :func:`detect_stripes` (defaults suit the HD endoscope's coded patterns)."""

    line_sigma_px: float = 1.5  # expected 1-sigma half-width of a stripe across it
    smooth_along_px: float = 1.0  # Gaussian smoothing along the stripes (rows) before peak finding
    background_px: int = 9  # width of the grey opening that estimates the background under the stripes
    min_snr: float = 6.0  # a peak must stand this many noise sigmas above the background
    # the noise is measured in tiles of about this size (px), each the median of its 3 x 3 tiles, and
    # interpolated between them, so that the threshold follows it (shot noise grows with the light,
    # dark parts of a frame have little); 0: one noise for the whole frame
    noise_tile_px: int = 128
    max_width_factor: float = 2.2  # wider (RMS width) than this times line_sigma: not a stripe
    link_px: float = 1.5  # largest shift of a stripe between two successive rows in a segment
    min_segment_rows: int = 3
    max_gap_rows: int = 110  # longest gap bridged between two segments of one track
    gap_tol_px: float = 2.0  # bridging tolerance at the end of the gap (plus 2 % of the gap)

    def __post_init__(self) -> None:
        if self.line_sigma_px <= 0 or self.min_snr <= 0 or self.link_px <= 0:
            raise ValueError("line_sigma_px, min_snr, link_px: must be > 0")
        if not 3 <= self.background_px <= 31:
            raise ValueError("background_px: must be within [3, 31]")
        if self.noise_tile_px != 0 and self.noise_tile_px < 16:
            raise ValueError("noise_tile_px: must be 0 (one noise for the frame) or >= 16")


@dataclass
class StripeDetection:
    """Stripe centres of one frame, with their segment and track labels.

    Attributes
    ----------
    uv : (P, 2) float64, px — peak centres (u sub-pixel, v the row)
    sigma_px : (P,) float64 — 1-sigma uncertainty of u from the noise (white-noise model)
    amplitude : (P,) float32 — peak height above the background (signal units)
    width_px : (P,) float32 — RMS width of the peak across the stripe
    segment : (P,) int32 — segment index of each peak
    track : (P,) int32 — track index of each peak (-1: its segment was too short)
    noise : float — the median of ``noise_map``: the frame's typical noise sigma (signal units)
    n_tracks : int
    scatter_px : (P,) float64 — realised scatter of u about its track's local trace
        (:func:`track_scatter_px`; 0 off tracks): errors correlated along the stripe (texture,
        speckle, faint light) that ``sigma_px`` does not see
    noise_map : NoiseMap or None — the noise sigma per tile, which the peaks' threshold and
        ``sigma_px`` follow (:func:`noise_map`)
    """

    uv: np.ndarray
    sigma_px: np.ndarray
    amplitude: np.ndarray
    width_px: np.ndarray
    segment: np.ndarray
    track: np.ndarray
    noise: float
    n_tracks: int
    scatter_px: np.ndarray | None = None
    noise_map: "NoiseMap | None" = None
    _tracks: list | None = field(default=None, repr=False, compare=False)
    _groups: tuple | None = field(default=None, repr=False, compare=False)

    def track_groups(self) -> tuple[np.ndarray, np.ndarray]:
        """``(order, cuts)``: the peaks of track t are ``order[cuts[t]:cuts[t + 1]]`` (int64), by row
        (:func:`group_by_label` of ``track``; computed once: detection, decoding and reconstruction
        all walk the tracks)."""
        if self._groups is None:
            self._groups = group_by_label(np.ascontiguousarray(self.track), self.n_tracks)
        return self._groups

    def track_indices(self) -> list[np.ndarray]:
        """Peak indices (sorted by row) of each track (computed once)."""
        if self._tracks is None:
            order, cuts = self.track_groups()
            self._tracks = [order[cuts[i]:cuts[i + 1]] for i in range(self.n_tracks)]
        return self._tracks


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _window_min(dst, pad, b1, b2, width):
    """dst[u] = min(pad[u:u + width]) for u < len(dst) (width <= 31), by doubling spans: a window of
    ``width`` is two overlapping windows of the largest power of two in it. The shifts of the
    doubling passes are literals and the buffers distinct, so that every pass vectorises; inlined,
    so that a literal ``width`` at the call compiles to its passes alone."""
    n = pad.shape[0]
    span = 1
    if width >= 2:
        for u in range(n - 1):
            b1[u] = min(pad[u], pad[u + 1])
        span = 2
    if width >= 4:
        for u in range(n - 3):
            b2[u] = min(b1[u], b1[u + 2])
        span = 4
    if width >= 8:
        for u in range(n - 7):
            b1[u] = min(b2[u], b2[u + 4])
        span = 8
    if width >= 16:
        for u in range(n - 15):
            b2[u] = min(b1[u], b1[u + 8])
        span = 16
    rest = width - span
    m = dst.shape[0]
    if span == 1:
        for u in range(m):
            dst[u] = pad[u]
    elif span == 2 or span == 8:
        for u in range(m):
            dst[u] = min(b1[u], b1[u + rest])
    else:
        for u in range(m):
            dst[u] = min(b2[u], b2[u + rest])


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _fill_row(flat, r, C, p0, p1, p2, out):
    """out (W,) = laser signal of image row r of ``flat`` (H, W * C), any pixel type: the products
    with the unmixing coefficients (on the interleaved bytes, which vectorises; a table per channel
    would be three gathers per pixel)."""
    row = flat[r]
    W = out.shape[0]
    if C == 3:
        for u in range(W):
            out[u] = (p0 * np.float32(row[3 * u]) + p1 * np.float32(row[3 * u + 1])
                      + p2 * np.float32(row[3 * u + 2]))
    else:
        for u in range(W):
            out[u] = p0 * np.float32(row[u])


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _open_row(row, out, pad, mid, b1, b2, ero, w):
    """out = row minus its grey opening (flat element of ``w``; beyond the row ends counts as absent:
    ``pad`` holds +inf there). The opening is the dilation of the erosion, the dilation as minus the
    erosion of minus."""
    W = row.shape[0]
    mid[:] = row
    _window_min(ero, pad, b1, b2, w)
    for u in range(W):
        mid[u] = -ero[u]
    _window_min(out, pad, b1, b2, w)
    for u in range(W):
        out[u] = row[u] + out[u]


@numba.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _open9_row(pad1, pad2, b3, out):
    """out (W,) = the row minus its grey opening with a flat 9-px element, in four vectorised passes.

    ``pad1`` (W + 8) holds the row between 4 +inf on each side, ``pad2`` (W + 8) has +inf at its
    ends. The erosion is the minimum of 9 = 3 x 3 (spans of 3 straight from the row, then three of
    them), its last pass writing minus the erosion into ``pad2``; the dilation is minus the erosion
    of that, its last pass adding it to the row. The same minima as the general :func:`_open_row`
    (min is exact in any order), with the copy, negation and sum folded into the passes; 12 loads
    a pixel where spans of 4 + 4 + 1 took 14 (the passes are load-bound).
    """
    W = out.shape[0]
    n = pad1.shape[0]
    for u in range(n - 2):
        b3[u] = min(min(pad1[u], pad1[u + 1]), pad1[u + 2])
    for u in range(W):
        pad2[4 + u] = -min(min(b3[u], b3[u + 3]), b3[u + 6])
    for u in range(n - 2):
        b3[u] = min(min(pad2[u], pad2[u + 1]), pad2[u + 2])
    for u in range(W):
        out[u] = pad1[4 + u] + min(min(b3[u], b3[u + 3]), b3[u + 6])


@numba.njit(cache=True, fastmath=True, nogil=True)
def _stripe_signal(flat, C, p, taps, bh):
    """(H, W) float32: laser signal of ``flat`` (H, W * C), smoothed along the columns (``taps``,
    symmetric, rows replicated at the borders), minus its grey opening along the rows (flat element
    of 2 bh + 1, clipped at the edges).

    One pass over the frame with a ring of ``len(taps) + 1`` signal rows, so each pixel is read
    once; every inner loop runs over a whole row between distinct buffers, so that it vectorises.
    The default smoothing (7 taps) makes two output rows per pass from the eight ring rows they
    span, the symmetric taps applied to sums of row pairs (8 loads and 8 multiplies for two rows,
    where 7 taps a row took 14 of each). The default element (9 px) has an opening of its own
    (:func:`_open9_row`), the smoothed rows written straight into its buffers.
    """
    H = flat.shape[0]
    W = flat.shape[1] // C
    K = taps.shape[0]
    R = K // 2
    RS = K + 1  # ring slots: row i sits in slot i % RS
    w = 2 * bh + 1
    p0 = p[0]
    p1 = p[1] if C == 3 else np.float32(0.0)
    p2 = p[2] if C == 3 else np.float32(0.0)
    ring = np.empty((RS, W), np.float32)
    sig = np.empty((H, W), np.float32)
    pads = np.empty((3, W + 2 * bh), np.float32)  # the two smoothed rows and the dilation's input
    b1 = np.empty(W + 2 * bh, np.float32)
    b2 = np.empty(W + 2 * bh, np.float32)
    ero = np.empty(W, np.float32)
    for k in range(3):
        for u in range(bh):
            pads[k, u] = np.inf
            pads[k, W + bh + u] = np.inf
    pad, pad_b, pad2 = pads[0], pads[1], pads[2]
    row = pad[bh:bh + W]
    row_b = pad_b[bh:bh + W]
    t0, t1, t2, t3 = taps[0], taps[min(1, K - 1)], taps[min(2, K - 1)], taps[min(3, K - 1)]
    step = 2 if K == 7 else 1
    filled = -1  # the last image row in the ring
    for r in range(0, H, step):
        top = min(r + step - 1 + R, H - 1)
        while filled < top:
            filled += 1
            _fill_row(flat, filled, C, p0, p1, p2, ring[filled % RS])
        if K == 7:  # the default smoothing (1 px): rows r - 3 .. r + 4 make rows r and r + 1
            s0 = ring[min(max(r - 3, 0), H - 1) % RS]
            s1 = ring[min(max(r - 2, 0), H - 1) % RS]
            s2 = ring[min(max(r - 1, 0), H - 1) % RS]
            s3 = ring[r % RS]
            s4 = ring[min(r + 1, H - 1) % RS]
            s5 = ring[min(r + 2, H - 1) % RS]
            s6 = ring[min(r + 3, H - 1) % RS]
            s7 = ring[min(r + 4, H - 1) % RS]
            for u in range(W):
                a1 = s1[u]
                a2 = s2[u]
                a3 = s3[u]
                a4 = s4[u]
                a5 = s5[u]
                a6 = s6[u]
                row[u] = t0 * (s0[u] + a6) + t1 * (a1 + a5) + t2 * (a2 + a4) + t3 * a3
                row_b[u] = t0 * (a1 + s7[u]) + t1 * (a2 + a6) + t2 * (a3 + a5) + t3 * a4
        else:
            src = ring[min(max(r - R, 0), H - 1) % RS]
            t = taps[0]
            for u in range(W):
                row[u] = t * src[u]
            for k in range(1, K):
                t = taps[k]
                src = ring[min(max(r + k - R, 0), H - 1) % RS]
                for u in range(W):
                    row[u] += t * src[u]
        for j in range(min(step, H - r)):
            if w == 9:
                _open9_row(pads[j], pad2, b2, sig[r + j])
            else:
                _open_row(pads[j, bh:bh + W], sig[r + j], pad2, pad2[bh:bh + W], b1, b2, ero, w)
    return sig


#: The noise map samples every 16th row of a tile: ~1000 second differences in a 128 px tile, whose
#: sigma, the median of its 3 x 3 tiles, is within -7/+12 % of the frame's (1st/99th percentiles on
#: white noise under HD stripes 30-70 px apart), at half the cost of one estimate from every 8th row.
NOISE_ROW_STEP = 16


class NoiseMap(NamedTuple):
    """The noise sigma of a frame's signal, per tile (:func:`noise_map`).

    sigma : (TR, TC) float64 — robust noise sigma of each tile (signal units)
    row_edges : (TR + 1,) int64 — the tiles' first rows, and H
    col_edges : (TC + 1,) int64 — the tiles' first columns, and W

    Between the tiles' centres the noise is bilinear (:func:`noise_at`); beyond the outer centres,
    it is the outer tiles'.
    """

    sigma: np.ndarray
    row_edges: np.ndarray
    col_edges: np.ndarray


def tile_edges(n: int, tile_px: int) -> np.ndarray:
    """(k + 1,) int64 edges of k = max(1, round(n / tile_px)) tiles of near-equal size over n pixels
    (one tile for ``tile_px`` 0).

    >>> tile_edges(100, 32).tolist(), tile_edges(100, 0).tolist()
    ([0, 33, 67, 100], [0, 100])
    """
    k = max(1, (n + tile_px // 2) // tile_px) if tile_px > 0 else 1
    return (np.arange(k + 1, dtype=np.int64) * n + k // 2) // k


@numba.njit(cache=True, nogil=True)
def _robust_sigma(buf, n):
    """What :func:`noise_sigma` makes of the n absolute second differences in ``buf[:n]`` (float32,
    reordered): their median, the median of those below 5 times it, times 1.4826 / sqrt(6), + 1e-6."""
    if n == 0:
        return 1e-6
    med = median(buf, n)
    # the cut in float32, as numpy compares a float32 array with a Python float
    cut = np.float32(5.0 * (med + 1e-6))
    m = 0
    for i in range(n):
        if buf[i] < cut:
            buf[m] = buf[i]
            m += 1
    if m == 0:
        return 1e-6
    return 1.4826 * median(buf, m) / math.sqrt(6.0) + 1e-6


@numba.njit(cache=True, nogil=True)
def _tile_noise(sig, row_step, row_edges, col_edges, floor):
    """(TR, TC) float64: per tile, :func:`noise_sigma` of the tile (its every ``row_step``-th row from
    its first, the second differences within its columns), at least ``floor``; then the median of
    each tile's 3 x 3 tiles (the outer tiles repeated beyond the edges)."""
    TR = row_edges.shape[0] - 1
    TC = col_edges.shape[0] - 1
    most = 0
    for i in range(TR):
        for j in range(TC):
            k = ((row_edges[i + 1] - row_edges[i] + row_step - 1) // row_step) * max(col_edges[j + 1] - col_edges[j] - 2, 0)
            most = max(most, k)
    buf = np.empty(most, np.float32)
    out = np.empty((TR, TC))
    for i in range(TR):
        for j in range(TC):
            c0, c1 = col_edges[j], col_edges[j + 1]
            n = 0
            for r in range(row_edges[i], row_edges[i + 1], row_step):
                s = sig[r]
                for u in range(c0, c1 - 2):
                    buf[n] = abs(s[u + 2] - 2.0 * s[u + 1] + s[u])
                    n += 1
            out[i, j] = max(_robust_sigma(buf, n), floor)
    # a tile holds ~1000 values, a share of them on stripe flanks: one tile's estimate scatters by
    # ~15 %, the median of nine by half that
    med = np.empty((TR, TC))
    nine = np.empty(9)
    for i in range(TR):
        for j in range(TC):
            k = 0
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    nine[k] = out[min(max(i + di, 0), TR - 1), min(max(j + dj, 0), TC - 1)]
                    k += 1
            med[i, j] = select(nine, 9, 4)
    return med


def noise_map(sig: np.ndarray, tile_px: int = 128, row_step: int = NOISE_ROW_STEP, floor: float = 0.0) -> NoiseMap:
    """The noise sigma of a background-free signal (H, W), per tile of about ``tile_px`` px.

    Per tile, :func:`noise_sigma` of the tile, the median of its 3 x 3 tiles; at least ``floor`` (:func:`quantisation_sigma`: where a
    frame is dark, the second differences of its integer pixels are mostly 0 and would say there is
    no noise at all). One noise for the whole frame would be too low where the light is bright (shot
    noise) and let the noise there through as peaks; too high where it is dark.

    >>> rng = np.random.default_rng(0)
    >>> sig = rng.normal(0, 1, (128, 256)).astype(np.float32) * np.r_[np.ones(128), 3 * np.ones(128)].astype(np.float32)
    >>> m = noise_map(sig, 64, 4)
    >>> m.sigma.shape, bool(np.all(np.abs(m.sigma[:, :2] - 1) < 0.1)), bool(np.all(np.abs(m.sigma[:, 2:] - 3) < 0.3))
    ((2, 4), True, True)
    """
    H, W = sig.shape
    re, ce = tile_edges(H, int(tile_px)), tile_edges(W, int(tile_px))
    return NoiseMap(_tile_noise(np.ascontiguousarray(sig, dtype=np.float32), int(row_step), re, ce, float(floor)), re, ce)


def noise_sigma(sig: np.ndarray, row_step: int = 8) -> float:
    """Robust noise sigma of a background-free signal (H, W): the MAD of horizontal second
    differences in every ``row_step``-th row, leaving out those beyond 5 times their median (stripe
    flanks), divided by sqrt(6) (the second difference of white noise has 6 times its variance),
    + 1e-6; 1e-6 when there is nothing to measure. The noise map of a single tile.

    >>> sig = np.random.default_rng(0).normal(0, 0.7, (400, 300)).astype(np.float32)
    >>> round(noise_sigma(sig, 4), 1)
    0.7
    """
    return float(noise_map(sig, 0, row_step).sigma[0, 0])


def quantisation_sigma(image: np.ndarray, weights: np.ndarray | None, options: "StripeDetectOptions") -> float:
    """The noise sigma (signal units) that rounding to integer pixels puts in the stripe signal:
    ``sqrt(sum p_c^2 / 12 * sum g_k^2)`` for the unmixing coefficients p and the taps g of the
    smoothing along the stripes; 0 for a float image.

    >>> round(quantisation_sigma(np.zeros((4, 4), np.uint8), None, StripeDetectOptions(smooth_along_px=0)), 6)
    0.288675
    """
    img = _as_channels(image)
    if not (np.issubdtype(img.dtype, np.integer) or img.dtype == np.bool_):
        return 0.0
    p = _unmixing(img, weights)
    g = _along_taps(float(options.smooth_along_px)).astype(np.float64)
    return math.sqrt(float(np.sum(p ** 2)) / 12.0 * float(np.sum(g ** 2)))


@numba.njit(cache=True, nogil=True, inline="always")
def _tile_pos(x, centres):
    """(i, f): x lies between tile centres i and i + 1 at fraction f (clamped to [0, 1] beyond the
    outer centres; i = 0, f = 0 for one tile)."""
    n = centres.shape[0]
    if n == 1:
        return 0, 0.0
    i = 0
    while i < n - 2 and centres[i + 1] <= x:
        i += 1
    f = (x - centres[i]) / (centres[i + 1] - centres[i])
    return i, min(max(f, 0.0), 1.0)


@numba.njit(cache=True, nogil=True, inline="always")
def _tile_centres(edges):
    """(k,) float64 centres (px) of the tiles between ``edges`` (k + 1,)."""
    k = edges.shape[0] - 1
    c = np.empty(k)
    for i in range(k):
        c[i] = 0.5 * (edges[i] + edges[i + 1] - 1)
    return c


@numba.njit(cache=True, nogil=True)
def noise_at_kernel(sigma, row_edges, col_edges, uv):
    """(N,) the noise map's sigma at points uv (N, 2) (see :func:`noise_at`)."""
    rc = _tile_centres(row_edges)
    cc = _tile_centres(col_edges)
    TR, TC = sigma.shape
    out = np.empty(uv.shape[0])
    for q in range(uv.shape[0]):
        i, fr = _tile_pos(uv[q, 1], rc)
        j, fc = _tile_pos(uv[q, 0], cc)
        i1 = min(i + 1, TR - 1)
        j1 = min(j + 1, TC - 1)
        a = sigma[i, j] * (1.0 - fr) + sigma[i1, j] * fr
        b = sigma[i, j1] * (1.0 - fr) + sigma[i1, j1] * fr
        out[q] = a * (1.0 - fc) + b * fc
    return out


def noise_at(nmap: NoiseMap, uv: np.ndarray) -> np.ndarray:
    """(N,) float64 noise sigma at points uv (N, 2) px: bilinear between the tiles' centres (first
    along the rows, then across the columns, as the peak search does).

    >>> m = NoiseMap(np.array([[1.0, 3.0]]), np.array([0, 10]), np.array([0, 10, 20]))
    >>> noise_at(m, np.array([[4.5, 3.0], [9.5, 3.0], [30.0, 0.0]])).tolist()
    [1.0, 2.0, 3.0]
    """
    return noise_at_kernel(np.asarray(nmap.sigma, np.float64), nmap.row_edges, nmap.col_edges,
                           np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2))


def _as_channels(image: np.ndarray) -> np.ndarray:
    """The frame as (H, W, C), C = 1 or 3; ValueError naming its shape otherwise."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 3):
        raise ValueError(f"image: must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
    return img


def _unmixing(img: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """(C,) float64 coefficients that turn a frame's channels (H, W, C) into the laser signal (the
    signal is made with them in float32)."""
    if img.shape[2] == 1:
        return np.ones(1)
    if weights is None:
        raise ValueError("weights: a colour frame needs the laser colour weights")
    return np.asarray(signal_coefficients(np.asarray(weights, float))[0], np.float64)


def stripe_signal(image: np.ndarray, weights: np.ndarray | None, options: "StripeDetectOptions") -> np.ndarray:
    """(H, W) float32 background-free laser signal of a pattern frame, the input of the peak search.

    The ruler's colour unmixing (:func:`endo3d.detect.line.signal_coefficients`), a Gaussian of
    ``smooth_along_px`` along the stripes, minus the grey opening of ``background_px`` across them
    (what is narrower than the opening is stripe light; the rest is background).
    """
    img = _as_channels(image)
    p = _unmixing(img, weights).astype(np.float32)
    if img.dtype not in (np.uint8, np.uint16, np.float32):
        img = img.astype(np.float32)
    img = np.ascontiguousarray(img)
    taps = _along_taps(float(options.smooth_along_px))
    C = img.shape[2]
    return _stripe_signal(img.reshape(img.shape[0], -1), C, p, taps, int(options.background_px) // 2)


@lru_cache(maxsize=8)
def _along_taps(sigma: float) -> np.ndarray:
    if sigma <= 0:
        return np.ones(1, np.float32)
    k = int(2 * np.ceil(3 * sigma) + 1)
    return cv2.getGaussianKernel(k, sigma).ravel().astype(np.float32)


@numba.njit(cache=True, nogil=True, inline="always")
def _top_flags(s, thr, half, f):
    """f[u] = 1 where s[u] >= thr is the highest within +-half (>= those before, > those after), for
    half < u < W - half - 1 (the rest of ``f`` is left as it is). Branch-free over the row so that
    it vectorises (inlined into a kernel that allocates ``f``: LLVM vectorises only when it knows
    that the flags cannot alias the signal). The default half (3) has literal shifts and bounds:
    with a bound known only at run time LLVM cannot see that u - 3 >= 0, and the test for negative
    indices that it then keeps stops the vectorisation (4x slower)."""
    W = s.shape[0]
    if half == 3:
        for u in range(4, W - 4):
            x = s[u]
            left = max(max(s[u - 1], s[u - 2]), s[u - 3])
            right = max(max(s[u + 1], s[u + 2]), s[u + 3])
            f[u] = (x >= thr) & (x >= left) & (x > right)
    else:
        for u in range(half + 1, W - half - 1):
            x = s[u]
            left = s[u - 1]
            right = s[u + 1]
            for k in range(2, half + 1):
                left = max(left, s[u - k])
                right = max(right, s[u + k])
            f[u] = (x >= thr) & (x >= left) & (x > right)


@numba.njit(cache=True, nogil=True, inline="always")
def _top_peak(s, u, half, max_w2, noise):
    """(ok, c, width, sigma) of the top at s[u]: the centre of gravity (offset c from u) of the
    positive signal over +-half, its RMS width and the centre's sigma for white noise ``noise``;
    ok is False when there is no positive signal or the peak is wider than sqrt(max_w2).
    Without fastmath (nor is its caller), so that the centres stay IEEE-exact."""
    m0 = 0.0
    m1 = 0.0
    s2 = 0.0
    for k in range(-half, half + 1):
        y = max(s[u + k], 0.0)
        m0 += y
        m1 += y * k
        s2 += y * k * k
    if m0 <= 0:
        return False, 0.0, 0.0, 0.0
    # the second moments in closed form
    c = m1 / m0
    m2 = max(s2 - c * m1, 0.0)  # sum y (k - c)^2
    e2 = half * (half + 1) * (2 * half + 1) / 3.0 + (2 * half + 1) * c * c  # sum (k - c)^2
    w2 = m2 / m0
    if w2 > max_w2:
        return False, 0.0, 0.0, 0.0
    return True, c, math.sqrt(w2) if w2 > 0 else 0.0, noise * math.sqrt(e2) / m0


@numba.njit(cache=True, nogil=True)
def _all_peaks(sig, min_snr, half, max_w2, sigma, row_edges, col_edges, cap):
    """Peaks of the background-free signal ``sig`` (H, W), in row order then u: COG centre ``u``,
    row ``v``, amplitude, RMS width and centre sigma (at most ``cap``).

    A peak is a pixel at least ``min_snr`` times the local noise (the noise map ``sigma`` (TR, TC)
    on tiles between ``row_edges`` and ``col_edges``, bilinear between their centres: first along
    the rows, then across the columns) that is the highest within +-``half`` (noise and speckle
    split a stripe's top into two local maxima). A row's tops are flagged against the row's least
    threshold in one vectorised pass (:func:`_top_flags`) and then looked for 8 flags (one 64-bit
    word) at a time, since few pixels are stripe tops; a word's set flags are found by counting its
    trailing zeros (a loop over its 8 bytes mispredicts about once a top). Each top is held to its
    own threshold, and its centre, width and sigma (for the local noise) come from :func:`_top_peak`.
    """
    H, W = sig.shape
    TR, TC = sigma.shape
    out_u = np.empty(cap)
    out_a = np.empty(cap, np.float32)
    out_w = np.empty(cap, np.float32)
    out_s = np.empty(cap)
    out_v = np.empty(cap, np.int32)
    n_words = (W + 7) // 8
    f = np.zeros(8 * n_words, np.uint8)  # 0 where no top can be
    words = f.view(np.uint64)
    rc = _tile_centres(row_edges)
    cc = _tile_centres(col_edges)
    # per column, its place between the tiles' centres (the same in every row)
    cj = np.empty(W, np.int64)
    cf = np.empty(W)
    for u in range(W):
        cj[u], cf[u] = _tile_pos(float(u), cc)
    row_sigma = np.empty(TC)
    n = 0
    for r in range(H):
        if W < 2 * half + 3:
            break
        i, fr = _tile_pos(float(r), rc)
        i1 = min(i + 1, TR - 1)
        least = np.inf
        for j in range(TC):
            row_sigma[j] = sigma[i, j] * (1.0 - fr) + sigma[i1, j] * fr
            least = min(least, row_sigma[j])
        s = sig[r]
        # (a hair below the least: a top's own threshold, interpolated, may round below it)
        _top_flags(s, np.float32(min_snr * least * (1.0 - 1e-9)), half, f)
        for jw in range(n_words):
            w = words[jw]
            while w != 0:  # the set flags of 8 pixels, lowest first
                u = 8 * jw + (trailing_zeros(w) >> 3)
                w &= w - np.uint64(1)
                j = cj[u]
                fc = cf[u]
                noise = row_sigma[j] * (1.0 - fc) + row_sigma[min(j + 1, TC - 1)] * fc
                if s[u] < np.float32(min_snr * noise):
                    continue
                ok, c, wid, sg = _top_peak(s, u, half, max_w2, noise)
                if not ok:
                    continue
                if n >= cap:
                    return out_u[:n], out_v[:n], out_a[:n], out_w[:n], out_s[:n]
                out_u[n] = u + c
                out_v[n] = r
                out_a[n] = s[u]
                out_w[n] = wid
                out_s[n] = sg
                n += 1
    return out_u[:n], out_v[:n], out_a[:n], out_w[:n], out_s[:n]


@numba.njit(cache=True, nogil=True, inline="always")
def _advance_nearest(u, a, hi, x):
    """(a', nearest): a' the last index in [a, hi) with u[a'] <= x (a itself if none), for sorted
    u[a:hi]; nearest is a' + 1 when that is strictly nearer to x, else a'. Called with x
    non-decreasing, a' is where the next search starts (a merge walk, not a binary search)."""
    # the first two steps branch-free (the walk usually moves by one peak, and a branch on it is
    # mispredicted often), the rest in a loop that is rarely entered
    top = hi - 1
    a += (a < top) & (u[min(a + 1, top)] <= x)
    a += (a < top) & (u[min(a + 1, top)] <= x)
    while a < top and u[a + 1] <= x:
        a += 1
    b = min(a + 1, top)
    return a, a + ((b > a) & (abs(u[b] - x) < abs(u[a] - x)))


@numba.njit(cache=True, nogil=True)
def _segments(u, v, link_px):
    """Segment label of each peak (peaks sorted by row, then u): a peak continues the segment of its
    nearest peak in the previous row when that is within ``link_px`` and has no nearer peak in this
    row (mutual nearest); else it starts a new segment.

    Both nearest-peak searches walk forward with the peaks (u grows along a row, and so does the
    nearest peak of the previous row), so a row pair costs the sum of their lengths.
    """
    P = u.shape[0]
    seg = np.full(P, -1, np.int32)
    n_seg = 0
    prev_lo, prev_hi = 0, 0
    i = 0
    last_row = -10
    while i < P:
        r = v[i]
        j = i
        while j < P and v[j] == r:
            j += 1
        if r != last_row + 1:
            prev_lo, prev_hi = i, i  # no previous row
        a = prev_lo  # walk in the previous row
        q0 = i  # walk in this row
        for k in range(i, j):
            if prev_hi > prev_lo:
                a, best = _advance_nearest(u, a, prev_hi, u[k])
                bd = abs(u[best] - u[k])
                # mutual: the peak of this row nearest to ``best`` is k itself (or as near)
                q0, q = _advance_nearest(u, q0, j, u[best])
                if bd <= link_px and abs(u[q] - u[best]) >= bd and seg[best] >= 0:
                    seg[k] = seg[best]
                    continue
            seg[k] = n_seg
            n_seg += 1
        prev_lo, prev_hi = i, j
        last_row = r
        i = j
    return seg, n_seg


@numba.njit(cache=True, nogil=True)
def group_by_label(labels, n):
    """(order, cuts): a stable counting sort of ``labels`` (P,) in [-1, n); the indices with label
    i are order[cuts[i]:cuts[i + 1]], in their original order (label -1 is left out)."""
    counts = np.zeros(n + 1, np.int64)
    for x in labels:
        if x >= 0:
            counts[x + 1] += 1
    cuts = np.cumsum(counts)
    fill = cuts[:-1].copy()
    order = np.empty(cuts[-1], np.int64)
    for i in range(labels.shape[0]):
        x = labels[i]
        if x >= 0:
            order[fill[x]] = i
            fill[x] += 1
    return order, cuts


@numba.njit(cache=True, nogil=True)
def running_median(x, order, cuts, window, shift_ends=False):
    """(P,) median of ``x`` (finite) over a window of ``window`` (odd) samples along each group:
    the samples order[cuts[g]:cuts[g + 1]] of group g, in that order.

    The window is centred, with the ends repeated (scipy.ndimage.median_filter, mode "nearest"),
    and a group of n < window samples uses a window of 2 (n // 2) + 1; or, with ``shift_ends``, the
    window is shifted inwards at the ends so that it always holds ``window`` samples of the group
    (all of it when it is shorter; the lower middle sample for an even count): a reference that
    the last few samples cannot take over.
    Samples in no group keep NaN.
    """
    out = np.full(x.shape[0], np.nan)
    buf = np.empty(window)  # the window's samples, sorted; slid by one removal and one insertion
    for g in range(cuts.shape[0] - 1):
        lo, hi = cuts[g], cuts[g + 1]
        n = hi - lo
        if n == 0:
            continue
        if shift_ends:
            w = min(window, n)
        else:
            w = min(window, 2 * (n // 2) + 1)
        h = w // 2
        first = 0 if shift_ends else -h  # start of the window of sample 0
        for k in range(w):
            buf[k] = x[order[lo + min(max(first + k, 0), n - 1)]]
        buf[:w].sort()
        start = first
        for i in range(n):
            want = min(max(i - h, 0), n - w) if shift_ends else i - h
            if want != start:  # slide by one: drop the first sample, take the next one in
                gone = x[order[lo + min(max(start, 0), n - 1)]]
                new = x[order[lo + min(max(start + w, 0), n - 1)]]
                start += 1
                k = 0
                while k < w - 1 and buf[k] != gone:
                    k += 1
                while k < w - 1 and buf[k + 1] < new:
                    buf[k] = buf[k + 1]
                    k += 1
                while k > 0 and buf[k - 1] > new:
                    buf[k] = buf[k - 1]
                    k -= 1
                buf[k] = new
            out[order[lo + i]] = buf[(w - 1) // 2] if shift_ends and w % 2 == 0 else buf[h]
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _local_quadratic_residuals(u, v, cuts, half):
    """(P,) residual of each peak's u about the least-squares quadratic u(v) through the peaks of its
    group within +-``half`` rows (NaN where fewer than 5 peaks are there). ``u``, ``v`` (P,) are in
    group order (group g is [cuts[g], cuts[g + 1]), by row), so the windows are contiguous runs.

    The window's power sums are slid along the group (O(1) per peak) in coordinates relative to an
    anchor peak (re-anchored, the sums recomputed, when the window has moved two half-widths on),
    and shifted to the window's centre by the binomial expansion (within 1e-7 px of direct fits).
    """
    out = np.full(u.shape[0], np.nan)
    longest = 0
    for g in range(cuts.shape[0] - 1):
        longest = max(longest, cuts[g + 1] - cuts[g])
    # per peak of a group: the 8 sums, its row and u, and 1 if it is fitted (a group at a time, so
    # that the fits read them from the cache)
    sums = np.empty((11, longest))
    S0s, S1s, S2s, S3s, S4s = sums[0], sums[1], sums[2], sums[3], sums[4]
    T0s, T1s, T2s, cs, es, fit = sums[5], sums[6], sums[7], sums[8], sums[9], sums[10]
    ih = 1.0 / half
    for g in range(cuts.shape[0] - 1):
        lo, hi = cuts[g], cuts[g + 1]
        if hi - lo < 5:
            continue
        vr = v[lo]
        ur = u[lo]
        a = lo
        b = lo
        S0 = S1 = S2 = S3 = S4 = T0 = T1 = T2 = 0.0
        for i in range(lo, hi):
            v0 = v[i]
            while v[a] < v0 - half:
                X = v[a] - vr
                Y = u[a] - ur
                X2 = X * X
                S0 -= 1.0
                S1 -= X
                S2 -= X2
                S3 -= X2 * X
                S4 -= X2 * X2
                T0 -= Y
                T1 -= Y * X
                T2 -= Y * X2
                a += 1
            if v0 - vr > 2.0 * half:
                # re-anchored on the window's first peak and the window re-added: the coordinates
                # stay within a few windows, and the add/remove rounding does not build up
                vr = v[a]
                ur = u[a]
                S0 = S1 = S2 = S3 = S4 = T0 = T1 = T2 = 0.0
                b = a
            while b < hi and v[b] <= v0 + half:
                X = v[b] - vr
                Y = u[b] - ur
                X2 = X * X
                S0 += 1.0
                S1 += X
                S2 += X2
                S3 += X2 * X
                S4 += X2 * X2
                T0 += Y
                T1 += Y * X
                T2 += Y * X2
                b += 1
            k = i - lo
            # (a peak with too few neighbours: zero sums, a zero determinant, not fitted)
            ok = b - a >= 5
            S0s[k] = S0 if ok else 0.0
            S1s[k] = S1 if ok else 0.0
            S2s[k] = S2 if ok else 0.0
            S3s[k] = S3 if ok else 0.0
            S4s[k] = S4 if ok else 0.0
            T0s[k] = T0 if ok else 0.0
            T1s[k] = T1 if ok else 0.0
            T2s[k] = T2 if ok else 0.0
            cs[k] = v0 - vr if ok else 0.0
            es[k] = u[i] - ur if ok else 0.0
            fit[k] = 1.0 if ok else 0.0
        # the group's fits in a loop of their own: no branches, so that the divisions of
        # successive peaks overlap (and vectorise) instead of waiting behind the sliding loop's
        og = out[lo:hi]
        for k in range(hi - lo):
            S0, S1, S2, S3, S4 = S0s[k], S1s[k], S2s[k], S3s[k], S4s[k]
            T0, T1, T2 = T0s[k], T1s[k], T2s[k]
            # power sums of d = X - c (c: this peak's row) and of y = Y - e (e: its u), then the
            # normal equations in x = d / half (in [-1, 1]) for conditioning
            c = cs[k]
            e = es[k]
            c2 = c * c
            d1 = S1 - c * S0
            d2 = S2 - 2 * c * S1 + c2 * S0
            d3 = S3 - 3 * c * S2 + 3 * c2 * S1 - c2 * c * S0
            d4 = S4 - 4 * c * S3 + 6 * c2 * S2 - 4 * c2 * c * S1 + c2 * c2 * S0
            y0 = T0 - e * S0
            y1 = (T1 - c * T0) - e * d1
            y2 = (T2 - 2 * c * T1 + c2 * T0) - e * d2
            s0 = S0
            s1 = d1 * ih
            s2 = d2 * ih * ih
            s3 = d3 * ih * ih * ih
            s4 = d4 * ih * ih * ih * ih
            t0 = y0
            t1 = y1 * ih
            t2 = y2 * ih * ih
            # the fit's value at x = 0 (Cramer's rule on the 3 x 3 system)
            det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
            c0 = (t0 * (s2 * s4 - s3 * s3) - s1 * (t1 * s4 - s3 * t2) + s2 * (t1 * s3 - s2 * t2)) / det
            og[k] = -c0 if (fit[k] > 0) & (abs(det) >= 1e-12) else np.nan
    return out


@numba.njit(cache=True, nogil=True)
def _windowed_rms(r2, v, cuts, rows):
    """(P,) mean of ``r2`` over the peaks of each group within +-``rows`` rows (NaN entries left
    out); ``r2``, ``v`` in group order, as in :func:`_local_quadratic_residuals`."""
    out = np.full(r2.shape[0], np.nan)
    for g in range(cuts.shape[0] - 1):
        lo, hi = cuts[g], cuts[g + 1]
        a = lo
        b = lo
        acc = 0.0
        cnt = 0
        for i in range(lo, hi):
            v0 = v[i]
            while b < hi and v[b] <= v0 + rows:
                x = r2[b]
                if x == x:
                    acc += x
                    cnt += 1
                b += 1
            while v[a] < v0 - rows:
                x = r2[a]
                if x == x:
                    acc -= x
                    cnt -= 1
                a += 1
            if cnt > 0:
                out[i] = max(acc, 0.0) / cnt
    return out


def track_scatter_px(u: np.ndarray, v: np.ndarray, track: np.ndarray, n_tracks: int, half: int = 20,
                     rows: int = 20, groups: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Local RMS scatter (P,) px of the peak centres about a smooth trace of their track.

    The stripe version of :func:`endo3d.detect.line.realised_scatter_px`: the detector's sigma
    models white noise, but faint light in a dark corner, speckle and blur give errors correlated
    over many rows that it does not see. The residuals about a local quadratic through the track's
    peaks within +-``half`` rows measure them directly; clipped at 4 robust sigmas, averaged over
    +-``rows`` rows and corrected for the fit's three degrees of freedom, they are a floor for
    sigma. Peaks on no track, or with too few neighbours, get 0. ``groups``: ``group_by_label(track,
    n_tracks)`` when the caller has it.
    """
    order, cuts = group_by_label(np.ascontiguousarray(track), int(n_tracks)) if groups is None else groups
    v_t, r, a = _track_residuals(np.ascontiguousarray(u, np.float64), v, order, cuts, float(half))
    if a.size == 0:
        return np.zeros(u.shape[0])
    # numpy's selection (numba's np.partition is ~9x slower)
    clip = 4.0 * 1.4826 * float(np.partition(a, a.size // 2)[a.size // 2]) + 1e-9
    return _track_scatter(u.shape[0], order, cuts, v_t, r, clip, float(half), float(rows))


@numba.njit(cache=True, nogil=True)
def _track_residuals(u, v, order, cuts, half):
    """(v_t, r, a) of the peaks grouped by track (``order``, ``cuts``: :func:`group_by_label`, each
    track by row, so that the windows are contiguous runs): their rows, the residuals of
    :func:`_local_quadratic_residuals` and the finite residuals' absolute values."""
    n = order.shape[0]
    u_t = np.empty(n)
    v_t = np.empty(n)
    for k in range(n):
        u_t[k] = u[order[k]]
        v_t[k] = np.float64(v[order[k]])
    r = _local_quadratic_residuals(u_t, v_t, cuts, half)
    a = np.empty(n)
    m = 0
    for k in range(n):
        if r[k] == r[k]:
            a[m] = abs(r[k])
            m += 1
    return v_t, r, a[:m]


@numba.njit(cache=True, nogil=True)
def _track_scatter(P, order, cuts, v_t, r, clip, half, rows):
    """The residuals clipped at ``clip``, their windowed mean square over +-``rows`` rows, corrected
    for the fit's degrees of freedom: the scatter (P,) (0 off tracks)."""
    out = np.zeros(P)
    n = order.shape[0]
    clip2 = clip * clip
    r2 = np.empty(n)
    for k in range(n):
        r2[k] = min(r[k] * r[k], clip2) if r[k] == r[k] else np.nan
    var = _windowed_rms(r2, v_t, cuts, rows)
    dof = 1.0 - 3.0 / (2 * half + 1)
    for k in range(n):
        if var[k] == var[k]:
            out[order[k]] = math.sqrt(var[k] / dof)
    return out


@numba.njit(cache=True, nogil=True)
def _cell_medians(cell, value, n_cells):
    """(n_cells,) median of ``value`` per cell index (NaN for empty cells)."""
    order, cuts = group_by_label(cell, n_cells)
    out = np.full(n_cells, np.nan)
    for c in range(n_cells):
        if cuts[c + 1] > cuts[c]:
            out[c] = np.median(value[order[cuts[c]:cuts[c + 1]]])
    return out


@numba.njit(cache=True, nogil=True)
def _line_fit(v, u, lo, hi):
    """Least-squares u = a v + b over v[lo:hi], u[lo:hi]; returns (a, b)."""
    n = hi - lo
    sv = 0.0
    su = 0.0
    for i in range(lo, hi):
        sv += v[i]
        su += u[i]
    mv = sv / n
    mu = su / n
    svv = 0.0
    svu = 0.0
    for i in range(lo, hi):
        dv = v[i] - mv
        svv += dv * dv
        svu += dv * (u[i] - mu)
    a = svu / svv if svv > 0 else 0.0
    return a, mu - a * mv


@numba.njit(cache=True, nogil=True)
def _segment_ends(v, u, cuts, n_fit):
    """Rows, positions and slopes at both ends of each segment (peaks grouped by segment, row order)."""
    S = cuts.shape[0] - 1
    out = np.empty((S, 7))  # r0, u0, du0, r1, u1, du1, n
    for s in range(S):
        lo = cuts[s]
        hi = cuts[s + 1]
        m = min(n_fit, hi - lo)
        a0, b0 = _line_fit(v, u, lo, lo + m)
        a1, b1 = _line_fit(v, u, hi - m, hi)
        r0 = v[lo]
        r1 = v[hi - 1]
        out[s, 0] = r0
        out[s, 1] = a0 * r0 + b0
        out[s, 2] = a0
        out[s, 3] = r1
        out[s, 4] = a1 * r1 + b1
        out[s, 5] = a1
        out[s, 6] = hi - lo
    return out


@numba.njit(cache=True, nogil=True)
def _gap_candidates(ends, ok, st_order, st_rows, max_gap, tol0, tol_rel):
    """Pairs (cost, a, b): segment a's end continues into segment b's start across a gap."""
    S = ends.shape[0]
    cap = 16 * S + 16
    cost = np.empty(cap)
    ca = np.empty(cap, np.int64)
    cb = np.empty(cap, np.int64)
    n = 0
    for a in range(S):
        if not ok[a]:
            continue
        r = ends[a, 3]
        u = ends[a, 4]
        du = ends[a, 5]
        lo = np.searchsorted(st_rows, r + 0.5)
        hi = np.searchsorted(st_rows, r + max_gap + 0.5)
        first_gap = -1.0
        for k in range(lo, hi):
            # only the nearest continuation along the path: a link must not jump over a dash
            if first_gap >= 0 and ends[st_order[k], 0] - r > first_gap + 3:
                break
            b = st_order[k]
            if b == a or not ok[b]:
                continue
            gap = ends[b, 0] - r
            tol = tol0 + tol_rel * gap
            err = abs(ends[b, 1] - (u + du * gap))
            if err > tol:
                continue
            back = ends[b, 1] - ends[b, 2] * gap
            if abs(back - u) > tol:
                continue
            if first_gap < 0:
                first_gap = gap
            if n < cap:
                cost[n] = err + 0.01 * gap
                ca[n] = a
                cb[n] = b
                n += 1
    return cost[:n], ca[:n], cb[:n]


@numba.njit(cache=True, nogil=True)
def _chain(S, ok, cost, ca, cb):
    """Greedy chaining (cheapest first, one successor and one predecessor each) into track labels."""
    order = np.argsort(cost)
    nxt = np.full(S, -1, np.int64)
    prv = np.full(S, -1, np.int64)
    for i in order:
        a = ca[i]
        b = cb[i]
        if nxt[a] < 0 and prv[b] < 0:
            nxt[a] = b
            prv[b] = a
    track = np.full(S, -1, np.int32)
    n = 0
    for s in range(S):
        if not ok[s] or prv[s] >= 0 or track[s] >= 0:
            continue
        c = s
        while c >= 0:
            track[c] = n
            c = nxt[c]
        n += 1
    return track, n


_FIELD_CELL = 64


@numba.njit(cache=True, nogil=True, inline="always")
def _field_cell(x, n):
    """The slope field's cell (of ``n`` along that axis) holding coordinate ``x`` px."""
    return min(max(np.int64(x // _FIELD_CELL), 0), n - 1)


@numba.njit(cache=True, nogil=True)
def _segment_field(u, v, seg, n_seg, shape_h, shape_w):
    """(ends, field): the ends of every segment (:func:`_segment_ends`, 12 peaks fitted at each end)
    and the median du/dv of the segments of 40 rows or more in cells of 64 x 64 px (NaN where a cell
    has none), from the peaks (``u``, ``v`` in row order, segment labels ``seg``)."""
    order, cuts = group_by_label(seg, n_seg)  # peaks are in row order, so each segment stays in row order
    P = order.shape[0]
    vo = np.empty(P)
    uo = np.empty(P)
    for k in range(P):
        vo[k] = np.float64(v[order[k]])
        uo[k] = u[order[k]]
    ends = _segment_ends(vo, uo, cuts, 12)
    gh = -(-shape_h // _FIELD_CELL)
    gw = -(-shape_w // _FIELD_CELL)
    n_long = 0
    for s in range(n_seg):
        n_long += ends[s, 6] >= 40
    ci = np.empty(n_long, np.int64)
    sl = np.empty(n_long)
    k = 0
    for s in range(n_seg):
        if ends[s, 6] >= 40:
            vm = 0.5 * (ends[s, 0] + ends[s, 3])
            um = 0.5 * (ends[s, 1] + ends[s, 4])
            sl[k] = (ends[s, 4] - ends[s, 1]) / max(ends[s, 3] - ends[s, 0], 1.0)
            ci[k] = _field_cell(vm, gh) * gw + _field_cell(um, gw)
            k += 1
    field = _cell_medians(ci, sl, gh * gw).reshape(gh, gw)
    return ends, field


@numba.njit(cache=True, nogil=True)
def _link_tracks(ends, field, seg, min_rows, max_gap, tol0, tol_rel):
    """(track (P,) int32, n_tracks): the segments chained into tracks across gaps. A short
    segment's (< 40 rows) end slopes are replaced by the slope ``field`` (NaN-free) at its ends:
    across a gap, the local direction of the stripes (from the long segments around) is followed,
    not a short dash's own slope, which is too noisy to bridge 50 rows."""
    S = ends.shape[0]
    gh, gw = field.shape
    seg_ok = np.empty(S, np.bool_)
    for s in range(S):
        seg_ok[s] = ends[s, 6] >= min_rows
        if ends[s, 6] < 40:
            for col, rc, uc in ((2, 0, 1), (5, 3, 4)):
                ends[s, col] = field[_field_cell(ends[s, rc], gh), _field_cell(ends[s, uc], gw)]
    st_order = np.argsort(ends[:, 0], kind="mergesort")  # stable
    st_rows = np.empty(S)
    for k in range(S):
        st_rows[k] = ends[st_order[k], 0]
    cost, ca, cb = _gap_candidates(ends, seg_ok, st_order, st_rows, max_gap, tol0, tol_rel)
    seg_track, n_tracks = _chain(S, seg_ok, cost, ca, cb)
    track = np.empty(seg.shape[0], np.int32)
    for p in range(seg.shape[0]):
        track[p] = seg_track[seg[p]]
    return track, n_tracks


def _fill_field(f: np.ndarray) -> np.ndarray:
    """The slope field NaN-free: empty cells take the nearest filled one, or 0 when there is none."""
    if np.isnan(f).all():
        return np.zeros(f.shape)
    if np.isnan(f).any():
        from scipy.ndimage import distance_transform_edt

        _, (ii, jj) = distance_transform_edt(np.isnan(f), return_indices=True)
        f = f[ii, jj]
    return f


def peak_window(options: StripeDetectOptions) -> tuple[int, float]:
    """The peak search's half window (px: a top is the highest pixel within +-half) and the largest
    squared RMS width (px^2) of a stripe's peak.

    >>> peak_window(StripeDetectOptions())
    (3, 10.890000000000002)
    """
    return max(2, int(round(2 * options.line_sigma_px))), (options.max_width_factor * options.line_sigma_px) ** 2


def detect_stripes(image: np.ndarray, weights: np.ndarray | None,
                   options: StripeDetectOptions = StripeDetectOptions()) -> StripeDetection:
    """Detect the stripe centres of a pattern frame and link them into segments and tracks.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) array
        The pattern frame (uint8, uint16 or float).
    weights : (3,) laser colour, or None for a grey frame
    options : StripeDetectOptions

    Returns
    -------
    StripeDetection
    """
    opt = options
    sig = stripe_signal(image, weights, opt)
    nmap = noise_map(sig, opt.noise_tile_px, NOISE_ROW_STEP, quantisation_sigma(image, weights, opt))
    noise = float(np.median(nmap.sigma))
    half, max_w2 = peak_window(opt)
    H, W = sig.shape
    cap = H * max(W // 6, 1)
    u, v, amp, wid, sgm = _all_peaks(sig, float(opt.min_snr), half, float(max_w2), *nmap, cap)
    del sig  # (8 MB at HD: nothing after the peaks reads it)
    sgm = np.sqrt(sgm ** 2 + 0.02 ** 2)  # a floor: the sub-pixel estimator's own bias
    seg, n_seg = _segments(u, v, float(opt.link_px))
    if n_seg:
        ends, field = _segment_field(u, v, seg, n_seg, H, W)
        track, n_tracks = _link_tracks(ends, _fill_field(field), seg, opt.min_segment_rows,
                                       float(opt.max_gap_rows), float(opt.gap_tol_px), 0.02)
        track = track.astype(np.int32)
        groups = group_by_label(track, int(n_tracks))
        scatter = track_scatter_px(u, v, track, int(n_tracks), groups=groups)
    else:
        track = np.zeros(0, np.int32)
        n_tracks = 0
        scatter = np.zeros(0)
        groups = None
    uv = np.empty((u.shape[0], 2))  # (np.c_ takes twice as long)
    uv[:, 0] = u
    uv[:, 1] = v
    return StripeDetection(uv=uv, sigma_px=sgm, amplitude=amp, width_px=wid,
                           segment=seg, track=track, noise=noise, n_tracks=int(n_tracks),
                           scatter_px=scatter, noise_map=nmap, _groups=groups)


@dataclass
class ZeroOrder:
    """The zero-order spot of a DOE pattern in a frame (the projector's optical axis)."""

    found: bool
    reason: str | None
    uv: tuple[float, float] | None = None
    strength: float = 0.0
    ratio: float = 0.0  # strength over the next strongest blob


def find_zero_order(image: np.ndarray, weights: np.ndarray | None, box_px: int = 13,
                    min_ratio: float = 2.0) -> ZeroOrder:
    """Find the zero-order spot: the brightest compact blob of the laser signal.

    The spot is round and bright (the undiffracted light); the stripes run along the columns. The
    energy in a box around a pixel, minus the mean of the boxes just above and below it, is about
    zero along a stripe (as much light above as in the box), the energy of a dash on a dashed
    stripe, and the whole spot's energy at the zero order. The best must be ``min_ratio`` times the
    next best found 30 px or more away, else the frame gives no answer.
    """
    w = np.asarray(weights if weights is not None else (1.0, 1.0, 1.0), float)
    sig = laser_signal(image, w) if image.ndim == 3 else image.astype(np.float32)
    sig = np.clip(sig, 0, None)
    k = int(box_px) | 1
    e = cv2.boxFilter(sig, cv2.CV_32F, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    score = np.zeros_like(e)
    score[k:-k] = e[k:-k] - 0.5 * (e[:-2 * k] + e[2 * k:])
    H, W = score.shape
    b = k + 2
    score[:b] = 0
    score[-b:] = 0
    score[:, :b] = 0
    score[:, -b:] = 0
    i = int(np.argmax(score))
    v0, u0 = divmod(i, W)
    best = float(score[v0, u0])
    if best <= 0:
        return ZeroOrder(False, "no bright spot in the frame")
    masked = score.copy()
    masked[max(0, v0 - 30):v0 + 31, max(0, u0 - 30):u0 + 31] = 0
    second = float(masked.max())
    ratio = best / max(second, 1e-12)
    if ratio < min_ratio:
        return ZeroOrder(False, f"no clear zero-order spot (the brightest spot is only {ratio:.1f}x the next)",
                         strength=best, ratio=ratio)
    r = k // 2
    patch = sig[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(np.float64)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    m = patch.sum()
    du, dv = (float((patch * xx).sum() / m), float((patch * yy).sum() / m)) if m > 0 else (0.0, 0.0)
    return ZeroOrder(True, None, (u0 + du, v0 + dv), best, ratio)


def relative_amplitude(det: StripeDetection, window: int = 41, shift_ends: bool = False) -> np.ndarray:
    """(P,) each peak's amplitude over the running median amplitude of its track (1 for peaks on no track).

    Blur leaves faint light at the ends of a dash, and in a short gap; those peaks are few photons
    and their centres are noisy: a share well below 1 marks them. ``shift_ends``: see
    :func:`running_median` (the faint tail of a track is then compared with the track, not with itself).
    """
    order, cuts = group_by_label(det.track, det.n_tracks)
    a = det.amplitude.astype(np.float64)
    ref = running_median(a, order, cuts, window, shift_ends)
    return np.where(np.isfinite(ref), a / np.maximum(ref, 1e-12), 1.0)
