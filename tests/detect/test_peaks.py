"""The stripe peak search (:func:`endo3d.detect.stripes._all_peaks`) against its definition."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.detect.stripes import _all_peaks, _segments


def _one_tile(noise, H, W):
    """A noise map of one tile: the same noise everywhere."""
    return np.full((1, 1), noise), np.array([0, H]), np.array([0, W])


def _reference_peaks(sig, thr, half, max_w2, noise):
    """The peak rule written out pixel by pixel: a top >= thr that is >= the half pixels before it
    and > the half after it, its centre of gravity over +-half of the positive signal, kept when
    its RMS width is at most sqrt(max_w2)."""
    H, W = sig.shape
    rows = []
    k = np.arange(-half, half + 1, dtype=float)
    for r in range(H):
        s = sig[r].astype(float)
        for u in range(half + 1, W - half - 1):
            x = s[u]
            if x < thr or (s[u - half:u] > x).any() or (s[u + 1:u + half + 1] >= x).any():
                continue
            y = np.maximum(s[u - half:u + half + 1], 0.0)
            if y.sum() <= 0:
                continue
            c = (y * k).sum() / y.sum()
            w2 = (y * (k - c) ** 2).sum() / y.sum()
            if w2 > max_w2:
                continue
            sg = noise * np.sqrt(((k - c) ** 2).sum()) / y.sum()
            rows.append((u + c, r, x, np.sqrt(w2), sg))
    return np.array(rows).reshape(-1, 5)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 5), st.integers(1, 6), st.integers(9, 70), st.integers(0, 2**31 - 1))
def test_peaks_follow_their_definition(half, H, W, seed):
    rng = np.random.default_rng(seed)
    # noise with a few plateaus (equal neighbours: the >= / > rule decides) and some stripes
    sig = np.round(rng.normal(0, 1, (H, W)), 1).astype(np.float32)
    for _ in range(W // 12):
        r, u = rng.integers(0, H), rng.uniform(0, W)
        sig[r] += (6 * np.exp(-0.5 * ((np.arange(W) - u) / rng.uniform(0.7, 3)) ** 2)).astype(np.float32)
    thr, max_w2, noise = np.float32(1.5), float(rng.uniform(1, 6)), 0.3
    u, v, a, w, sg = _all_peaks(sig, 5.0, half, max_w2, *_one_tile(noise, H, W), H * W)  # 5 x 0.3 = 1.5
    ref = _reference_peaks(sig, thr, half, max_w2, noise)
    got = np.c_[u, v, a, w, sg]
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-9)


def test_peaks_stop_at_the_capacity_and_on_narrow_rows():
    sig = np.zeros((4, 40), np.float32)
    sig[:, 10] = sig[:, 25] = 5.0
    u, v, *_ = _all_peaks(sig, 10.0, 3, 9.0, *_one_tile(0.1, 4, 40), 3)
    assert u.size == 3 and (v == [0, 0, 1]).all() and np.allclose(u, [10, 25, 10])
    assert _all_peaks(sig[:, :8], 10.0, 3, 9.0, *_one_tile(0.1, 4, 8), 10)[0].size == 0


def _reference_segments(u, v, link_px):
    """The linking rule by brute force: nearest peak of the previous row (the lower index on a tie),
    kept when it is within link_px and no peak of this row is nearer to it."""
    seg = np.full(u.size, -1)
    n = 0
    for k in range(u.size):
        prev = np.nonzero(v == v[k] - 1)[0]
        this = np.nonzero(v == v[k])[0]
        if prev.size:
            best = prev[np.argmin(np.abs(u[prev] - u[k]))]
            bd = abs(u[best] - u[k])
            if bd <= link_px and np.abs(u[this] - u[best]).min() >= bd:
                seg[k] = seg[best]
                continue
        seg[k] = n
        n += 1
    return seg, n


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 40)), max_size=60), st.floats(0.5, 6.0))
def test_segments_link_mutual_nearest_peaks(peaks, link_px):
    # quarter-pixel positions: ties between two candidates happen, and the rule must break them alike
    pk = sorted({(r, x / 4) for r, x in peaks})
    v = np.array([p[0] for p in pk], np.int32)
    u = np.array([p[1] for p in pk], float)
    seg, n = _segments(u, v, link_px)
    ref, n_ref = _reference_segments(u, v, link_px)
    assert n == n_ref
    np.testing.assert_array_equal(seg, ref)
