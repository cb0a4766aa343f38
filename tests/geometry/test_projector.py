"""Projector model: pattern point <-> ray round trips, poses, stripe surfaces."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.geometry.projector import Projector, rotation_from_rotvec, rotvec_from_rotation
from endo3d.geometry.rays import intersect_ray_plane

rotvecs = st.tuples(*[st.floats(-0.6, 0.6)] * 3).map(np.array)
trans = st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-3, 3)).map(np.array)


@settings(max_examples=200, deadline=None)
@given(rv=rotvecs, t=trans, a=st.floats(-0.7, 0.7), b=st.floats(-0.6, 0.6), dist=st.floats(5.0, 80.0))
def test_pattern_point_ray_round_trip(rv, t, a, b, dist):
    """(alpha, beta) -> ray -> a 3D point on it -> (alpha, beta) again."""
    if a * a + b * b >= 0.95:
        return
    proj = Projector.from_rotvec(rv, t)
    d = proj.rays_cam(np.array([a]), np.array([b]))
    assert abs(np.linalg.norm(d) - 1) < 1e-12
    X = proj.centre_cam + dist * d
    ab = proj.dircos_from_cam(X)
    np.testing.assert_allclose(ab[0], [a, b], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(rv=st.tuples(*[st.floats(-3.0, 3.0)] * 3).map(np.array))
def test_rotvec_round_trip(rv):
    if np.linalg.norm(rv) >= np.pi - 1e-3:
        return
    R = rotation_from_rotvec(rv)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_from_rotvec(rotvec_from_rotation(R)), R, atol=1e-9)


def test_rotvec_matches_opencv_rodrigues():
    import cv2
    rng = np.random.default_rng(0)
    for _ in range(20):
        rv = rng.normal(size=3) * 0.8
        R_cv, _ = cv2.Rodrigues(rv)
        np.testing.assert_allclose(rotation_from_rotvec(rv), R_cv, atol=1e-12)
        np.testing.assert_allclose(rotvec_from_rotation(R_cv), rv, atol=1e-9)


def test_points_behind_the_projector_are_nan():
    proj = Projector(np.eye(3), np.array([5.0, 0.0, 0.0]))
    ab = proj.dircos_from_cam(np.array([[5.0, 0.0, -3.0], [5.0, 0.0, 0.0], [6.0, 0.0, 10.0]]))
    assert np.isnan(ab[0]).all() and np.isnan(ab[1]).all() and np.isfinite(ab[2]).all()
    assert np.isnan(proj.rays_cam(np.array([0.9]), np.array([0.9]))).all()


def test_stripe_surface_contains_the_stripe_rays():
    proj = Projector.from_rotvec(np.array([0.02, -0.17, 0.01]), np.array([5.0, 0.3, 0.2]))
    for alpha in (0.0, 0.15, -0.3):
        surf = proj.stripe_surface(alpha)
        betas = np.linspace(-0.5, 0.5, 11)
        d = proj.rays_cam(np.full(11, alpha), betas)
        for s in (10.0, 40.0):
            X = proj.centre_cam + s * d
            np.testing.assert_allclose(surf.residual(X), 0.0, atol=1e-9)
        # a camera ray hits the stripe surface where the projector sees alpha
        t = surf.intersect(np.zeros(3), np.array([[0.1, 0.05, 1.0]]) / np.linalg.norm([0.1, 0.05, 1.0]))
        if np.isfinite(t[0]):
            X = t[0] * np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])
            assert proj.dircos_from_cam(X[None])[0, 0] == pytest.approx(alpha, abs=1e-10)


def test_alpha_zero_stripe_is_a_plane():
    proj = Projector.from_rotvec(np.array([0.0, -0.17, 0.0]), np.array([5.0, 0.0, 0.0]))
    n = proj.R_cam_from_proj[:, 0]
    rays = np.array([[0.0, 0.0, 1.0], [0.1, 0.2, 1.0], [-0.2, -0.1, 1.0]])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    t_cone = proj.stripe_surface(0.0).intersect(np.zeros(3), rays)
    t_plane = intersect_ray_plane(np.zeros(3), rays, n, float(n @ proj.centre_cam))
    np.testing.assert_allclose(t_cone, t_plane, rtol=1e-10)


def test_invalid_pose_is_refused():
    with pytest.raises(ValueError, match="R_cam_from_proj"):
        Projector(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="t_cam_from_proj"):
        Projector(np.eye(3), np.array([np.nan, 0, 0]))
