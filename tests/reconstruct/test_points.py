"""The reconstruction's fused triangulation kernel against the exact lens inversion and cone hit."""

import numpy as np
import pytest

from endo3d.geometry.camera import Camera
from endo3d.geometry.rays import ALPHA_PLANE_TOL, PARALLEL_TOL, intersect_ray_cone
from endo3d.reconstruct._kernels import cone_points
from endo3d.reconstruct.pipeline import RAY_GRID_PX

CAMERAS = {
    # an HD fisheye of ~140 degrees (wider than the endoscope), and a mild radtan lens of another size
    "fisheye_hd": Camera("fisheye", 1920, 1080, 900.0, 900.0, 959.5, 539.5, np.array([-0.03, 0.01, -0.003, 0.0005])),
    "radtan_720p": Camera("radtan", 1280, 721, 600.0, 605.0, 641.0, 358.0, np.array([-0.05, 0.01, 0.0005, -0.0003, 0.0])),
}
APEX, AXIS, FRONT = np.array([4.5, 0.3, -0.2]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])


def _exact(cam, uv, alpha):
    d = cam.unproject(uv)
    t = intersect_ray_cone(np.zeros(3), d, APEX, AXIS, alpha, front=FRONT)
    return d * t[:, None]


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_cone_points_match_exact_triangulation_and_its_derivative(name):
    cam = CAMERAS[name]
    rng = np.random.default_rng(7)
    n = 400
    uv = np.c_[rng.uniform(0, cam.width - 1, n), rng.uniform(0, cam.height - 1, n)]
    uv[:4] = [[0, 0], [cam.width - 1, cam.height - 1], [cam.width - 1, 0], [0.3, cam.height - 1]]  # the hull's corners
    # each stripe cone through the point of its pixel at 15-60 mm (the working depths)
    X = cam.unproject(uv) * rng.uniform(15, 60, n)[:, None]
    alpha = (X - APEX) @ AXIS / np.linalg.norm(X - APEX, axis=1)
    pts, dX = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    grid, nu, nv = cam.ray_grid(RAY_GRID_PX)
    outside = cone_points(grid, nu, nv, float(RAY_GRID_PX), uv, alpha, APEX, AXIS, FRONT, PARALLEL_TOL,
                          ALPHA_PLANE_TOL, pts, dX)
    assert not outside.any()
    want = _exact(cam, uv, alpha)
    hit = np.isfinite(want).all(axis=1)
    assert hit.all()
    np.testing.assert_array_equal(np.isfinite(pts).all(axis=1), hit)
    h = 1e-3
    fd = (_exact(cam, uv + [h, 0], alpha) - _exact(cam, uv - [h, 0], alpha)) / (2 * h)
    # the grid's rays (within 2e-6 rad) move the points less than a 0.005 px shift of the stripe
    # centre would: a quarter of the detector's sigma floor (0.02 px)
    err_mm = np.linalg.norm(pts[hit] - want[hit], axis=1)
    assert (err_mm <= 0.005 * np.linalg.norm(fd[hit], axis=1) + 1e-9).all()
    ok = hit & np.isfinite(fd).all(axis=1)
    rel = np.linalg.norm(dX[ok] - fd[ok], axis=1) / np.linalg.norm(fd[ok], axis=1)
    assert np.median(rel) < 2e-3 and rel.max() < 0.05


def test_cone_points_outside_the_image_are_left_to_the_caller():
    cam = CAMERAS["radtan_720p"]
    uv = np.array([[-0.4, 10.0], [cam.width - 0.6, 10.0], [np.nan, 3.0], [700.0, 300.0]])
    pts, dX = np.full((4, 3), -1.0), np.full((4, 3), -1.0)
    grid, nu, nv = cam.ray_grid(RAY_GRID_PX)
    X = cam.unproject(uv[3:]) * 30.0
    alpha = np.full(4, float((X[0] - APEX) @ AXIS / np.linalg.norm(X[0] - APEX)))
    outside = cone_points(grid, nu, nv, float(RAY_GRID_PX), uv, alpha, APEX, AXIS, FRONT, PARALLEL_TOL,
                          ALPHA_PLANE_TOL, pts, dX)
    assert outside.tolist() == [True, True, True, False]
    assert (pts[:3] == -1).all() and np.isfinite(pts[3]).all()


def test_ray_grid_nodes_cover_the_pixel_centres():
    cam = CAMERAS["radtan_720p"]
    rays, nu, nv = cam.ray_grid(4)
    assert nu[0] == 0 and nu[-1] == cam.width - 1 and nv[-1] == cam.height - 1
    assert rays.shape == (nv.size, nu.size, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=2), 1.0)
    with pytest.raises(ValueError, match="step_px"):
        cam.ray_grid(0)
