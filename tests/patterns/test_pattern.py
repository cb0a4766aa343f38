"""Pattern type and built-ins: grid conventions, sampling, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.patterns import Pattern, Stripe, builtin_pattern, line_pattern, render_stripes, stripes_pattern


LINE = line_pattern()


@settings(max_examples=200, deadline=None)
@given(col=st.floats(0, 4096), row=st.floats(0, 1024))
def test_colrow_dircos_round_trip(col, row):
    p = LINE
    a, b = p.dircos_from_colrow(col, row)
    c2, r2 = p.colrow_from_dircos(a, b)
    assert abs(c2 - col) < 1e-9 and abs(r2 - row) < 1e-9


def test_stripe_profile_is_centred_on_alpha():
    p = stripes_pattern(5, spacing=0.1)
    beta = np.zeros(4001)
    for s in p.stripes:
        alpha = s.alpha + np.linspace(-0.01, 0.01, 4001)
        I = p.sample(alpha, beta)
        centre = float((I * alpha).sum() / I.sum())
        assert abs(centre - s.alpha) < 1e-6
        # 1-sigma width as stated
        sd = np.sqrt((I * (alpha - centre) ** 2).sum() / I.sum())
        assert sd == pytest.approx(s.sigma_alpha, rel=0.05)


def test_sample_is_zero_outside_and_at_nan():
    p = line_pattern()
    out = p.sample(np.array([0.95, np.nan, 0.0]), np.array([0.0, 0.0, 0.9]))
    assert out.tolist() == [0.0, 0.0, 0.0]


def test_line_ends_fade_smoothly():
    p = line_pattern(half_length=0.5)
    I = p.sample(np.zeros(3), np.array([0.0, 0.5, 0.56]))
    assert I[0] == pytest.approx(1.0, abs=1e-3) and 0.3 < I[1] < 0.7 and I[2] < 0.01


def test_builtin_patterns_are_symmetric():
    p = stripes_pattern()
    alphas = np.array([s.alpha for s in p.stripes])
    np.testing.assert_allclose(alphas, -alphas[::-1], atol=1e-15)
    np.testing.assert_allclose(p.image, p.image[:, ::-1], atol=1e-6)
    assert builtin_pattern("line").name == "line"
    with pytest.raises(ValueError, match="unknown built-in pattern"):
        builtin_pattern("coded-v7")


@pytest.mark.parametrize("kwargs,field", [
    (dict(alpha_range=(0.5, -0.5)), "alpha_range"),
    (dict(beta_range=(-1.2, 0.2)), "beta_range"),
    (dict(alpha_range=(-0.9, 0.9), beta_range=(-0.9, 0.9)), "alpha_range, beta_range"),
    (dict(wavelength_nm=50.0), "wavelength_nm"),
    (dict(image=np.zeros(5)), "image"),
    (dict(image=-np.ones((4, 4))), "image"),
])
def test_invalid_pattern_names_the_field(kwargs, field):
    args = dict(name="p", image=np.zeros((4, 4)), alpha_range=(-0.5, 0.5), beta_range=(-0.5, 0.5),
                wavelength_nm=650.0, stripes=())
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        Pattern(**args)


def test_duplicate_stripe_ids_refused():
    s = Stripe(1, 0.0, -0.1, 0.1, 1e-3)
    img = render_stripes((s,), (-0.5, 0.5), (-0.5, 0.5), (64, 64))
    with pytest.raises(ValueError, match="unique"):
        Pattern("p", img, (-0.5, 0.5), (-0.5, 0.5), 650.0, (s, s))
