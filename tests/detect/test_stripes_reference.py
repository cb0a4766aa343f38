"""The stripe detector's Numba kernels against the plain NumPy reference (:mod:`endo3d.detect.stripes_reference`).

Small rendered frames (320 x 180: both coded patterns, two devices, a wall and a polyp) and hand-made
arrays (an empty frame, a frame too narrow for a peak, stripes at the image's borders, crossing and
touching stripes, a gap and dashes to bridge, saturated stripes and a saturated blob, grey, uint16
and float frames, other smoothing, opening and line widths), through the whole detector and step
by step.

What is compared how:

* step by step, each kernel is fed the kernel's own inputs (its signal, its peaks, its segments),
  so rounding cannot build up between steps: integers and floats must be *equal* (the peaks'
  moments are float32 values summed exactly in float64, the segments' end fits are summed in the
  kernels' order), except the quadratic fits of the scatter (``FIT_ATOL``) and the signal
  (``SIGNAL_RTOL``);
* the whole detector: integers (peak count, rows, segment and track labels, track count) equal,
  floats to the tolerances below, all of which come from the signal's float32 rounding. The
  segment and track labels are the kernels' own numbering (segments in peak order, tracks in the
  order of their first segment), not arbitrary, so they are compared as they are, not up to a
  relabelling. (A signal one float32 ulp off could in principle move a threshold decision; on
  these frames none does.)
"""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.detect import stripes as S
from endo3d.detect import stripes_reference as ref
from endo3d.detect.line import laser_weights_from_wavelength
from endo3d.detect.stripes import StripeDetectOptions

RED = laser_weights_from_wavelength(650.0)
#: the signal kernel runs with fastmath: its float32 products and sums may be fused (FMA) or
#: reordered, the reference rounds each one as written, so the two differ by a few float32 ulps of
#: the values summed (~1.2e-7 relative each; 1 - 2 ulps seen on the rendered frames). The tolerance
#: is relative to the largest |unmixed signal| of the frame.
SIGNAL_RTOL = 2e-6
#: the whole detector, from signals a few ulps apart: centres, widths and sigmas (px) move by
#: ~1e-6 px (seen: <= 1.3e-6), the noise by ~1e-7 relative, the scatter by ~2e-7 px
PX_ATOL = 2e-5
NOISE_RTOL = 1e-5
#: the kernel's local quadratic fits slide power sums along the track in coordinates relative to an
#: anchor row (its docstring: within 1e-7 px of direct fits); the reference fits directly
FIT_ATOL = 1e-6

#: the keys of ``coded_frames`` (tests/conftest.py)
KEYS = [(d, p, sc) for d in ("default", "other") for p in ("direct", "debruijn") for sc in ("wall", "polyp")]


@pytest.fixture(scope="module")
def rendered(coded_frames):
    """(device, pattern, scene) -> (pattern frame, laser weights) of the 320x180 frames."""
    return {key: (img, w) for key, (img, w, *_) in coded_frames(320).items()}


# ---------------------------------------------------------------------- hand-made frames
def stripes_frame(H, W, paths, sigma=1.5, amp=180.0, noise=1.5, seed=0, rows=None, colour=True,
                  dtype=np.uint8, top=255):
    """Stripes of Gaussian profile centred at u = f(v) for each f of ``paths`` (lit where
    ``rows[i](v)`` is True, all rows if None), on a dim background with noise: (H, W, 3) red
    (or (H, W) grey) frame of ``dtype`` (clipped at ``top``)."""
    rng = np.random.default_rng(seed)
    v = np.arange(H, dtype=float)[:, None]
    uu = np.arange(W, dtype=float)[None, :]
    prof = np.zeros((H, W))
    for i, f in enumerate(paths):
        lit = np.ones((H, 1), bool) if rows is None or rows[i] is None else rows[i](v)
        prof += lit * amp * np.exp(-0.5 * ((uu - f(v)) / sigma) ** 2)
    if colour:
        img = np.zeros((H, W, 3)) + np.array([12.0, 8.0, 7.0]) + rng.normal(0.0, noise, (H, W, 3))
        img[..., 0] += prof
        img[..., 1:] += 0.05 * prof[..., None]
    else:
        img = 10.0 + prof + rng.normal(0.0, noise, (H, W))
    if dtype in (np.float32, np.float64):
        return img.astype(dtype)
    return np.clip(np.round(img), 0, top).astype(dtype)


def _vertical(u0, slope=0.0, v0=0.0):
    return lambda v: u0 + slope * (v - v0)


def hand_made():
    """name -> (image, weights, options): the edge cases."""
    cases = {}
    cases["empty"] = (np.zeros((40, 64, 3), np.uint8), RED, StripeDetectOptions())
    cases["too-narrow"] = (stripes_frame(30, 8, [_vertical(4.0)]), RED, StripeDetectOptions())
    # stripes whose tops are at column 4 and W - 5, the first and last a top can be at (half = 3), and
    # stripes beyond them (at 1.0 and W - 1.5: not found)
    cases["borders"] = (stripes_frame(90, 64, [_vertical(4.0), _vertical(59.0)], seed=1), RED, StripeDetectOptions())
    cases["beyond-borders"] = (stripes_frame(90, 64, [_vertical(1.0), _vertical(62.5)], seed=1), RED,
                               StripeDetectOptions())
    # two stripes crossing in an X, and two that touch (4 px apart) in the middle rows
    cases["crossing"] = (stripes_frame(120, 80, [_vertical(20.0, 0.25), _vertical(50.0, -0.25),
                                                 lambda v: 62.0 + 4.0 * np.exp(-((v - 60.0) / 25.0) ** 2),
                                                 lambda v: 70.0 - 4.0 * np.exp(-((v - 60.0) / 25.0) ** 2)],
                                         seed=2), RED, StripeDetectOptions())
    # a slanted stripe hidden for 40 rows, a dashed one (dashes of 12 rows, gaps of 9), a lone dash of
    # 2 rows (6 with the smoothing along the stripes: shorter than min_segment_rows)
    cases["gaps"] = (stripes_frame(200, 96, [_vertical(20.0, 0.06), _vertical(45.0, 0.06), _vertical(70.0, 0.06),
                                             _vertical(85.0)],
                                   rows=[lambda v: (v < 60) | (v >= 100), None, lambda v: (v % 21) < 12,
                                         lambda v: (v >= 90) & (v < 92)], seed=3),
                     RED, StripeDetectOptions(min_segment_rows=8))
    # saturated stripes (plateaus of 2-3 px), and a saturated white-ish blob as wide as no stripe is
    img = stripes_frame(100, 80, [_vertical(20.3), _vertical(40.1, 0.03)], amp=700.0, seed=4).astype(float)
    vv, uu = np.mgrid[0:100, 0:80]
    blob = np.clip(7.0 - np.hypot(vv - 50, uu - 62) + 0.5, 0, 1)[..., None]
    img = img * (1 - blob) + blob * np.array([255.0, 120.0, 100.0])
    cases["saturated"] = (np.clip(img, 0, 255).astype(np.uint8), RED, StripeDetectOptions())
    # the same with a width limit that the plateaus exceed (at the default limit no top can be too
    # wide: see test_hand_made_frames_reach_the_cases_they_are_for)
    cases["saturated-too-wide"] = (cases["saturated"][0], RED, StripeDetectOptions(max_width_factor=0.8))
    # saturated grey stripes without noise: flat tops of 5 and 4 equal pixels (the top is the rightmost)
    cases["flat-tops"] = (stripes_frame(40, 48, [_vertical(15.0), _vertical(32.5)], amp=700.0, noise=0.0, seed=4,
                                        colour=False), None, StripeDetectOptions())
    cases["grey-uint16"] = (stripes_frame(80, 70, [_vertical(15.5, 0.1), _vertical(40.2, -0.05)], amp=30000.0,
                                          noise=200.0, seed=5, colour=False, dtype=np.uint16, top=65535),
                            None, StripeDetectOptions())
    cases["float64-general-widths"] = (stripes_frame(90, 72, [_vertical(12.0, 0.1), _vertical(30.5), _vertical(52.2)],
                                                     sigma=1.0, seed=6, dtype=np.float64),
                                       RED, StripeDetectOptions(line_sigma_px=1.0, smooth_along_px=0.6,
                                                                background_px=6, min_snr=4.0))
    cases["grey-no-smoothing"] = (stripes_frame(60, 50, [_vertical(10.0), _vertical(30.0, 0.2)], seed=7, colour=False,
                                                dtype=np.float32), None,
                                  StripeDetectOptions(smooth_along_px=0.0, background_px=17, line_sigma_px=2.0))
    return cases


HAND = hand_made()


def assert_same_detection(fast, plain, scale):
    """The whole detector: integers equal, floats to the signal's rounding (``scale``: its size)."""
    assert (fast.n_tracks, len(fast.uv)) == (plain.n_tracks, len(plain.uv))
    np.testing.assert_array_equal(plain.uv[:, 1], fast.uv[:, 1], err_msg="v")
    np.testing.assert_array_equal(plain.segment, fast.segment, err_msg="segment")
    np.testing.assert_array_equal(plain.track, fast.track, err_msg="track")
    for f in ("sigma_px", "width_px", "scatter_px"):
        np.testing.assert_allclose(getattr(plain, f), getattr(fast, f), rtol=0, atol=PX_ATOL, err_msg=f)
    np.testing.assert_allclose(plain.uv[:, 0], fast.uv[:, 0], rtol=0, atol=PX_ATOL, err_msg="u")
    np.testing.assert_allclose(plain.amplitude, fast.amplitude, rtol=0, atol=SIGNAL_RTOL * scale, err_msg="amplitude")
    np.testing.assert_allclose(plain.noise, fast.noise, rtol=NOISE_RTOL)
    for f in ("uv", "sigma_px", "scatter_px"):
        assert getattr(plain, f).dtype == getattr(fast, f).dtype == np.float64
    assert plain.amplitude.dtype == plain.width_px.dtype == fast.amplitude.dtype == np.float32
    assert plain.segment.dtype == plain.track.dtype == fast.track.dtype == np.int32


def _scale(img, weights):
    return max(float(np.abs(ref.unmix(img, weights)).max()), 1.0)


# ---------------------------------------------------------------------- the whole detector
@pytest.mark.parametrize("key", KEYS, ids="-".join)
def test_rendered_frames_detect_as_the_reference(rendered, key):
    img, w = rendered[key]
    fast = S.detect_stripes(img, w)
    plain = ref.detect_stripes(img, w)
    assert fast.n_tracks > 20 and len(fast.uv) > 4000  # a frame with stripes to find
    assert_same_detection(fast, plain, _scale(img, w))
    np.testing.assert_array_equal(ref.relative_amplitude(plain, 41, True), S.relative_amplitude(plain, 41, True))


@pytest.mark.parametrize("case", list(HAND))
def test_hand_made_frames_detect_as_the_reference(case):
    img, w, opt = HAND[case]
    fast = S.detect_stripes(img, w, opt)
    plain = ref.detect_stripes(img, w, opt)
    assert_same_detection(fast, plain, _scale(img, w))


def test_hand_made_frames_reach_the_cases_they_are_for():
    """The edge cases do what they are named for (else the comparison above proves little)."""
    det = {c: ref.detect_stripes(*HAND[c]) for c in HAND}
    assert len(det["empty"].uv) == 0 and det["empty"].n_tracks == 0
    assert len(det["too-narrow"].uv) == 0
    b = det["borders"]
    assert b.n_tracks == 2 and np.round(b.uv[b.track >= 0, 0]).min() == 4 and np.round(b.uv[b.track >= 0, 0]).max() == 59
    assert det["beyond-borders"].n_tracks == 0
    c = det["crossing"]
    assert c.n_tracks >= 4 and c.segment.max() + 1 > c.n_tracks  # broken at the crossing, linked again
    g = det["gaps"]
    u, v = g.uv[:, 0], g.uv[:, 1]
    hidden = np.abs(u - (20.0 + 0.06 * v)) < 1.0
    assert not (hidden & (v >= 63) & (v < 97)).any()  # (the smoothing along spreads light 3 rows)
    assert len(np.unique(g.segment[hidden])) == 2 and len(np.unique(g.track[hidden])) == 1  # bridged
    dashed = np.abs(u - (70.0 + 0.06 * v)) < 1.0
    assert len(np.unique(g.segment[dashed])) >= 9 and len(np.unique(g.track[dashed])) == 1
    lone = np.abs(u - 85.0) < 1.0
    assert 2 <= lone.sum() < 8 and (g.track[lone] == -1).all()  # the lone dash is too short for a track
    s = det["saturated"]
    img = HAND["saturated"][0]
    assert (img[:, 19:22, 0] == 255).all() and (s.track[np.abs(s.uv[:, 0] - 20.3) < 1] >= 0).sum() == 100
    # the width test: within the +-half window the RMS width of a top is at most sqrt(2 half^2 / 3)
    # (2.45 px at half = 3) < 2.2 x 1.5 px, so at the defaults it leaves nothing out; with a tighter
    # limit the plateaus of the saturated stripes are too wide
    wide = det["saturated-too-wide"]
    assert s.width_px.max() < 2.45 and len(wide.uv) < len(s.uv) - 100
    assert not (np.abs(wide.uv[:, 0] - 20.3) < 1).any()
    flat = HAND["flat-tops"][0]
    fu = det["flat-tops"].uv[:, 0]
    # one peak a row on each plateau (13..17 and 30..34), its window centred on the rightmost pixel
    assert (flat[:, 13:18] == 255).all() and fu.size == 80 and np.ptp(fu[0::2]) == np.ptp(fu[1::2]) == 0
    assert 15.5 < fu[0] < 16 and 32.5 < fu[1] < 33
    for case in ("grey-uint16", "float64-general-widths", "grey-no-smoothing"):
        assert det[case].n_tracks >= 2


# ---------------------------------------------------------------------- step by step
def _signal(img, w, opt):
    return S.stripe_signal(img, w, opt)


@pytest.mark.parametrize("case", list(HAND))
def test_signal(case):
    img, w, opt = HAND[case]
    np.testing.assert_allclose(ref.stripe_signal(img, w, opt), _signal(img, w, opt), rtol=0,
                               atol=SIGNAL_RTOL * _scale(img, w))


@pytest.mark.parametrize("background_px", [3, 9, 10, 31])
@pytest.mark.parametrize("rows", [1, 2, 7])
def test_opening_is_exact(background_px, rows):
    """A grey float frame without smoothing is unmixed and smoothed exactly (times 1): the opening,
    exact in any order, must agree to the bit, at every element width and at the row ends."""
    img = np.random.default_rng(rows).uniform(0, 200, (rows, 45)).astype(np.float32)
    opt = StripeDetectOptions(smooth_along_px=0.0, background_px=background_px)
    np.testing.assert_array_equal(ref.stripe_signal(img, None, opt), _signal(img, None, opt))


def test_smoothing_taps():
    for sigma in (0.0, 0.3, 0.6, 1.0, 1.5, 2.0, 3.7):
        np.testing.assert_array_equal(ref.along_taps(sigma), S._along_taps(sigma))


@pytest.mark.parametrize("smooth_px", [1.0, 0.6, 2.0])
@pytest.mark.parametrize("rows", [1, 2, 5, 36])  # the default smoothing makes two rows a pass
def test_smoothing_along_the_stripes(smooth_px, rows):
    img = np.random.default_rng(rows).integers(0, 255, (rows, 40, 3)).astype(np.uint8)
    opt = StripeDetectOptions(smooth_along_px=smooth_px)
    np.testing.assert_allclose(ref.stripe_signal(img, RED, opt), _signal(img, RED, opt), rtol=0,
                               atol=SIGNAL_RTOL * _scale(img, RED))


def _peaks_args(sig, opt, nmap):
    half = max(2, int(round(2 * opt.line_sigma_px)))
    H, W = sig.shape
    return (float(opt.min_snr), half, float((opt.max_width_factor * opt.line_sigma_px) ** 2), *nmap,
            H * max(W // 6, 1))


def _steps_equal(sig, opt, H, W):
    """Every step after the signal, each fed the kernel's inputs: equal (the scatter to FIT_ATOL)."""
    assert ref.noise_sigma(sig, 8) == S.noise_sigma(sig, 8)
    nmap = S.noise_map(sig, opt.noise_tile_px, S.NOISE_ROW_STEP, 0.1)
    nmap_r = ref.noise_map(sig, opt.noise_tile_px, S.NOISE_ROW_STEP, 0.1)
    for a, b in zip(nmap, nmap_r):
        np.testing.assert_array_equal(b, a)
    args = _peaks_args(sig, opt, nmap)
    fast = S._all_peaks(sig, *args)
    plain = ref.all_peaks(sig, *args)
    for name, a, b in zip(("u", "v", "amplitude", "width", "sigma"), fast, plain):
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(b, a, err_msg=name)
    u, v = fast[0], fast[1]
    seg, n_seg = S._segments(u, v, float(opt.link_px))
    seg_r, n_seg_r = ref.segments(u, v, float(opt.link_px))
    assert n_seg_r == n_seg
    np.testing.assert_array_equal(seg_r, seg)
    if n_seg == 0:
        return 0
    ends, field = S._segment_field(u, v, seg, n_seg, H, W)
    ends_r, field_r = ref.segment_field(u, v, seg, n_seg, H, W)
    np.testing.assert_array_equal(ends_r, ends)
    np.testing.assert_array_equal(field_r, field)
    filled = ref.fill_field(field)
    np.testing.assert_array_equal(filled, S._fill_field(field))
    args = (opt.min_segment_rows, float(opt.max_gap_rows), float(opt.gap_tol_px), 0.02)
    track, n_tracks = S._link_tracks(ends.copy(), filled, seg, *args)  # (it rewrites the short segments' slopes)
    track_r, n_tracks_r = ref.link_tracks(ends, filled, seg, *args)
    assert n_tracks_r == n_tracks
    np.testing.assert_array_equal(track_r, track)
    order, cuts = S.group_by_label(track, n_tracks)
    order_r, cuts_r = ref.group_by_label(track, n_tracks)
    np.testing.assert_array_equal(order_r, order)
    np.testing.assert_array_equal(cuts_r, cuts)
    u_t, v_t = u[order], v[order].astype(np.float64)
    np.testing.assert_allclose(ref.local_quadratic_residuals(u_t, v_t, cuts, 20.0),
                               S._local_quadratic_residuals(u_t, v_t, cuts, 20.0), rtol=0, atol=FIT_ATOL)
    np.testing.assert_allclose(ref.track_scatter_px(u, v, track, n_tracks),
                               S.track_scatter_px(u, v, track, n_tracks), rtol=0, atol=FIT_ATOL)
    return n_tracks


@pytest.mark.parametrize("key", KEYS[::3], ids="-".join)
def test_rendered_frames_step_by_step(rendered, key):
    img, w = rendered[key]
    opt = StripeDetectOptions()
    sig = _signal(img, w, opt)
    assert _steps_equal(sig, opt, *sig.shape) > 20


@pytest.mark.parametrize("case", list(HAND))
def test_hand_made_frames_step_by_step(case):
    img, w, opt = HAND[case]
    sig = _signal(img, w, opt)
    _steps_equal(sig, opt, *sig.shape)


@pytest.mark.parametrize("line_sigma", [1.0, 1.5, 2.4])  # half 2, 3 (the kernel's literal case), 5
def test_peaks_at_other_half_widths(rendered, line_sigma):
    img, w = rendered["default", "debruijn", "polyp"]
    opt = StripeDetectOptions(line_sigma_px=line_sigma, min_snr=3.0)
    sig = _signal(img, w, opt)
    args = _peaks_args(sig, opt, S.noise_map(sig, opt.noise_tile_px))
    for name, a, b in zip(("u", "v", "amplitude", "width", "sigma"), S._all_peaks(sig, *args), ref.all_peaks(sig, *args)):
        np.testing.assert_array_equal(b, a, err_msg=name)


def test_peaks_stop_at_the_cap():
    sig = np.tile(np.float32([0, 0, 0, 5, 0, 0, 0, 0]), (6, 4))  # 4 tops a row, 24 in all
    args = (1.0, 2, 10.0, np.ones((1, 1)), np.array([0, 6]), np.array([0, 32]), 10)
    fast, plain = S._all_peaks(sig, *args), ref.all_peaks(sig, *args)
    assert fast[0].size == 10
    for a, b in zip(fast, plain):
        np.testing.assert_array_equal(b, a)


def test_segments_of_hand_placed_peaks():
    """Ties, a missing row, two peaks wanting one: the mutual-nearest rule as the kernel walks it."""
    # (all exact in binary: the ties are exact)
    u = np.array([10.0, 20.5, 30.0,  # row 0
                  10.5, 15.0, 20.0, 21.0, 31.5,  # row 1: 20.0 and 21.0 both nearest to 20.5; 31.5 at link_px
                  10.25, 10.75, 20.5,  # row 2: both nearest to 10.5; 20.5 as near to 20.0 as to 21.0
                  11.0,  # row 4, after a row without peaks
                  12.5, 20.0])  # row 5: 12.5 at link_px from 11.0
    v = np.array([0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 4, 5, 5], np.int32)
    seg, n = S._segments(u, v, 1.5)
    seg_r, n_r = ref.segments(u, v, 1.5)
    assert n == n_r
    np.testing.assert_array_equal(seg_r, seg)
    assert seg.tolist() == [0, 1, 2, 0, 3, 1, 1, 2, 0, 0, 1, 4, 4, 5]
    empty = ref.segments(np.zeros(0), np.zeros(0, np.int32), 1.5)
    assert empty[1] == 0 and empty[0].size == 0


def test_gap_links_take_the_cheapest_and_nearest():
    """Two segments that could continue one end, one start wanted by two ends, a continuation past a
    nearer one: the greedy chaining as the kernel does it."""
    rng = np.random.default_rng(11)
    u, v = [], []
    for u0, r0, r1 in ((10.0, 0, 50), (10.4, 60, 100), (11.5, 62, 90), (30.0, 0, 45), (29.0, 0, 40),
                       (30.2, 52, 120), (50.0, 10, 30), (50.1, 33, 36), (50.2, 45, 80)):
        for r in range(r0, r1):
            u.append(u0 + 0.01 * r + rng.normal(0, 0.05))
            v.append(r)
    v = np.array(v, np.int32)
    o = np.lexsort((u, v))
    u, v = np.array(u)[o], v[o]
    seg, n_seg = S._segments(u, v, 1.5)
    ends, field = S._segment_field(u, v, seg, n_seg, 128, 64)
    filled = S._fill_field(field)
    for args in ((3, 110.0, 2.0, 0.02), (5, 20.0, 0.5, 0.0)):
        fast = S._link_tracks(ends.copy(), filled, seg, *args)
        plain = ref.link_tracks(ends, filled, seg, *args)
        assert fast[1] == plain[1]
        np.testing.assert_array_equal(plain[0], fast[0])


def test_group_by_label_running_median_and_relative_amplitude():
    rng = np.random.default_rng(5)
    labels = rng.integers(-1, 7, 300).astype(np.int32)
    labels[labels == 4] = 5  # an empty group
    x = rng.normal(size=300)
    order, cuts = S.group_by_label(labels, 7)
    plain = ref.group_by_label(labels, 7)
    np.testing.assert_array_equal(plain[0], order)
    np.testing.assert_array_equal(plain[1], cuts)
    x[order[cuts[2]:cuts[2] + 5]] = 0.25  # equal samples in one window
    for window in (1, 5, 41, 101):
        for shift in (False, True):
            np.testing.assert_array_equal(ref.running_median(x, order, cuts, window, shift),
                                          S.running_median(x, order, cuts, window, shift), err_msg=f"{window} {shift}")
    det = ref.detect_stripes(*HAND["gaps"])
    for shift in (False, True):
        np.testing.assert_array_equal(ref.relative_amplitude(det, 41, shift), S.relative_amplitude(det, 41, shift))


def test_scatter_of_short_and_singular_tracks():
    """Tracks of fewer than 5 peaks, windows with fewer than 5, two peaks per row (few distinct rows)."""
    v = np.array([0, 1, 2, 3, 0, 0, 1, 1, 2, 2, 10, 11, 12, 13, 14, 40, 41, 42, 43, 44, 45], np.int32)
    u = np.r_[np.zeros(4), [5.0, 5.5, 5.1, 5.6, 5.2, 5.7], 9.0 + 0.1 * np.arange(5) ** 2,
              20.0 + np.random.default_rng(2).normal(0, 0.3, 6)]
    track = np.array([0] * 4 + [1] * 6 + [2] * 5 + [3] * 6, np.int32)
    track[0] = -1
    np.testing.assert_allclose(ref.track_scatter_px(u, v, track, 4), S.track_scatter_px(u, v, track, 4),
                               rtol=0, atol=FIT_ATOL)
    none = np.full(5, -1, np.int32)
    np.testing.assert_array_equal(ref.track_scatter_px(u[:5], v[:5], none, 0), np.zeros(5))
    np.testing.assert_array_equal(S.track_scatter_px(u[:5], v[:5], none, 0), np.zeros(5))


# ---------------------------------------------------------------------- the zero order
def _spot_frame(seed, spot=True, amp=250.0):
    img = stripes_frame(160, 160, [_vertical(u0) for u0 in range(20, 150, 16)], amp=60.0, seed=seed).astype(float)
    if spot:
        vv, uu = np.mgrid[0:160, 0:160]
        img[..., 0] += amp * np.exp(-0.5 * (np.hypot(vv - 70.3, uu - 88.6) / 2.0) ** 2)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("spot", [True, False])
def test_zero_order(rendered, spot):
    frames = [_spot_frame(1, spot), rendered["default", "direct", "wall"][0]]
    for img in frames:
        fast = S.find_zero_order(img, RED)
        plain = ref.find_zero_order(img, RED)
        assert (fast.found, fast.reason is None) == (plain.found, plain.reason is None)
        # box sums: float64 here, OpenCV's (float32 data) there
        np.testing.assert_allclose([plain.strength, plain.ratio], [fast.strength, fast.ratio], rtol=1e-5)
        if fast.found:
            np.testing.assert_allclose(plain.uv, fast.uv, rtol=0, atol=1e-4)
    assert S.find_zero_order(frames[0], RED).found == spot
