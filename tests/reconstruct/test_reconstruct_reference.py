"""The reconstruction kernels (endo3d.reconstruct._kernels) against their plain NumPy reference
(endo3d.reconstruct.reference): the dense depth map's row and column passes, the triangulation on
the cones with its derivative, the running median of 9, the point checks, the faint segments and
the selection and tally of the points; with empty inputs, NaN, rows of invalid points only and
single points. (test_checks.py and test_dense.py compare more of the same on other inputs.)

Every comparison is exact: the reference does the kernels' arithmetic in their order (float32
where the map is float32; numba does not contract to fused multiply-adds without fastmath), and
NaN must be NaN in the same places.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.detect.stripes import group_by_label
from endo3d.geometry.camera import Camera
from endo3d.geometry.rays import ALPHA_PLANE_TOL, PARALLEL_TOL
from endo3d.reconstruct import _kernels as K
from endo3d.reconstruct import reference as R


def _kernel_fill_rows(u, v, z, max_gap, jump, shape, columns=False, max_vgap=0.0):
    # the outputs start as garbage: the kernel must write every pixel
    d, m, i = np.full(shape, 7.0, np.float32), np.ones(shape, bool), np.ones(shape, bool)
    used = K.fill_rows(np.ascontiguousarray(u, np.float64), np.ascontiguousarray(v, np.float64),
                       np.ascontiguousarray(z, np.float64), float(max_gap), float(jump), d, m, i, columns,
                       float(max_vgap))
    return d, m, i, used


def _same_map(got, want):
    for g, w, name in zip(got, want, ("depth", "measured", "interp", "used")):
        np.testing.assert_array_equal(g, w, err_msg=name)


def _points(rng, n, H, W):
    """Stripe-like points: a few columns per row with sub-pixel u, some sharing a pixel, on depths of
    two surfaces, with NaN, non-positive and infinite depths and points just off the map."""
    u = rng.uniform(-0.6, W - 0.4, n)
    v = rng.uniform(-0.6, H - 0.4, n)
    z = np.where(rng.uniform(size=n) < 0.7, 30.0 + 0.05 * u, 45.0) + rng.normal(0, 0.05, n)
    dup = rng.uniform(size=n) < 0.15  # a second point on the previous one's pixel
    u[1:][dup[1:]] = np.round(u[:-1][dup[1:]]) + rng.uniform(-0.4, 0.4, dup[1:].sum())
    v[1:][dup[1:]] = v[:-1][dup[1:]]
    bad = rng.uniform(size=n)
    z[bad < 0.03] = np.nan
    z[(bad >= 0.03) & (bad < 0.05)] = -1.0
    z[(bad >= 0.05) & (bad < 0.06)] = np.inf
    u[(bad >= 0.06) & (bad < 0.07)] = np.nan
    return u, v, z


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 120), H=st.integers(1, 14), W=st.integers(1, 50),
       max_gap=st.sampled_from([0.0, 3.0, 12.5, 1e9]), jump=st.sampled_from([0.0, 0.5, 3.0, 1e9]),
       columns=st.booleans(), max_vgap=st.sampled_from([0.0, 2.0, 5.5, 1e12]))
def test_fill_rows_is_the_row_by_row_fill(seed, n, H, W, max_gap, jump, columns, max_vgap):
    rng = np.random.default_rng(seed)
    u, v, z = _points(rng, n, H, W)
    got = _kernel_fill_rows(u, v, z, max_gap, jump, (H, W), columns, max_vgap)
    _same_map(got, R.fill_rows(u, v, z, max_gap, jump, (H, W), columns, max_vgap))


def test_fill_rows_of_nothing_of_invalid_points_and_of_one_point():
    shape = (4, 9)
    empty = np.zeros(0)
    want = R.fill_rows(empty, empty, empty, 5.0, 1.0, shape, True, 3.0)
    assert want[3] == 0 and np.isnan(want[0]).all() and not want[1].any() and not want[2].any()
    _same_map(_kernel_fill_rows(empty, empty, empty, 5.0, 1.0, shape, True, 3.0), want)
    # a row of invalid points only (NaN, no depth, off the map on either side), and one good point
    u = np.array([2.0, 3.0, -0.51, 8.5, np.nan, 4.2])
    v = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 2.6])
    z = np.array([np.nan, 0.0, 30.0, 30.0, 30.0, 25.0])
    want = R.fill_rows(u, v, z, 5.0, 1.0, shape, True, 3.0)
    assert want[3] == 1 and want[1].sum() == 1 and want[1][3, 4] and want[0][3, 4] == np.float32(25.0)
    _same_map(_kernel_fill_rows(u, v, z, 5.0, 1.0, shape, True, 3.0), want)


def test_fill_rows_merges_a_pixels_points_and_bridges_between_pixels():
    # two points on pixel 1 (mean inverse depth), one on pixel 5: the gap between is filled
    u, v, z = np.array([0.8, 1.3, 5.0]), np.zeros(3), np.array([20.0, 30.0, 25.0])
    want = R.fill_rows(u, v, z, 10.0, 100.0, (1, 7))
    assert want[0][0, 1] == np.float32(1.0 / (0.5 / 20.0 + 0.5 / 30.0))
    assert want[2][0, 2:5].all() and not want[2][0, [0, 1, 5, 6]].any()
    _same_map(_kernel_fill_rows(u, v, z, 10.0, 100.0, (1, 7)), want)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), H=st.integers(1, 25), W=st.integers(1, 30), known=st.floats(0.0, 1.0),
       max_vgap=st.sampled_from([0.0, 2.0, 4.9, 1e12]), jump=st.sampled_from([0.0, 1.0, 1e9]))
def test_fill_columns_is_the_column_by_column_fill(seed, H, W, known, max_vgap, jump):
    rng = np.random.default_rng(seed)
    depth = np.where(rng.uniform(size=(H, W)) < known, rng.choice([20.0, 20.5, 40.0], (H, W)), np.nan)
    depth = depth.astype(np.float32)
    interp = rng.uniform(size=(H, W)) < 0.1
    d, i = depth.copy(), interp.copy()
    filled = K.fill_columns(d, i, float(max_vgap), float(jump))
    want_d, want_i, want_n = R.fill_columns(depth, interp, max_vgap, jump)
    np.testing.assert_array_equal(d, want_d)
    np.testing.assert_array_equal(i, want_i)
    assert filled == want_n


def test_fill_columns_of_an_unknown_map_and_of_one_known_pixel():
    for depth in (np.full((5, 3), np.nan, np.float32), np.where(np.eye(5, 3) * np.arange(5)[:, None] == 2,
                                                                 np.float32(30.0), np.float32(np.nan))):
        d, i = depth.copy(), np.zeros(depth.shape, bool)
        assert K.fill_columns(d, i, 10.0, 1.0) == 0
        want_d, want_i, n = R.fill_columns(depth, np.zeros(depth.shape, bool), 10.0, 1.0)
        assert n == 0
        np.testing.assert_array_equal(d, want_d)
        np.testing.assert_array_equal(i, want_i)


# ------------------------------------------------------------------------ the cones
CAM = Camera("radtan", 160, 97, 120.0, 121.0, 80.0, 48.0, np.array([-0.2, 0.05, 0.001, -0.002, 0.0]))
APEX, AXIS, FRONT = np.array([4.5, 0.3, -0.2]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])


def _cone_points_kernel(grid, nu, nv, step, uv, alpha):
    pts, dX = np.full((uv.shape[0], 3), np.nan), np.full((uv.shape[0], 3), np.nan)
    outside = K.cone_points(grid, nu, nv, float(step), uv, alpha, APEX, AXIS, FRONT, PARALLEL_TOL,
                            ALPHA_PLANE_TOL, pts, dX)
    return pts, dX, outside


@pytest.mark.parametrize("step", [1, 4])
def test_cone_points_are_the_reference(step):
    grid, nu, nv = CAM.ray_grid(step)
    rng = np.random.default_rng(3)
    n = 1100  # more than two of the kernel's blocks of 512
    uv = np.c_[rng.uniform(-1.0, CAM.width, n), rng.uniform(-1.0, CAM.height, n)]
    uv[:3] = [[np.nan, 4.0], [0.0, 0.0], [CAM.width - 1, CAM.height - 1]]
    X = CAM.unproject(np.clip(uv, 0, [CAM.width - 1, CAM.height - 1])) * rng.uniform(15, 60, n)[:, None]
    alpha = (X - APEX) @ AXIS / np.linalg.norm(X - APEX, axis=1)
    alpha[3:40] = 0.0  # the plane through the apex
    alpha[40:60] = 0.99  # narrow cones about the projector's x axis, out of the camera's view: missed
    got = _cone_points_kernel(grid, nu, nv, step, np.ascontiguousarray(uv), alpha)
    want = R.cone_points(grid, nu, nv, step, uv, alpha, APEX, AXIS, FRONT, PARALLEL_TOL, ALPHA_PLANE_TOL)
    assert want[2][0] and not want[2][1:3].any() and want[2].sum() > 20
    assert np.isnan(want[0][40:60]).all() and np.isfinite(want[0][~want[2]]).sum() > 900
    for g, w, name in zip(got, want, ("pts", "dX", "outside")):
        np.testing.assert_array_equal(g, w, err_msg=name)


def test_cone_points_of_no_points_and_of_one():
    grid, nu, nv = CAM.ray_grid(4)
    got = _cone_points_kernel(grid, nu, nv, 4, np.zeros((0, 2)), np.zeros(0))
    want = R.cone_points(grid, nu, nv, 4, np.zeros((0, 2)), np.zeros(0), APEX, AXIS, FRONT, PARALLEL_TOL,
                         ALPHA_PLANE_TOL)
    assert all(g.shape[0] == 0 for g in got) and all(w.shape[0] == 0 for w in want)
    uv = np.array([[50.3, 20.7]])
    X = CAM.unproject(uv)[0] * 30.0
    alpha = np.array([(X - APEX) @ AXIS / np.linalg.norm(X - APEX)])
    got = _cone_points_kernel(grid, nu, nv, 4, uv, alpha)
    want = R.cone_points(grid, nu, nv, 4, uv, alpha, APEX, AXIS, FRONT, PARALLEL_TOL, ALPHA_PLANE_TOL)
    assert np.isfinite(want[0]).all()
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


# ------------------------------------------------------------------------ the checks
@settings(max_examples=50, deadline=None)
@given(sizes=st.lists(st.integers(0, 25), min_size=0, max_size=5), seed=st.integers(0, 2**31 - 1),
       ties=st.booleans())
def test_running_median9_is_the_reference(sizes, seed, ties):
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    x = rng.integers(0, 3, n).astype(float) if ties else rng.normal(size=n)
    labels = rng.permutation(np.repeat(np.arange(len(sizes)), sizes)).astype(np.int32)
    order, cuts = group_by_label(labels, len(sizes))
    np.testing.assert_array_equal(K.running_median9(x, order, cuts), R.running_median9(x, order, cuts))


def _checks_kernel(idx, track, n_tracks, pts, dX, sigma, conf_id, z_lo, z_hi, tol, min_conf, window):
    N = idx.size
    status, conf, sig_z = np.full(N, 9, np.int8), np.full(N, -1.0), np.full(N, -1.0)
    K.point_checks(idx, track, n_tracks, pts, dX, sigma, conf_id, z_lo, z_hi, tol, min_conf, window, status, conf,
                   sig_z)
    return status, conf, sig_z


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 120), n_tracks=st.integers(0, 4),
       window=st.sampled_from([5, 8, 9]))
def test_point_checks_are_the_reference(seed, n, n_tracks, window):
    rng = np.random.default_rng(seed)
    P = n + 10
    track = rng.integers(-1, n_tracks, P) if n_tracks else np.full(P, -1)
    idx = np.sort(rng.choice(P, size=n, replace=False)).astype(np.int64)
    z = 30.0 + np.cumsum(rng.normal(0.0, 0.05, n)) + np.where(rng.uniform(size=n) < 0.1, rng.normal(0, 3, n), 0)
    pts = np.c_[rng.normal(0, 5, n), rng.normal(0, 5, n), z]
    pts[rng.uniform(size=n) < 0.05] = np.nan
    dX = rng.normal(0.0, 0.05, (n, 3))
    dX[rng.uniform(size=n) < 0.05] = 0.0  # no uncertainty: full confidence
    dX[rng.uniform(size=n) < 0.03, 1] = np.nan
    sigma = rng.uniform(0.0, 0.5, P)
    conf_id = rng.uniform(0.0, 1.0, P)
    args = (idx, track, n_tracks, pts, dX, sigma, conf_id, 25.0, 35.0, 0.5, 0.5, window)
    got, want = _checks_kernel(*args), R.point_checks(*args)
    for g, w, name in zip(got, want, ("status", "conf", "sig_z")):
        np.testing.assert_array_equal(g, w, err_msg=name)


def test_point_checks_of_no_points_and_of_one():
    args = (np.zeros(0, np.int64), np.zeros(0, np.int64), 0, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
            np.zeros(0), 10.0, 60.0, 0.5, 0.5, 9)
    assert all(x.size == 0 for x in _checks_kernel(*args)) and all(x.size == 0 for x in R.point_checks(*args))
    args = (np.array([0]), np.array([0]), 1, np.array([[0.0, 0.0, 30.0]]), np.array([[0.01, 0.0, 0.02]]),
            np.array([0.1]), np.array([0.9]), 10.0, 60.0, 0.5, 0.5, 9)
    want = R.point_checks(*args)
    assert want[0][0] == R.POINT_OK and want[1][0] == 0.9
    for g, w in zip(_checks_kernel(*args), want):
        np.testing.assert_array_equal(g, w)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), P=st.integers(0, 200), n_tracks=st.integers(0, 4),
       window=st.sampled_from([1, 4, 9, 41]), share=st.sampled_from([0.0, 0.3, 1.0]))
def test_faint_segments_are_the_reference(seed, P, n_tracks, window, share):
    rng = np.random.default_rng(seed)
    track = (rng.integers(-1, n_tracks, P) if n_tracks else np.full(P, -1)).astype(np.int32)
    segment = np.cumsum(rng.uniform(size=P) < 0.2).astype(np.int64)
    n_seg = int(segment.max()) + 2 if P else 1  # one segment more than used: it holds no peak
    amplitude = rng.choice([5.0, 50.0, 100.0, 200.0], P).astype(np.float32)  # ties at the median
    order, cuts = group_by_label(track, n_tracks)
    got = K.faint_segments(amplitude, order, cuts, segment, n_seg, window, share)
    np.testing.assert_array_equal(got, R.faint_segments(amplitude, order, cuts, segment, n_seg, window, share))


def test_a_single_peak_is_never_fainter_than_itself():
    amp, seg = np.array([10.0], np.float32), np.array([0])
    order, cuts = group_by_label(np.array([0], np.int32), 1)
    for share in (0.5, 1.0, 1.5):
        want = R.faint_segments(amp, order, cuts, seg, 1, 9, share)
        assert want.tolist() == [share > 1.0]
        np.testing.assert_array_equal(K.faint_segments(amp, order, cuts, seg, 1, 9, share), want)


@settings(max_examples=50, deadline=None)
@given(P=st.integers(0, 60), seed=st.integers(0, 2**31 - 1))
def test_selection_and_tally_are_the_reference(P, seed):
    rng = np.random.default_rng(seed)
    stripe = rng.integers(-1, 4, P).astype(np.int32)
    conf_id = rng.uniform(0, 1, P)
    conf_id[rng.uniform(size=P) < 0.1] = np.nan
    sigma = rng.uniform(0, 0.5, P)
    sigma[rng.uniform(size=P) < 0.05] = np.nan
    faint = rng.uniform(size=P) < 0.2
    got, want = K.select_points(stripe, conf_id, sigma, faint, 0.25, 0.5), R.select_points(stripe, conf_id, sigma,
                                                                                          faint, 0.25, 0.5)
    np.testing.assert_array_equal(got[0], want[0])
    assert got[1:] == want[1:]
    idx = want[0]
    status = rng.integers(0, 4, idx.size).astype(np.int8)
    reason = rng.integers(0, 7, P).astype(np.int8)
    for g, w in zip(K.kept_points(idx, status, reason, 7), R.kept_points(idx, status, reason, 7)):
        np.testing.assert_array_equal(g, w)
