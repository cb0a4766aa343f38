"""Tests of endo3d.geometry.error_model (seed thesis, eqs. 2.7-2.13)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.geometry.error_model import (
    depth_error_mm,
    disparity_px,
    lateral_error_mm,
    relative_depth_error,
    relative_depth_error_angles,
    relative_depth_error_two_views,
)

SETTINGS = settings(max_examples=200, deadline=None)

depth = st.floats(1.0, 300.0)
baseline = st.floats(0.5, 50.0)
focal = st.floats(100.0, 5000.0)
sigma = st.floats(0.0, 2.0)


def test_numbers_by_hand():
    # z = 30 mm, d = 5 mm, f = 1000 px, sigma = 0.1 px
    assert depth_error_mm(30.0, 5.0, 1000.0, 0.1) == pytest.approx(0.018, rel=1e-12)
    assert relative_depth_error(30.0, 5.0, 1000.0, 0.1) == pytest.approx(0.0006, rel=1e-12)
    assert disparity_px(30.0, 5.0, 1000.0) == pytest.approx(1000.0 * 5.0 / 30.0, rel=1e-12)
    # lateral: 0.018 * |x| / 1000 + 30 * 0.1 / 1000
    assert lateral_error_mm(30.0, 5.0, 1000.0, 0.1, 0.0) == pytest.approx(0.003, rel=1e-12)
    assert lateral_error_mm(30.0, 5.0, 1000.0, 0.1, 500.0) == pytest.approx(0.012, rel=1e-12)
    assert lateral_error_mm(30.0, 5.0, 1000.0, 0.1, -500.0) == pytest.approx(0.012, rel=1e-12)
    # eq. 2.8 with both angles off by 1e-4: 2e-4 * 30 / 5
    assert relative_depth_error_two_views(30.0, 5.0, 1e-4, 1e-4) == pytest.approx(1.2e-3)
    assert relative_depth_error_two_views(30.0, 5.0, 1e-4, -1e-4) == pytest.approx(0.0, abs=1e-18)
    # eq. 2.10 with tan(alpha) + tan(beta) = 1/6
    assert relative_depth_error_angles(0.05, 1 / 6 - 0.05, 1000.0, 0.1) == pytest.approx(6e-4)
    # a doubling of the depth quadruples the depth error, a doubling of the baseline halves it
    assert depth_error_mm(60.0, 5.0, 1000.0, 0.1) == pytest.approx(4 * 0.018)
    assert depth_error_mm(30.0, 10.0, 1000.0, 0.1) == pytest.approx(0.018 / 2)
    assert depth_error_mm(30.0, 5.0, 1000.0, 0.0) == 0.0


def test_scalars_give_floats_and_arrays_broadcast():
    assert isinstance(depth_error_mm(30, 5, 1000, 0.1), float)
    z = np.linspace(10.0, 100.0, 7)[:, None]
    s = np.array([0.05, 0.1, 0.2])
    out = depth_error_mm(z, 5.0, 1000.0, s)
    assert isinstance(out, np.ndarray) and out.shape == (7, 3)
    np.testing.assert_allclose(out, z**2 * s / (1000.0 * 5.0))
    lat = lateral_error_mm(z, 5.0, 1000.0, s, np.array([0.0, 10.0, -300.0]))
    assert lat.shape == (7, 3)


@SETTINGS
@given(z=depth, d=baseline, f=focal, s=sigma)
def test_relative_and_absolute_depth_errors_agree(z, d, f, s):
    dz = depth_error_mm(z, d, f, s)
    rel = relative_depth_error(z, d, f, s)
    # eq. 2.9 times z is eq. 2.12 solved for delta z
    assert dz == pytest.approx(rel * z, rel=1e-12, abs=1e-300)
    # eq. 2.12 in pixels: |f d delta z / z^2| = sigma
    assert f * d * dz / z**2 == pytest.approx(s, rel=1e-12, abs=1e-300)
    # eq. 2.8 with an exact projector angle and delta tan(alpha) = sigma / f is eq. 2.9
    two_views = relative_depth_error_two_views(z, d, s / f, 0.0)
    assert two_views == pytest.approx(rel, rel=1e-12, abs=1e-300)
    # depth error in pixels of disparity: delta z = z * sigma / disparity
    assert dz == pytest.approx(z * s / disparity_px(z, d, f), rel=1e-12, abs=1e-300)


@SETTINGS
@given(z=depth, d=baseline, f=focal, s=sigma, frac=st.floats(-2.0, 3.0))
def test_angles_form_equals_depth_form(z, d, f, s, frac):
    # any split of d / z between tan(alpha) and tan(beta)
    tan_a = frac * d / z
    tan_b = d / z - tan_a
    rel_angles = relative_depth_error_angles(tan_a, tan_b, f, s)
    assert rel_angles == pytest.approx(relative_depth_error(z, d, f, s), rel=1e-9, abs=1e-300)


def _parallax_depth(p_px: np.ndarray, f: float, d: float, tan_beta: float) -> np.ndarray:
    # eq. 2.7: x = z tan(alpha) = d - z tan(beta), with tan(alpha) = p / f
    return d / (p_px / f + tan_beta)


def test_monte_carlo_depth_and_lateral_error():
    rng = np.random.default_rng(12345)
    f, d, sig = 1000.0, 5.0, 0.1
    n = 40000
    for z, x in [(30.0, 2.0), (15.0, -1.0), (80.0, 10.0)]:
        tan_beta = (d - x) / z  # the projector angle is exact (eq. 2.9)
        p_true = f * x / z
        p = p_true + rng.normal(0.0, sig, n)
        z_hat = _parallax_depth(p, f, d, tan_beta)
        assert _parallax_depth(np.array([p_true]), f, d, tan_beta)[0] == pytest.approx(z)
        expected = depth_error_mm(z, d, f, sig)
        assert np.std(z_hat) == pytest.approx(expected, rel=0.05)
        # eq. 2.13 adds both contributions in absolute value: an upper bound of the std
        x_hat = z_hat * p / f
        assert np.std(x_hat) <= 1.05 * lateral_error_mm(z, d, f, sig, p_true)


@pytest.mark.parametrize(
    ("fn", "args", "name"),
    [
        (depth_error_mm, (0.0, 5.0, 1000.0, 0.1), "depth_mm"),
        (depth_error_mm, (30.0, -5.0, 1000.0, 0.1), "baseline_mm"),
        (depth_error_mm, (30.0, 5.0, 0.0, 0.1), "focal_px"),
        (depth_error_mm, (30.0, 5.0, 1000.0, -0.1), "sigma_px"),
        (depth_error_mm, (np.nan, 5.0, 1000.0, 0.1), "depth_mm"),
        (depth_error_mm, (np.array([10.0, -1.0]), 5.0, 1000.0, 0.1), "depth_mm"),
        (relative_depth_error, (30.0, 0.0, 1000.0, 0.1), "baseline_mm"),
        (relative_depth_error, (30.0, 5.0, 1000.0, np.nan), "sigma_px"),
        (relative_depth_error_angles, (0.1, -0.1, 1000.0, 0.1), "tan_alpha"),
        (relative_depth_error_angles, (0.1, 0.1, -1.0, 0.1), "focal_px"),
        (relative_depth_error_angles, (0.1, 0.1, 1000.0, -1.0), "sigma_px"),
        (relative_depth_error_two_views, (-30.0, 5.0, 1e-4, 0.0), "depth_mm"),
        (relative_depth_error_two_views, (30.0, 0.0, 1e-4, 0.0), "baseline_mm"),
        (relative_depth_error_two_views, (30.0, 5.0, np.inf, 0.0), "dtan_alpha"),
        (lateral_error_mm, (30.0, 5.0, 1000.0, 0.1, np.nan), "x_px"),
        (lateral_error_mm, (30.0, 5.0, 1000.0, -0.1, 3.0), "sigma_px"),
        (disparity_px, (0.0, 5.0, 1000.0), "depth_mm"),
        (disparity_px, (30.0, 5.0, -1000.0), "focal_px"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(fn, args, name):
    with pytest.raises(ValueError, match=name):
        fn(*args)
