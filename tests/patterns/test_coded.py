"""The coded patterns: De Bruijn windows, direct codes, centrosymmetry, export round trip."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.io.pattern_files import export_pattern, load_pattern
from endo3d.patterns import builtin_pattern
from endo3d.patterns.coded import (
    check_centrosymmetric, code_distance, competing_band, debruijn_pattern, direct_code_margin, direct_pattern,
    euler_trail, hamming,
)


def test_euler_trail_uses_every_pair_once():
    t = euler_trail((1, 2))
    assert t[0] == (1, 2)
    pairs = [frozenset(p) for p in zip(t, t[1:])]
    assert len(pairs) == len(set(pairs)) == 18
    assert all(hamming(a, b) == 2 for a, b in zip(t, t[1:]))


def test_debruijn_windows_are_unique_over_the_whole_pattern():
    p = builtin_pattern("debruijn")
    st = sorted(p.stripes, key=lambda s: s.alpha)
    # lines alternate dashed / continuous
    assert [s.dashed for s in st] == [j % 2 == 0 for j in range(len(st))]
    dashed = [(s.period, s.duty) for s in st if s.dashed]
    windows = list(zip(dashed, dashed[1:]))
    assert len(windows) == len(set(windows))  # read left to right, the mirrored half included
    # successive dashed lines differ in both period and duty (Hamming distance 2)
    assert all(a[0] != b[0] and a[1] != b[1] for a, b in windows)
    assert len(dashed) >= 16


@pytest.mark.parametrize("name", ["debruijn", "direct"])
def test_coded_patterns_are_centrosymmetric_and_avoid_the_zero_order(name):
    p = builtin_pattern(name)
    assert check_centrosymmetric(p)
    for s in p.stripes:
        if abs(s.alpha) < 3 * s.sigma_alpha:
            assert not s.lit(np.array([0.0]))[0]  # a gap where the zero order falls
    # the mirror twin of each stripe is in the pattern
    by_alpha = {round(s.alpha, 9): s for s in p.stripes}
    for s in p.stripes:
        t = by_alpha[round(-s.alpha, 9)]
        b = np.linspace(-0.5, 0.5, 501) + 3.1e-4  # off the dash edges, where rounding decides
        assert np.array_equal(s.lit(b), t.lit(-b))


def test_direct_codes_stay_apart_within_the_competing_band():
    p = builtin_pattern("direct")
    assert all(s.dashed for s in p.stripes)
    assert direct_code_margin(p, 6.0, (15.0, 60.0)) >= 0.25
    # the band a stripe can move over 15-60 mm with a 6 mm baseline covers several stripes
    assert competing_band(6.0, (15.0, 60.0)) > 5 * 0.04


def test_direct_refuses_a_range_that_no_code_can_cover():
    with pytest.raises(ValueError, match="depth_range_mm"):
        direct_pattern(n_half=4, spacing=0.01, depth_range_mm=(2.0, 100.0))


def test_debruijn_refuses_too_many_lines():
    with pytest.raises(ValueError, match="n_half"):
        debruijn_pattern(n_half=40)


def test_code_distance_of_a_stripe_to_itself_is_zero():
    s = builtin_pattern("direct").stripes[5]
    assert code_distance(s, s) == 0.0


def test_coded_pattern_export_round_trip(tmp_path):
    p = builtin_pattern("debruijn")
    out = export_pattern(p, tmp_path / "db")
    q = load_pattern(out)
    assert [(s.id, s.alpha, s.period, s.duty, s.phase, s.code) for s in q.stripes] == \
        [(s.id, s.alpha, s.period, s.duty, s.phase, s.code) for s in p.stripes]
    from endo3d.io.system import pattern_fingerprint
    assert pattern_fingerprint(q) == pattern_fingerprint(p)
    assert pattern_fingerprint(p) != pattern_fingerprint(builtin_pattern("direct"))
