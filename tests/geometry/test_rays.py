"""Tests of endo3d.geometry.rays: plane / cone / implicit-surface intersections, triangulation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from endo3d.geometry.rays import (
    ConeSurface,
    LightSurface,
    PlaneSurface,
    intersect_ray_cone,
    intersect_ray_plane,
    intersect_ray_surface,
    points_on_rays,
    triangulate_rays,
)

SETTINGS = settings(max_examples=200, deadline=None)

coord = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)
rotvec = st.tuples(
    st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)
).map(lambda v: Rotation.from_rotvec(np.array(v)).as_matrix())


def cone_residual(X: np.ndarray, apex: np.ndarray, axis: np.ndarray, alpha: float) -> np.ndarray:
    v = np.atleast_2d(X) - apex
    return v @ axis - alpha * np.linalg.norm(v, axis=1)


def cone_point(apex: np.ndarray, R: np.ndarray, alpha: float, beta: float, r: float) -> np.ndarray:
    g = np.sqrt(1.0 - alpha**2 - beta**2)
    return apex + r * (R @ np.array([alpha, beta, g]))


# --------------------------------------------------------------------------------------------
# planes
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    normal=vec3,
    offset=coord,
    origin=vec3,
    tangent=st.tuples(coord, coord),
    k=st.floats(0.01, 100.0),
)
def test_plane_hit_recovers_point_on_plane(normal, offset, origin, tangent, k):
    n_norm = np.linalg.norm(normal)
    assume(n_norm > 1e-3)
    n_hat = normal / n_norm
    # an orthonormal basis of the plane
    e1 = np.cross(n_hat, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 0.5:
        e1 = np.cross(n_hat, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_hat, e1)
    P = offset / n_norm * n_hat + tangent[0] * e1 + tangent[1] * e2
    to_p = P - origin
    dist = np.linalg.norm(to_p)
    assume(dist > 1e-2)
    assume(abs(to_p @ n_hat) / dist > 1e-4)  # not grazing
    d = to_p * k
    t = intersect_ray_plane(origin, d[None, :], normal, offset)
    assert t.shape == (1,)
    assert np.isclose(t[0], 1.0 / k, rtol=1e-8)
    X = origin + t[0] * d
    scale = 1.0 + np.abs(P).max()
    assert abs(X @ n_hat - offset / n_norm) < 1e-9 * scale
    assert np.allclose(X, P, atol=1e-8 * scale / (abs(to_p @ n_hat) / dist))
    # the same ray reversed points away from the plane
    assert np.isnan(intersect_ray_plane(origin, -d[None, :], normal, offset)[0])


def test_plane_vectorised_and_broadcast_origin():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 3))
    o = rng.normal(size=(50, 3))
    n = np.array([0.2, -0.3, 1.0])
    t_many = intersect_ray_plane(o, d, n, 7.0)
    t_loop = np.array([intersect_ray_plane(o[i], d[i : i + 1], n, 7.0)[0] for i in range(50)])
    np.testing.assert_array_equal(np.isnan(t_many), np.isnan(t_loop))
    np.testing.assert_allclose(t_many, t_loop, equal_nan=True)
    X = points_on_rays(o, d, t_many)
    ok = np.isfinite(t_many)
    assert ok.sum() > 10
    np.testing.assert_allclose(X[ok] @ n, 7.0, atol=1e-9)
    assert np.all(t_many[ok] > 0)


def test_plane_parallel_grazing_and_behind():
    n = np.array([0.0, 0.0, 1.0])
    o = np.zeros(3)
    dirs = np.array(
        [
            [1.0, 0.0, 0.0],  # parallel
            [1.0, 0.0, 1e-12],  # grazing, below tolerance
            [1.0, 0.0, 1e-6],  # shallow but valid
            [0.0, 0.0, -1.0],  # pointing away
            [0.0, 0.0, 1e-3],  # short direction, valid: tolerance is relative to |d|
        ]
    )
    t = intersect_ray_plane(o, dirs, n, 10.0)
    assert np.isnan(t[0]) and np.isnan(t[1]) and np.isnan(t[3])
    assert np.isclose(t[2], 1e7)
    assert np.isclose(t[4], 1e4)
    # origin on the plane: t = 0 is not strictly in front
    assert np.isnan(intersect_ray_plane(np.array([0.0, 0.0, 10.0]), dirs[4:5], n, 10.0)[0])


def test_plane_bad_inputs():
    with pytest.raises(ValueError, match="normal"):
        intersect_ray_plane(np.zeros(3), np.ones((1, 3)), np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="dirs"):
        intersect_ray_plane(np.zeros(3), np.ones((1, 2)), np.ones(3), 1.0)
    with pytest.raises(ValueError, match="origins"):
        intersect_ray_plane(np.zeros((2, 3)), np.ones((3, 3)), np.ones(3), 1.0)


# --------------------------------------------------------------------------------------------
# cones
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    R=rotvec,
    apex=vec3.map(lambda v: v / 5.0),
    alpha=st.floats(-0.6, 0.6),
    beta=st.floats(-0.6, 0.6),
    r=st.floats(5.0, 100.0),
    origin=vec3,
    k=st.floats(0.05, 20.0),
)
def test_cone_round_trip_recovers_point(R, apex, alpha, beta, r, origin, k):
    assume(alpha**2 + beta**2 < 0.95)
    axis, front = R[:, 0], R[:, 2]
    P = cone_point(apex, R, alpha, beta, r)
    to_p = P - origin
    dist = np.linalg.norm(to_p)
    assume(dist > 1.0)
    # transversal crossing (well-conditioned root)
    v_hat = (P - apex) / np.linalg.norm(P - apex)
    grad = axis - alpha * v_hat
    assume(abs(grad @ to_p) / (np.linalg.norm(grad) * dist) > 0.05)
    d = to_p * k
    scale = 1.0 + np.abs(P).max() + np.abs(origin).max()

    t = intersect_ray_cone(origin, d[None, :], apex, axis, alpha, front=front)
    assert np.isfinite(t[0]) and t[0] > 0
    assert t[0] <= (1.0 / k) * (1 + 1e-9) + 1e-9
    # Walk the hits along the ray (at most two on a line): P must be one of them.
    start = origin.copy()
    found = False
    for _ in range(3):
        t = intersect_ray_cone(start, d[None, :], apex, axis, alpha, front=front)[0]
        if not np.isfinite(t):
            break
        X = start + t * d
        v = X - apex
        assert abs(cone_residual(X, apex, axis, alpha)[0]) < 1e-9 * scale
        assert v @ front > 0
        if np.linalg.norm(X - P) < 1e-7 * scale:
            found = True
            break
        # a different hit must come before P
        assert np.linalg.norm(X - origin) < dist + 1e-7 * scale
        start = X + 1e-6 * d / np.linalg.norm(d)
    assert found


@SETTINGS
@given(
    R=rotvec,
    alpha=st.floats(-0.9, 0.9),
    seed=st.integers(0, 2**32 - 1),
    use_front=st.booleans(),
)
def test_cone_hits_lie_on_the_right_nappe(R, alpha, seed, use_front):
    rng = np.random.default_rng(seed)
    apex = rng.uniform(-10, 10, 3)
    o = rng.uniform(-30, 30, (100, 3))
    d = rng.normal(size=(100, 3)) * rng.uniform(0.1, 10.0, (100, 1))
    front = R[:, 2] if use_front else None
    t = intersect_ray_cone(o, d, apex, R[:, 0], alpha, front=front)
    ok = np.isfinite(t)
    assert np.all(t[ok] > 0)
    X = points_on_rays(o, d, t)[ok]
    v = X - apex
    scale = 1.0 + np.abs(X).max()
    if abs(alpha) > 1e-12:
        assert np.all(np.sign(v @ R[:, 0]) == np.sign(alpha))
    np.testing.assert_allclose(cone_residual(X, apex, R[:, 0], alpha), 0.0, atol=1e-9 * scale)
    if use_front:
        assert np.all(v @ R[:, 2] > 0)


def test_cone_known_values():
    apex = np.zeros(3)
    axis = np.array([1.0, 0.0, 0.0])
    # A ray parallel to a generatrix (leading coefficient zero): one root.
    g = np.array([[0.6, 0.0, 0.8]])
    t = intersect_ray_cone(np.array([0.0, 0.0, -5.0]), g, apex, axis, 0.6)
    assert np.isclose(t[0], 3.125, rtol=1e-12)
    # A ray crossing only the opposite nappe: NaN; for the opposite alpha it is a hit.
    o, d = np.array([-10.0, 0.0, -100.0]), np.array([[0.0, 0.0, 1.0]])
    assert np.isnan(intersect_ray_cone(o, d, apex, axis, 0.5)[0])
    t = intersect_ray_cone(o, d, apex, axis, -0.5)[0]
    assert np.isclose(t, 100.0 - np.sqrt(300.0), rtol=1e-12)
    # Requiring z > 0 in front of the projector keeps the second root only.
    t = intersect_ray_cone(o, d, apex, axis, -0.5, front=np.array([0.0, 0.0, 1.0]))[0]
    assert np.isclose(t, 100.0 + np.sqrt(300.0), rtol=1e-12)
    # Pointing away from the cone.
    assert np.isnan(intersect_ray_cone(o, -d, apex, axis, -0.5)[0])
    # Per-ray alpha.
    t = intersect_ray_cone(o, np.vstack([d, d]), apex, axis, np.array([0.5, -0.5]))
    assert np.isnan(t[0]) and np.isfinite(t[1])


def test_cone_alpha_zero_is_the_plane():
    rng = np.random.default_rng(1)
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    apex = np.array([4.0, -1.0, 0.5])
    o = rng.uniform(-20, 20, (500, 3))
    d = rng.normal(size=(500, 3))
    axis = R[:, 0]
    t_plane = intersect_ray_plane(o, d, axis, axis @ apex)
    for alpha in (0.0, 1e-13, -1e-13):
        t_cone = intersect_ray_cone(o, d, apex, axis, alpha)
        np.testing.assert_array_equal(np.isnan(t_cone), np.isnan(t_plane))
        np.testing.assert_allclose(t_cone, t_plane, rtol=1e-12, equal_nan=True)
    # continuity: a tiny non-zero alpha is close to the plane for rays that hit its nappe
    t_small = intersect_ray_cone(o, d, apex, axis, 1e-7)
    both = np.isfinite(t_small) & np.isfinite(t_plane)
    assert both.sum() > 100
    X1 = points_on_rays(o, d, t_small)[both]
    X0 = points_on_rays(o, d, t_plane)[both]
    near = np.linalg.norm(X0 - apex, axis=1) < 100
    assert np.all(np.linalg.norm(X1 - X0, axis=1)[near] < 1e-3)


def test_cone_bad_inputs():
    d = np.ones((2, 3))
    with pytest.raises(ValueError, match="alpha"):
        intersect_ray_cone(np.zeros(3), d, np.zeros(3), np.array([1.0, 0, 0]), 1.0)
    with pytest.raises(ValueError, match="alpha"):
        intersect_ray_cone(np.zeros(3), d, np.zeros(3), np.array([1.0, 0, 0]), np.zeros(3))
    with pytest.raises(ValueError, match="axis"):
        intersect_ray_cone(np.zeros(3), d, np.zeros(3), np.zeros(3), 0.1)
    with pytest.raises(ValueError, match="alpha"):
        ConeSurface(np.zeros(3), np.array([1.0, 0, 0]), -1.5)


# --------------------------------------------------------------------------------------------
# surfaces and the generic solver
# --------------------------------------------------------------------------------------------


def _camera_rays(n: int = 41) -> np.ndarray:
    u = np.linspace(-0.7, 0.7, n)
    uu, vv = np.meshgrid(u, u)
    return np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)


def test_surfaces_are_light_surfaces():
    plane = PlaneSurface(np.array([1.0, 0.0, 0.0]), 2.0)
    cone = ConeSurface(np.zeros(3), np.array([2.0, 0.0, 0.0]), 0.2, front=np.array([0, 0, 3.0]))
    assert isinstance(plane, LightSurface) and isinstance(cone, LightSurface)
    assert np.allclose(cone.axis, [1.0, 0.0, 0.0]) and np.allclose(cone.front, [0.0, 0.0, 1.0])
    with pytest.raises(ValueError):
        cone.axis[0] = 3.0  # read-only
    # residual is a signed distance for the plane and zero on the cone
    assert np.allclose(plane.residual(np.array([[5.0, 1.0, 1.0]])), 3.0)
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    cone = ConeSurface(np.array([1.0, 2.0, 3.0]), R[:, 0], -0.3)
    P = np.array([cone_point(cone.apex, R, -0.3, b, r) for b, r in [(0.1, 10), (-0.5, 50)]])
    np.testing.assert_allclose(cone.residual(P), 0.0, atol=1e-12)
    # the residual is a true signed distance next to the cone
    normal = R @ np.array([np.sqrt(1 - 0.09), 0.0, 0.3])  # residual gradient at beta = 0
    Q = cone_point(cone.apex, R, -0.3, 0.0, 20.0)
    np.testing.assert_allclose(cone.residual((Q + 0.5 * normal)[None]), 0.5, rtol=1e-9)


def test_generic_solver_matches_analytic_plane_and_cone():
    d = _camera_rays()
    o = np.zeros(3)
    R = Rotation.from_rotvec([0.02, -0.35, 0.05]).as_matrix()
    apex = np.array([6.0, 0.5, 0.0])
    surfaces = [
        PlaneSurface(R[:, 0], R[:, 0] @ apex),
        ConeSurface(apex, R[:, 0], 0.0),
        ConeSurface(apex, R[:, 0], 0.25),
        ConeSurface(apex, R[:, 0], -0.4),
    ]
    for surf in surfaces:
        t_ref = surf.intersect(o, d)
        t_gen = intersect_ray_surface(o, d, surf.residual, 1.0, 300.0, n_samples=64)
        ref_in = np.isfinite(t_ref) & (t_ref > 1.0) & (t_ref < 300.0)
        assert ref_in.sum() > 0.3 * d.shape[0]
        np.testing.assert_array_equal(np.isfinite(t_gen), ref_in)
        np.testing.assert_allclose(t_gen[ref_in], t_ref[ref_in], rtol=0, atol=1e-7)


def test_generic_solver_sphere_per_ray_bounds_and_exact_zero():
    sphere = lambda X: np.linalg.norm(X, axis=1) - 10.0  # noqa: E731
    o = np.array([0.0, 0.0, -20.0])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.3, 1.0]])
    # per-ray windows: the second ray starts inside the sphere so it finds the far side
    t = intersect_ray_surface(o, d, sphere, np.array([0.0, 15.0, 0.0, 0.0]), 40.0, n_samples=7)
    assert np.allclose(t[:3], [10.0, 30.0, 5.0], atol=1e-8)
    # oblique ray: check the residual
    X = points_on_rays(o, d, t)
    assert abs(sphere(X[3:4])[0]) < 1e-8
    # exact zero on a sample
    t = intersect_ray_surface(o, d[:1], sphere, 0.0, 20.0, n_samples=3)
    assert t[0] == 10.0
    # no sign change -> NaN; NaN residuals -> NaN
    t = intersect_ray_surface(o, d[:1], sphere, 0.0, 5.0)
    assert np.isnan(t[0])
    t = intersect_ray_surface(o, d[:1], lambda X: np.full(len(X), np.nan), 0.0, 5.0)
    assert np.isnan(t[0])
    with pytest.raises(ValueError, match="t_max"):
        intersect_ray_surface(o, d, sphere, 5.0, 5.0)
    with pytest.raises(ValueError, match="n_samples"):
        intersect_ray_surface(o, d, sphere, 0.0, 5.0, n_samples=1)


def test_generic_solver_converges_to_tolerance_on_hard_function():
    # steep, very asymmetric function: plain regula falsi would stall
    f = lambda X: np.exp(X[:, 2]) - np.exp(3.0)  # noqa: E731
    d = np.array([[0.0, 0.0, 1.0]])
    t = intersect_ray_surface(np.zeros(3), d, f, 0.0, 10.0, n_samples=2)
    assert abs(t[0] - 3.0) < 1e-9


# --------------------------------------------------------------------------------------------
# triangulation
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(P=vec3, o1=vec3, o2=vec3, k1=st.floats(0.01, 100.0), k2=st.floats(0.01, 100.0))
def test_triangulate_recovers_points(P, o1, o2, k1, k2):
    d1, d2 = (P - o1) * k1, (P - o2) * k2
    n1, n2 = np.linalg.norm(P - o1), np.linalg.norm(P - o2)
    assume(n1 > 0.5 and n2 > 0.5)
    sin = np.linalg.norm(np.cross(P - o1, P - o2)) / (n1 * n2)
    assume(sin > 1e-3)
    X, gap = triangulate_rays(o1, d1[None], o2, d2[None])
    scale = 1.0 + max(np.abs(P).max(), np.abs(o1).max(), np.abs(o2).max())
    assert np.allclose(X[0], P, atol=1e-9 * scale / sin)
    assert gap[0] < 1e-9 * scale / sin


@SETTINGS
@given(
    P=vec3,
    R=rotvec,
    h=st.floats(0.0, 20.0),
    s1=st.floats(0.1, 50.0),
    s2=st.floats(0.1, 50.0),
    theta=st.floats(0.05, np.pi - 0.05),
)
def test_triangulate_skew_rays_gap_and_midpoint(P, R, h, s1, s2, theta):
    n = R[:, 2]
    d1 = R[:, 0]
    d2 = np.cos(theta) * R[:, 0] + np.sin(theta) * R[:, 1]
    p1, p2 = P + 0.5 * h * n, P - 0.5 * h * n
    o1, o2 = p1 - s1 * d1, p2 - s2 * d2
    X, gap = triangulate_rays(o1, d1[None], o2, d2[None])
    assert np.allclose(X[0], P, atol=1e-8 * (1 + np.abs(P).max()) / np.sin(theta))
    assert np.isclose(gap[0], h, atol=1e-9 * (1 + np.abs(P).max()))
    # closest point behind an origin -> NaN
    X, gap = triangulate_rays(p1 + s1 * d1, d1[None], o2, d2[None])
    assert np.all(np.isnan(X)) and np.isnan(gap[0])
    X, gap = triangulate_rays(o1, d1[None], p2 + s2 * d2, d2[None])
    assert np.all(np.isnan(X)) and np.isnan(gap[0])


def test_triangulate_parallel_and_vectorised():
    o1 = np.zeros(3)
    o2 = np.array([5.0, 0.0, 0.0])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [-0.25, 0.0, 1.0], [0.0, 1e-12, 1.0]])
    d2 = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [-0.5, 0.0, 1.0], [0.0, 0.0, 1.0]])
    X, gap = triangulate_rays(o1, d, o2, d2)
    assert np.all(np.isnan(X[[0, 1, 3]])) and np.all(np.isnan(gap[[0, 1, 3]]))
    # third pair: x = -0.25 z and x = 5 - 0.5 z meet at z = 20
    assert np.allclose(X[2], [-5.0, 0.0, 20.0]) and np.isclose(gap[2], 0.0)
    with pytest.raises(ValueError, match="d2"):
        triangulate_rays(o1, d, o2, d2[:2])


def test_points_on_rays():
    o = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    X = points_on_rays(o, d, np.array([2.0, np.nan]))
    assert X[0].tolist() == [3.0, 2.0, 3.0]
    assert np.all(np.isnan(X[1]))
    assert points_on_rays(np.zeros(3), d, 1.5).tolist() == [[1.5, 0.0, 0.0], [0.0, 3.0, 0.0]]


@pytest.mark.parametrize("alpha", [1e-11, -1e-11, 1e-9, -1e-9, 1e-6, -1e-6, 0.999, -0.999])
def test_cone_near_planar_and_near_degenerate_alpha(alpha):
    rng = np.random.default_rng(2)
    R = Rotation.from_rotvec([0.4, 0.1, -0.2]).as_matrix()
    apex = np.array([3.0, -2.0, 1.0])
    g_max = np.sqrt(1 - alpha**2)
    beta = rng.uniform(-0.9, 0.9, 200) * g_max
    r = rng.uniform(5.0, 80.0, 200)
    P = np.array([cone_point(apex, R, alpha, b, rr) for b, rr in zip(beta, r, strict=True)])
    origin = np.array([0.0, 0.0, -5.0])
    d = P - origin
    t = intersect_ray_cone(origin, d, apex, R[:, 0], alpha, front=R[:, 2])
    X = points_on_rays(origin, d, t)
    # each hit is on the cone, and at or before P
    assert np.all(np.isfinite(t))
    assert np.all(t <= 1 + 1e-9)
    np.testing.assert_allclose(cone_residual(X, apex, R[:, 0], alpha), 0.0, atol=1e-9)
    first = t > 1 - 1e-9
    assert first.mean() > 0.5
    np.testing.assert_allclose(X[first], P[first], atol=1e-7)
