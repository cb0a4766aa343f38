"""The stripe detector's kernels against OpenCV / SciPy / NumPy, and its peaks on synthetic stripes."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import median_filter, minimum_filter1d

from endo3d.detect.line import laser_signal
from endo3d.detect.stripes import (NoiseMap, StripeDetectOptions, _local_quadratic_residuals, _window_min,
                                   detect_stripes, group_by_label, noise_at, noise_map, noise_sigma,
                                   quantisation_sigma, running_median, stripe_signal, tile_edges)


def _opencv_signal(img, weights, opt):
    """The detector's signal the OpenCV way: unmixing, Gaussian along the columns, minus the opening."""
    sig = laser_signal(img, weights) if img.ndim == 3 else img.astype(np.float32)
    k = int(2 * np.ceil(3 * opt.smooth_along_px) + 1)
    sig = cv2.GaussianBlur(sig, (1, k), 0, sigmaY=opt.smooth_along_px, borderType=cv2.BORDER_REPLICATE)
    bk = int(opt.background_px) | 1
    return sig - cv2.morphologyEx(sig, cv2.MORPH_OPEN, np.ones((1, bk), np.uint8))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
@pytest.mark.parametrize("background_px", [3, 9, 17])
@pytest.mark.parametrize("rows", [1, 2, 5, 37])  # odd and even counts: the default pass makes two rows at a time
@pytest.mark.parametrize("smooth_px", [1.0, 0.6])  # 7 taps (the two-row pass), 5 taps (the general one)
def test_signal_matches_opencv(dtype, background_px, rows, smooth_px):
    rng = np.random.default_rng(3)
    top = 255 if dtype == np.uint8 else 4000
    img = rng.integers(0, top, (rows, 61, 3)).astype(dtype)
    w = np.array([0.1, 0.3, 1.0])
    opt = StripeDetectOptions(background_px=background_px, smooth_along_px=smooth_px)
    ref = _opencv_signal(img, w, opt)
    got = stripe_signal(img, w, opt)
    assert got.shape == ref.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=2e-6 * top, rtol=0)


def test_signal_of_a_grey_frame_matches_opencv():
    img = np.random.default_rng(4).integers(0, 255, (20, 33)).astype(np.uint8)
    opt = StripeDetectOptions()
    np.testing.assert_allclose(stripe_signal(img, None, opt), _opencv_signal(img, None, opt), atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 31), st.integers(1, 40), st.integers(0, 2**31 - 1))
def test_window_min_is_scipy_minimum_filter(width, n, seed):
    x = np.random.default_rng(seed).normal(size=n).astype(np.float32)
    left, right = width // 2, width - 1 - width // 2
    pad = np.r_[np.full(left, np.inf), x, np.full(right, np.inf)].astype(np.float32)
    out = np.empty(n, np.float32)
    _window_min(out, pad, np.empty_like(pad), np.empty_like(pad), width)
    np.testing.assert_array_equal(out, np.array([pad[i:i + width].min() for i in range(n)]))
    if width % 2:  # centred windows: SciPy's minimum filter with the outside ignored
        np.testing.assert_array_equal(out, minimum_filter1d(x, width, mode="constant", cval=np.inf))


@settings(deadline=None)
@given(st.lists(st.integers(-1, 6), max_size=60))
def test_group_by_label_is_a_stable_sort(labels):
    lab = np.array(labels, np.int32)
    order, cuts = group_by_label(lab, 7)
    keep = np.nonzero(lab >= 0)[0]
    ref = keep[np.argsort(lab[keep], kind="stable")]
    np.testing.assert_array_equal(order, ref)
    np.testing.assert_array_equal(cuts, np.searchsorted(lab[ref], np.arange(8)))


def test_noise_sigma_of_white_noise():
    sig = np.random.default_rng(5).normal(0, 0.7, (400, 300)).astype(np.float32)
    assert noise_sigma(sig, 4) == pytest.approx(0.7, rel=0.03)


def test_noise_map_of_one_tile_is_the_frames_noise():
    sig = np.random.default_rng(6).normal(0, 0.7, (90, 130)).astype(np.float32)
    m = noise_map(sig, 0, 8)
    assert m.sigma.shape == (1, 1) and m.sigma[0, 0] == noise_sigma(sig, 8)
    assert m.row_edges.tolist() == [0, 90] and m.col_edges.tolist() == [0, 130]


@pytest.mark.parametrize("n, tile", [(1, 128), (100, 32), (1080, 128), (1920, 128), (360, 0), (17, 16)])
def test_tile_edges_cover_the_pixels_in_near_equal_tiles(n, tile):
    e = tile_edges(n, tile)
    assert e[0] == 0 and e[-1] == n and np.all(np.diff(e) >= 1)
    assert np.ptp(np.diff(e)) <= 1
    assert e.size - 1 == (1 if tile == 0 else max(1, round(n / tile)))


def test_noise_map_follows_a_noise_that_grows_across_the_frame():
    """Shot noise grows with the light: a frame whose noise rises 1 -> 4 from left to right is
    measured as such (each tile within 15 % of its true sigma), not as one middle value."""
    rng = np.random.default_rng(7)
    H, W = 512, 1024
    true = np.linspace(1.0, 4.0, W)
    sig = (rng.normal(0, 1, (H, W)) * true).astype(np.float32)
    m = noise_map(sig, 128, 8)
    centres = 0.5 * (m.col_edges[:-1] + m.col_edges[1:] - 1)
    expect = np.interp(centres, np.arange(W), true)
    assert np.all(np.abs(m.sigma / expect[None, :] - 1) < 0.15)
    # between the outer tiles' centres the noise follows the truth, beyond them it is the outer tiles'
    x = np.arange(0, W, 7.0)
    got = noise_at(m, np.c_[x, np.full(x.size, 300.0)])
    inner = (x >= centres[0]) & (x <= centres[-1])
    assert np.all(np.abs(got[inner] / np.interp(x[inner], np.arange(W), true) - 1) < 0.15)
    assert np.all(got[x < centres[0]] == got[0]) and np.all(got[x > centres[-1]] == got[-1])


def test_noise_at_is_bilinear_between_tile_centres_and_flat_beyond():
    m = NoiseMap(np.array([[1.0, 2.0], [3.0, 6.0]]), np.array([0, 10, 20]), np.array([0, 10, 20]))
    # centres at 4.5 and 14.5 in both directions
    uv = np.array([[4.5, 4.5], [14.5, 4.5], [4.5, 14.5], [14.5, 14.5], [9.5, 9.5], [0.0, 0.0], [19.0, 19.0]])
    np.testing.assert_allclose(noise_at(m, uv), [1.0, 2.0, 3.0, 6.0, 3.0, 1.0, 6.0])


def test_quantisation_sigma_of_integer_and_float_frames():
    opt = StripeDetectOptions()
    g = cv2.getGaussianKernel(7, 1.0).ravel()
    q = quantisation_sigma(np.zeros((3, 3), np.uint8), None, opt)
    assert q == pytest.approx(np.sqrt(np.sum(g ** 2) / 12.0))
    assert quantisation_sigma(np.zeros((3, 3), np.uint16), None, opt) == q
    assert quantisation_sigma(np.zeros((3, 3), np.float32), None, opt) == 0.0


def test_a_dark_integer_frame_has_no_peaks():
    """Where a frame is dark its second differences are mostly 0; without the quantisation floor
    the noise would be ~1e-6 and every lone 1-LSB pixel a peak."""
    rng = np.random.default_rng(8)
    img = (rng.random((200, 300)) < 0.03).astype(np.uint8)  # sparse 1-LSB pixels on black
    det = detect_stripes(img, None)
    assert det.uv.shape[0] == 0 and det.n_tracks == 0
    assert det.noise >= quantisation_sigma(img, None, StripeDetectOptions())


def test_stripes_under_a_bright_noisy_half_give_no_false_tracks():
    """One noise for the whole frame: a mostly dark frame with a bright, noisy band, where the
    frame's noise is far below the band's and the band's noise comes through as peaks and tracks
    (a steep wall close to the tip). The noise map holds each part to its own noise."""
    rng = np.random.default_rng(9)
    H, W = 512, 768
    centres = np.arange(30.0, W - 20, 48.0)
    u = np.arange(W, dtype=float)
    prof = sum(90.0 * np.exp(-0.5 * ((u - c) / 1.5) ** 2) for c in centres)
    img = np.repeat(prof[None], H, 0) + 2.0
    noisy = np.zeros((H, W), bool)
    noisy[:128] = True  # a quarter of the frame: 40 grey levels with shot-like noise
    img[noisy] += 40.0 + rng.normal(0, 4.0, noisy.sum())
    img[~noisy] += rng.normal(0, 0.6, (~noisy).sum())
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    for tile, false_ok in ((0, False), (128, True)):
        det = detect_stripes(img, None, StripeDetectOptions(noise_tile_px=tile))
        on = np.min(np.abs(det.uv[:, 0][:, None] - centres[None]), axis=1) < 1.0
        long = [i for i in det.track_indices() if i.size >= 20]
        false_tracks = sum(1 for i in long if np.mean(on[i]) < 0.5)
        if false_ok:
            # (the map is bilinear between tile centres: within ~30 rows of the band's sharp edge
            # the threshold eases towards the quiet part's, and a few noise peaks pass there)
            assert false_tracks == 0 and np.mean(~on[det.uv[:, 1] < 96]) < 0.005
            assert np.mean(~on[det.uv[:, 1] < 128]) < 0.05
            # every stripe is still found in every row of the quiet part
            quiet = det.uv[:, 1] >= 160
            assert np.sum(on & quiet) >= 0.99 * centres.size * (H - 160)
        else:  # the failure it fixes
            assert np.mean(~on[det.uv[:, 1] < 128]) > 0.2


def _stripes_frame(centres, sigma=1.5, amp=120.0, noise=1.0, shape=(120, 160), seed=0):
    """A grey frame with vertical Gaussian stripes at ``centres`` (px) on a sloping background."""
    H, W = shape
    u = np.arange(W, dtype=float)
    row = 20.0 + 0.05 * u + sum(amp * np.exp(-0.5 * ((u - c) / sigma) ** 2) for c in centres)
    img = np.repeat(row[None, :], H, axis=0) + np.random.default_rng(seed).normal(0, noise, (H, W))
    return np.clip(img, 0, 255).astype(np.float32)


def test_detects_each_stripe_on_every_row_at_its_centre():
    centres = [20.3, 57.8, 95.5, 131.1]
    det = detect_stripes(_stripes_frame(centres), None)
    assert det.n_tracks == len(centres)
    for idx, c in zip(sorted(det.track_indices(), key=lambda i: det.uv[i[0], 0]), centres):
        assert idx.size == 120  # every row
        err = det.uv[idx, 0] - c
        assert np.abs(err).max() < 0.1  # the centre of gravity over +-2 sigma: a bias of ~0.05 px
        assert np.all(det.sigma_px[idx] < 0.05)


def test_a_dash_gap_is_bridged_into_one_track():
    img = _stripes_frame([40.2, 100.7])
    img[50:70, 35:46] = img[50:70, 30:31]  # a gap in the first stripe (the background there)
    det = detect_stripes(img, None)
    assert det.n_tracks == 2
    first = min(det.track_indices(), key=lambda i: det.uv[i[0], 0])
    # the vertical smoothing lights the gap's first and last rows a little
    assert 100 <= first.size <= 104 and np.unique(det.segment[first]).size == 2


def test_no_stripes_no_tracks():
    det = detect_stripes(_stripes_frame([]), None)
    # the tallest noise tops pass 6 sigmas now and then, but never for three rows in a row
    assert det.uv.shape[0] < 10 and det.n_tracks == 0 and np.all(det.track == -1)


def test_options_are_checked():
    with pytest.raises(ValueError, match="background_px"):
        StripeDetectOptions(background_px=41)
    with pytest.raises(ValueError, match="weights"):
        detect_stripes(np.zeros((8, 8, 3), np.uint8), None)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=1, max_size=6), st.sampled_from([1, 3, 9, 41]),
       st.integers(0, 2**31 - 1))
def test_running_median_is_scipy_median_filter_per_group(sizes, window, seed):
    rng = np.random.default_rng(seed)
    lab = np.repeat(np.arange(len(sizes)), sizes)
    rng.shuffle(lab)
    x = rng.integers(0, 6, lab.size).astype(float)  # ties on purpose
    order, cuts = group_by_label(lab, len(sizes))
    got = running_median(x, order, cuts, window)
    for g, n in enumerate(sizes):
        idx = order[cuts[g]:cuts[g + 1]]
        if n:
            ref = median_filter(x[idx], size=min(window, 2 * (n // 2) + 1), mode="nearest")
            np.testing.assert_array_equal(got[idx], ref)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.sampled_from([1, 5, 9, 41]), st.integers(0, 2**31 - 1))
def test_running_median_with_shifted_ends_always_holds_a_full_window(n, window, seed):
    x = np.random.default_rng(seed).integers(0, 9, n).astype(float)
    got = running_median(x, np.arange(n), np.array([0, n]), window, True)
    w = min(window, n)
    for i in range(n):
        s = min(max(i - w // 2, 0), n - w)
        assert got[i] == np.sort(x[s:s + w])[(w - 1) // 2]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4), st.sampled_from([5.0, 20.0, 40.0]))
def test_sliding_quadratic_residuals_match_direct_fits(seed, n_groups, half):
    """The sliding power sums give the residuals of direct least-squares quadratics (np.polyfit)
    through each peak's +-half rows, on tracks with gaps anywhere in a 4000-row image."""
    rng = np.random.default_rng(seed)
    us, vs, cuts = [], [], [0]
    for _ in range(n_groups):
        n = int(rng.integers(1, 120))
        v = np.sort(rng.choice(np.arange(4000), n, replace=False)).astype(float)
        u = 1500 + 0.3 * v - 2e-4 * (v - 2000) ** 2 + rng.normal(0, 0.2, n)
        us.append(u)
        vs.append(v)
        cuts.append(cuts[-1] + n)
    u, v = np.concatenate(us), np.concatenate(vs)
    got = _local_quadratic_residuals(u, v, np.array(cuts, np.int64), half)
    want = np.full(u.size, np.nan)
    for g in range(n_groups):
        lo, hi = cuts[g], cuts[g + 1]
        for i in range(lo, hi):
            w = np.arange(lo, hi)[np.abs(v[lo:hi] - v[i]) <= half]
            if w.size >= 5:
                c = np.polyfit((v[w] - v[i]) / half, u[w] - u[i], 2)
                want[i] = -c[-1]
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, atol=1e-6)


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 25), st.integers(1, 40), st.integers(1, 8), st.integers(0, 2**31 - 1),
       st.sampled_from(["normal", "rounded", "zero", "stripes"]))
def test_noise_sigma_is_the_two_medians(H, W, row_step, seed, kind):
    # the definition: the median of |second differences|, then the median of those below 5 times it
    rng = np.random.default_rng(seed)
    sig = rng.normal(0, 1, (H, W)).astype(np.float32)
    if kind == "rounded":  # ties
        sig = np.round(sig, 1)
    elif kind == "zero":
        sig[:] = 0
    elif kind == "stripes":  # many flanks beyond the cut
        sig[:, ::3] += 50
    rows = sig[::row_step].astype(np.float64)
    d = np.abs(rows[:, 2:] - 2.0 * rows[:, 1:-1] + rows[:, :-2]).astype(np.float32).ravel()
    if d.size == 0:
        assert noise_sigma(sig, row_step) == 1e-6
        return

    def median(x):
        n, k = x.size, x.size // 2
        s = np.sort(x)
        return float(s[k]) if n % 2 else 0.5 * float(s[k - 1] + s[k])

    d2 = d[d < 5 * (median(d) + 1e-6)]
    ref = (1.4826 * median(d2) / np.sqrt(6.0) if d2.size else 0.0) + 1e-6
    assert noise_sigma(sig, row_step) == ref
