"""Tests of endo3d.geometry.camera: the OpenCV radial-tangential and fisheye lens models.

Round trips over whole images, property tests over random intrinsics, golden values against
OpenCV, degenerate inputs and constructor validation, and the whole-image helpers.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from endo3d.geometry.camera import N_DIST, Camera

SETTINGS = settings(max_examples=200, deadline=None)

#: Round-trip tolerance for the fixed cameras below; the brief asks for 1e-3 px, the model does ~1e-12.
TIGHT_PX = 1e-6
#: Round-trip tolerance for the property tests (random, sometimes extreme, lenses).
ROUND_TRIP_PX = 1e-3

FISHEYE_140_DIST = (-0.03, 0.01, -0.003, 0.0005)
FISHEYE_120_DIST = (-0.02, 0.005, -0.001, 0.0001)
#: Strong barrel distortion; the radial profile is monotonic up to tan(theta) ~ 1.718 (~59.8 deg).
RADTAN_STRONG_DIST = (-0.3, 0.1, 0.0005, -0.0003, -0.015)
#: Mild distortion whose radial profile is monotonic everywhere.
RADTAN_MILD_DIST = (-0.1, 0.01, 1e-3, -5e-4, 0.0)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def fisheye_profile(theta: float, dist: tuple[float, ...]) -> float:
    k1, k2, k3, k4 = dist
    t2 = theta * theta
    return theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4)


def radtan_profile(r: float, dist: tuple[float, ...]) -> float:
    k1, k2, _, _, k3 = dist
    r2 = r * r
    return r * (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3)


def fisheye_with_fov(fov_deg: float, dist, width: int = 1920, height: int = 1080) -> Camera:
    """A centred fisheye whose image corners lie at fov_deg / 2 off-axis."""
    half_diag = math.hypot(width / 2, height / 2)
    f = half_diag / fisheye_profile(math.radians(fov_deg / 2), dist)
    return Camera("fisheye", width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, dist)


def radtan_with_fov(fov_deg: float, dist, width: int = 1920, height: int = 1080) -> Camera:
    """A centred radtan camera whose image corners lie (up to the tangential terms) at fov_deg / 2."""
    half_diag = math.hypot(width / 2, height / 2)
    f = half_diag / radtan_profile(math.tan(math.radians(fov_deg / 2)), dist)
    return Camera("radtan", width, height, f, f, width / 2 - 0.5, height / 2 - 0.5, dist)


FISHEYE_140 = fisheye_with_fov(140.0, FISHEYE_140_DIST)
FISHEYE_120 = fisheye_with_fov(120.0, FISHEYE_120_DIST)
RADTAN_115 = radtan_with_fov(115.0, RADTAN_STRONG_DIST)
RADTAN_MILD = Camera("radtan", 1280, 720, 600.0, 605.0, 641.0, 358.0, RADTAN_MILD_DIST)
#: A fisheye seeing more than 180 degrees: its corners are 100 degrees off-axis.
FISHEYE_200 = fisheye_with_fov(200.0, FISHEYE_140_DIST, 640, 480)

ROUND_TRIP_CAMERAS = {
    "fisheye-140": FISHEYE_140,
    "fisheye-120": FISHEYE_120,
    "radtan-115": RADTAN_115,
    "radtan-mild": RADTAN_MILD,
    "fisheye-200": FISHEYE_200,
}


def image_points(cam: Camera, step: int) -> np.ndarray:
    """A dense grid of pixel centres (every ``step``-th), the whole border row/column of pixel
    centres, the four corner pixels and the four outer corners of the image (pixel edges)."""
    w, h = cam.width, cam.height
    v, u = np.mgrid[0:h:step, 0:w:step]
    grid = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    us, vs = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    border = np.concatenate([
        np.column_stack([us, np.zeros(w)]), np.column_stack([us, np.full(w, h - 1.0)]),
        np.column_stack([np.zeros(h), vs]), np.column_stack([np.full(h, w - 1.0), vs]),
    ])
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1],
                        [-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]], float)
    return np.concatenate([grid, border, corners])


def directions(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit vectors at field angle theta (from +z) and azimuth phi."""
    s = np.sin(theta)
    return np.column_stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)])


def field_angle_of_image(cam: Camera) -> float:
    """Largest field angle (rad) seen at the image's outer corners."""
    w, h = cam.width, cam.height
    rays = cam.unproject(np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]]))
    return float(np.max(np.arccos(np.clip(rays[:, 2], -1.0, 1.0))))


def round_trip_px(cam: Camera, uv: np.ndarray) -> np.ndarray:
    rays = cam.unproject(uv)
    assert np.all(np.isfinite(rays)), "unproject returned NaN inside the image"
    uv2, ok = cam.project(rays)
    assert ok.all()
    return np.linalg.norm(uv2 - uv, axis=1)


# --------------------------------------------------------------------------------------------
# 1. round trips over the whole image
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(ROUND_TRIP_CAMERAS))
def test_round_trip_over_whole_image(name):
    cam = ROUND_TRIP_CAMERAS[name]
    uv = image_points(cam, step=3)
    err = round_trip_px(cam, uv)
    assert err.max() < TIGHT_PX, f"{name}: worst round trip {err.max():.3g} px at {uv[np.argmax(err)]}"


@pytest.mark.parametrize("name", list(ROUND_TRIP_CAMERAS))
def test_unproject_returns_unit_rays_in_front_of_the_lens_where_expected(name):
    cam = ROUND_TRIP_CAMERAS[name]
    rays = cam.unproject(image_points(cam, step=17))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    if cam.model == "radtan":
        assert np.all(rays[:, 2] > 0)
    # the principal point looks straight ahead
    np.testing.assert_allclose(cam.unproject(np.array([[cam.cx, cam.cy]]))[0], [0.0, 0.0, 1.0], atol=1e-15)


@pytest.mark.parametrize("name", list(ROUND_TRIP_CAMERAS))
def test_unproject_of_project_recovers_the_direction(name):
    cam = ROUND_TRIP_CAMERAS[name]
    rng = np.random.default_rng(7)
    n = 5000
    theta = rng.uniform(0.0, field_angle_of_image(cam), n)
    theta[:3] = [0.0, 1e-9, field_angle_of_image(cam) * 0.999]
    X = directions(theta, rng.uniform(0.0, 2 * np.pi, n)) * rng.uniform(0.1, 500.0, (n, 1))
    uv, ok = cam.project(X)
    assert ok.all()
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays, X / np.linalg.norm(X, axis=1, keepdims=True), rtol=0, atol=1e-11)


def test_diagonal_fov_of_the_test_cameras():
    assert math.degrees(FISHEYE_140.diagonal_fov_rad()) == pytest.approx(140.0, abs=1.0)
    assert math.degrees(FISHEYE_120.diagonal_fov_rad()) == pytest.approx(120.0, abs=1.0)
    assert math.degrees(RADTAN_115.diagonal_fov_rad()) == pytest.approx(115.0, abs=1.0)
    # the 140-degree lens really is a wide one: its focal length is far below a pinhole's
    pinhole_f = math.hypot(960, 540) / math.tan(math.radians(70.0))
    assert FISHEYE_140.fx > pinhole_f
    assert 900 < FISHEYE_140.fx < 960


def test_fisheye_sees_behind_the_image_plane():
    """A fisheye of more than 180 degrees images points with z < 0 and lifts its corners to them."""
    diagonal = math.atan2(240.0, 320.0)
    X = directions(np.radians([92.0, 99.0, 99.9]), np.array([diagonal, np.pi + diagonal, -diagonal])) * 7.0
    assert np.all(X[:, 2] < 0)
    uv, ok = FISHEYE_200.project(X)
    assert ok.all() and FISHEYE_200.in_image(uv).all()
    np.testing.assert_allclose(FISHEYE_200.unproject(uv), X / np.linalg.norm(X, axis=1, keepdims=True),
                               atol=1e-12)
    corner = FISHEYE_200.unproject(np.array([[-0.5, -0.5]]))[0]
    assert math.degrees(math.acos(corner[2])) == pytest.approx(100.0, abs=1e-9)
    assert math.degrees(FISHEYE_200.diagonal_fov_rad()) == pytest.approx(200.0, abs=1e-9)


# --------------------------------------------------------------------------------------------
# 2. property tests over random intrinsics
# --------------------------------------------------------------------------------------------

SIZES = [(640, 480), (400, 400), (1280, 720), (1920, 1080), (320, 240)]


@st.composite
def cameras(draw, model: str) -> Camera:
    width, height = draw(st.sampled_from(SIZES))
    fx = draw(st.floats(200.0, 2000.0))
    fy = fx * draw(st.floats(0.97, 1.03))
    cx = (width - 1) / 2 + draw(st.floats(-0.05, 0.05)) * width
    cy = (height - 1) / 2 + draw(st.floats(-0.05, 0.05)) * height
    if model == "radtan":
        dist = (draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.01, 0.01)),
                draw(st.floats(-0.01, 0.01)), draw(st.floats(-0.1, 0.1)))
    else:
        dist = (draw(st.floats(-0.1, 0.1)), draw(st.floats(-0.05, 0.05)), draw(st.floats(-0.01, 0.01)),
                draw(st.floats(-0.005, 0.005)))
    try:
        cam = Camera(model, width, height, fx, fy, cx, cy, dist)
    except ValueError:
        assume(False)
    return cam


unit = st.floats(0.0, 1.0)
pixel_fractions = st.lists(st.tuples(unit, unit), min_size=1, max_size=30)


def pixels_from_fractions(cam: Camera, fractions) -> np.ndarray:
    f = np.array(fractions, dtype=np.float64)
    uv = np.column_stack([-0.5 + f[:, 0] * cam.width, -0.5 + f[:, 1] * cam.height])
    corners = np.array([[-0.5, -0.5], [cam.width - 0.5, -0.5], [-0.5, cam.height - 0.5],
                        [cam.width - 0.5, cam.height - 0.5]])
    return np.concatenate([uv, corners])


@SETTINGS
@given(cam=cameras("radtan"), fractions=pixel_fractions)
def test_property_radtan_pixel_round_trip(cam, fractions):
    uv = pixels_from_fractions(cam, fractions)
    assert round_trip_px(cam, uv).max() < ROUND_TRIP_PX


@SETTINGS
@given(cam=cameras("fisheye"), fractions=pixel_fractions)
def test_property_fisheye_pixel_round_trip(cam, fractions):
    uv = pixels_from_fractions(cam, fractions)
    assert round_trip_px(cam, uv).max() < ROUND_TRIP_PX


angles = st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 2 * np.pi)), min_size=1, max_size=30)


@SETTINGS
@given(cam=cameras("fisheye"), angles=angles, depth=st.floats(0.01, 1e4))
def test_property_fisheye_direction_round_trip(cam, angles, depth):
    """Every direction the fisheye declares valid (up to the fold of its polynomial, possibly beyond
    90 degrees and beyond the image) comes back from unproject(project(X))."""
    a = np.array(angles)
    X = directions(0.999 * math.pi * a[:, 0], a[:, 1]) * depth
    uv, ok = cam.project(X)
    assume(ok.any())
    X, uv = X[ok], uv[ok]
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays, X / depth, rtol=0, atol=1e-8)
    uv2, ok2 = cam.project(rays)
    assert ok2.all()
    assert np.abs(uv2 - uv).max() < ROUND_TRIP_PX


@SETTINGS
@given(cam=cameras("radtan"), angles=angles, depth=st.floats(0.01, 1e4))
def test_property_radtan_direction_round_trip(cam, angles, depth):
    """Directions within the image's field of view come back from unproject(project(X))."""
    a = np.array(angles)
    X = directions(field_angle_of_image(cam) * a[:, 0], a[:, 1]) * depth
    uv, ok = cam.project(X)
    assert ok.all()
    inside = cam.in_image(uv)
    assume(inside.any())
    X, uv = X[inside], uv[inside]
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays, X / depth, rtol=0, atol=1e-8)
    uv2, _ = cam.project(rays)
    assert np.abs(uv2 - uv).max() < ROUND_TRIP_PX


@SETTINGS
@given(cam=cameras("radtan"), fractions=pixel_fractions)
def test_property_distort_inverts_undistort_points(cam, fractions):
    uv = pixels_from_fractions(cam, fractions)
    xy = cam.undistort_points(uv)
    d = cam.distort(xy)
    uv2 = np.column_stack([cam.fx * d[:, 0] + cam.cx, cam.fy * d[:, 1] + cam.cy])
    assert np.abs(uv2 - uv).max() < ROUND_TRIP_PX


# --------------------------------------------------------------------------------------------
# 3. golden values against OpenCV
# --------------------------------------------------------------------------------------------


def random_points(max_angle_deg: float, n: int = 500, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    theta = np.radians(np.linspace(0.0, max_angle_deg, n))
    return directions(theta, rng.uniform(0, 2 * np.pi, n)) * rng.uniform(1.0, 200.0, (n, 1))


@pytest.mark.parametrize(("cam", "max_angle"), [(RADTAN_115, 59.0), (RADTAN_MILD, 75.0)],
                         ids=["radtan-115", "radtan-mild"])
def test_project_matches_cv2_projectPoints(cam, max_angle):
    X = random_points(max_angle)
    uv, ok = cam.project(X)
    assert ok.all()
    ref, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), rtol=0, atol=1e-6)


@pytest.mark.parametrize("cam", [FISHEYE_140, FISHEYE_120], ids=["fisheye-140", "fisheye-120"])
def test_project_matches_cv2_fisheye_projectPoints(cam):
    X = random_points(89.0)  # OpenCV's fisheye divides by z, so stay in front of the lens
    uv, ok = cam.project(X)
    assert ok.all()
    ref, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), rtol=0, atol=1e-6)
    # and distort() agrees with OpenCV's own distortPoints on the normalised coordinates
    xy = X[:, :2] / X[:, 2:]
    ref_d = cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), cam.K, cam.D).reshape(-1, 2)
    d = cam.distort(xy)
    np.testing.assert_allclose(np.column_stack([cam.fx * d[:, 0] + cam.cx, cam.fy * d[:, 1] + cam.cy]),
                               ref_d, rtol=0, atol=1e-6)


_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-15)


def cv_undistort_radtan(uv: np.ndarray, cam: Camera) -> tuple[np.ndarray, bool]:
    """OpenCV's undistortPoints with many iterations; (xy, converged_settings_used)."""
    src = uv.reshape(-1, 1, 2)
    if hasattr(cv2, "undistortPointsIter"):
        return cv2.undistortPointsIter(src, cam.K, cam.D, None, None, _CRITERIA).reshape(-1, 2), True
    try:
        return cv2.undistortPoints(src, cam.K, cam.D, criteria=_CRITERIA).reshape(-1, 2), True
    except (cv2.error, TypeError):
        return cv2.undistortPoints(src, cam.K, cam.D).reshape(-1, 2), False


@pytest.mark.parametrize(("cam", "max_angle"), [(RADTAN_115, 57.0), (RADTAN_MILD, 79.0)],
                         ids=["radtan-115", "radtan-mild"])
def test_undistort_points_matches_cv2_undistortPoints(cam, max_angle):
    X = random_points(max_angle)
    uv, _ = cam.project(X)
    ref, iterated = cv_undistort_radtan(uv, cam)
    mine = cam.undistort_points(uv)
    np.testing.assert_allclose(mine, X[:, :2] / X[:, 2:], rtol=0, atol=1e-12)
    if iterated:
        err_px = np.abs(mine - ref).max() * cam.fx
        assert err_px < 1e-6
    else:  # OpenCV's default 5 fixed-point iterations only converge at moderate field angles
        Xm = random_points(30.0)
        uvm, _ = RADTAN_MILD.project(Xm)
        refm, _ = cv_undistort_radtan(uvm, RADTAN_MILD)
        assert np.abs(RADTAN_MILD.undistort_points(uvm) - refm).max() * RADTAN_MILD.fx < 1e-3


@pytest.mark.parametrize("cam", [FISHEYE_140, FISHEYE_120], ids=["fisheye-140", "fisheye-120"])
def test_undistort_points_matches_cv2_fisheye_undistortPoints(cam):
    X = random_points(79.0)
    uv, _ = cam.project(X)
    src = uv.reshape(-1, 1, 2)
    try:
        ref = cv2.fisheye.undistortPoints(src, cam.K, cam.D, criteria=_CRITERIA)
    except (cv2.error, TypeError):  # OpenCV before 4.6 has no criteria argument here
        ref = cv2.fisheye.undistortPoints(src, cam.K, cam.D)
    ref = ref.reshape(-1, 2)
    mine = cam.undistort_points(uv)
    np.testing.assert_allclose(mine, X[:, :2] / X[:, 2:], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mine, ref, rtol=1e-9, atol=1e-9)


def test_undistort_points_is_nan_at_and_beyond_90_degrees():
    X = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -0.3], [0.3, 0.2, 1.0]])
    uv, ok = FISHEYE_200.project(X)
    assert ok.all()
    xy = FISHEYE_200.undistort_points(uv)
    assert np.isnan(xy[:2]).all()
    np.testing.assert_allclose(xy[2], [0.3, 0.2], atol=1e-12)


# --------------------------------------------------------------------------------------------
# 4. degenerate inputs and validation
# --------------------------------------------------------------------------------------------


def test_points_behind_a_radtan_camera_are_invalid():
    X = np.array([[0.0, 0.0, -1.0], [1.0, 2.0, -0.001], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.1, 1.0]])
    uv, ok = RADTAN_MILD.project(X)
    assert ok.tolist() == [False, False, False, False, True]
    assert np.isnan(uv[:4]).all()
    assert np.isfinite(uv[4]).all()


def test_radtan_points_beyond_the_monotonic_range_are_invalid():
    # RADTAN_STRONG_DIST folds at tan(theta) ~ 1.718
    X = np.array([[1.70, 0.0, 1.0], [1.75, 0.0, 1.0], [0.0, 5.0, 1.0]])
    _, ok = RADTAN_115.project(X)
    assert ok.tolist() == [True, False, False]


def test_fisheye_points_beyond_the_monotonic_range_are_invalid():
    # theta - 0.1 theta^3 increases up to theta = sqrt(1/0.3) = 1.8257 rad (104.6 degrees)
    cam = Camera("fisheye", 640, 480, 400.0, 400.0, 319.5, 239.5, (-0.1, 0.0, 0.0, 0.0))
    fold = math.sqrt(1 / 0.3)
    theta = np.array([0.5, fold - 1e-3, fold + 1e-3, 2.5, math.pi])
    uv, ok = cam.project(directions(theta, np.full(theta.size, 0.7)))
    assert ok.tolist() == [True, True, False, False, False]
    assert np.isnan(uv[~ok]).all()
    # the point straight behind and the centre of projection are never valid
    uv, ok = FISHEYE_140.project(np.array([[0.0, 0.0, -5.0], [0.0, 0.0, 0.0]]))
    assert not ok.any() and np.isnan(uv).all()


def test_fisheye_with_fold_unprojects_up_to_the_fold_only():
    cam = Camera("fisheye", 640, 480, 400.0, 400.0, 319.5, 239.5, (-0.1, 0.0, 0.0, 0.0))
    fold = math.sqrt(1 / 0.3)
    rd_max = fold - 0.1 * fold**3  # the largest distorted radius the lens produces
    uv = np.array([[319.5 + 400.0 * (rd_max - 1e-3), 239.5], [319.5 + 400.0 * (rd_max + 1e-3), 239.5]])
    rays = cam.unproject(uv)
    assert np.isfinite(rays[0]).all() and np.isnan(rays[1]).all()


@pytest.mark.parametrize("cam", [RADTAN_115, FISHEYE_140, RADTAN_MILD], ids=["radtan-115", "fisheye-140", "mild"])
def test_unproject_far_outside_the_lens_domain_is_nan(cam):
    uv = np.array([[1e12, 1e12], [-1e12, 20.0], [np.nan, 10.0], [np.inf, 0.0], [cam.cx, cam.cy]])
    rays = cam.unproject(uv)
    assert np.isnan(rays[:4]).all()
    if cam is not RADTAN_MILD:  # a monotonic radtan lens reaches almost 90 degrees (~1e9 px here)
        assert np.isnan(cam.unproject(np.array([[1e6, 1e6], [-3e5, 20.0]]))).all()
    assert np.isfinite(rays[4]).all()
    assert np.isnan(cam.undistort_points(uv[:1])).all()


BASE = dict(model="radtan", width=640, height=480, fx=500.0, fy=500.0, cx=319.5, cy=239.5,
            dist=(-0.1, 0.01, 0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"width": 0}, "width"),
        ({"width": -640}, "width"),
        ({"height": 0}, "height"),
        ({"fx": 0.0}, "fx"),
        ({"fx": -500.0}, "fx"),
        ({"fx": float("nan")}, "fx"),
        ({"fx": float("inf")}, "fx"),
        ({"fy": 0.0}, "fy"),
        ({"cx": -1.0}, "cx"),
        ({"cx": 640.0}, "cx"),
        ({"cx": float("nan")}, "cx"),
        ({"cy": -0.5}, "cy"),
        ({"cy": 479.5}, "cy"),
        ({"dist": (0.1, 0.0, 0.0, 0.0)}, "dist"),
        ({"dist": (0.1,) * 6}, "dist"),
        ({"model": "fisheye"}, "dist"),  # 5 coefficients for a 4-coefficient model
        ({"model": "pinhole"}, "model"),
    ],
)
def test_constructor_names_the_invalid_field(changes, field):
    with pytest.raises(ValueError, match=rf"^{field}:"):
        Camera(**{**BASE, **changes})


def test_constructor_defaults_and_normalises_fields():
    cam = Camera("fisheye", 640, 480, 300, 300, 320, 240)
    assert cam.dist == (0.0,) * 4 and isinstance(cam.fx, float) and isinstance(cam.width, int)
    cam = Camera("radtan", np.int64(640), 480, np.float32(500), 500.0, 320, 240, np.array([0.1, 0, 0, 0, 0]))
    assert type(cam.width) is int and type(cam.fx) is float and cam.dist == (0.1, 0.0, 0.0, 0.0, 0.0)
    assert len(cam.dist) == N_DIST["radtan"]


@pytest.mark.parametrize(
    "kwargs",
    [
        # strong barrel distortion on a 150-degree image: the polynomial folds at ~60 degrees
        dict(width=1920, height=1080, fx=600.0, fy=600.0, cx=959.5, cy=539.5, dist=RADTAN_STRONG_DIST),
        # a distortion-free "pinhole" whose corners would need 179.9 degrees
        dict(width=640, height=480, fx=0.2, fy=0.2, cx=319.5, cy=239.5, dist=(0.0,) * 5),
        # tangential terms that fold the lens where its radial profile is almost flat
        dict(width=640, height=480, fx=271.518, fy=279.059, cx=324.139, cy=254.978,
             dist=(-0.43539, 0.092472, -0.0038246, 0.0038856, -0.0032655)),
        # tangential terms that push the image corner past the fold of the radial profile
        dict(width=1920, height=1080, fx=607.152, fy=631.538, cx=1019.96, cy=549.727,
             dist=(0.44291, -0.045034, 0.0085854, 0.00012525, -0.045289)),
    ],
    ids=["barrel-150deg", "pinhole-180deg", "tangential-flat", "tangential-corner"],
)
def test_radtan_lens_that_folds_inside_the_image_is_rejected(kwargs):
    with pytest.raises(ValueError, match=r"^dist:") as info:
        Camera("radtan", **kwargs)
    assert "fisheye" in str(info.value)


def test_the_same_wide_field_is_fine_with_a_fisheye():
    cam = Camera("fisheye", 1920, 1080, 600.0, 600.0, 959.5, 539.5, FISHEYE_140_DIST)
    assert math.degrees(cam.diagonal_fov_rad()) > 150


def test_fisheye_that_folds_inside_the_image_is_rejected():
    with pytest.raises(ValueError, match=r"^dist:.*field angle"):
        Camera("fisheye", 640, 480, 250.0, 250.0, 319.5, 239.5, (-0.1, 0.0, 0.0, 0.0))


# --------------------------------------------------------------------------------------------
# 5. with_size, from_opencv, K, D, distort
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cam", [FISHEYE_140, RADTAN_115], ids=["fisheye-140", "radtan-115"])
def test_with_size_maps_rays_to_scaled_pixels(cam):
    small = cam.with_size(960, 540)
    assert small.size == (960, 540) and small.shape == (540, 960)
    assert small.dist == cam.dist and small.model == cam.model
    rays = cam.unproject(image_points(cam, step=41))
    uv, ok = cam.project(rays)
    uv_s, ok_s = small.project(rays)
    assert ok.all() and ok_s.all()
    np.testing.assert_allclose(uv_s, (uv + 0.5) / 2 - 0.5, rtol=0, atol=1e-9)
    # same field of view, and the outer corners of both images are the same rays
    assert small.diagonal_fov_rad() == pytest.approx(cam.diagonal_fov_rad(), abs=1e-12)
    np.testing.assert_allclose(small.unproject(np.array([[-0.5, -0.5], [959.5, 539.5]])),
                               cam.unproject(np.array([[-0.5, -0.5], [1919.5, 1079.5]])), atol=1e-12)
    assert cam.with_size(cam.width, cam.height) == cam


def test_with_size_non_uniform_scale():
    cam = RADTAN_MILD.with_size(640, 480)  # 1280x720 -> 640x480: x halves, y scales by 2/3
    X = random_points(40.0, n=50)
    uv, _ = RADTAN_MILD.project(X)
    uv_s, _ = cam.project(X)
    np.testing.assert_allclose(uv_s[:, 0], (uv[:, 0] + 0.5) * 0.5 - 0.5, atol=1e-9)
    np.testing.assert_allclose(uv_s[:, 1], (uv[:, 1] + 0.5) * (480 / 720) - 0.5, atol=1e-9)


@pytest.mark.parametrize("cam", [FISHEYE_140, RADTAN_115, RADTAN_MILD], ids=["fisheye", "radtan", "mild"])
def test_K_D_and_from_opencv_round_trip(cam):
    K, D = cam.K, cam.D
    assert K.shape == (3, 3) and K.dtype == np.float64
    assert D.shape == (N_DIST[cam.model],) and D.dtype == np.float64
    np.testing.assert_array_equal(K, [[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    assert Camera.from_opencv(cam.model, K, D, cam.size) == cam
    assert Camera.from_opencv(cam.model, K, D.reshape(1, -1), cam.size) == cam  # OpenCV's (1, n)


def test_from_opencv_pads_and_checks_radtan_coefficients():
    K = RADTAN_MILD.K
    cam = Camera.from_opencv("radtan", K, np.array([[-0.1, 0.01, 1e-3, -5e-4]]), RADTAN_MILD.size)
    assert cam == RADTAN_MILD
    # CALIB_RATIONAL_MODEL returns 8 coefficients: zeros beyond k3 are fine, others are not
    D8 = np.concatenate([RADTAN_MILD.D, np.zeros(3)])
    assert Camera.from_opencv("radtan", K, D8, RADTAN_MILD.size) == RADTAN_MILD
    D8[5] = 0.01
    with pytest.raises(ValueError, match=r"^D:"):
        Camera.from_opencv("radtan", K, D8, RADTAN_MILD.size)
    with pytest.raises(ValueError, match=r"^dist:"):
        Camera.from_opencv("fisheye", K, np.zeros(3), RADTAN_MILD.size)
    with pytest.raises(ValueError, match=r"^model:"):
        Camera.from_opencv("pinhole", K, np.zeros(5), RADTAN_MILD.size)


@pytest.mark.parametrize("cam", [FISHEYE_140, RADTAN_115], ids=["fisheye", "radtan"])
def test_distort_is_project_in_normalised_coordinates(cam):
    X = random_points(57.0, n=200)
    d = cam.distort(X[:, :2] / X[:, 2:])
    uv, _ = cam.project(X)
    np.testing.assert_allclose(np.column_stack([cam.fx * d[:, 0] + cam.cx, cam.fy * d[:, 1] + cam.cy]), uv,
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(cam.distort(np.zeros((1, 2))), [[0.0, 0.0]])


def test_in_image():
    cam = Camera("radtan", 4, 3, 2.0, 2.0, 1.5, 1.0)
    uv = np.array([[-0.5, -0.5], [3.5, 2.5], [-0.51, 0.0], [0.0, 2.51], [1.0, 1.0]])
    assert cam.in_image(uv).tolist() == [True, True, False, False, True]
    assert cam.in_image(uv, margin_px=0.6).tolist() == [False, False, False, False, True]


# --------------------------------------------------------------------------------------------
# 6. undistort_maps
# --------------------------------------------------------------------------------------------

SOURCE = fisheye_with_fov(140.0, FISHEYE_140_DIST, 800, 600)
TARGET = Camera("radtan", 320, 240, 160.0, 160.0, 159.5, 119.5)  # a pinhole of ~102 degrees diagonal


def test_undistort_maps_are_the_projection_of_the_target_rays():
    map_u, map_v = SOURCE.undistort_maps(TARGET)
    assert map_u.shape == map_v.shape == TARGET.shape
    assert map_u.dtype == map_v.dtype == np.float32
    uv, ok = SOURCE.project(TARGET.unproject(TARGET.pixel_grid()))
    assert ok.all()
    np.testing.assert_allclose(map_u.ravel(), uv[:, 0], rtol=0, atol=1e-3)
    np.testing.assert_allclose(map_v.ravel(), uv[:, 1], rtol=0, atol=1e-3)
    assert SOURCE.in_image(uv).all()


def test_undistort_maps_mark_unseen_pixels():
    narrow = Camera("fisheye", 64, 48, 40.0, 40.0, 31.5, 23.5, (-0.1, 0.0, 0.0, 0.0))  # folds at 104.6 deg
    wide = fisheye_with_fov(300.0, (0.0,) * 4, 64, 48)
    map_u, map_v = narrow.undistort_maps(wide)
    assert np.isfinite(map_u).all() and np.isfinite(map_v).all()
    unseen = map_u == -1.0
    assert unseen.any() and not unseen.all()
    np.testing.assert_array_equal(map_v[unseen], -1.0)
    assert not unseen[24, 32]  # the centre is always seen


def test_undistort_maps_remap_puts_dots_where_the_pinhole_sees_them():
    """Render dots in the distorted fisheye image, remap to the pinhole: blob centroids match."""
    sigma = 2.0  # target pixels
    dots = np.array([[u, v] for u in (40.0, 100.3, 159.5, 221.7, 280.0) for v in (30.0, 80.6, 119.5, 170.2, 210.0)])
    # the scene: Gaussian dots on the target's image plane; each source pixel sees the scene point on its ray
    rays = SOURCE.pixel_rays.reshape(-1, 3)
    q = np.column_stack([TARGET.fx * rays[:, 0] / rays[:, 2] + TARGET.cx,
                         TARGET.fy * rays[:, 1] / rays[:, 2] + TARGET.cy])
    image = np.zeros(q.shape[0])
    for p in dots:
        image += np.exp(-np.sum((q - p) ** 2, axis=1) / (2 * sigma**2))
    image = image.reshape(SOURCE.shape).astype(np.float32)

    map_u, map_v = SOURCE.undistort_maps(TARGET)
    out = cv2.remap(image, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    v, u = np.mgrid[0:TARGET.height, 0:TARGET.width]
    for p in dots:
        win = (np.abs(u - p[0]) <= 4 * sigma) & (np.abs(v - p[1]) <= 4 * sigma)
        w = out[win].astype(np.float64)
        centroid = np.array([np.sum(w * u[win]), np.sum(w * v[win])]) / np.sum(w)
        assert np.linalg.norm(centroid - p) < 0.05, (p, centroid)


# --------------------------------------------------------------------------------------------
# 7. pixel_grid and pixel_rays
# --------------------------------------------------------------------------------------------


def test_pixel_grid_is_row_major():
    cam = Camera("radtan", 5, 3, 4.0, 4.0, 2.0, 1.0)
    g = cam.pixel_grid()
    assert g.shape == (15, 2) and g.dtype == np.float64
    k = np.arange(15)
    np.testing.assert_array_equal(g[:, 0], k % 5)
    np.testing.assert_array_equal(g[:, 1], k // 5)


@pytest.mark.parametrize("cam", [SOURCE, TARGET, fisheye_with_fov(200.0, FISHEYE_140_DIST, 61, 47)],
                         ids=["fisheye", "pinhole", "fisheye-200-odd-size"])
def test_pixel_rays(cam):
    rays = cam.pixel_rays
    assert rays.shape == (cam.height, cam.width, 3) and rays.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    assert not rays.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        rays[0, 0, 0] = 1.0
    assert cam.pixel_rays is rays  # computed once
    # row-major: pixel_rays.reshape(-1, 3)[k] is the ray of pixel_grid()[k], and rays[v, u] is pixel (u, v)
    np.testing.assert_array_equal(rays.reshape(-1, 3), cam.unproject(cam.pixel_grid()))
    for u, v in [(0, 0), (cam.width - 1, 0), (0, cam.height - 1), (cam.width - 1, cam.height - 1), (7, 3)]:
        uv, ok = cam.project(rays[v, u][None])
        assert ok[0]
        np.testing.assert_allclose(uv[0], [u, v], atol=1e-9)


def test_rays_at_interpolates_the_per_pixel_rays():
    cam = fisheye_with_fov(120.0, FISHEYE_120_DIST, 160, 90)
    rng = np.random.default_rng(11)
    uv = np.c_[rng.uniform(-0.5, 159.5, 400), rng.uniform(-0.5, 89.5, 400)]
    uv[:3] = [[0.0, 0.0], [159.0, 89.0], [-0.4, 40.0]]  # the last centre, and the outer half pixel
    uv[3] = np.nan
    rays = cam.rays_at(uv)
    ref = cam.unproject(uv)
    assert np.all(np.isnan(rays[3]))
    good = np.isfinite(uv).all(axis=1)
    np.testing.assert_allclose(np.linalg.norm(rays[good], axis=1), 1.0, atol=1e-12)
    # bilinear between pixel centres: the rays' curvature across one pixel, ~1e-6 rad at this size
    assert np.degrees(np.arccos(np.clip((rays[good] * ref[good]).sum(axis=1), -1, 1))).max() < 1e-3
    # the grid of step 1 is the per-pixel table itself (no second copy), nodes at every centre
    grid, nu, nv = cam.ray_grid(1)
    assert grid is cam.pixel_rays and not grid.flags.writeable
    np.testing.assert_array_equal(nu, np.arange(160.0))
    np.testing.assert_array_equal(nv, np.arange(90.0))


@pytest.mark.parametrize("grid_px", [2, 4, 7])
def test_rays_at_on_a_coarser_grid(grid_px):
    cam = fisheye_with_fov(120.0, FISHEYE_120_DIST, 160, 90)
    rng = np.random.default_rng(12)
    uv = np.c_[rng.uniform(-0.5, 159.5, 400), rng.uniform(-0.5, 89.5, 400)]
    uv[:4] = [[0.0, 0.0], [159.0, 89.0], [-0.4, 40.0], [159.3, 89.4]]  # the grid's corners and beyond
    uv[4] = np.nan
    rays = cam.rays_at(uv, grid_px)
    ref = cam.unproject(uv)
    assert np.all(np.isnan(rays[4]))
    good = np.isfinite(uv).all(axis=1)
    np.testing.assert_allclose(np.linalg.norm(rays[good], axis=1), 1.0, atol=1e-12)
    # exact at the nodes and beyond them (the lens inverted there)
    np.testing.assert_allclose(rays[:4], ref[:4], atol=1e-12)
    # bilinear across grid_px pixels: the error grows with the square of the step
    err = np.arccos(np.clip((rays[good] * ref[good]).sum(axis=1), -1, 1))
    assert err.max() < 2e-5 * grid_px ** 2
    # the grid is computed once, read-only
    assert cam.ray_grid(grid_px)[0] is cam.ray_grid(grid_px)[0]
    assert not cam.ray_grid(grid_px)[0].flags.writeable


# --------------------------------------------------------------------------------------------
# 8. image circles (circular fisheyes): the lens images a disc inside the frame
# --------------------------------------------------------------------------------------------

#: 220 degrees across a circle of 370 px in a 1032x778 frame; the frame's corners need 3.35 rad.
CIRCLE = (515.5, 388.5, 370.0)


def test_circular_fisheye_is_checked_inside_its_circle_only():
    with pytest.raises(ValueError, match=r"^dist:.*the corners need"):
        Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4)
    cam = Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4, CIRCLE)
    assert cam.circle == CIRCLE
    # the rim round-trips; the frame's corners lie beyond the model's fold: no ray
    phi = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    rim = np.column_stack([515.5 + 369.9 * np.cos(phi), 388.5 + 369.9 * np.sin(phi)])
    rim = rim[cam.in_image(rim)]
    uv, ok = cam.project(cam.unproject(rim))
    assert ok.all() and np.max(np.abs(uv - rim)) < TIGHT_PX
    assert np.isnan(cam.unproject(np.array([[-0.5, -0.5]]))).all()
    # a lens that folds inside the circle is still refused, naming the rim
    with pytest.raises(ValueError, match=r"^dist:.*rim of the image circle"):
        Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (-0.1, 0.0, 0.0, 0.0), CIRCLE)


def test_circle_cut_by_the_frame_checks_the_part_inside_the_frame():
    # the circle reaches beyond the top and bottom edges: the frame's edge inside the circle counts
    cam = Camera("fisheye", 1600, 1200, 300.0, 300.0, 799.5, 599.5, (0.0,) * 4, (799.5, 599.5, 650.0))
    border = cam._image_border()
    assert np.all(np.hypot(border[:, 0] - 799.5, border[:, 1] - 599.5) <= 650.0 + 1e-9)
    assert np.any(np.isclose(border[:, 1], -0.5)) and np.any(np.isclose(border[:, 1], 1199.5))
    assert cam._max_corner_distorted_radius() == pytest.approx(650.0 / 300.0, rel=1e-6)


def test_radtan_tangential_check_uses_the_circle():
    # with these tangential terms the frame's corners fold over; the circle around the centre does not
    kw = dict(width=1920, height=1080, fx=607.152, fy=631.538, cx=1019.96, cy=549.727,
              dist=(0.44291, -0.045034, 0.0085854, 0.00012525, -0.045289))
    with pytest.raises(ValueError, match=r"^dist:"):
        Camera("radtan", **kw)
    cam = Camera("radtan", **kw, circle=(1019.96, 549.727, 400.0))
    assert np.all(np.isfinite(cam.unproject(cam._image_border())))


def test_in_image_and_field_of_view_with_a_circle():
    cam = Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4, CIRCLE)
    uv = np.array([[515.5, 388.5], [515.5 + 369.0, 388.5], [515.5 + 371.0, 388.5], [5.0, 5.0]])
    assert cam.in_image(uv).tolist() == [True, True, False, False]
    assert cam.in_image(uv, margin_px=2.0).tolist() == [True, False, False, False]
    # across the circle: twice the rim's field angle, 370 / 192.7 rad
    assert cam.diagonal_fov_rad() == pytest.approx(2 * 370.0 / 192.7, rel=1e-9)


def test_with_size_scales_the_circle():
    cam = Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4, CIRCLE)
    small = cam.with_size(516, 389)
    assert small.circle == pytest.approx(((515.5 + 0.5) / 2 - 0.5, (388.5 + 0.5) / 2 - 0.5, 185.0))
    assert small.diagonal_fov_rad() == pytest.approx(cam.diagonal_fov_rad(), rel=1e-9)
    K, D = cam.K, cam.D
    assert Camera.from_opencv("fisheye", K, D, cam.size, CIRCLE) == cam


@pytest.mark.parametrize("circle,words", [
    ((515.5, 388.5, -1.0), "positive radius"),
    ((515.5, float("nan"), 300.0), "positive radius"),
    ((515.5, 388.5), "positive radius"),
    ("circle", "positive radius"),
    ((100.0, 100.0, 50.0), "principal point"),
])
def test_invalid_circles_are_refused(circle, words):
    with pytest.raises(ValueError, match=rf"^circle:.*{words}"):
        Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4, circle)
