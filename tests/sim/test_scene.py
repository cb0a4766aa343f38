"""Analytic scenes: exact ray casting of every primitive, and validated scene files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.sim.scene import (Bump, BumpyWall, Capsule, Ellipsoid, Lumen, Plane, Scene, SceneError, Sphere,
                              StepEdge, cast_rays, load_scene, scene_from_dict)


def _rays(n=4000, half_angle=1.0, seed=0):
    rng = np.random.default_rng(seed)
    th = np.arccos(rng.uniform(np.cos(half_angle), 1.0, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)


def _hits(prim, d, o=np.zeros(3)):
    h = cast_rays(Scene(name="s", primitives=(prim,)), o, d)
    ok = np.isfinite(h.t)
    return o + h.t[ok, None] * d[ok], h.normal[ok], ok


def test_plane_hits_are_on_the_plane_with_the_right_normal():
    p = Plane(point=(0, 0, 30), normal=(0.2, -0.1, 1.0))
    X, n, ok = _hits(p, _rays())
    assert ok.mean() > 0.99
    np.testing.assert_allclose(p.signed(X), 0, atol=1e-10)
    np.testing.assert_allclose(n, np.broadcast_to(-np.array(p.normal) / np.linalg.norm(p.normal), n.shape), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(c=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(15, 40)), r=st.floats(0.5, 8.0))
def test_sphere_and_ellipsoid_hits(c, r):
    d = _rays(800, 0.6)
    X, n, ok = _hits(Sphere(centre=c, radius_mm=r), d)
    np.testing.assert_allclose(np.linalg.norm(X - np.array(c), axis=1), r, atol=1e-8)
    np.testing.assert_allclose(n, (X - np.array(c)) / r, atol=1e-7)
    # the entry is the near side: the normal faces the camera
    assert np.all(np.einsum("ij,ij->i", n, d[ok]) < 1e-9)
    e = Ellipsoid(centre=c, radii_mm=(r, 0.5 * r + 0.2, 1.3 * r), rotvec_rad=(0.3, -0.2, 0.5))
    X, n, ok = _hits(e, d)
    R = e._R()
    q = ((X - np.array(c)) @ R) / np.array(e.radii_mm)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-8)


def test_lumen_hits_from_inside():
    lum = Lumen(axis_point=(2, -1, 0), axis_dir=(0.1, 0.05, 1.0), radius_mm=12.0)
    X, n, ok = _hits(lum, _rays(half_angle=1.4))
    assert ok.mean() > 0.97
    np.testing.assert_allclose(lum.signed(X), 0, atol=1e-9)
    # normals point back into the lumen (toward the axis)
    rad = lum._radial(X)
    assert np.all(np.einsum("ij,ij->i", n, rad) < 0)


def test_bumpy_wall_hits_lie_on_the_implicit_surface():
    host = Plane(point=(0, 0, 25), normal=(0, 0, 1))
    wall = BumpyWall(host=host, bumps=(Bump(centre=(0.5, 0.5, 25), height_mm=2.0, sigma_mm=1.5),))
    X, n, ok = _hits(wall, _rays(6000, 0.3))
    # on the bump the root is refined to 1e-7; far from it (beyond 4.5 sigma) the bump's tail
    # (below 1e-4 of its height) is neglected
    np.testing.assert_allclose(wall._f(X), 0, atol=2e-4)
    near = np.linalg.norm(X[:, :2] - 0.5, axis=1) < 4 * 1.5
    np.testing.assert_allclose(wall._f(X[near]), 0, atol=1e-7)
    top = np.argmin(X[:, 2])
    assert X[top, 2] == pytest.approx(23.0, abs=0.05)  # the bump rises 2 mm toward the camera
    lum = Lumen(axis_point=(0, 0, 0), axis_dir=(0, 0, 1), radius_mm=10.0)
    wall = BumpyWall(host=lum, bumps=(Bump(centre=(10.0, 0, 20), height_mm=2.5, sigma_mm=1.2),))
    X, n, ok = _hits(wall, _rays(6000, 1.2))
    np.testing.assert_allclose(wall._f(X), 0, atol=2e-4)
    apex = np.array([[7.5, 0.0, 20.0]])
    Xa, _, _ = _hits(wall, apex / np.linalg.norm(apex))
    assert lum.signed(Xa)[0] == pytest.approx(-2.5, abs=1e-6)  # the bump rises 2.5 mm into the lumen


def test_step_edge_and_capsule():
    step = StepEdge(point=(0, 2, 30), normal=(0, 0, 1), step_dir=(0, 1, 0), height_mm=3.0)
    X, n, ok = _hits(step, _rays(20000, 0.8))
    low = X[:, 1] < 2 - 1e-6
    np.testing.assert_allclose(X[low, 2], 30.0, atol=1e-9)
    high = X[:, 1] > 2 + 1e-6
    np.testing.assert_allclose(X[high, 2], 27.0, atol=1e-9)
    riser = np.abs(X[:, 1] - 2) < 1e-6
    assert riser.any() and np.all((X[riser, 2] > 27.0 - 1e-9) & (X[riser, 2] < 30.0 + 1e-9))
    cap = Capsule(p0=(0, 0, 15), p1=(5, 5, 10), radius_mm=1.0, material="metal")
    X, n, ok = _hits(cap, _rays(20000, 0.6))
    assert ok.sum() > 10
    p0, p1 = np.array(cap.p0), np.array(cap.p1)
    s = np.clip((X - p0) @ (p1 - p0) / np.sum((p1 - p0) ** 2), 0, 1)
    dist = np.linalg.norm(X - (p0 + s[:, None] * (p1 - p0)), axis=1)
    np.testing.assert_allclose(dist, 1.0, atol=1e-8)


def test_nearest_surface_wins_and_misses_are_inf():
    wall = Plane(point=(0, 0, 30), normal=(0, 0, 1))
    ball = Sphere(centre=(0, 0, 20), radius_mm=2.0)
    h = cast_rays(Scene(name="s", primitives=(wall, ball)), np.zeros(3),
                  np.array([[0, 0, 1.0], [0.5, 0, 0.866], [0, 0, -1.0], [np.nan, 0, 1]]))
    assert h.t[0] == pytest.approx(18.0) and h.prim[0] == 1
    assert h.prim[1] == 0 and h.t[1] == pytest.approx(30 / 0.866)
    assert np.isinf(h.t[2]) and h.prim[2] == -1
    assert np.isinf(h.t[3])


@pytest.mark.parametrize("data,field", [
    ({"name": "x", "primitives": []}, "primitives"),
    ({"name": "x y", "primitives": [{"type": "plane", "point": [0, 0, 30], "normal": [0, 0, 1]}]}, "name"),
    ({"name": "x", "primitives": [{"type": "plane", "point": [0, 0, 30], "normal": [0, 0, 0]}]},
     "primitives[0].normal"),
    ({"name": "x", "primitives": [{"type": "lumen", "axis_point": [0, 0, 0], "axis_dir": [0, 0, 1],
                                   "radius_mm": 0.5}]}, "primitives[0].radius_mm"),
    ({"name": "x", "primitives": [{"type": "cone"}]}, "primitives[0].type"),
    ({"name": "x", "primitives": [{"point": [0, 0, 30]}]}, "primitives[0].type"),
    ({"name": "x", "primitives": [{"type": "plane", "point": [0, 0, -5], "normal": [0, 0, 1]}]}, "primitives"),
    ({"name": "x", "version": 3, "primitives": [{"type": "plane", "point": [0, 0, 5], "normal": [0, 0, 1]}]},
     "version"),
    ({"name": "x", "primitives": [{"type": "bumpy", "host": {"type": "plane", "point": [0, 0, 30],
                                                             "normal": [0, 0, 0]}, "bumps": []}]},
     "primitives[0].host.normal"),
    # model-wide checks of a primitive name their field: it goes into the path, not a bare "normal:"
    ({"name": "x", "primitives": [{"type": "step", "point": [0, 0, 30], "normal": [0, 0, 0], "step_dir": [1, 0, 0],
                                   "height_mm": 1.0}]}, "primitives[0].normal"),
    ({"name": "x", "primitives": [{"type": "step", "point": [0, 0, 30], "normal": [0, 0, 1], "step_dir": [0, 0, 2],
                                   "height_mm": 1.0}]}, "primitives[0].step_dir"),
    ({"name": "x", "primitives": [{"type": "capsule", "p0": [0, 0, 20], "p1": [0, 0, 20], "radius_mm": 1.0}]},
     "primitives[0].p1"),
    ({"name": "x", "primitives": [{"type": "plane", "point": [0, 0, 30], "normal": [0, 0, 1]}],
      "polyps": [{"kind": "cap", "diameter_mm": 3, "height_mm": 1, "base_centre": ["inf", 0, 30]}]},
     "polyps[0].base_centre[0]"),
])
def test_invalid_scene_names_the_field(data, field):
    with pytest.raises(SceneError) as e:
        scene_from_dict(data, "scene.json")
    msg = str(e.value)
    assert msg.startswith(f"scene.json: field '{field}': "), msg
    assert "\n" not in msg and ": Field required" not in msg and "Value error" not in msg


def test_scene_file_round_trip_and_errors(tmp_path):
    s = Scene(name="w", primitives=(Plane(point=(0, 0, 30), normal=(0, 0, 1)),
                                    Sphere(centre=(0, 0, 28), radius_mm=3.0)))
    p = tmp_path / "scene.json"
    p.write_text(s.model_dump_json())
    assert load_scene(p) == s
    with pytest.raises(SceneError, match="no such file"):
        load_scene(tmp_path / "nope.json")
    p.write_text("{")
    with pytest.raises(SceneError, match="not valid JSON"):
        load_scene(p)
    p.write_text(json.dumps({"name": "w"}))
    with pytest.raises(SceneError, match="primitives"):
        load_scene(p)


def test_the_kernels_columns_are_where_the_primitives_write_them():
    """The named columns of the kernels' parameter table (sim._kernels) read what sim.scene writes."""
    from endo3d.sim import _kernels as K

    kind, P = Plane(point=(1.0, 2.0, 30.0), normal=(0.0, 0.0, 2.0))._kernel_table()
    assert kind == K.KIND_PLANE
    np.testing.assert_allclose(P[0, K.PLANE_NORMAL:K.PLANE_NORMAL + 3], (0, 0, 1))
    np.testing.assert_allclose(P[0, K.PLANE_POINT:K.PLANE_POINT + 3], (1, 2, 30))
    kind, P = Sphere(centre=(1.0, 0.0, 25.0), radius_mm=4.0)._kernel_table()
    assert kind == K.KIND_ELLIPSOID and P[0, K.ELL_BOUND] == 4.0
    np.testing.assert_allclose(P[0, K.ELL_CENTRE:K.ELL_CENTRE + 3], (1, 0, 25))
    np.testing.assert_allclose(P[0, K.ELL_INV_RADII:K.ELL_INV_RADII + 3], 0.25)
    np.testing.assert_allclose(P[0, K.ELL_ROT:K.ELL_ROT + 9], np.eye(3).ravel())
    kind, P = Ellipsoid(centre=(0.0, 0.0, 30.0), radii_mm=(2.0, 3.0, 6.0))._kernel_table()
    assert P[0, K.ELL_BOUND] == 6.0
    kind, P = Lumen(axis_point=(0.0, 1.0, 0.0), axis_dir=(0.0, 0.0, 3.0), radius_mm=14.0)._kernel_table()
    assert kind == K.KIND_LUMEN and P[0, K.LUMEN_RADIUS] == 14.0
    np.testing.assert_allclose(P[0, K.LUMEN_AXIS:K.LUMEN_AXIS + 3], (0, 0, 1))
    np.testing.assert_allclose(P[0, K.LUMEN_POINT:K.LUMEN_POINT + 3], (0, 1, 0))
    kind, P = StepEdge(point=(0.0, 0.0, 30.0), normal=(0.0, 0.0, 1.0), step_dir=(1.0, 0.0, 0.0),
                       height_mm=2.0)._kernel_table()
    assert kind == K.KIND_STEP and P[0, K.STEP_HEIGHT] == 2.0
    np.testing.assert_allclose(P[0, K.STEP_DIR:K.STEP_DIR + 3], (1, 0, 0))
    np.testing.assert_allclose(P[0, K.STEP_RAISED:K.STEP_RAISED + 3], (0, 0, 28))
    kind, P = Capsule(p0=(0.0, 0.0, 20.0), p1=(0.0, 0.0, 30.0), radius_mm=2.0)._kernel_table()
    assert kind == K.KIND_CAPSULE and P.shape[0] == 3  # its row, then its two end spheres
    assert P[0, K.CAP_LENGTH] == 10.0 and P[0, K.CAP_RADIUS] == 2.0 and P[0, K.CAP_BOUND] == 7.0
    np.testing.assert_allclose(P[0, K.CAP_MID:K.CAP_MID + 3], (0, 0, 25))
    np.testing.assert_allclose(P[0, K.CAP_AXIS:K.CAP_AXIS + 3], (0, 0, 1))
    np.testing.assert_allclose(P[2, K.ELL_CENTRE:K.ELL_CENTRE + 3], (0, 0, 30))
