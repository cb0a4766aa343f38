"""The geometry kernels (endo3d.geometry._kernels) against their plain NumPy reference
(endo3d.geometry.reference): ray-cone hits (cones, the plane alpha = 0, misses, rays behind the
projector, grazing and parallel rays) and the bilinear ray look-up (inside, on the hull, outside,
NaN)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.geometry import _kernels as K
from endo3d.geometry import reference as R
from endo3d.geometry.camera import Camera
from endo3d.geometry.rays import ALPHA_PLANE_TOL, PARALLEL_TOL

APEX, AXIS, FRONT = np.array([4.5, 0.3, -0.2]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
CAM = Camera("radtan", 97, 61, 80.0, 82.0, 48.0, 30.5, np.array([-0.2, 0.05, 0.001, -0.002, 0.0]))


def _rays(rng, n):
    """Rays from the camera centre, most towards the scene, some sideways or backwards."""
    d = np.c_[rng.normal(0, 0.5, n), rng.normal(0, 0.5, n), rng.uniform(-0.3, 1.0, n)]
    return d


def _alpha(rng, n):
    al = rng.uniform(-0.6, 0.6, n)
    al[rng.uniform(size=n) < 0.1] = 0.0  # the plane through the apex
    al[rng.uniform(size=n) < 0.05] = 1e-13  # below plane_tol: also the plane
    return al


def _same(got, want):
    # the reference does the kernel's arithmetic in the kernel's order (no fused multiply-adds: numba
    # does not contract without fastmath), so the ray parameters agree to the bit, NaN for NaN
    np.testing.assert_array_equal(got, want)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 60), use_front=st.booleans(), shared=st.booleans())
def test_ray_cone_t_is_the_reference(seed, n, use_front, shared):
    rng = np.random.default_rng(seed)
    d = _rays(rng, n)
    o = np.zeros((1, 3)) if shared else rng.normal(0, 1.0, (n, 3))
    al = _alpha(rng, n)
    got = K.ray_cone_t(o, d, APEX, AXIS, al, FRONT, use_front, PARALLEL_TOL, ALPHA_PLANE_TOL)
    _same(got, R.ray_cone_t(o, d, APEX, AXIS, al, FRONT, use_front, PARALLEL_TOL, ALPHA_PLANE_TOL))
    # ray_terms and cone_hit one ray at a time (the decoder's use) are ray_cone_t bit for bit
    for i in range(min(n, 5)):
        w = (o[0] if shared else o[i]) - APEX
        terms = K.ray_terms(*w, *d[i], *AXIS)
        ref_terms = R.ray_terms(w[None], d[i:i + 1], AXIS)
        np.testing.assert_array_equal(np.array(terms), np.array([x[0] for x in ref_terms]))


def test_ray_cone_hits_and_misses():
    # a ray through a point of the cone of alpha, the same ray with -alpha (it meets the other nappe
    # nearer), a ray parallel to the plane alpha = 0, a ray behind the projector, a ray along the
    # axis towards the apex, a NaN ray
    X = np.array([10.0, 2.0, 30.0])
    al = float((X - APEX) @ AXIS / np.linalg.norm(X - APEX))
    d = np.array([X, X, [0.0, 1.0, 0.0], [0.3, 0.0, -1.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 1.0]])
    alpha = np.array([al, -al, 0.0, 0.1, 0.2, 0.1])
    o = np.zeros((1, 3))
    got = K.ray_cone_t(o, d, APEX, AXIS, alpha, FRONT, True, PARALLEL_TOL, ALPHA_PLANE_TOL)
    want = R.ray_cone_t(o, d, APEX, AXIS, alpha, FRONT, True, PARALLEL_TOL, ALPHA_PLANE_TOL)
    _same(got, want)
    assert want[0] == pytest.approx(1.0, rel=1e-12)  # the hit is X itself
    assert 0 < want[1] < 1 and want[4] > 0
    assert np.isnan(want[[2, 3, 5]]).all()
    # and without the front constraint, the backward ray meets the cone behind the projector
    back = R.ray_cone_t(o, d[3:4], APEX, AXIS, alpha[3:4], FRONT, False, PARALLEL_TOL, ALPHA_PLANE_TOL)
    assert np.isfinite(back).all()
    _same(K.ray_cone_t(o, d[3:4], APEX, AXIS, alpha[3:4], FRONT, False, PARALLEL_TOL, ALPHA_PLANE_TOL), back)


def test_tangent_ray_hits_once():
    # a ray tangent to the cone (discriminant zero up to rounding) meets it at the tangent point
    al = 0.3
    gen = np.array([al, 0.0, np.sqrt(1 - al * al)])  # a generatrix from the apex
    P = APEX + 20.0 * gen
    side = np.array([0.0, 1.0, 0.0])  # perpendicular to the generatrix's plane with the axis
    o = (P - 5.0 * side)[None]
    d = side[None]
    got = K.ray_cone_t(o, d, APEX, AXIS, np.array([al]), FRONT, True, PARALLEL_TOL, ALPHA_PLANE_TOL)
    want = R.ray_cone_t(o, d, APEX, AXIS, np.array([al]), FRONT, True, PARALLEL_TOL, ALPHA_PLANE_TOL)
    _same(got, want)
    assert want[0] == pytest.approx(5.0, abs=1e-6)


@pytest.mark.parametrize("step", [1, 4, 7])
def test_grid_rays_and_their_derivative_are_the_reference(step):
    grid, nu, nv = CAM.ray_grid(step)
    rng = np.random.default_rng(step)
    n = 300
    uv = np.c_[rng.uniform(-1.0, CAM.width, n), rng.uniform(-1.0, CAM.height, n)]
    # the hull's corners and edges, nodes, the last cell, NaN
    uv[:8] = [[0, 0], [CAM.width - 1, CAM.height - 1], [CAM.width - 1, 0], [0, CAM.height - 1],
              [nu[1], nv[1]], [CAM.width - 1.5, CAM.height - 1.2], [np.nan, 3.0], [3.0, np.nan]]
    out = np.full((n, 3), np.nan)
    rest = K.grid_rays(grid, nu, nv, float(step), uv, out)
    want, outside = R.grid_rays(grid, nu, nv, float(step), uv)
    np.testing.assert_array_equal(rest, outside)
    assert not outside[:6].any() and outside[6:8].all()
    _same(out, want)
    np.testing.assert_array_equal(K.grid_steps(nu), R.grid_steps(nu))
    # the raw ray and its derivative, one pixel at a time (the kernels' inline helpers)
    inv_du, inv_dv = K.grid_steps(nu), K.grid_steps(nv)
    x, g, ok = R.grid_ray_raw(grid, nu, nv, float(step), uv[:, 0], uv[:, 1])
    d, e = R.unit_ray(x[ok], g[ok])
    got = np.array([K.grid_ray_raw(grid, nu, nv, 1.0 / step, inv_du, inv_dv, a, b) for a, b in uv])
    np.testing.assert_array_equal(got[:, 6].astype(bool), ok)
    _same(got[:, :3], x)
    _same(got[:, 3:6], g)
    got_unit = np.array([K.unit_ray(*row[:6]) for row in got[ok]])
    _same(got_unit[:, :3], d)
    _same(got_unit[:, 3:], e)


def test_grid_rays_of_no_pixels_and_a_single_one():
    grid, nu, nv = CAM.ray_grid(4)
    out = np.empty((0, 3))
    assert K.grid_rays(grid, nu, nv, 4.0, np.zeros((0, 2)), out).size == 0
    want, outside = R.grid_rays(grid, nu, nv, 4.0, np.zeros((0, 2)))
    assert want.shape == (0, 3) and outside.size == 0
    one = np.array([[nu[2], nv[3]]])  # a node: the grid's own ray
    out = np.empty((1, 3))
    K.grid_rays(grid, nu, nv, 4.0, one, out)
    want, _ = R.grid_rays(grid, nu, nv, 4.0, one)
    _same(out, want)
    # a node's ray is the grid's, to the rounding of its normalisation (the grid's rays are unit)
    np.testing.assert_allclose(want[0], grid[3, 2], rtol=0, atol=1e-15)
