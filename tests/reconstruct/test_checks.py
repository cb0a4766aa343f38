"""The checks of the triangulated stripe points (reconstruct._kernels.point_checks) against their
definition: range, depth jumps along a track (running median, window shifted inwards at the ends,
short tracks not judged), confidence and depth uncertainty; the faint segments, the selection and
tally of the points and the median network, against endo3d.reconstruct.reference and by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.detect.stripes import group_by_label
from endo3d.reconstruct import reference as R
from endo3d.reconstruct._kernels import (POINT_DEPTH_JUMP, POINT_OK, POINT_OUT_OF_RANGE, POINT_VAGUE,
                                         point_checks)

WINDOW = 9


def reference(idx, track, pts, dX, sigma, conf_id, z_lo, z_hi, tol, min_conf):
    """The plain NumPy checks (endo3d.reconstruct.reference.point_checks), as :func:`run` calls the kernel."""
    return R.point_checks(idx, track, int(track.max()) + 1 if track.size else 0, pts, dX, sigma, conf_id, z_lo, z_hi,
                          tol, min_conf, WINDOW)


def run(idx, track, pts, dX, sigma, conf_id, z_lo=10.0, z_hi=60.0, tol=0.5, min_conf=0.5):
    N = idx.size
    status, conf, sig_z = np.empty(N, np.int8), np.empty(N), np.empty(N)
    point_checks(idx, track, int(track.max()) + 1 if track.size else 0, pts, dX, sigma, conf_id, z_lo, z_hi, tol,
                 min_conf, WINDOW, status, conf, sig_z)
    return status, conf, sig_z


def test_a_step_on_a_track_and_the_other_checks():
    # one track of 30 points at 30 mm with a 3-point glint 2 mm nearer, one short track (5 points)
    # with a jump that is not judged, a point beyond the range, one without a hit, one vague point
    P = 40
    track = np.r_[np.zeros(30, np.int64), np.ones(5, np.int64), -np.ones(5, np.int64)]
    idx = np.arange(P, dtype=np.int64)
    pts = np.column_stack([np.zeros(P), np.zeros(P), np.full(P, 30.0)])
    pts[12:15, 2] = 28.0
    pts[32, 2] = 25.0
    pts[36, 2] = 80.0
    pts[37] = np.nan
    dX = np.tile([0.02, 0.0, 0.05], (P, 1))
    sigma = np.full(P, 0.1)
    conf_id = np.full(P, 0.95)
    conf_id[39] = 0.4
    status, conf, sig_z = run(idx, track, pts, dX, sigma, conf_id)
    assert (status[12:15] == POINT_DEPTH_JUMP).all()
    assert (np.delete(status[:30], [12, 13, 14]) == POINT_OK).all()
    assert (status[30:35] == POINT_OK).all()  # too short to be judged
    assert status[36] == status[37] == POINT_OUT_OF_RANGE
    assert status[39] == POINT_VAGUE
    np.testing.assert_allclose(sig_z, 0.05 * sigma)
    want = 0.95 * math.erf(0.5 / (math.sqrt(2) * math.hypot(0.02, 0.05) * 0.1))
    assert conf[0] == pytest.approx(want, rel=1e-12)
    ref = reference(idx, track, pts, dX, sigma, conf_id, 10.0, 60.0, 0.5, 0.5)
    np.testing.assert_array_equal(status, ref[0])
    np.testing.assert_allclose(conf[np.isfinite(ref[1])], ref[1][np.isfinite(ref[1])], rtol=1e-12)


def test_zero_uncertainty_is_full_confidence_and_empty_input():
    status, conf, _ = run(np.array([0], np.int64), np.array([0]), np.array([[0.0, 0.0, 30.0]]),
                          np.zeros((1, 3)), np.zeros(1), np.ones(1))
    assert status[0] == POINT_OK and conf[0] == 1.0
    status, conf, _ = run(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                          np.zeros(0), np.zeros(0))
    assert status.size == 0


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 200), n_tracks=st.integers(1, 6))
def test_matches_the_reference(seed, n, n_tracks):
    rng = np.random.default_rng(seed)
    P = n + 20
    track = rng.integers(-1, n_tracks, P)
    idx = np.sort(rng.choice(P, size=n, replace=False)).astype(np.int64)
    z = 30.0 + np.cumsum(rng.normal(0.0, 0.05, n)) + np.where(rng.random(n) < 0.1, rng.normal(0.0, 3.0, n), 0.0)
    pts = np.column_stack([rng.normal(0, 5, n), rng.normal(0, 5, n), z])
    pts[rng.random(n) < 0.05] = np.nan
    dX = rng.normal(0.0, 0.05, (n, 3))
    sigma = rng.uniform(0.01, 0.5, P)
    conf_id = rng.uniform(0.0, 1.0, P)
    got = run(idx, track, pts, dX, sigma, conf_id, 25.0, 35.0)
    ref = reference(idx, track, pts, dX, sigma, conf_id, 25.0, 35.0, 0.5, 0.5)
    np.testing.assert_array_equal(got[0], ref[0])
    fin = np.isfinite(ref[1])
    np.testing.assert_allclose(got[1][fin], ref[1][fin], rtol=1e-12)
    np.testing.assert_allclose(got[2][fin], ref[2][fin], rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), P=st.integers(1, 400), n_tracks=st.integers(1, 5),
       window=st.sampled_from([5, 8, 41]), share=st.sampled_from([0.1, 0.5, 1.0]))
def test_faint_segments_match_the_running_median_definition(seed, P, n_tracks, window, share):
    from endo3d.reconstruct._kernels import faint_segments

    rng = np.random.default_rng(seed)
    track = rng.integers(-1, n_tracks, P)
    # segments: runs of peaks within a track, a few of them faint (light leaking past an occluder)
    segment = np.cumsum(rng.random(P) < 0.15)
    amplitude = rng.uniform(50.0, 200.0, P).astype(np.float32)
    faint_seg = rng.random(segment.max() + 1) < 0.3
    amplitude[faint_seg[segment]] *= np.float32(rng.choice([0.01, 0.05, 0.3, 1.0]))
    groups = group_by_label(track, n_tracks)
    got = faint_segments(amplitude, *groups, segment, int(segment.max()) + 1, window, share)
    np.testing.assert_array_equal(got, R.faint_segments(amplitude, *groups, segment, int(segment.max()) + 1, window,
                                                        share))


def test_faint_tail_of_a_track_is_found():
    # a track of 60 bright peaks (segment 0) and a faint 6-peak tail past an occluder (segment 1);
    # a third segment on no track is never faint
    from endo3d.reconstruct._kernels import faint_segments

    amplitude = np.r_[np.full(60, 120.0), np.full(6, 5.0), np.full(4, 1.0)].astype(np.float32)
    track = np.r_[np.zeros(66, np.int64), -np.ones(4, np.int64)]
    segment = np.r_[np.zeros(60, np.int64), np.ones(6, np.int64), np.full(4, 2)]
    got = faint_segments(amplitude, *group_by_label(track, 1), segment, 3, 41, 0.1)
    assert not got[:60].any() and got[60:66].all() and not got[66:].any()


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(0, 30), min_size=1, max_size=6), st.integers(0, 2**31 - 1), st.booleans())
def test_median9_network_is_the_running_median(sizes, seed, ties):
    from endo3d.detect.stripes import group_by_label, running_median
    from endo3d.reconstruct._kernels import running_median9

    rng = np.random.default_rng(seed)
    n = sum(sizes)
    x = rng.integers(0, 4, n).astype(float) if ties else rng.normal(size=n)
    labels = np.repeat(np.arange(len(sizes)), sizes)
    perm = rng.permutation(n)  # groups scattered through the samples, as tracks are through the peaks
    labels = labels[perm]
    order, cuts = group_by_label(labels.astype(np.int32), len(sizes))
    got = running_median9(x, order, cuts)
    ref = running_median(x, order, cuts, 9, True)
    long_ = np.isin(labels, np.nonzero(np.array(sizes) >= 9)[0])
    np.testing.assert_array_equal(got[long_], ref[long_])
    assert np.isnan(got[~long_]).all()
    np.testing.assert_array_equal(got, R.running_median9(x, order, cuts))
