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

import cv2
import numba
import numpy as np

from endo3d.detect.line import laser_signal


@dataclass(frozen=True)
class StripeDetectOptions:
    """Settings of :func:`detect_stripes` (defaults suit the HD endoscope's coded patterns)."""

    line_sigma_px: float = 1.5  # expected 1-sigma half-width of a stripe across it
    smooth_along_px: float = 1.0  # Gaussian smoothing along the stripes (rows) before peak finding
    background_px: int = 9  # width of the grey opening that estimates the background under the stripes
    min_snr: float = 6.0  # a peak must stand this many noise sigmas above the background
    max_width_factor: float = 2.2  # wider (RMS width) than this times line_sigma: not a stripe
    link_px: float = 1.5  # largest shift of a stripe between two successive rows in a segment
    min_segment_rows: int = 3
    max_gap_rows: int = 110  # longest gap bridged between two segments of one track
    gap_tol_px: float = 2.0  # bridging tolerance at the end of the gap (plus 2 % of the gap)
    saturation: float | None = None  # raw level at which a pixel counts as clipped (None: 250 for uint8)

    def __post_init__(self) -> None:
        if self.line_sigma_px <= 0 or self.min_snr <= 0 or self.link_px <= 0:
            raise ValueError("line_sigma_px, min_snr, link_px: must be > 0")
        if self.background_px < 3:
            raise ValueError("background_px: must be >= 3")


@dataclass
class StripeDetection:
    """Stripe centres of one frame, with their segment and track labels.

    Attributes
    ----------
    uv : (P, 2) float64, px — peak centres (u sub-pixel, v the row)
    sigma_px : (P,) float64 — 1-sigma uncertainty of u
    amplitude : (P,) float32 — peak height above the background (signal units)
    width_px : (P,) float32 — RMS width of the peak across the stripe
    segment : (P,) int32 — segment index of each peak
    track : (P,) int32 — track index of each peak (-1: its segment was too short)
    noise : float — robust noise sigma of the signal
    n_tracks : int
    """

    uv: np.ndarray
    sigma_px: np.ndarray
    amplitude: np.ndarray
    width_px: np.ndarray
    segment: np.ndarray
    track: np.ndarray
    noise: float
    n_tracks: int
    diag: dict = field(default_factory=dict)
    _tracks: list | None = field(default=None, repr=False, compare=False)

    def track_indices(self) -> list[np.ndarray]:
        """Peak indices (sorted by row) of each track (computed once; detection, decoding and
        reconstruction all walk the tracks)."""
        if self._tracks is None:
            order = np.argsort(self.track, kind="stable")
            t = self.track[order]
            cuts = np.searchsorted(t, np.arange(self.n_tracks + 1))
            self._tracks = [order[cuts[i]:cuts[i + 1]] for i in range(self.n_tracks)]
        return self._tracks


@numba.njit(cache=True)
def _row_peaks(s, v, thr, half, max_w2, out_u, out_a, out_w, out_s, noise, n0):
    """Peaks of one row of the background-free signal ``s`` (W,): COG centre, RMS width, sigma."""
    W = s.shape[0]
    n = n0
    for u in range(half + 1, W - half - 1):
        x = s[u]
        if x < thr or x < s[u - 1] or x <= s[u + 1]:
            continue
        # the highest within +-half (noise and speckle split a stripe's top into two local maxima)
        top = True
        for k in range(2, half + 1):
            if s[u - k] > x or s[u + k] >= x:
                top = False
                break
        if not top:
            continue
        m0 = 0.0
        m1 = 0.0
        for k in range(-half, half + 1):
            y = s[u + k]
            if y > 0:
                m0 += y
                m1 += y * k
        if m0 <= 0:
            continue
        c = m1 / m0
        m2 = 0.0
        e2 = 0.0
        for k in range(-half, half + 1):
            y = s[u + k]
            d = k - c
            if y > 0:
                m2 += y * d * d
            e2 += d * d
        w2 = m2 / m0
        if w2 > max_w2:
            continue
        if n >= out_u.shape[0]:
            return n
        out_u[n] = u + c
        out_a[n] = x
        out_w[n] = math.sqrt(w2) if w2 > 0 else 0.0
        out_s[n] = noise * math.sqrt(e2) / m0
        n += 1
    return n


@numba.njit(cache=True)
def _all_peaks(sig, thr, half, max_w2, noise, cap):
    H, W = sig.shape
    u = np.empty(cap)
    a = np.empty(cap, np.float32)
    w = np.empty(cap, np.float32)
    sg = np.empty(cap)
    v = np.empty(cap, np.int32)
    n = 0
    for r in range(H):
        m = _row_peaks(sig[r], r, thr, half, max_w2, u, a, w, sg, noise, n)
        for i in range(n, m):
            v[i] = r
        n = m
        if n >= cap:
            break
    return u[:n], v[:n], a[:n], w[:n], sg[:n]


@numba.njit(cache=True)
def _segments(u, v, link_px):
    """Segment label of each peak (peaks sorted by row, then u): mutual nearest in the previous row."""
    P = u.shape[0]
    seg = np.full(P, -1, np.int32)
    n_seg = 0
    # start index of each row's peaks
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
        for k in range(i, j):
            # nearest in the previous row
            best = -1
            bd = link_px
            for q in range(prev_lo, prev_hi):
                d = abs(u[q] - u[k])
                if d <= bd:
                    bd = d
                    best = q
            if best >= 0:
                # mutual: no other peak of this row nearer to ``best``
                ok = True
                for k2 in range(i, j):
                    if k2 != k and abs(u[k2] - u[best]) < bd:
                        ok = False
                        break
                if ok and seg[best] >= 0:
                    seg[k] = seg[best]
                    continue
            seg[k] = n_seg
            n_seg += 1
        prev_lo, prev_hi = i, j
        last_row = r
        i = j
    return seg, n_seg


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


def _slope_field(ends: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Median du/dv of the segments of 40 rows or more in cells of 64 x 64 px (NaN-free: empty cells
    take the nearest filled one, or 0 when there is none)."""
    H, W = shape
    gh, gw = -(-H // _FIELD_CELL), -(-W // _FIELD_CELL)
    long_ = ends[:, 6] >= 40
    f = np.full((gh, gw), np.nan)
    if long_.any():
        vm = 0.5 * (ends[long_, 0] + ends[long_, 3])
        um = 0.5 * (ends[long_, 1] + ends[long_, 4])
        sl = (ends[long_, 4] - ends[long_, 1]) / np.maximum(ends[long_, 3] - ends[long_, 0], 1.0)
        ci = np.clip((vm // _FIELD_CELL).astype(int), 0, gh - 1) * gw + np.clip((um // _FIELD_CELL).astype(int), 0, gw - 1)
        order = np.argsort(ci)
        ci, sl = ci[order], sl[order]
        cells, start = np.unique(ci, return_index=True)
        for c, a, b in zip(cells, start, np.r_[start[1:], ci.size]):
            f.flat[c] = np.median(sl[a:b])
    if np.isnan(f).all():
        return np.zeros((gh, gw))
    if np.isnan(f).any():
        from scipy.ndimage import distance_transform_edt

        _, (ii, jj) = distance_transform_edt(np.isnan(f), return_indices=True)
        f = f[ii, jj]
    return f


def _sample_field(f: np.ndarray, u: np.ndarray, v: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    gh, gw = f.shape
    i = np.clip((v // _FIELD_CELL).astype(int), 0, gh - 1)
    j = np.clip((u // _FIELD_CELL).astype(int), 0, gw - 1)
    return f[i, j]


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
    if image.ndim == 3 and weights is None:
        raise ValueError("weights: a colour frame needs the laser colour weights")
    w = np.asarray(weights if weights is not None else (1.0, 1.0, 1.0), float)
    sig = laser_signal(image, w) if image.ndim == 3 else image.astype(np.float32)
    if opt.smooth_along_px > 0:
        k = int(2 * np.ceil(3 * opt.smooth_along_px) + 1)
        sig = cv2.GaussianBlur(sig, (1, k), 0, sigmaY=opt.smooth_along_px, borderType=cv2.BORDER_REPLICATE)
    bk = int(opt.background_px) | 1
    bg = cv2.morphologyEx(sig, cv2.MORPH_OPEN, np.ones((1, bk), np.uint8))
    sig = np.ascontiguousarray(sig - bg, dtype=np.float32)
    # noise: robust sigma of horizontal second differences where there is no stripe
    sub = sig[::8]
    d2 = (sub[:, 2:] - 2 * sub[:, 1:-1] + sub[:, :-2]).ravel()
    d2 = d2[np.abs(d2) < 5 * (np.median(np.abs(d2)) + 1e-6)]
    noise = float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0)) + 1e-6
    half = max(2, int(round(2 * opt.line_sigma_px)))
    max_w2 = (opt.max_width_factor * opt.line_sigma_px) ** 2
    H, W = sig.shape
    cap = H * max(W // 6, 1)
    u, v, amp, wid, sgm = _all_peaks(sig, float(opt.min_snr * noise), half, float(max_w2), noise, cap)
    sgm = np.sqrt(sgm ** 2 + 0.02 ** 2)  # a floor: the sub-pixel estimator's own bias
    seg, n_seg = _segments(u, v, float(opt.link_px))
    if n_seg:
        order = np.argsort(seg, kind="stable")  # peaks are in row order, so each segment stays in row order
        cuts = np.searchsorted(seg[order], np.arange(n_seg + 1))
        ends = _segment_ends(v[order].astype(np.float64), u[order], cuts, 12)
        seg_ok = ends[:, 6] >= opt.min_segment_rows
        # across a gap, follow the local direction of the stripes (from the long segments around),
        # not a short dash's own slope, which is too noisy to bridge 50 rows
        field_slope = _slope_field(ends, sig.shape)
        for col in (2, 5):
            short = ends[:, 6] < 40
            r = ends[short, 0 if col == 2 else 3]
            uu = ends[short, 1 if col == 2 else 4]
            ends[short, col] = _sample_field(field_slope, uu, r, sig.shape)
        st_order = np.argsort(ends[:, 0], kind="stable")
        cost, ca, cb = _gap_candidates(ends, seg_ok, st_order, ends[st_order, 0], float(opt.max_gap_rows),
                                       float(opt.gap_tol_px), 0.02)
        seg_track, n_tracks = _chain(n_seg, seg_ok, cost, ca, cb)
        track = seg_track[seg]
    else:
        track = np.zeros(0, np.int32)
        n_tracks = 0
    return StripeDetection(uv=np.c_[u, v.astype(np.float64)], sigma_px=sgm, amplitude=amp, width_px=wid,
                           segment=seg, track=track.astype(np.int32), noise=noise, n_tracks=int(n_tracks),
                           diag={"signal": sig})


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


def relative_amplitude(det: StripeDetection, window: int = 41) -> np.ndarray:
    """(P,) each peak's amplitude over the running median amplitude of its track (1 for peaks on no track).

    Blur leaves faint light at the ends of a dash, and in a short gap; those peaks are few photons
    and their centres are noisy: a share well below 1 marks them.
    """
    from scipy.ndimage import median_filter

    out = np.ones(det.uv.shape[0])
    for idx in det.track_indices():
        if idx.size == 0:
            continue
        a = det.amplitude[idx].astype(np.float64)
        ref = median_filter(a, size=min(window, 2 * (a.size // 2) + 1), mode="nearest")
        out[idx] = a / np.maximum(ref, 1e-12)
    return out
