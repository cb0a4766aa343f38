"""Tests of endo3d.geometry.epipolar with tiny duck-typed pinhole stand-ins."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from endo3d.geometry.epipolar import (
    dircos_from_proj_tangent,
    epipolar_curve_px,
    epipolar_dircos_of_pixel,
    epipolar_residual,
    epipole_px,
    essential_cam_from_proj,
    proj_tangent_from_dircos,
)

SETTINGS = settings(max_examples=200, deadline=None)


class PinholeCam:
    """Ideal pinhole, optionally with one radial distortion term (project only)."""

    def __init__(self, f: float = 600.0, cx: float = 320.0, cy: float = 240.0, k1: float = 0.0):
        self.f, self.cx, self.cy, self.k1 = f, cx, cy, k1

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.asarray(X, dtype=np.float64)
        valid = X[:, 2] > 0
        z = np.where(valid, X[:, 2], 1.0)
        xy = X[:, :2] / z[:, None]
        xy = xy * (1.0 + self.k1 * np.sum(xy**2, axis=1))[:, None]
        uv = self.f * xy + np.array([self.cx, self.cy])
        uv[~valid] = np.nan
        return uv, valid

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        assert self.k1 == 0.0
        uv = np.asarray(uv, dtype=np.float64)
        r = np.column_stack([(uv - [self.cx, self.cy]) / self.f, np.ones(len(uv))])
        return r / np.linalg.norm(r, axis=1, keepdims=True)


class PointProjector:
    """Point-source projector: X_cam = R X_proj + t; rays (alpha, beta, sqrt(1-a^2-b^2))."""

    def __init__(self, R: np.ndarray, t: np.ndarray):
        self.R_cam_from_proj = np.asarray(R, dtype=np.float64)
        self.t_cam_from_proj = np.asarray(t, dtype=np.float64)

    def rays_cam(self, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
        g = np.sqrt(1.0 - alpha**2 - beta**2)
        return np.column_stack([alpha, beta, g]) @ self.R_cam_from_proj.T

    def dircos_from_cam(self, X: np.ndarray) -> np.ndarray:
        P = (np.asarray(X) - self.t_cam_from_proj) @ self.R_cam_from_proj
        ab = P[:, :2] / np.linalg.norm(P, axis=1, keepdims=True)
        ab[~(P[:, 2] > 0)] = np.nan
        return ab


small = st.floats(-1.0, 1.0)
rot = st.tuples(small, small, small).map(
    lambda v: Rotation.from_rotvec(0.4 * np.array(v)).as_matrix()
)
any_rot = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)).map(
    lambda v: Rotation.from_rotvec(np.array(v)).as_matrix()
)
# projector centre beside the camera (baseline >= 0.5 mm), as at an endoscope tip
centre = (
    st.tuples(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0), st.floats(-3.0, 3.0))
    .map(np.array)
    .filter(lambda t: np.linalg.norm(t) >= 0.5)
)
dircos = st.floats(-0.45, 0.45)


def _polyline_distance(p: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    ab2 = np.sum(ab * ab, axis=1)
    s = np.clip(np.sum((p - a) * ab, axis=1) / np.where(ab2 > 0, ab2, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + s[:, None] * ab - p, axis=1)))


# --------------------------------------------------------------------------------------------
# essential matrix and tangent coordinates
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(R=any_rot, t=centre, seed=st.integers(0, 2**32 - 1))
def test_epipolar_residual_vanishes_for_true_correspondences(R, t, seed):
    rng = np.random.default_rng(seed)
    X_cam = np.column_stack([rng.uniform(-40, 40, (50, 2)), rng.uniform(2, 100, 50)])
    X_proj = (X_cam - t) @ R
    keep = np.abs(X_proj[:, 2]) > 0.5
    assume(keep.sum() >= 5)
    X_cam, X_proj = X_cam[keep], X_proj[keep]
    x_cam = X_cam / X_cam[:, 2:3]
    x_proj = X_proj / X_proj[:, 2:3]
    E = essential_cam_from_proj(R, t)
    res = epipolar_residual(E, x_cam, x_proj)
    scale = np.linalg.norm(t) * np.linalg.norm(x_cam, axis=1) * np.linalg.norm(x_proj, axis=1)
    assert np.all(np.abs(res) < 1e-12 * scale + 1e-12)
    # a wrong correspondence does not satisfy it (generically)
    wrong = epipolar_residual(E, x_cam, np.roll(x_proj, 1, axis=0))
    assert np.max(np.abs(wrong) / scale) > 1e-9 or len(res) < 2
    # an essential matrix has singular values (|t|, |t|, 0)
    sv = np.linalg.svd(E, compute_uv=False)
    np.testing.assert_allclose(sv, [np.linalg.norm(t)] * 2 + [0.0], atol=1e-12 * np.linalg.norm(t))


@SETTINGS
@given(R=any_rot, t=centre, alpha=dircos, beta=dircos, s=st.floats(1.0, 100.0))
def test_epipolar_constraint_through_direction_cosines(R, t, alpha, beta, s):
    proj = PointProjector(R, t)
    X = t + s * proj.rays_cam(np.array([alpha]), np.array([beta]))
    assume(X[0, 2] > 0.5)
    ab = proj.dircos_from_cam(X)
    np.testing.assert_allclose(ab, [[alpha, beta]], atol=1e-12)
    x_proj = proj_tangent_from_dircos(ab[:, 0], ab[:, 1])
    res = epipolar_residual(essential_cam_from_proj(R, t), X / X[:, 2:3], x_proj)
    assert abs(res[0]) < 1e-11 * (1 + np.linalg.norm(t)) * np.linalg.norm(X[0] / X[0, 2]) * 2


@SETTINGS
@given(alpha=st.floats(-0.99, 0.99), beta=st.floats(-0.99, 0.99))
def test_tangent_round_trip(alpha, beta):
    x = proj_tangent_from_dircos(alpha, beta)
    assert x.shape == (1, 3)
    if alpha**2 + beta**2 >= 1.0:
        assert np.all(np.isnan(x))
        return
    g = np.sqrt(1.0 - alpha**2 - beta**2)
    assume(g > 1e-6)
    np.testing.assert_allclose(x[0], [alpha / g, beta / g, 1.0], rtol=1e-12)
    back = dircos_from_proj_tangent(x)
    np.testing.assert_allclose(back[0], [alpha, beta], atol=1e-12)
    # any positive scaling of the homogeneous vector, and the (N, 2) form
    np.testing.assert_allclose(dircos_from_proj_tangent(3.5 * x), back, atol=1e-12)
    np.testing.assert_allclose(dircos_from_proj_tangent(x[:, :2]), back, atol=1e-12)


def test_tangent_vectorised_and_invalid():
    a = np.array([0.0, 0.6, 0.8, 0.3])
    b = np.array([0.0, 0.0, 0.6, -0.4])
    x = proj_tangent_from_dircos(a, b)
    assert x.shape == (4, 3)
    assert np.all(np.isnan(x[2]))  # a^2 + b^2 = 1: no forward ray
    np.testing.assert_allclose(x[[0, 1, 3]], [[0, 0, 1], [0.75, 0, 1], [0.3 / np.sqrt(0.75),
                               -0.4 / np.sqrt(0.75), 1]])
    assert np.all(np.isnan(dircos_from_proj_tangent([[0.1, 0.1, -1.0], [0.1, 0.1, 0.0]])))
    with pytest.raises(ValueError, match="x_proj"):
        dircos_from_proj_tangent(np.ones((2, 4)))
    with pytest.raises(ValueError, match="E"):
        epipolar_residual(np.eye(2), np.ones((1, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError, match="x_proj"):
        epipolar_residual(np.eye(3), np.ones((2, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError, match="t_cam_from_proj"):
        essential_cam_from_proj(np.eye(3), np.ones(2))


# --------------------------------------------------------------------------------------------
# curves in the image and in the pattern
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(R=rot, t=centre, alpha=dircos, beta=dircos, frac=st.floats(0.0, 1.0))
def test_curve_passes_through_projection_of_ray_points(R, t, alpha, beta, frac):
    cam = PinholeCam()
    proj = PointProjector(R, t)
    zmin, zmax = 10.0, 80.0
    d = proj.rays_cam(np.array([alpha]), np.array([beta]))[0]
    assume(d[2] > 0.2)
    z = zmin + frac * (zmax - zmin)
    X = t + (z - t[2]) / d[2] * d
    uv_true = cam.project(X[None])[0][0]

    curve = epipolar_curve_px(cam, proj, alpha, beta, zmin, zmax, n=32)
    assert curve.shape == (32, 2) and np.all(np.isfinite(curve))
    # pinhole: the image of the ray is a straight segment, the point lies on it
    assert _polyline_distance(uv_true, curve) < 1e-7 * (1 + np.abs(uv_true).max())
    # sampling starting at the point's depth hits it exactly
    curve_z = epipolar_curve_px(cam, proj, alpha, beta, z, zmax + 1.0, n=8)
    np.testing.assert_allclose(curve_z[0], uv_true, atol=1e-8)
    # every curve pixel satisfies the epipolar constraint with the ray's tangent coordinates
    x_cam = np.column_stack([(curve - [cam.cx, cam.cy]) / cam.f, np.ones(len(curve))])
    x_proj = np.repeat(proj_tangent_from_dircos(alpha, beta), len(curve), axis=0)
    res = epipolar_residual(essential_cam_from_proj(R, t), x_cam, x_proj)
    assert np.all(np.abs(res) < 1e-9 * (1 + np.linalg.norm(t)))
    # ... and the epipole, when in front of the camera, is on the same line
    e = epipole_px(cam, proj)
    if t[2] > 0.5:
        seg = curve[-1] - curve[0]
        rel = e - curve[0]
        cross = seg[0] * rel[1] - seg[1] * rel[0]
        assert abs(cross) <= 1e-6 * np.linalg.norm(seg) * (1 + np.linalg.norm(rel))
    elif t[2] <= 0:
        assert np.all(np.isnan(e))


@SETTINGS
@given(R=rot, t=centre, alpha=dircos, beta=dircos, frac=st.floats(0.0, 1.0))
def test_distorted_curve_hits_distorted_projections(R, t, alpha, beta, frac):
    cam = PinholeCam(k1=-0.25)
    proj = PointProjector(R, t)
    d = proj.rays_cam(np.array([alpha]), np.array([beta]))[0]
    assume(d[2] > 0.2)
    z = 10.0 + frac * 70.0
    X = t + (z - t[2]) / d[2] * d
    uv_true = cam.project(X[None])[0][0]
    curve = epipolar_curve_px(cam, proj, alpha, beta, z, 90.0, n=16)
    np.testing.assert_allclose(curve[0], uv_true, atol=1e-8)
    zs = np.linspace(z, 90.0, 16)
    Xs = t + ((zs - t[2]) / d[2])[:, None] * d
    np.testing.assert_allclose(curve, cam.project(Xs)[0], atol=1e-8)


def test_distortion_bends_the_curve():
    cam = PinholeCam(k1=-0.25)
    proj = PointProjector(np.eye(3), np.array([8.0, 0.0, 0.0]))
    curve = epipolar_curve_px(cam, proj, -0.3, 0.3, 5.0, 100.0, n=64)
    seg = curve[-1] - curve[0]
    rel = curve - curve[0]
    off_line = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / np.linalg.norm(seg)
    assert off_line.max() > 1.0  # pixels
    straight = epipolar_curve_px(PinholeCam(), proj, -0.3, 0.3, 5.0, 100.0, n=64)
    seg = straight[-1] - straight[0]
    rel = straight - straight[0]
    assert np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]).max() < 1e-6 * np.linalg.norm(seg)


def test_curve_nan_where_the_ray_does_not_reach_the_depth():
    cam = PinholeCam()
    # projector 50 mm ahead of the camera looking back towards it
    R = Rotation.from_rotvec([0.0, np.pi, 0.0]).as_matrix()
    proj = PointProjector(R, np.array([0.0, 0.0, 50.0]))
    curve = epipolar_curve_px(cam, proj, 0.0, 0.0, 10.0, 80.0, n=8)
    z = np.linspace(10.0, 80.0, 8)
    np.testing.assert_array_equal(np.isnan(curve[:, 0]), z >= 50.0)
    # a ray at constant camera depth has no depth parametrisation
    R = Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).as_matrix()
    proj = PointProjector(R, np.array([0.0, 0.0, 20.0]))
    assert np.all(np.isnan(epipolar_curve_px(cam, proj, 0.0, 0.0, 10.0, 80.0, n=4)))
    # a projection the camera reports invalid
    class Picky(PinholeCam):
        def project(self, X):
            uv, ok = super().project(X)
            ok = ok & (X[:, 2] < 30.0)
            return uv, ok

    proj = PointProjector(np.eye(3), np.array([5.0, 0.0, 0.0]))
    curve = epipolar_curve_px(Picky(), proj, 0.0, 0.0, 10.0, 50.0, n=5)
    np.testing.assert_array_equal(np.isnan(curve[:, 1]), [False, False, True, True, True])


def test_curve_bad_depths():
    cam, proj = PinholeCam(), PointProjector(np.eye(3), np.array([5.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="depth_min_mm"):
        epipolar_curve_px(cam, proj, 0.0, 0.0, 0.0, 10.0)
    with pytest.raises(ValueError, match="depth_max_mm"):
        epipolar_curve_px(cam, proj, 0.0, 0.0, 10.0, 10.0)
    with pytest.raises(ValueError, match="n"):
        epipolar_dircos_of_pixel(cam, proj, [1.0, 2.0], 5.0, 10.0, n=1)
    with pytest.raises(ValueError, match="uv"):
        epipolar_dircos_of_pixel(cam, proj, [1.0, 2.0, 3.0], 5.0, 10.0)


def test_epipole():
    cam = PinholeCam()
    e = epipole_px(cam, PointProjector(np.eye(3), np.array([6.0, -3.0, 2.0])))
    np.testing.assert_allclose(e, [320.0 + 600.0 * 3.0, 240.0 - 600.0 * 1.5])
    for tz in (0.0, -1.0):
        e = epipole_px(cam, PointProjector(np.eye(3), np.array([6.0, -3.0, tz])))
        assert e.shape == (2,) and np.all(np.isnan(e))


@SETTINGS
@given(
    R=rot,
    t=centre,
    uv=st.tuples(st.floats(0.0, 640.0), st.floats(0.0, 480.0)).map(np.array),
    frac=st.floats(0.0, 1.0),
)
def test_dircos_of_pixel(R, t, uv, frac):
    cam = PinholeCam()
    proj = PointProjector(R, t)
    zmin, zmax = 10.0, 80.0
    ab = epipolar_dircos_of_pixel(cam, proj, uv, zmin, zmax, n=16)
    assert ab.shape == (16, 2)
    ray = cam.unproject(uv[None])[0]
    zs = np.linspace(zmin, zmax, 16)
    X = (zs / ray[2])[:, None] * ray
    np.testing.assert_allclose(ab, proj.dircos_from_cam(X), atol=1e-12)
    # the pattern-space curve satisfies the epipolar constraint with the pixel
    ok = np.all(np.isfinite(ab), axis=1)
    x_cam = np.repeat((ray / ray[2])[None], ok.sum(), axis=0)
    x_proj = proj_tangent_from_dircos(ab[ok, 0], ab[ok, 1])
    good = np.all(np.isfinite(x_proj), axis=1) & (np.abs(x_proj).max(axis=1) < 1e3)
    res = epipolar_residual(essential_cam_from_proj(R, t), x_cam[good], x_proj[good])
    assert np.all(np.abs(res) < 1e-9 * (1 + np.linalg.norm(t)) * (1 + np.abs(x_proj[good]).max()))
    # round trip: the point at depth z seen from the projector is the first sample
    z = zmin + frac * (zmax - zmin)
    Xz = (z / ray[2]) * ray
    ab_z = epipolar_dircos_of_pixel(cam, proj, uv, z, zmax + 1.0, n=4)
    np.testing.assert_allclose(ab_z[0], proj.dircos_from_cam(Xz[None])[0], atol=1e-12)


@SETTINGS
@given(R=rot, t=centre, alpha=dircos, beta=dircos, k=st.integers(0, 15))
def test_pixel_on_curve_maps_back_to_the_projector_ray(R, t, alpha, beta, k):
    cam = PinholeCam()
    proj = PointProjector(R, t)
    d = proj.rays_cam(np.array([alpha]), np.array([beta]))[0]
    assume(d[2] > 0.2)
    zs = np.linspace(10.0, 80.0, 16)
    curve = epipolar_curve_px(cam, proj, alpha, beta, 10.0, 80.0, n=16)
    ab = epipolar_dircos_of_pixel(cam, proj, curve[k], zs[k], 100.0, n=8)
    np.testing.assert_allclose(ab[0], [alpha, beta], atol=1e-9)


def test_dircos_of_pixel_without_forward_ray():
    class Backwards(PinholeCam):
        def unproject(self, uv):
            return np.array([[0.0, 0.0, -1.0]])

    proj = PointProjector(np.eye(3), np.array([5.0, 0.0, 0.0]))
    ab = epipolar_dircos_of_pixel(Backwards(), proj, [1.0, 2.0], 5.0, 10.0, n=3)
    assert ab.shape == (3, 2) and np.all(np.isnan(ab))
