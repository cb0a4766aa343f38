"""The ruler's along-surface kernels (endo3d.measure._kernels) against their plain NumPy reference
(endo3d.measure.reference): the smoothing of a run at many half windows (runs shorter than a
window, of one window, empty), the segments' terms (segments of no length, NaN errors, a single
point) and the feet on the curve (ties, NaN points, no segment to try)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.measure import _kernels as K
from endo3d.measure import reference as R
from endo3d.measure.profile import _quadratic_taps, smooth_run

# the kernel slides running sums of k^2 (x - mean) along the run where the reference sums each
# window; the sums reach ~(n / 2)^2 |x - mean| (~1e6 mm at 400 points of a random walk) and their
# rounding, ~1e-10 mm per slide, adds up over the run to ~1e-9 mm (seen: 1.1e-9 at n = 310);
# 2e-8 mm is still 1e6 times below a point's noise (~0.01 mm)
SMOOTH_ATOL_MM = 2e-8
# segment_terms: the same formulas, summed in another order (np.linalg.norm, einsum): a few ulp of
# values of order 1 mm. (foot and feet are compared exactly: their sums are written in the
# kernel's order, so that near ties between two segments go the same way.)
ULP_RTOL, ULP_ATOL = 1e-12, 1e-12


def _taps(h, n):
    if h and n >= 2 * h + 1:
        c, edge = _quadratic_taps(h)
        return float(c[h]), float(c[h] - c[h + 1]), np.ascontiguousarray(edge)
    return 1.0, 0.0, np.zeros((0, 1))


def _smooth_kernel(P, h):
    a, b, edge = _taps(h, P.shape[0])
    out = np.full_like(P, np.nan)
    K.smooth_run(P, h, a, b, edge, out)
    return out


def _run(rng, n):
    return np.cumsum(rng.normal(size=(n, 3)), axis=0) + 40.0


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 400), h=st.sampled_from([0, 1, 2, 3, 8, 23, 64]))
def test_smooth_run_is_the_windowed_sum(seed, n, h):
    P = _run(np.random.default_rng(seed), n)
    want = R.smooth_run(P, h, *_taps(h, n))
    np.testing.assert_allclose(_smooth_kernel(P, h), want, rtol=0, atol=SMOOTH_ATOL_MM)
    # and the profile's cumulative-sum form is the same smoothing; its sums of k^2 x run over the
    # whole run before they are differenced per window, and lose more (seen: 2.7e-8 mm at n = 351)
    np.testing.assert_allclose(smooth_run(P, h), want, rtol=0, atol=1e-6)


def test_smooth_run_of_short_runs_keeps_them():
    rng = np.random.default_rng(1)
    for n, h in ((0, 2), (1, 2), (4, 2), (5, 2)):  # empty, one point, one short of a window, one window
        P = _run(rng, n)
        got, want = _smooth_kernel(P, h), R.smooth_run(P, h, *_taps(h, n))
        np.testing.assert_allclose(got, want, rtol=0, atol=SMOOTH_ATOL_MM)
        if n < 5:
            np.testing.assert_array_equal(got, P)  # a copy, exactly
    # a quadratic is kept by the fit, at the ends too (the edge taps)
    t = np.arange(30.0)
    P = np.c_[t, 0.5 * t ** 2 - t, 3.0 - 0.1 * t ** 2]
    np.testing.assert_allclose(R.smooth_run(P, 4, *_taps(4, 30)), P, rtol=0, atol=1e-9)


def _terms_kernel(S, S2, g, G1, G2):
    out = [np.full(max(S.shape[0] - 1, 0), np.nan) for _ in range(4)]
    K.segment_terms(S, S2, g, G1, G2, *out)
    return out


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 200), G1=st.floats(0.0, 2.0), G2=st.floats(0.0, 2.0))
def test_segment_terms_are_the_reference(seed, n, G1, G2):
    rng = np.random.default_rng(seed)
    S = _run(rng, n) * 0.1
    for k in np.nonzero(rng.uniform(size=n - 1) < 0.1)[0]:  # segments of no length
        S[k + 1] = S[k]
    S2 = S + rng.normal(0, 0.01, S.shape)
    g = rng.normal(0, 0.02, (n, 3))
    for got, want in zip(_terms_kernel(S, S2, g, G1, G2), R.segment_terms(S, S2, g, G1, G2)):
        np.testing.assert_allclose(got, want, rtol=ULP_RTOL, atol=ULP_ATOL)


def test_segment_terms_of_one_point_of_a_null_segment_and_of_nan():
    one = np.zeros((1, 3))
    assert all(x.size == 0 for x in _terms_kernel(one, one, one, 1.0, 1.0))
    assert all(x.size == 0 for x in R.segment_terms(one, one, one, 1.0, 1.0))
    # a segment of no length: its bias is over the 1e-12 floor, not a division by zero
    S = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    g = np.array([[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [np.nan, 0.0, 0.0]])
    got, want = _terms_kernel(S, S, g, 0.5, 0.5), R.segment_terms(S, S, g, 0.5, 0.5)
    assert np.isfinite(want[0][0]) and np.isnan(want[0][1])
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=ULP_RTOL, atol=ULP_ATOL)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 60), reach=st.integers(0, 9), edge=st.integers(0, 6))
def test_foot_and_feet_are_the_reference(seed, n, reach, edge):
    rng = np.random.default_rng(seed)
    S = _run(rng, n) * 0.2
    S[1:][rng.uniform(size=n - 1) < 0.1] = 7.0  # repeated points: segments of no length
    hint = rng.integers(0, n, 12)
    X = S[hint] + rng.normal(0, 0.5, (12, 3))
    X[0] = S[hint[0]]  # on a point of the curve: two segments equally near
    X[1, 1] = np.nan
    X[2] = 0.5 * (S[0] + S[-1])  # far from a closed-looking curve: near ties between distant segments
    for x, k in zip(X, hint):
        assert K.foot(S, x, int(k), reach) == R.foot(S, x, int(k), reach)
    out = np.full(12, np.nan)
    K.feet(S, X, hint.astype(np.int64), reach, edge, out)
    np.testing.assert_array_equal(out, R.feet(S, X, hint, reach, edge))


def test_foot_with_nothing_to_try():
    S = np.array([[1.0, 2.0, 3.0]])
    for S_, k, reach in ((S, 0, 3), (np.zeros((4, 3)), 2, 0)):
        assert K.foot(S_, np.ones(3), k, reach) == R.foot(S_, np.ones(3), k, reach) == float(k)
    out = np.full(0, np.nan)
    K.feet(S, np.zeros((0, 3)), np.zeros(0, np.int64), 3, 1, out)
    assert R.feet(S, np.zeros((0, 3)), np.zeros(0, np.int64), 3, 1).size == 0
