"""The line detector's Numba kernels against the plain NumPy reference (:mod:`endo3d.detect.reference`).

Small rendered frames (320 x 180, the default device, a slanted wall, with and without a white
frame) and hand-made arrays (a clipped line core, a white highlight and a coloured blob, a line at
the image's edge, rows without the line, a frame without it, grey and uint16 images, no smoothing
along the line across the kernels' row blocks), through the whole detector and kernel by kernel.
Integers and flags must be equal, floats equal to 1e-9, except the frame's noise estimate and what
scales with it (see ``NOISE_RTOL``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from endo3d.detect import _kernels as K
from endo3d.detect import line as L
from endo3d.detect import reference as ref
from endo3d.detect.line import LineDetectOptions, detect_line, laser_weights_from_wavelength
from endo3d.patterns import line_pattern
from endo3d.sim.device import default_device
from endo3d.sim.render import RenderOptions, render_pair
from endo3d.sim.scene import Plane, Scene

RED = laser_weights_from_wavelength(650.0)
#: floats computed in the same order as the kernels: equal to rounding (in fact to the bit)
ATOL = 1e-9
#: the coarse pass's noise is a trimmed mean of float32 |differences| that the kernel sums under
#: fastmath (vectorised: its own order of additions), the reference in float64: they differ by
#: float32 rounding, ~1e-9 relative on these frames, at most ~n * 6e-8 for n ~ 100 bins a row.
#: The SNR (peak / noise) and the confidence (from the SNR) inherit it.
NOISE_RTOL = 1e-5
EXACT = ("reason", "clipped")
CLOSE = ("uv", "width_px", "peak", "sigma_px")


@pytest.fixture(scope="module")
def rendered():
    """Two 320 x 180 frames of a slanted wall (speckle; and less light with a white frame)."""
    dev = default_device().scaled(320, 180)
    proj = dev.projector_model(line_pattern())
    cam = dev.camera_model()
    scene = Scene(name="wall", primitives=(Plane(point=(0.0, 0.0, 30.0), normal=(0.1, 0.2, 1.0)),),
                  texture_seed=3)
    a = render_pair(dev, proj, scene, np.random.default_rng(1), RenderOptions(speckle_contrast=0.6), camera=cam)
    b = render_pair(dev, proj, scene, np.random.default_rng(2), RenderOptions(snr_scale=0.4), camera=cam)
    return {"speckle": (a.pattern, None), "white": (b.pattern, b.white)}


def synth(u0, H=150, W=96, sigma=1.5, amp=180.0, slope=0.02, seed=0, dtype=np.uint8, noise=1.5):
    """A Gaussian red line u = u0 + slope (v - H / 2) on a dim reddish background, with noise; the
    true centres (H,)."""
    rng = np.random.default_rng(seed)
    v = np.arange(H, dtype=float)[:, None]
    c = u0 + slope * (v - H / 2)
    prof = amp * np.exp(-0.5 * ((np.arange(W)[None, :] - c) / sigma) ** 2)
    img = np.zeros((H, W, 3)) + np.array([12.0, 8.0, 7.0]) + rng.normal(0.0, noise, (H, W, 3))
    img[..., 0] += prof
    img[..., 1:] += 0.05 * prof[..., None]
    if dtype == np.float32:
        return img.astype(np.float32), c[:, 0]
    return np.clip(np.round(img), 0, np.iinfo(dtype).max).astype(dtype), c[:, 0]


def _disc(shape, cv, cu, r):
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]]
    return np.clip(r - np.hypot(vv - cv, uu - cu) + 0.5, 0.0, 1.0)[..., None]


def hand_made():
    """name -> (image, white, options overrides): the edge cases."""
    cases = {}
    img, _ = synth(40.3, amp=600.0)  # a clipped core: plateaus of 2-3 px
    cases["clipped-core"] = (img, None, {})
    img, _ = synth(48.2, amp=160.0, seed=1)
    f = img.astype(float)
    w = _disc(img.shape, 40, 50.0, 9.0)  # a white saturated highlight on the line
    f = f * (1 - w) + 255.0 * w
    f += _disc(img.shape, 100, 52.0, 8.0) * np.array([255.0, 70.0, 60.0])  # a saturated red blob across it
    cases["highlight-and-blob"] = (np.clip(f, 0, 255).astype(np.uint8), None, {})
    img, _ = synth(47.0, seed=2)
    img[50:80] = synth(47.0, amp=0.0, seed=15)[0][50:80]  # rows without the line (something dark hides it)
    cases["occluded-rows"] = (img, None, {})
    img, _ = synth(47.0, amp=0.0, seed=3)
    cases["no-line"] = (img, None, {})
    img, _ = synth(5.3, slope=0.0, seed=4)
    cases["left-edge"] = (img, None, {})
    img, _ = synth(90.4, slope=0.0, seed=5)
    cases["right-edge"] = (img, None, {})
    img, _ = synth(30.0, slope=0.3, seed=6)
    cases["steep"] = (img, None, {})
    img, _ = synth(47.37, amp=25000.0, seed=7, dtype=np.uint16, noise=150.0)
    cases["uint16"] = (img, None, {})
    img, _ = synth(47.37, seed=8, dtype=np.float32)
    cases["grey-float"] = (img[..., 0], None, {})
    img, _ = synth(47.37, seed=9)
    cases["grey-clipped"] = (np.clip(img[..., 0].astype(int) * 2, 0, 255).astype(np.uint8), None, {})
    img, _ = synth(45.1, seed=10, noise=4.0)
    cases["no-smoothing-blocks"] = (img, None, {"smooth_along_px": 0.0})
    img, _ = synth(45.1, seed=11)
    white = np.clip(img.astype(int) * 0 + 90 + np.arange(96)[None, :, None] // 4, 0, 255).astype(np.uint8)
    cases["white-frame"] = (np.clip(img.astype(int) + white // 3, 0, 255).astype(np.uint8), white, {})
    img, _ = synth(45.1, seed=12)
    cases["cols"] = (np.ascontiguousarray(img.transpose(1, 0, 2)), None, {"axis": "cols"})
    cases["search-range"] = (synth(60.0, seed=13)[0], None, {"search_range": (30.0, 90.0)})
    return cases


HAND = hand_made()
#: Steger's estimate (within Rs + 1 px of the image's left or right edge) and the parabola's (peak at
#: column 1 or W - 2) read columns beyond the row's evaluated range in the kernels: stale buffer
#: contents, or memory past the buffer (reported; the reference lets the estimate fail there, and
#: the row falls back to the middle of its half-level crossings). They are compared only where the
#: line keeps off the edges.
EDGE_SAFE = ("cog", "gaussian")


def assert_same_detection(fast, plain):
    for f in EXACT:
        np.testing.assert_array_equal(getattr(plain, f), getattr(fast, f), err_msg=f)
    for f in CLOSE:
        np.testing.assert_allclose(getattr(plain, f), getattr(fast, f), rtol=0, atol=ATOL, err_msg=f)
    for f in ("draw", "u_all", "coarse_score", "coarse_second"):
        np.testing.assert_allclose(plain.diag[f], fast.diag[f], rtol=0, atol=ATOL, err_msg=f)
    np.testing.assert_array_equal(plain.diag["coarse_v"], fast.diag["coarse_v"])
    np.testing.assert_allclose(plain.noise, fast.noise, rtol=NOISE_RTOL)
    np.testing.assert_allclose(plain.clutter, fast.clutter, rtol=NOISE_RTOL, atol=ATOL)
    np.testing.assert_allclose(plain.snr, fast.snr, rtol=NOISE_RTOL, atol=ATOL)
    np.testing.assert_allclose(plain.confidence, fast.confidence, rtol=NOISE_RTOL, atol=ATOL)


# ---------------------------------------------------------------------- the whole detector
@pytest.mark.parametrize("method", L.METHODS)
@pytest.mark.parametrize("frame", ["speckle", "white"])
def test_rendered_frames_detect_as_the_reference(rendered, frame, method):
    img, white = rendered[frame]
    opt = LineDetectOptions(method=method)
    fast = detect_line(img, RED, opt, white=white)
    plain = ref.detect_line(img, RED, opt, white=white)
    assert fast.n_valid > 150  # a frame with a line to find
    assert_same_detection(fast, plain)


@pytest.mark.parametrize("method", L.METHODS)
@pytest.mark.parametrize("case", list(HAND))
def test_hand_made_frames_detect_as_the_reference(case, method):
    img, white, over = HAND[case]
    opt = LineDetectOptions(method=method, **over)
    fast = detect_line(img, RED, opt, white=white)
    plain = ref.detect_line(img, RED, opt, white=white)
    assert_same_detection(fast, plain)


def test_hand_made_frames_reach_the_cases_they_are_for():
    """The edge cases do what they are named for (else the comparison above proves little)."""
    def det(case):
        img, white, over = HAND[case]
        return detect_line(img, RED, LineDetectOptions(**over), white=white)

    assert det("clipped-core").clipped.sum() > 100 and det("clipped-core").n_valid > 100
    counts = det("highlight-and-blob").reason_counts()
    assert counts.get(2, 0) > 3 and counts.get(3, 0) > 3
    assert np.all(det("occluded-rows").reason[55:75] == 1)
    assert not det("no-line").found
    for case in ("left-edge", "right-edge"):
        d = det(case)
        assert d.n_valid > 100 and (np.nanmin(d.uv[:, 0]) < 6.0 or np.nanmax(d.uv[:, 0]) > 90.0)
    assert det("grey-clipped").clipped.any()
    assert det("search-range").n_valid > 100 and det("cols").n_valid > 100


def test_no_smoothing_block_edges_are_reproduced():
    """Without smoothing along the line, the kernels' raw-row tests (rows v-1..v+1) see only the rows
    of their block of 64: a grey highlight on the line in row 63 alone spoils the colour of rows 62
    and 63 but not of row 64, across the block's edge, while one in row 30 spoils rows 29 to 31."""
    img, _ = synth(45.1, H=130, slope=0.0, seed=14, dtype=np.float32)
    grey = 2000.0 * np.exp(-0.5 * ((np.arange(96) - 45.1) / 1.5) ** 2)[:, None]
    img[63] += grey  # float: nothing clips
    img[30] += grey
    opt = LineDetectOptions(smooth_along_px=0.0, continuity=False)
    fast = detect_line(img, RED, opt)
    plain = ref.detect_line(img, RED, opt)
    assert_same_detection(fast, plain)
    assert fast.reason[29:32].tolist() == [3, 3, 3] and fast.reason[62:66].tolist() == [3, 3, 0, 0]


# ---------------------------------------------------------------------- kernel by kernel
def _rand_image(rng, H, W, nch, dtype):
    img = rng.uniform(0, 60, (H, W, nch))
    u0 = rng.uniform(5, W - 5)
    img[..., 0] += 150 * np.exp(-0.5 * ((np.arange(W) - u0 - 0.1 * np.arange(H)[:, None]) / 1.5) ** 2)
    return np.clip(img, 0, 255).astype(dtype)


@pytest.mark.parametrize("nch", [1, 3])
@pytest.mark.parametrize("has_white", [False, True])
def test_coarse_pass(nch, has_white):
    rng = np.random.default_rng(nch + 2 * has_white)
    p, _ = L.signal_coefficients(RED)
    p = p if nch == 3 else np.array([1.0, 0.0, 0.0])
    pw = 0.3 * p if has_white else np.zeros(3)
    for H, W, c0, c1, step, dbin in [(90, 77, 0, 77, 8, 2), (41, 64, 5, 60, 3, 1), (17, 40, 0, 40, 8, 4),
                                     (9, 20, 2, 11, 4, 2), (30, 200, 13, 190, 5, 3)]:
        img = _rand_image(rng, H, W, nch, np.uint8)
        white = _rand_image(rng, H, W, nch, np.uint8) if has_white else np.zeros((1, 1, nch), np.uint8)
        n = max((H - step // 2 + step - 1) // step, 1)
        excl = 2 * dbin + 4
        v, u, s, s2 = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n)
        noise = K.coarse_pass(img, white, has_white, p, pw, c0, c1, step, dbin, excl, v, u, s, s2)
        rv, ru, rs, rs2, rnoise = ref.coarse_pass(img, white if has_white else None, p, pw, c0, c1, step, dbin,
                                                  excl, n)
        np.testing.assert_array_equal(rv, v)
        np.testing.assert_array_equal(ru, u)  # bin centres: exact
        # ridge scores: float32 differences of float32 bins, exact
        np.testing.assert_array_equal(rs, s)
        np.testing.assert_array_equal(rs2, s2)
        np.testing.assert_allclose(rnoise, noise, rtol=NOISE_RTOL)


def test_coarse_pass_takes_the_first_of_equal_ridges():
    """Two identical lines (a float image without noise): equal ridge scores, the first one wins,
    and the other is the row's second best."""
    W = 120
    prof = 100.0 * (np.exp(-0.5 * ((np.arange(W) - 30.0) / 1.5) ** 2) + np.exp(-0.5 * ((np.arange(W) - 90.0) / 1.5) ** 2))
    img = np.repeat(prof[None, :, None], 20, axis=0).astype(np.float32)
    n = 3
    v, u, s, s2 = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n)
    p = np.array([1.0, 0.0, 0.0])
    K.coarse_pass(img, np.zeros((1, 1, 1), np.float32), False, p, p * 0, 0, W, 8, 2, 8, v, u, s, s2)
    rv, ru, rs, rs2, _ = ref.coarse_pass(img, None, p, p * 0, 0, W, 8, 2, 8, n)
    assert np.all(u < 60) and np.array_equal(s, s2)
    np.testing.assert_array_equal(ru, u)
    np.testing.assert_array_equal(rs2, s2)


def test_coarse_track_local_median_and_row_windows():
    rng = np.random.default_rng(5)
    for trial in range(60):
        n = int(rng.integers(0, 40))
        v = 4 + 8 * np.arange(n, dtype=np.int64)
        u = np.cumsum(rng.normal(0, 6, n)) + 100 + np.where(rng.random(n) < 0.15, rng.uniform(-200, 200, n), 0)
        ok = rng.random(n) < 0.8
        seed = ok & (rng.random(n) < 0.6)
        # the track's extent: sometimes exactly a whole number of coarse rows (the test is >=)
        min_extent = float(8 * rng.integers(0, 6)) if trial % 2 else float(rng.uniform(0, 80))
        max_span, max_skip = float(rng.uniform(5, 40)), int(rng.integers(0, 3))
        got = K.coarse_track(v, u, ok, seed, max_span, min_extent, max_skip)
        np.testing.assert_array_equal(ref.coarse_track(v, u, ok, seed, max_span, min_extent, max_skip), got)
        # the public NumPy version is the same rule
        np.testing.assert_array_equal(L.coarse_track(v, u, ok, max_span, min_extent, seed, max_skip), got)
        x = rng.normal(10, 3, n).round(1)  # ties: equal values
        half = int(rng.integers(1, 6))
        out = np.empty(n)
        K.local_median(x, ok, half, out)
        np.testing.assert_array_equal(ref.local_median(x, ok, half), out)
        H, W = int(rng.integers(1, 8 * n + 10)), 320
        score = rng.normal(10, 3, n).round(0)  # ties: the first of equal scores wins
        lo, hi = np.empty(H, np.int64), np.empty(H, np.int64)
        K.row_windows(H, W, v, np.clip(u, -5, W + 5), ok, score, 8, max_span, lo, hi)
        rlo, rhi = ref.row_windows(H, W, v, np.clip(u, -5, W + 5), ok, score, 8, max_span)
        np.testing.assert_array_equal(rlo, lo)
        np.testing.assert_array_equal(rhi, hi)


def _fine_inputs(img, method, lo, hi, noise=1.0, along=3.0, sigma=1.5):
    """The kernels' fine-pass arguments for an image, as detect_line makes them."""
    p, cw = L.signal_coefficients(RED) if img.shape[2] == 3 else (np.array([1.0, 0, 0]),) * 2
    ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2, ga64 = L._kernel_set(sigma, along, sigma)
    Rs = (gs0.shape[0] - 1) // 2
    cog_half = 3.0 * sigma
    margin = max(int(math.ceil(2.5 * sigma)) + 4, Rs + 2, int(math.ceil(cog_half)) + 2) + 1
    colour = K.FineColour(p, cw, np.zeros(3), np.zeros(3))
    kernels = K.FineKernels(ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2)
    settings = K.FineSettings(L._METHOD_CODE[method], sigma, 6.0, float(noise), 2.5 * L._FWHM * sigma, 0.35, 0.7,
                              cog_half)
    return colour, kernels, settings, margin, ga64


def _run_fine(img, colour, kernels, settings, lo, hi, margin):
    H = img.shape[0]
    out = K.RowOutputs(np.empty(H), np.empty(H), np.empty(H), np.empty(H), np.empty(H), np.empty(H, np.int8),
                       np.empty(H, np.uint8))
    K.fine_pass(img, np.zeros((1, 1, img.shape[2]), img.dtype), False, colour, 250.0, lo, hi, margin, kernels,
                settings, out)
    return out


def _assert_rows(plain, fast):
    for f in ("reason", "clipped"):
        np.testing.assert_array_equal(getattr(plain, f), getattr(fast, f), err_msg=f)
    for f in ("u", "width", "peak", "snr", "draw"):
        np.testing.assert_allclose(getattr(plain, f), getattr(fast, f), rtol=0, atol=ATOL, err_msg=f)


@pytest.mark.parametrize("method", L.METHODS)
def test_fine_pass_and_finish_with_arbitrary_windows(method):
    """Windows of every width (empty ones too), off the line and on it, on a clipped line, kept off
    the image's edges for Steger and the parabola; then the checks along the line on the result."""
    rng = np.random.default_rng(L.METHODS.index(method))
    img, truth = synth(50.0, H=140, W=110, amp=320.0, seed=20)  # clipped in its middle rows
    H, W = img.shape[:2]
    edge = {"steger": 12, "parabolic": 3}.get(method, 0)  # see EDGE_SAFE
    a = rng.integers(edge, W - edge, H)
    b = a + rng.integers(-3, 30, H)
    on = rng.random(H) < 0.6  # most windows around the line
    a[on] = np.floor(truth[on]).astype(int) - rng.integers(0, 9, on.sum())
    b[on] = np.ceil(truth[on]).astype(int) + rng.integers(0, 9, on.sum())
    lo, hi = np.clip(a, edge, W - 1 - edge).astype(np.int64), np.clip(b, edge, W - 1 - edge).astype(np.int64)
    colour, kernels, settings, margin, ga64 = _fine_inputs(img, method, lo, hi, noise=1.2)
    fast = _run_fine(img, colour, kernels, settings, lo, hi, margin)
    plain = ref.fine_pass(img, None, colour, 250.0, lo, hi, margin, kernels, settings)
    _assert_rows(plain, fast)
    assert fast.clipped.sum() > 10 and (fast.reason == 0).sum() > 40 and (lo > hi).any()
    for do_cont, min_rel in [(True, 0.15), (False, 0.0), (True, 0.9)]:
        u, reason = fast.u.copy(), fast.reason.copy()
        sigma, conf = np.empty(H), np.empty(H)
        K.finish(u, reason, fast.peak, fast.snr, fast.width, fast.draw, 1.5, ga64, 1.3, 0.012, 40, do_cont, 6, 1.0,
                 6.0, min_rel, sigma, conf)
        ru, rreason, rsigma, rconf = ref.finish(fast.u, fast.reason, fast.peak, fast.snr, fast.width, fast.draw,
                                                1.5, ga64, 1.3, 0.012, 40, do_cont, 6, 1.0, 6.0, min_rel)
        np.testing.assert_array_equal(rreason, reason)
        for x, y in ((ru, u), (rsigma, sigma), (rconf, conf)):
            np.testing.assert_allclose(x, y, rtol=0, atol=ATOL)


@pytest.mark.parametrize("method", EDGE_SAFE)
def test_fine_pass_with_the_line_on_the_image_edge(method):
    """A line 2.6 px from the left edge and from the right one, windows reaching the edge."""
    for u0 in (2.6, 92.4):
        img, _ = synth(u0, H=40, slope=0.0, seed=30)
        H, W = img.shape[:2]
        lo = np.full(H, 0 if u0 < 10 else W - 11, np.int64)
        hi = lo + 10
        colour, kernels, settings, margin, _ = _fine_inputs(img, method, lo, hi)
        fast = _run_fine(img, colour, kernels, settings, lo, hi, margin)
        _assert_rows(ref.fine_pass(img, None, colour, 250.0, lo, hi, margin, kernels, settings), fast)
        assert np.isfinite(fast.u).sum() > 20


def test_finish_near_the_ends_and_without_rows():
    """The truncated kernel at the image's ends, few valid rows, none at all."""
    ga64 = L._kernel_set(1.5, 3.0, 1.5)[-1]
    rng = np.random.default_rng(3)
    for H, share in [(25, 0.9), (12, 0.5), (30, 0.0), (1, 1.0)]:
        ok = rng.random(H) < share
        u = np.where(ok, 40 + 0.1 * np.arange(H) + rng.normal(0, 0.2, H), np.nan)
        reason = np.where(ok, 0, rng.integers(1, 6, H)).astype(np.int8)
        reason[ok & (rng.random(H) < 0.1)] = 5
        draw = np.where(ok, rng.normal(0, 0.1, H), np.nan)
        peak = np.where(ok, rng.uniform(20, 100, H), np.nan)
        snr, width = peak / 2.0, np.where(ok, rng.uniform(2.0, 6.0, H), np.nan)
        u2, r2, sigma, conf = u.copy(), reason.copy(), np.empty(H), np.empty(H)
        K.finish(u2, r2, peak, snr, width, draw, 1.5, ga64, 1.3, 0.012, 40, True, 6, 1.0, 6.0, 0.15, sigma, conf)
        ru, rr, rs, rc = ref.finish(u, reason, peak, snr, width, draw, 1.5, ga64, 1.3, 0.012, 40, True, 6, 1.0,
                                    6.0, 0.15)
        np.testing.assert_array_equal(rr, r2)
        for x, y in ((ru, u2), (rs, sigma), (rc, conf)):
            np.testing.assert_allclose(x, y, rtol=0, atol=ATOL)
