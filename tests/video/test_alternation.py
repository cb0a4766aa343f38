"""Telling pattern frames from white-light frames: laser energy, declared phase, drops and phase flips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.video.alternation import AlternationOptions, AlternationTracker, laser_score, two_clusters

RED = (1.0, 0.05, 0.0)


def _frames(rng, n_rows=60, n_cols=120):
    """A white-light frame of textured tissue and a pattern frame (two laser stripes, little ambient)."""
    tissue = np.clip(rng.normal((150, 90, 80), 30, (n_rows, n_cols, 3)), 0, 255).astype(np.uint8)
    pattern = (0.05 * tissue).astype(np.uint8)
    pattern[:, 40:42] = (240, 40, 30)
    pattern[:, 80:82] = (200, 30, 25)
    return tissue, pattern


def test_laser_score_separates_pattern_from_white_frames(rng):
    white, pattern = _frames(rng)
    assert laser_score(white, RED) < 0.5
    assert laser_score(pattern, RED) > 3.0
    # columns as scan lines for a device whose line crosses every column
    assert laser_score(pattern.transpose(1, 0, 2).copy(), RED, axis="cols") > 3.0
    with pytest.raises(ValueError, match="image"):
        laser_score(white[..., 0], RED)


def test_two_clusters_splits_at_the_largest_gap():
    lo, hi, n_lo = two_clusters(np.array([0.0, 4.0, 0.2, 3.8, 0.1, 4.1]))
    assert (lo, n_lo) == (0.1, 3) and hi == pytest.approx(3.9667, abs=1e-4)
    with pytest.raises(ValueError):
        two_clusters(np.array([1.0]))


def _stream(kinds, rng, noise=0.3):
    """Laser scores of a stream: about 0 for white frames, about 4 for pattern frames."""
    return [float(rng.normal(4.0 if k == "pattern" else 0.0, noise)) for k in kinds]


def test_phase_is_learned_and_frames_follow_it():
    rng = np.random.default_rng(3)
    kinds = ["white", "pattern"] * 20
    tr = AlternationTracker()
    got = [tr.decide(i, i / 25, s).kind for i, s in enumerate(_stream(kinds, rng))]
    assert got[:3] == ["unknown"] * 3  # too few frames to tell: held back, never shown
    assert got[3:] == kinds[3:]
    assert tr.phase == 1 and tr.flips == 0


def test_ambiguous_score_follows_the_declared_phase_and_a_leaning_white_is_held_back():
    tr = AlternationTracker(AlternationOptions(phase="even"))
    for i in range(10):
        tr.decide(i, i / 25, 4.0 if i % 2 == 0 else 0.0)
    assert tr.decide(10, 10 / 25, 2.1).kind == "pattern"  # an even slot: the phase decides
    d = tr.decide(11, 11 / 25, 2.1)  # an odd slot leaning to the pattern: neither shown nor processed
    assert (d.kind, d.by) == ("unknown", "ambiguous")


def test_a_phase_flip_is_relocked_and_counted():
    rng = np.random.default_rng(4)
    kinds = ["white", "pattern"] * 10 + ["pattern", "white"] * 10  # a repeated frame kind flips the phase
    tr = AlternationTracker()
    got = [tr.decide(i, i / 25, s) for i, s in enumerate(_stream(kinds, rng))]
    assert tr.flips == 1
    assert all(d.kind == k for d, k in zip(got[3:], kinds[3:]))


def test_lost_frames_are_counted_in_the_slots():
    tr = AlternationTracker(fps=25.0)
    slots = [tr.decide(i, t, 0.0).slot for i, t in [(0, 0.0), (1, 0.04), (4, 0.16), (5, 0.28)]]
    assert slots == [0, 1, 4, 7]  # an index jump of 3, then a timestamp jump of 3 periods


def test_without_laser_every_frame_is_white():
    rng = np.random.default_rng(5)
    tr = AlternationTracker()
    got = [tr.decide(i, i / 25, float(rng.normal(0.0, 0.1))).kind for i in range(20)]
    assert set(got[8:]) == {"white"} and "pattern" not in got


def test_options_are_validated():
    with pytest.raises(ValueError, match="phase"):
        AlternationOptions(phase="sometimes")
    with pytest.raises(ValueError):
        AlternationOptions(window=2)
    with pytest.raises(ValueError, match="weights"):
        AlternationTracker().update(0, 0.0, np.zeros((4, 4, 3), np.uint8))


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), flip_every=st.one_of(st.just(0), st.integers(6, 40)), drop=st.floats(0.0, 0.3),
       phase=st.sampled_from(["auto", "even", "odd"]))
def test_a_pattern_frame_is_never_shown(seed, flip_every, drop, phase):
    """Whatever the drops and flips: no pattern frame is classified white, and once locked almost
    every frame gets its kind."""
    rng = np.random.default_rng(seed)
    parity = rng.integers(2)
    tr = AlternationTracker(AlternationOptions(phase=phase), fps=25.0)
    wrong_white = right = total = 0
    for slot in range(200):
        if rng.random() < drop:
            continue
        flips = slot // flip_every if flip_every else 0
        kind = "pattern" if (slot + flips) % 2 == parity else "white"
        d = tr.decide(slot, slot / 25, _stream([kind], rng, noise=0.4)[0])
        wrong_white += kind == "pattern" and d.kind == "white"
        if slot >= 20:
            total += 1
            right += d.kind == kind
    assert wrong_white == 0
    assert right >= 0.97 * total
