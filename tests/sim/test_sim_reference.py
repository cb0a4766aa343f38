"""The renderer's Numba kernels against the plain NumPy reference (:mod:`endo3d.sim.reference`).

Small inputs: a few hundred rays per primitive kind (hit, missed and grazing an edge), a scene of
several primitives where the nearest must win, and 64 x 48 frames of the shading, sensor and board
stages. Which primitive is hit, counts, indices, boxes, random-number bits and quantised frames are
compared exactly; floats with the tolerances stated where they are used.
"""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.io.board import Board
from endo3d.patterns import builtin_pattern
from endo3d.sim import _kernels as _k
from endo3d.sim import reference as ref
from endo3d.sim.boards import (
    BACKGROUND_ALBEDO,
    BoardPose,
    _packed_levels,
    board_texture,
)
from endo3d.sim.device import default_device
from endo3d.sim.render import (
    METAL_RGB,
    REF_DISTANCE_MM,
    TISSUE_RGB,
    VESSEL_RGB,
    _noise_params,
    _pupil_count,
    _pattern_args,
    channel_response,
    laser_gain,
)
from endo3d.sim.scene import (
    Bump,
    BumpyWall,
    Capsule,
    Ellipsoid,
    Lumen,
    Plane,
    Scene,
    Sphere,
    StepEdge,
    _scene_table,
    cast_rays,
    kernel_entry,
)

# Float64 ray casting: the reference does the kernels' operations in the same order without
# fast-math, so t and the normals come out bit-equal (observed); 4 ulp of margin for a compiler
# that orders a sum of three products differently.
RT_T = 4 * np.finfo(np.float64).eps
AT_N = 4 * np.finfo(np.float64).eps
# float32 radiometry from the same float64 values: bit-equal (observed); one float32 ulp of margin.
RT_F32 = float(np.finfo(np.float32).eps)
# The kernels' plane-wave noise is compiled with fast-math contraction (fused multiply-adds): the
# float32 phases, up to ~1000 rad in the finest octave (ulp 6e-5, amplitude ~0.1), round apart;
# observed at most 6e-6 on fields of amplitude ~1.6.
AT_NOISE = 3e-5
# The bumpy wall: np.exp and the kernels' math.exp may differ in the last bit (bit-equal here),
# which moves a bisected root by ~1e-14 mm and a central difference over 2e-4 mm by ~1e-11.
RT_BUMPY_T, AT_BUMPY_N = 1e-12, 1e-9

O0 = np.zeros((1, 3))


def _dirs(n_u: int, n_v: int, half_fov: float = 0.9) -> np.ndarray:
    """(n_u n_v, 3) unit rays on a grid of tangents in [-half_fov, half_fov]."""
    a = np.linspace(-half_fov, half_fov, n_u)
    b = np.linspace(-half_fov, half_fov, n_v)
    A, B = np.meshgrid(a, b)
    d = np.stack([A.ravel(), B.ravel(), np.ones(A.size)], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _kernel_entry(kind, P, O, D):
    return kernel_entry(kind, P, O, D)


def _assert_hits_equal(t_k, n_k, t_r, n_r, what=""):
    """Same rays hit (exactly), same t and normals where they do."""
    hit = np.isfinite(t_r)
    np.testing.assert_array_equal(np.isfinite(t_k), hit, err_msg=f"{what}: which rays hit")
    np.testing.assert_allclose(t_k[hit], t_r[hit], rtol=RT_T, atol=0, err_msg=f"{what}: t")
    np.testing.assert_allclose(n_k[hit], n_r[hit], rtol=0, atol=AT_N, err_msg=f"{what}: normal")


PRIMS = {
    "plane": Plane(point=(0.0, 0.0, 30.0), normal=(0.1, -0.3, 1.0)),
    "sphere": Sphere(centre=(2.0, -1.0, 25.0), radius_mm=6.0),
    "ellipsoid": Ellipsoid(centre=(-3.0, 2.0, 28.0), radii_mm=(7.0, 3.0, 4.0), rotvec_rad=(0.3, -0.5, 0.8)),
    "lumen": Lumen(axis_point=(1.0, 0.5, 0.0), axis_dir=(0.1, 0.05, 1.0), radius_mm=12.0),
    "step": StepEdge(point=(0.0, 0.0, 30.0), normal=(0.0, 0.2, 1.0), step_dir=(1.0, -0.3, 0.0), height_mm=4.0),
    "capsule": Capsule(p0=(-8.0, 3.0, 22.0), p1=(6.0, -2.0, 30.0), radius_mm=2.5, material="metal"),
}


def _grazing(name: str, prim) -> np.ndarray:
    """Unit rays from the origin that graze an edge of the primitive: just in and just out."""
    rng = np.random.default_rng(3)
    eps = np.array([-1e-7, -1e-9, 1e-9, 1e-7])
    if name in ("sphere", "ellipsoid"):
        # rays tangent to the bounding sphere of a sphere (its silhouette), or through an ellipsoid's tip
        c = np.asarray(prim.centre)
        r = prim.radius_mm if name == "sphere" else max(prim.radii_mm)
        dist = np.linalg.norm(c)
        ang = np.arcsin(r / dist)
        w = _unit(c)
        u = _unit(np.cross(w, rng.normal(size=(16, 3))))
        a = (ang * (1 + eps))[:, None, None]
        d = np.cos(a) * w + np.sin(a) * u  # at the bounding sphere: the kernels' cull decides these
        if name == "sphere":
            return d.reshape(-1, 3)
        # the ellipsoid's own silhouette, found by bisection of the angle off its centre's direction
        kind, P = prim._kernel_table()
        lo, hi = np.zeros(16), np.full(16, ang)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            hit = np.isfinite(ref.entry_prim(O0, np.cos(mid)[:, None] * w + np.sin(mid)[:, None] * u, kind, P)[0])
            lo, hi = np.where(hit, mid, lo), np.where(hit, hi, mid)
        a2 = (lo * (1 + eps)[:, None])[..., None]
        return np.concatenate([d.reshape(-1, 3), (np.cos(a2) * w + np.sin(a2) * u).reshape(-1, 3)])
    if name == "capsule":
        # rays at the rims of the shaft (where the end spheres take over) and past the tips
        p0, p1 = np.asarray(prim.p0), np.asarray(prim.p1)
        ax = _unit(p1 - p0)
        side = _unit(np.cross(ax, [0.0, 0.0, 1.0]))
        pts = [p + s * prim.radius_mm * (1 + e) * side + k * ax * prim.radius_mm * (1 + e)
               for p, k in ((p0, 0.0), (p1, 0.0), (p0, -1.0), (p1, 1.0)) for s in (-1.0, 1.0) for e in eps]
        return _unit(np.array(pts))
    if name == "step":
        # rays at the edge line on the low wall and at the riser's top
        n = _unit(prim.normal)
        s = _unit(np.asarray(prim.step_dir) - (np.asarray(prim.step_dir) @ n) * n)
        along = _unit(np.cross(n, s))
        p = np.asarray(prim.point)
        pts = [p + a * along + e * s - h * n for a in (-3.0, 0.0, 4.0) for e in eps for h in (0.0, prim.height_mm)]
        return _unit(np.array(pts))
    if name == "lumen":
        # rays almost along the axis (A near 1e-15) and exactly along it
        ax = _unit(prim.axis_dir)
        return _unit(ax + np.array([[1e-9, 0, 0], [0, 1e-7, 0], [1e-3, 0, 0], [0, 0, 0]]))
    # plane: rays almost parallel to it (d . n around the 1e-12 threshold)
    n = _unit(prim.normal)
    t1 = _unit(np.cross(n, [1.0, 0.0, 0.0]))
    return _unit(t1 + np.array([5e-13, 2e-12, 1e-6, -1e-6])[:, None] * n)


@pytest.mark.parametrize("name", list(PRIMS))
def test_entry_of_each_primitive_kind(name):
    """Each kind, with a shared origin (the kernels cull by bounding spheres) and per-ray origins."""
    prim = PRIMS[name]
    kind, P = prim._kernel_table()
    D = np.concatenate([_dirs(20, 15, 0.45), _dirs(8, 6, 1.2), _grazing(name, prim), -_dirs(4, 4)])
    t_k, n_k = _kernel_entry(kind, P, O0, D)
    t_r, n_r = ref.entry_prim(O0, D, kind, P)
    _assert_hits_equal(t_k, n_k, t_r, n_r, name)
    hit = np.isfinite(t_r)
    # the rays both hit and miss (a lumen surrounds the camera: only rays along its axis miss)
    assert hit.sum() >= 10 and (~hit).sum() >= (1 if name == "lumen" else 5)
    # per-ray origins (no culling): shifted inside free space
    O = np.random.default_rng(1).uniform(-1.0, 1.0, size=(D.shape[0], 3))
    t_k, n_k = _kernel_entry(kind, P, O, D)
    t_r, n_r = ref.entry_prim(O, D, kind, P)
    _assert_hits_equal(t_k, n_k, t_r, n_r, name + " per-ray origins")


def test_grazing_rays_are_decided_both_ways():
    """The grazing sets straddle the edges (else they test nothing): some rays hit, some miss; at the
    step, some meet the riser and some a wall."""
    for name in ("sphere", "ellipsoid", "capsule", "plane", "lumen"):
        prim = PRIMS[name]
        kind, P = prim._kernel_table()
        t, _ = ref.entry_prim(O0, _grazing(name, prim), kind, P)
        assert np.isfinite(t).any() and not np.isfinite(t).all(), name
    prim = PRIMS["step"]
    kind, P = prim._kernel_table()
    _, n = ref.entry_prim(O0, _grazing("step", prim), kind, P)
    riser = np.isclose(n @ P[0, _k.STEP_DIR:_k.STEP_DIR + 3], -1.0)
    assert riser.any() and not riser.all()


def _scene() -> Scene:
    """A wall, a polyp on it, an ellipsoid, a step behind, a metal instrument in front."""
    return Scene(name="several", wet=0.3, primitives=(
        Plane(point=(0.0, 0.0, 34.0), normal=(0.05, 0.1, 1.0)),
        Sphere(centre=(1.0, 0.5, 33.0), radius_mm=5.0, name="polyp"),
        Ellipsoid(centre=(-7.0, -5.0, 30.0), radii_mm=(3.0, 2.0, 2.5), rotvec_rad=(0.2, 0.4, -0.1)),
        StepEdge(point=(0.0, 6.0, 35.0), normal=(0.3, 0.0, 1.0), step_dir=(0.0, 1.0, 0.0), height_mm=2.0),
        Capsule(p0=(-9.0, 6.0, 24.0), p1=(3.0, 1.0, 27.0), radius_mm=1.5, material="metal"),
        Sphere(centre=(1.0, 0.5, 33.0), radius_mm=5.0, name="the polyp again: ties go to the first"),
    ))


def test_cast_scene_nearest_primitive_wins():
    scene = _scene()
    D = np.concatenate([_dirs(24, 18, 0.7), [[np.nan, 0.0, 1.0], [0.0, np.inf, 1.0]]])
    D = np.ascontiguousarray(D)
    kinds, rows, P, pre_t, pre_n = _scene_table(scene, O0[0], D)
    t_k = np.empty(D.shape[0])
    n_k = np.empty((D.shape[0], 3))
    p_k = np.empty(D.shape[0], np.int32)
    _k.cast_scene(O0, D, kinds, rows, P, pre_t, pre_n, t_k, n_k, p_k)
    t_r, n_r, p_r = ref.cast_scene(O0, D, kinds, rows, P)
    np.testing.assert_array_equal(p_k, p_r)  # which primitive: exactly
    _assert_hits_equal(t_k, n_k, t_r, n_r, "scene")
    assert set(np.unique(p_r)) == {-1, 0, 1, 2, 3, 4}  # each primitive wins somewhere; the duplicate never
    assert (p_r[-2:] == -1).all() and np.isnan(n_k[-2:]).all()  # non-finite directions hit nothing
    # the nearest wins: no primitive is entered before the winner's t
    for j, (kind, r0) in enumerate(zip(kinds, rows)):
        tj, _ = ref.entry_prim(O0, D[:-2], int(kind), P[r0:])
        assert (tj >= t_r[:-2]).all()


def _bumpy_scene() -> Scene:
    wall = BumpyWall(host=Plane(point=(0.0, 0.0, 30.0), normal=(0.1, 0.0, 1.0)),
                     bumps=(Bump(centre=(1.0, 0.0, 29.9), height_mm=3.0, sigma_mm=2.0),
                            Bump(centre=(-5.0, 3.0, 30.5), height_mm=1.5, sigma_mm=1.2)))
    fold = BumpyWall(host=Lumen(axis_point=(0.0, 0.0, 0.0), axis_dir=(0.0, 0.1, 1.0), radius_mm=14.0),
                     bumps=(Bump(centre=(14.0, 0.0, 20.0), height_mm=2.5, sigma_mm=3.0),))
    return Scene(name="bumpy", primitives=(wall, fold))


def test_bumpy_walls():
    """Gaussian bumps on a plane and on a lumen (via the bumpy_entry kernel in the scene's table)."""
    scene = _bumpy_scene()
    D = np.ascontiguousarray(_dirs(24, 18, 0.8))
    h = cast_rays(scene, np.zeros(3), D)
    t_r, n_r, p_r = ref.cast_rays(scene, np.zeros(3), D)
    np.testing.assert_array_equal(h.prim, p_r)
    hit = np.isfinite(t_r)
    np.testing.assert_array_equal(np.isfinite(h.t), hit)
    np.testing.assert_allclose(h.t[hit], t_r[hit], rtol=RT_BUMPY_T)
    np.testing.assert_allclose(h.normal[hit], n_r[hit], atol=AT_BUMPY_N)
    # rays that meet a bump moved off the host's plane: the bumps were found
    host_t = ref.plane_t(O0, D, _unit((0.1, 0.0, 1.0)), np.array([0.0, 0.0, 30.0]))
    assert (np.abs(t_r - host_t)[p_r == 0] > 0.1).sum() >= 10
    assert set(np.unique(p_r)) == {0, 1}
    # per-ray origins (no culling), some inside a bump's bounding sphere (the search starts at t = 0);
    # rays away from the wall miss it
    wall = scene.primitives[0]
    D = np.concatenate([D, -_dirs(4, 4)])
    O = np.array([1.0, 0.0, 22.0]) + np.random.default_rng(7).uniform(-2.0, 2.0, size=(D.shape[0], 3))
    t_k, n_k = wall.entry(O, D)
    t_r, n_r = ref.bumpy_entry(O, D, *ref.bumpy_tables(wall))
    hit = np.isfinite(t_r)
    assert hit.sum() > 100 and (~hit).sum() == 16
    np.testing.assert_array_equal(np.isfinite(t_k), hit)
    np.testing.assert_allclose(t_k[hit], t_r[hit], rtol=RT_BUMPY_T)
    np.testing.assert_allclose(n_k[hit], n_r[hit], atol=AT_BUMPY_N)


# ---------------------------------------------------------------------- pattern light and shading
W_, H_ = 64, 48


def _floating() -> Scene:
    """Solids without a wall: many pixels see nothing."""
    return Scene(name="floating", wet=0.5, primitives=(
        Sphere(centre=(2.0, 1.0, 30.0), radius_mm=7.0),
        Ellipsoid(centre=(-9.0, -4.0, 26.0), radii_mm=(3.0, 2.0, 2.5), rotvec_rad=(0.2, 0.4, -0.1)),
        Capsule(p0=(-9.0, 6.0, 20.0), p1=(4.0, 0.0, 22.0), radius_mm=1.5, material="metal"),
    ))


@pytest.fixture(scope="module", params=["several", "floating"])
def frame(request):
    """A 64 x 48 view of a scene: rays, hits, the device's projector with the DeBruijn pattern."""
    dev = default_device().scaled(W_, H_)
    cam = dev.camera_model()
    proj = dev.projector_model(builtin_pattern("debruijn"))
    scene = _scene() if request.param == "several" else _floating()
    rays3 = np.ascontiguousarray(cam.pixel_rays, dtype=np.float64)
    rays = rays3.reshape(-1, 3)
    h = cast_rays(scene, np.zeros(3), rays)
    return {"dev": dev, "proj": proj, "scene": scene, "rays3": rays3, "t": h.t,
            "nrm": h.normal.astype(np.float32), "nrm64": h.normal, "prim": h.prim.astype(np.int32)}


def test_pattern_light(frame):
    hit = np.isfinite(frame["t"])
    R, tp, img, _, a0, da, b0, db = _pattern_args(frame["proj"])
    # the frame's hit points, and points behind the projector (whose directions also fall on the grid)
    behind = tp - 10.0 * R[:, 2] + np.random.default_rng(5).uniform(-0.5, 0.5, size=(20, 3))
    X = np.ascontiguousarray(np.concatenate([frame["rays3"].reshape(-1, 3)[hit] * frame["t"][hit, None], behind]))
    nrm = np.ascontiguousarray(np.concatenate([frame["nrm64"][hit], np.tile(-R[:, 2], (20, 1))]))
    out_k = _k.pattern_light(X, nrm, R, tp, img, a0, da, b0, db, REF_DISTANCE_MM)
    out_r = ref.pattern_light(X, nrm, R, tp, img, a0, da, b0, db, REF_DISTANCE_MM)
    assert (out_r[0] > 0).sum() > 50 and (out_r[0] == 0).sum() > 50  # stripes and gaps
    for a, b, what in zip(out_k, out_r, ("E", "I", "r", "ldir")):
        # E, I: float32 of the same float64 value; r, ldir: float64 from the same operations
        np.testing.assert_allclose(a, b, rtol=RT_T, atol=0, err_msg=what)


def _prepass_args(frame, sig_on=True):
    dev = frame["dev"]
    kd_w, ph_w, am_w = _noise_params(frame["scene"].texture_seed + 7, 2, 5.0)
    o = dev.optics
    return (frame["rays3"], frame["t"], frame["nrm"], True, kd_w, ph_w, am_w, True, *_pattern_args(frame["proj"]),
            REF_DISTANCE_MM), (sig_on, float(o.blur_sigma_px), float(o.defocus_px_mm), float(o.focus_mm))


def _kernel_prepass(frame):
    N = H_ * W_
    args, (sig_on, b, k, f) = _prepass_args(frame)
    E = np.empty(N, np.float32)
    on_idx = np.empty(N, np.int64)
    w_film = np.empty(N, np.float32)
    depth = np.empty(N, np.float32)
    sigma = np.empty(N, np.float32)
    srange = np.zeros(2, np.float32)
    n_on, n_valid = _k.render_prepass(*args, E, on_idx, w_film, depth, sig_on, b, k, f, sigma, srange)
    return E, on_idx[:n_on], w_film, depth, sigma, srange, n_valid


def test_render_prepass(frame):
    E, on_idx, w_film, depth, sigma, srange, n_valid = _kernel_prepass(frame)
    args, sig = _prepass_args(frame)
    r = ref.render_prepass(*args, *sig)
    np.testing.assert_array_equal(on_idx, r.on_idx)  # which pixels the pattern lights: exactly
    assert n_valid == r.n_valid and r.on_idx.size > 50
    np.testing.assert_array_equal(np.isnan(depth), np.isnan(r.depth))
    # depth, sigma and E: float32 roundings of the same float64 values
    np.testing.assert_allclose(depth, r.depth, rtol=RT_F32)
    np.testing.assert_allclose(sigma, r.sigma, rtol=RT_F32)
    np.testing.assert_allclose(srange, r.srange, rtol=RT_F32)
    np.testing.assert_allclose(E, r.E, rtol=RT_F32, atol=0)
    np.testing.assert_allclose(w_film, r.w_film, rtol=0, atol=AT_NOISE)


def test_solid_noise_and_sine():
    X = np.random.default_rng(4).uniform(-40, 40, size=(3000, 3)).astype(np.float32)  # > one 2048 block
    kd, ph, am = _noise_params(5, 5, 4.0)
    np.testing.assert_allclose(_k.solid_noise_fast(X, kd, ph, am), ref.solid_noise(X, kd, ph, am),
                               rtol=0, atol=AT_NOISE)
    # the sine's polynomial itself is what the kernel uses: within its stated 4e-7 of np.sin
    x = np.linspace(-300, 300, 20001).astype(np.float32)
    assert np.max(np.abs(ref.sin32(x) - np.sin(x.astype(np.float64)))) < 4e-7


def test_shadows(frame):
    _, on_idx, *_ = _kernel_prepass(frame)
    E, *_ = _kernel_prepass(frame)
    tp = np.ascontiguousarray(frame["proj"].t_cam_from_proj, dtype=np.float64)
    dirs = np.empty((on_idx.size, 3))
    r = np.empty(on_idx.size)
    _k.shadow_rays(frame["rays3"], frame["t"], on_idx, tp, dirs, r)
    dirs_r, r_r = ref.shadow_rays(frame["rays3"], frame["t"], on_idx, tp)
    np.testing.assert_allclose(dirs, dirs_r, rtol=0, atol=AT_N)
    np.testing.assert_allclose(r, r_r, rtol=RT_T)
    ts = cast_rays(frame["scene"], frame["proj"].centre_cam, dirs).t
    lit = np.zeros(H_ * W_, np.bool_)
    E_k = E.copy()
    _k.apply_shadows(on_idx, ts, r, E_k, lit)
    E_r, vis = ref.apply_shadows(on_idx, ts, r, E)
    np.testing.assert_array_equal(lit[on_idx], vis)
    np.testing.assert_array_equal(E_k, E_r)
    assert (~vis).sum() > 0 and vis.sum() > 0  # the instrument shadows part of the pattern


def _shade_inputs(frame, E, w_film, tex_on=True):
    scene, dev = frame["scene"], frame["dev"]
    resp = channel_response(dev.laser.wavelength_nm)
    metal = np.array([p.material == "metal" for p in scene.primitives], np.bool_)
    kd1, ph1, am1 = _noise_params(scene.texture_seed, 5, 4.0)
    kd2, ph2, am2 = _noise_params(scene.texture_seed + 1, 2, 7.0)
    thr_wet = np.float32(np.quantile(w_film[np.isfinite(frame["t"])], 1 - scene.wet))
    tp = np.ascontiguousarray(frame["proj"].t_cam_from_proj, dtype=np.float64)
    return (_k.ShadeHits(frame["rays3"], frame["t"], frame["nrm"], frame["prim"], metal, E, tp),
            _k.ShadeFilms(w_film, thr_wet, True, w_film, np.float32(thr_wet + 0.2), True),
            _k.ShadeTexture(tex_on, kd1, ph1, am1, kd2, ph2, am2),
            _k.ShadeColours(resp / resp.sum(), TISSUE_RGB.astype(np.float32), METAL_RGB.astype(np.float32),
                            VESSEL_RGB.astype(np.float32)),
            _k.ShadeScales(True, 1.0, REF_DISTANCE_MM, np.float32(dev.sensor.white_level / TISSUE_RGB[0]),
                           np.float32(0.8), np.float32(laser_gain(dev))))


@pytest.mark.parametrize("tex_on", [False, True], ids=["flat-albedo", "textured"])
def test_render_shade(frame, tex_on):
    E, _, w_film, *_ = _kernel_prepass(frame)
    inputs = _shade_inputs(frame, E, w_film, tex_on)
    white = np.empty((3, H_, W_), np.float32)
    laser = np.empty((H_, W_), np.float32)
    bbox = np.empty(4, np.int64)
    _k.render_shade(*inputs, white, laser, bbox)
    white_r, laser_r, bbox_r = ref.render_shade(*inputs)
    np.testing.assert_array_equal(bbox, bbox_r)
    assert (laser_r > 0).sum() > 50 and (white_r > 0).all(axis=0).sum() > 300
    if tex_on:
        # the texture noise (fast-math, AT_NOISE) enters the vessels' exp(-(v / 0.05)^2), whose slope
        # reaches 17 per unit of v: up to 5e-4 of a vessel's 0.55 depth, 1e-3 relative where the
        # vessel darkens the albedo to 0.45 (observed 4e-5)
        tol = {"rtol": 1e-3, "atol": 0}
    else:
        tol = {"rtol": RT_F32, "atol": 0}  # the same float32 roundings of the same float64 values
    np.testing.assert_allclose(white, white_r, **tol)
    np.testing.assert_allclose(laser, laser_r, **tol)


def _synthetic_pattern():
    """Pattern arguments of a coarse test pattern: lit columns between dark ones (the column mask
    matters at every stripe's edge), a dark row, intensities down to 1e-7 (below the 1e-6 cut),
    and a projector 4 mm to the side, turned a little."""
    rng = np.random.default_rng(12)
    img = np.zeros((30, 40), np.float32)
    img[:, 2::5] = rng.uniform(0.0, 1.0, size=(30, 8)).astype(np.float32)
    img[:, 3::5] = rng.uniform(0.0, 1.0, size=(30, 8)).astype(np.float32)
    img[4] = 0.0
    img[7, 2::5] = 1e-7
    c, s = np.cos(0.1), np.sin(0.1)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return R, np.array([4.0, 0.5, 0.0]), img, np.any(img != 0, axis=0), -0.5, 1.0 / 39, -0.4, 0.8 / 29


def test_prepass_and_board_on_a_coarse_pattern(frame):
    """Pixels across dark and lit columns of a pattern grid coarser than the pixels."""
    pat = _synthetic_pattern()
    args, sig = _prepass_args(frame)
    args = args[:8] + pat + args[16:]
    N = H_ * W_
    E, on_idx, w_film, depth = (np.empty(N, np.float32), np.empty(N, np.int64), np.empty(N, np.float32),
                                np.empty(N, np.float32))
    n_on, _ = _k.render_prepass(*args, E, on_idx, w_film, depth, False, *sig[1:], np.empty(1, np.float32),
                                np.zeros(2, np.float32))
    r = ref.render_prepass(*args, False, *sig[1:])
    np.testing.assert_array_equal(on_idx[:n_on], r.on_idx)
    np.testing.assert_allclose(E, r.E, rtol=RT_F32, atol=0)
    assert 100 < n_on < 0.8 * np.isfinite(frame["t"]).sum()
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.96, -0.28], [0.0, 0.28, 0.96]])  # a tilted board
    t = np.array([-5.0, -3.0, 28.0])
    xb, yb = np.empty((H_, W_)), np.empty((H_, W_))
    depth, wl, E = (np.empty((H_, W_), np.float32) for _ in range(3))
    _k.board_pass(frame["rays3"], R, t, True, *pat, REF_DISTANCE_MM, xb, yb, depth, wl, E)
    rb = ref.board_pass(frame["rays3"], R, t, True, *pat, REF_DISTANCE_MM)
    np.testing.assert_allclose(E, rb.E, rtol=RT_F32, atol=0)
    assert (rb.E > 0).sum() > 100 and (rb.E == 0).sum() > 100


def test_film_threshold_quantile(frame):
    w = np.random.default_rng(9).normal(size=H_ * W_).astype(np.float32)
    t = frame["t"]
    for q in (0.0, 0.15, 0.5, 0.85, 1.0):
        assert _k.quantile_valid(w, t, q) == ref.quantile_valid(w, t, q)
        # np.quantile's linear method, up to its rounding of the blend
        np.testing.assert_allclose(ref.quantile_valid(w, t, q), np.quantile(w[np.isfinite(t)].astype(np.float64), q),
                                   rtol=1e-15)
    assert np.isnan(_k.quantile_valid(w, np.full(w.size, np.inf), 0.5))
    assert np.isnan(ref.quantile_valid(w, np.full(w.size, np.inf), 0.5))


def test_shadow_threshold():
    """Points lit or not within the threshold's rounding allowance (1e-7 relative, 1 um)."""
    r = np.array([10.0, 10.0, 10.0, 50.0, 50.0, 50.0])
    thr = r * (1 - 1e-7) - 1e-3
    t_shadow = thr + np.array([-1e-9, 0.0, 1e-9, -1e-8, 0.0, np.inf])
    idx = np.array([5, 0, 3, 2, 7, 6])
    E = np.arange(1, 9, dtype=np.float32)
    lit = np.zeros(8, np.bool_)
    E_k = E.copy()
    _k.apply_shadows(idx, t_shadow, r, E_k, lit)
    E_r, vis = ref.apply_shadows(idx, t_shadow, r, E)
    np.testing.assert_array_equal(vis, [False, True, True, False, True, True])
    np.testing.assert_array_equal(lit[idx], vis)
    np.testing.assert_array_equal(E_k, E_r)


# ---------------------------------------------------------------------- sensor
def test_defocus_and_blur_levels():
    rng = np.random.default_rng(2)
    depth = rng.uniform(8, 90, size=(H_, W_)).astype(np.float32)
    depth[::7, ::5] = np.nan
    out = np.empty_like(depth)
    lo, hi = _k.defocus_sigma(depth, 0.6, 40.0, 30.0, out)
    s_r, lo_r, hi_r = ref.defocus_sigma(depth, 0.6, 40.0, 30.0)
    np.testing.assert_array_equal(out, s_r)  # float64 of the same operations, one float32 rounding
    assert (lo, hi) == (lo_r, hi_r)
    levels = np.geomspace(lo, hi, 4)
    pos = np.empty_like(out)
    boxes = np.empty((4, 4), np.int64)
    _k.blur_positions(out, levels, pos, boxes)
    pos_r, boxes_r = ref.blur_positions(out, levels)
    np.testing.assert_array_equal(pos, pos_r)
    np.testing.assert_array_equal(boxes, boxes_r)
    # the docstring's np.interp, up to one float32 rounding of a float64 that differs in the last bits
    np.testing.assert_allclose(pos, np.interp(out, levels, [0, 1, 2, 3]).astype(np.float32), rtol=0, atol=4.8e-7)
    # a level with no pixel: the empty box
    _k.blur_positions(np.full((4, 6), 0.1, np.float32), np.array([1.0, 2.0, 3.0, 4.0]), pos[:4, :6], boxes)
    np.testing.assert_array_equal(boxes, ref.blur_positions(np.full((4, 6), 0.1, np.float32),
                                                            np.array([1.0, 2.0, 3.0, 4.0]))[1])
    b = rng.uniform(0, 1, size=(H_, W_)).astype(np.float32)
    acc = rng.uniform(0, 1, size=(H_, W_)).astype(np.float32)
    for k in range(4):
        for first in (True, False):
            o = acc.copy()
            _k.add_level(o, b, pos, k, first)
            np.testing.assert_array_equal(o, ref.add_level(None if first else acc, b, pos, k))


def test_gaussian_numbers_bit_for_bit():
    seed = np.uint64(0xDEADBEEF12345678)
    n = 700
    out = np.empty(2 * n, np.float32)
    _k.gauss_pairs(seed, 12345, n, out, np.empty(n), np.empty(n, np.int64), np.empty(n, np.float32))
    np.testing.assert_array_equal(out, ref.gauss_pairs(seed, 12345, n))
    z = np.empty(9001, np.float32)  # more than one 8192-value block, odd
    _k.gauss_fill(seed, z)
    np.testing.assert_array_equal(z, ref.gauss_fill(seed, z.size))
    x = np.array([0, 1, 2 ** 63, 2 ** 64 - 1], np.uint64)
    np.testing.assert_array_equal(ref.mix64(x)[1], np.uint64(0x5692161D100B05E5))


def test_readout():
    dev = default_device()
    s = dev.sensor
    fw, rn2, black, gain = (np.float32(s.full_well_e), np.float32(s.read_noise_e ** 2),
                            np.float32(s.black_level_dn), np.float32(255.0 - s.black_level_dn))
    rng = np.random.default_rng(8)
    seed = np.uint64(987654321)
    sig = rng.uniform(-0.05, 1.1, size=9000).astype(np.float32)
    for noise in (False, True):
        for quant in (False, True):
            u8 = np.empty(sig.size if quant else 1, np.uint8)
            f = np.empty(1 if quant else sig.size, np.float32)
            _k.readout_flat(sig, seed, noise, fw, rn2, black, gain, quant, u8, f)
            np.testing.assert_array_equal(u8 if quant else f, ref.readout_flat(sig, seed, noise, fw, rn2, black,
                                                                                 gain, quant))
    white = rng.uniform(0, 0.8, size=(3, H_, W_)).astype(np.float32)
    laser = rng.uniform(0, 0.5, size=(10, 20)).astype(np.float32)
    vig = rng.uniform(0.7, 1.0, size=(H_, W_)).astype(np.float32)
    wc, lc = np.array([0.02, 0.02, 0.02], np.float32), np.array([1.0, 0.3, 0.1], np.float32)
    for P in (1, 3):
        for noise, quant, has_vig in ((False, False, True), (True, False, False), (True, True, True)):
            u8 = np.empty((H_, W_, 3) if quant else (1, 1, 3), np.uint8)
            f = np.empty((1, 1, 3) if quant else (H_, W_, 3), np.float32)
            _k.compose_readout(white[:P], wc, laser, 30, 40, lc, True, vig, has_vig, seed, noise, fw, rn2, black,
                               gain, quant, u8, f)
            out_r = ref.compose_readout(white[:P], wc, laser, 30, 40, lc, True, vig, has_vig, seed, noise, fw, rn2,
                                        black, gain, quant)
            np.testing.assert_array_equal(u8 if quant else f, out_r)  # float32 operations in the same order


def test_speckle():
    Hp, Wp, lim = 50, 72, (1.0 / (2.0 * 1.7)) ** 2
    n = _pupil_count(Hp, Wp, lim)
    assert n == ref.pupil_mask(Hp, Wp, lim).sum()
    z = ref.gauss_fill(np.uint64(11), 2 * n)
    field = np.empty((Hp, Wp), np.complex64)
    assert _k.fill_pupil(field, lim, z) == n
    field_r, n_r = ref.fill_pupil((Hp, Wp), lim, z)
    assert n_r == n
    np.testing.assert_array_equal(field, field_r)
    u = np.fft.ifft2(field).astype(np.complex64)
    out = np.empty((H_, W_), np.float32)
    _k.speckle_from_field(u, H_, W_, 0.6, out)
    S_r = ref.speckle_from_field(u, H_, W_, 0.6)
    np.testing.assert_array_equal(out, S_r)  # the mean summed in the kernel's order
    laser = np.random.default_rng(0).uniform(0, 1, size=(9, 13)).astype(np.float32)
    lk = laser.copy()
    _k.multiply_speckle(lk, out, 5, 7)
    np.testing.assert_array_equal(lk, ref.multiply_speckle(laser, out, 5, 7))


# ---------------------------------------------------------------------- boards
@pytest.fixture(scope="module")
def board():
    b = Board(type="chessboard", inner_corners=(5, 4), square_mm=2.0)
    return b, board_texture(b)


@pytest.mark.parametrize("pose", [BoardPose((0.3, -0.2, 0.1), (-6.0, -4.0, 25.0)),
                                  BoardPose((1.2, 0.0, 0.0), (-6.0, -4.0, 12.0))],
                         ids=["tilted", "steep-past-the-horizon"])
def test_board(board, pose):
    brd, tex = board
    dev = default_device().scaled(W_, H_)
    rays = np.ascontiguousarray(dev.camera_model().pixel_rays, dtype=np.float64)
    proj = dev.projector_model(builtin_pattern("debruijn"))
    pat_args = _pattern_args(proj)
    R, t = np.ascontiguousarray(pose.R), np.ascontiguousarray(pose.t)
    xb, yb = np.empty((H_, W_)), np.empty((H_, W_))
    depth, wl, E = (np.empty((H_, W_), np.float32) for _ in range(3))
    _k.board_pass(rays, R, t, True, *pat_args, REF_DISTANCE_MM, xb, yb, depth, wl, E)
    r = ref.board_pass(rays, R, t, True, *pat_args, REF_DISTANCE_MM)
    on = np.isfinite(r.xb)
    np.testing.assert_array_equal(np.isfinite(xb), on)
    assert on.sum() > 100
    np.testing.assert_allclose(xb[on], r.xb[on], rtol=RT_T, atol=1e-15)  # same float64 operations; 1e-15 mm near 0
    np.testing.assert_allclose(yb[on], r.yb[on], rtol=RT_T, atol=1e-15)
    for a, b_, what in ((depth, r.depth, "depth"), (wl, r.wl, "wl"), (E, r.E, "E")):
        np.testing.assert_allclose(a, b_, rtol=RT_F32, atol=0, err_msg=what)  # one float32 rounding
    foot = np.empty((H_, W_))
    fmax = _k.board_footprint(xb, yb, foot)
    foot_r, fmax_r = ref.board_footprint(r.xb, r.yb)
    np.testing.assert_allclose(foot, foot_r, rtol=RT_T)  # np.gradient of the same coordinates
    np.testing.assert_allclose(fmax, fmax_r, rtol=RT_T)
    bw, bh = brd.size_mm
    lim = tex.margin_mm + 2 * max(float(fmax), 0.1)
    packed = _packed_levels(tex)
    ls = np.float32(laser_gain(dev))
    white, laser, mask = np.empty((1, H_, W_), np.float32), np.empty((H_, W_), np.float32), np.empty((H_, W_), bool)
    bbox = np.empty(4, np.int64)
    _k.board_shade(*packed, xb, yb, foot, float(tex.margin_mm), float(tex.texels_per_mm), lim, float(bw), float(bh),
                   float(BACKGROUND_ALBEDO), wl, E, True, ls, white, laser, mask, bbox)
    white_r, laser_r, mask_r, bbox_r = ref.board_shade(tex.levels, xb, yb, foot, tex.margin_mm, tex.texels_per_mm,
                                                       lim, bw, bh, BACKGROUND_ALBEDO, wl, E, True, ls)
    np.testing.assert_array_equal(mask, mask_r)
    np.testing.assert_array_equal(bbox, bbox_r)
    # the mip level is log2 of the footprint: math.log2 and np.log2 may differ in the last bit, which
    # the float32 level absorbs; so the albedo is float32-exact, and white, laser within one rounding
    np.testing.assert_allclose(white, white_r, rtol=RT_F32, atol=0)
    np.testing.assert_allclose(laser, laser_r, rtol=RT_F32, atol=0)
    assert (mask_r & on).sum() > 20 and (on & ~mask_r).sum() > 5  # the card and the plane beyond it


def test_sample_mip_at_the_texture_border(board):
    """Points across the texture's edges and footprints across the levels, on the flat sampler."""
    _, tex = board
    rng = np.random.default_rng(6)
    m = tex.margin_mm
    w_mm = tex.levels[0].shape[1] / tex.texels_per_mm
    h_mm = tex.levels[0].shape[0] / tex.texels_per_mm
    x = np.concatenate([rng.uniform(-m - 1, w_mm - m + 1, 400), np.full(50, -m), np.full(50, w_mm - m)])
    y = np.concatenate([rng.uniform(-m - 1, h_mm - m + 1, 400), rng.uniform(-m, h_mm - m, 100)])
    foot = np.exp(rng.uniform(np.log(1e-4), np.log(4.0), x.size))
    out = np.empty(x.size, np.float32)
    _k.sample_mip(*_packed_levels(tex), x, y, foot, m, tex.texels_per_mm, BACKGROUND_ALBEDO, out)
    out_r = ref.sample_mip(tex.levels, x, y, foot, m, tex.texels_per_mm, BACKGROUND_ALBEDO)
    np.testing.assert_allclose(out, out_r, rtol=RT_F32, atol=0)  # float32 results of the same float64 blend
