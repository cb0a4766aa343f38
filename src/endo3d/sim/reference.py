"""The renderer's kernels in plain NumPy: what :mod:`endo3d.sim._kernels` computes, readably.

This is the reference the Numba kernels of the virtual endoscope are tested against
(``tests/sim/test_sim_reference.py``, small inputs, kernel against reference). It computes the same
quantities from the same inputs, array by array instead of pixel by pixel, and with the same
arithmetic where that is cheap to keep: the same float64 operations in the same order (so ray
parameters agree to the last bit), the same float32 roundings in the radiometry, and the same
counter-based random numbers (SplitMix64 and Box-Muller written with NumPy integer and float
operations). Where the kernels take a shortcut that must not change the result (bounding-sphere
culling, the host-distance pre-filter of the bumpy wall), the reference leaves it out, so the test
checks that the shortcut is safe. Read it to learn what a kernel does; change a step here first,
then in the kernel, and keep the two equal.

Conventions: lengths in mm, image positions in px; a point (u, v) is (column, row) and an image is
(rows, cols) = (H, W); rays and hit points are in the camera frame; per-pixel arrays of a frame are
flat in row-major order (index ``v * W + u``) where the kernels take them flat.

The stages, and the kernel each function mirrors (``_kernels.<name>``):

1. ray casting, float64 (the parameter table's rows and columns are the constants of
   :mod:`endo3d.sim._kernels`, written by ``sim.scene``'s ``_kernel_table`` methods):
   :func:`plane_t` (``_plane_t``), :func:`hit_ellipsoid` (``_hit_ellipsoid``), :func:`hit_lumen`
   (``_hit_lumen``), :func:`hit_step` (``_hit_step``), :func:`hit_cylinder` (``_hit_cylinder``),
   :func:`hit_capsule` (the capsule branch of ``cast_scene``), :func:`entry_prim` (``cast_scene``
   on one primitive, :func:`endo3d.sim.scene.kernel_entry`),
   :func:`cast_scene` (``cast_scene``) and :func:`cast_rays` (``sim.scene.cast_rays`` with the
   reference throughout, bumpy walls included);
2. the pattern light: :func:`pattern_light` (``pattern_light``);
3. shading: :func:`sin32` (``_sin32``), :func:`solid_noise` (``_noise_block``,
   ``solid_noise_fast``), :func:`exp_neg32` (``_exp_neg32``), :func:`render_prepass`
   (``render_prepass``), :func:`shadow_rays` (``shadow_rays``), :func:`apply_shadows`
   (``apply_shadows``), :func:`quantile_valid` (``quantile_valid``), :func:`render_shade`
   (``render_shade``);
4. the sensor: :func:`defocus_sigma` (``defocus_sigma``), :func:`blur_positions`
   (``blur_positions``), :func:`add_level` (``add_level``), :func:`mix64` (``_mix64``),
   :func:`gauss_pairs` (``gauss_pairs``), :func:`sin_turns32` (``_sin_turns32``),
   :func:`gauss_fill` (``gauss_fill``),
   :func:`readout` (``_readout``), :func:`readout_flat` (``readout_flat``),
   :func:`compose_readout` (``compose_readout``), and the speckle: :func:`pupil_mask`
   (``sim.render._pupil_count``), :func:`fill_pupil` (``fill_pupil``), :func:`speckle_from_field`
   (``speckle_from_field``), :func:`multiply_speckle` (``multiply_speckle``);
5. calibration boards: :func:`board_pass` (``board_pass``), :func:`board_footprint`
   (``board_footprint``), :func:`sample_mip` (``_sample_points``, ``sample_mip``),
   :func:`board_shade` (``board_shade``);
6. Gaussian bumps on a wall: :func:`bumpy_f` (``_bumpy_eval``), :func:`bumpy_entry`
   (``bumpy_entry``).

Where the two cannot agree to the bit: the kernels' plane-wave noise (``_noise_block``) is compiled
with fast-math contraction (fused multiply-adds), so its sums and its sine polynomial round
differently from the float32 operations here (a few 1e-6 per term); ``math.exp`` and ``math.log2``
of the kernels and ``np.exp``, ``np.log2`` may differ in the last bit. The tests compare those with
a tolerance and everything else exactly or to a few ulp.

Not mirrored: ``_bumpy_host_eval`` (the bumpy wall's pre-filter, left out on purpose) and the
blur itself (``cv2.GaussianBlur`` in ``sim.render``, not a kernel). :func:`quantile_valid` mirrors
``quantile_valid``, the film thresholds' quantile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# the parameter table's layout: constants only, no kernel is imported
from endo3d.sim._kernels import (
    CAP_AXIS,
    CAP_LENGTH,
    CAP_P0,
    CAP_RADIUS,
    ELL_BOUND,
    ELL_CENTRE,
    ELL_INV_RADII,
    ELL_ROT,
    KIND_CAPSULE,
    KIND_ELLIPSOID,
    KIND_LUMEN,
    KIND_PLANE,
    KIND_PRE,
    KIND_STEP,
    LUMEN_AXIS,
    LUMEN_POINT,
    LUMEN_RADIUS,
    PLANE_NORMAL,
    PLANE_POINT,
    PRE_INDEX,
    STEP_DIR,
    STEP_HEIGHT,
    STEP_NORMAL,
    STEP_POINT,
    STEP_RAISED,
)

F32 = np.float32
F64 = np.float64


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a . b over the last axis (3), summed x + y + z in that order, as the kernels do (bit-equal)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _unit_or_nan(v: np.ndarray) -> np.ndarray:
    """v / |v| over the last axis (NaN where |v| = 0, as the kernels' division)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return v / np.sqrt(_dot(v, v))[..., None]


def _miss(t: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """t where ok, inf elsewhere."""
    return np.where(ok, t, np.inf)


def _at(O: np.ndarray, D: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points O + t D (N, 3), with t = 0 where t is inf (the kernels evaluate a missed ray at its origin)."""
    tx = np.where(t < np.inf, t, 0.0)
    return O + tx[:, None] * D


# ====================================================================== 1. ray casting (float64)
def plane_t(O: np.ndarray, D: np.ndarray, n: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Ray parameter where rays enter the half-space behind a plane (``_kernels._plane_t``).

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
        Ray origins (one shared origin or one per ray).
    D : (N, 3) float64
        Directions (unit for ``t`` in mm).
    n : (3,) float64
        Unit normal pointing into the tissue (away from the free side).
    p : (3,) float64, mm
        A point of the plane.

    Returns
    -------
    t : (N,) float64
        Entry parameter, inf where the ray runs parallel to the plane, away from it (a ray
        must cross it going *into* the tissue, ``d . n > 1e-12``) or meets it behind the origin.

    Examples
    --------
    >>> O, D = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    >>> plane_t(O, D, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 30.0]))
    array([30., inf])
    """
    nd = _dot(D, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _dot(p - O, n) / nd
    return _miss(t, (nd > 1e-12) & (t > 0.0))


def hit_ellipsoid(O: np.ndarray, D: np.ndarray, c: np.ndarray, R: np.ndarray, inv_radii: np.ndarray):
    """Entry into a solid ellipsoid and the outward unit normal there (``_kernels._hit_ellipsoid``).

    The ray is mapped to the frame where the ellipsoid is the unit ball (rotate by R^T, scale by
    1/radii); the entry is the smaller root of |o' + t d'|^2 = 1 if it is positive (a ray that
    starts inside does not enter). The normal is the gradient of the implicit function
    |R^T (x - c) / radii|^2 mapped back to the camera frame. The kernel's bounding-sphere cull is a
    speed-up that must not change a hit; it is left out here.

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    c : (3,) float64, mm
        Centre.
    R : (3, 3) float64
        Rotation whose columns are the semi-axes' directions.
    inv_radii : (3,) float64, 1/mm
        Reciprocals of the semi-axes.

    Returns
    -------
    t : (N,) float64
        Entry parameter, inf where missed.
    normal : (N, 3) float64
        Outward unit normal at the entry, NaN where missed.

    Examples
    --------
    >>> t, n = hit_ellipsoid(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([0.0, 0.0, 10.0]),
    ...                      np.eye(3), np.full(3, 0.5))
    >>> float(t[0]), n[0].tolist()
    (8.0, [0.0, 0.0, -1.0])
    """
    e = O - c
    o_l = np.stack([_dot(e, R[:, k]) * inv_radii[k] for k in range(3)], axis=-1)
    d_l = np.stack([_dot(D, R[:, k]) * inv_radii[k] for k in range(3)], axis=-1)
    a = _dot(d_l, d_l)
    b = _dot(d_l, o_l)
    cc = _dot(o_l, o_l) - 1.0
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    t = _miss(t, (disc > 0.0) & (t > 0.0))
    x = _at(O, D, t) - c
    g = np.stack([_dot(x, R[:, k]) * inv_radii[k] * inv_radii[k] for k in range(3)], axis=-1)
    normal = _unit_or_nan(np.stack([_dot(g, R[k, :]) for k in range(3)], axis=-1))
    return t, np.where((t < np.inf)[:, None], normal, np.nan)


def _radial(q: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The part of q (N, 3) across the unit axis a: q - (q . a) a."""
    return q - _dot(q, a)[:, None] * a


def _radial_quadratic(O: np.ndarray, D: np.ndarray, p: np.ndarray, a: np.ndarray, radius: float):
    """``A t^2 + 2 B t + C = 0`` for the ray o + t d at ``radius`` from the axis through ``p`` along
    ``a`` (unit): the coefficients A, B (N,) and the discriminant ``B^2 - A C`` (N,)."""
    q = _radial(O - p, a)
    u = _radial(D, a)
    A = _dot(u, u)
    B = _dot(u, q)
    C = _dot(q, q) - radius * radius
    return A, B, B * B - A * C


def hit_lumen(O: np.ndarray, D: np.ndarray, a: np.ndarray, p: np.ndarray, radius: float):
    """Entry into the tissue *outside* an infinite cylinder, from inside it (``_kernels._hit_lumen``).

    The camera is inside the lumen, so a ray enters the tissue where it leaves the cylinder: the
    larger root of |radial(o + t d - p)|^2 = radius^2. Rays along the axis (no radial motion,
    A <= 1e-15) never reach the wall.

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    a : (3,) float64
        Unit axis direction.
    p : (3,) float64, mm
        A point on the axis.
    radius : float, mm

    Returns
    -------
    t : (N,) float64
        inf where missed.
    normal : (N, 3) float64
        Unit normal pointing toward the axis (out of the tissue), NaN where missed.
    """
    A, B, disc = _radial_quadratic(O, D, p, a, radius)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-B + np.sqrt(np.maximum(disc, 0.0))) / A
    t = _miss(t, (disc > 0.0) & (A > 1e-15) & (t > 0.0))
    r = _radial(_at(O, D, t) - p, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        normal = -r / np.sqrt(_dot(r, r))[:, None]
    return t, np.where((t < np.inf)[:, None], normal, np.nan)


def hit_step(O: np.ndarray, D: np.ndarray, n: np.ndarray, s: np.ndarray, p: np.ndarray, h: float,
             q: np.ndarray):
    """Entry into a wall with a raised step (``_kernels._hit_step``).

    Three candidate faces: the low wall (the plane through p, where (x - p) . s < 0), the raised
    wall (the plane through q = p - h n, where (x - p) . s >= 0) and the riser (the plane through p
    with normal s, between the two walls: -h < (x - p) . n < 0). The nearest valid one wins, in
    that order on ties.

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    n : (3,) float64
        Unit wall normal into the tissue.
    s : (3,) float64
        Unit step direction, along the wall: the +s side is raised toward the camera.
    p : (3,) float64, mm
        A point of the low wall on the step's edge line.
    h : float, mm
        Step height.
    q : (3,) float64, mm
        p - h n, a point of the raised wall.

    Returns
    -------
    t : (N,) float64
        inf where missed.
    normal : (N, 3) float64
        -s on the riser, -n on either wall; NaN where missed.
    """
    t1 = plane_t(O, D, n, p)
    t2 = plane_t(O, D, n, q)
    tr = plane_t(O, D, s, p)
    t1 = _miss(t1, _dot(_at(O, D, t1) - p, s) < 0.0)
    t2 = _miss(t2, _dot(_at(O, D, t2) - p, s) >= 0.0)
    hr = _dot(_at(O, D, tr) - p, n)
    tr = _miss(tr, (hr > -h) & (hr < 0.0))
    t = np.minimum(np.minimum(t1, t2), tr)
    # the riser wins only where it is strictly nearer than both walls (the kernel's order on ties)
    riser = (tr < np.minimum(t1, t2))
    normal = np.where(riser[:, None], -s, -n)
    return t, np.where((t < np.inf)[:, None], normal, np.nan)


def hit_cylinder(O: np.ndarray, D: np.ndarray, p0: np.ndarray, a: np.ndarray, L: float, radius: float):
    """Entry into the side of a finite cylinder (a capsule's shaft; ``_kernels._hit_cylinder``).

    The smaller root of |radial(o + t d - p0)|^2 = radius^2, kept when it is positive and the
    point lies between the ends (0 <= (x - p0) . a <= L).

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    p0 : (3,) float64, mm
        Centre of the first end.
    a : (3,) float64
        Unit axis from p0 to the other end.
    L : float, mm
        Length.
    radius : float
        The shaft's radius, mm.

    Returns
    -------
    t : (N,) float64
        inf where missed.
    normal : (N, 3) float64
        Outward unit (radial) normal, NaN where missed.
    """
    A, B, disc = _radial_quadratic(O, D, p0, a, radius)
    ok = (disc > 0.0) & (A > 1e-15)
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (-B - np.sqrt(np.maximum(disc, 0.0))) / A
    tc = _miss(tc, ok)
    x = _at(O, D, tc) - p0
    along = _dot(x, a)
    tc = _miss(tc, (tc > 0.0) & (along >= 0.0) & (along <= L))
    normal = _unit_or_nan(x - along[:, None] * a)
    return tc, np.where((tc < np.inf)[:, None], normal, np.nan)


def _ellipsoid_of_row(O, D, row):
    R = row[ELL_ROT:ELL_ROT + 9].reshape(3, 3)  # row-major
    return hit_ellipsoid(O, D, row[ELL_CENTRE:ELL_CENTRE + 3], R, row[ELL_INV_RADII:ELL_INV_RADII + 3])


def hit_capsule(O: np.ndarray, D: np.ndarray, P: np.ndarray):
    """Entry into a capsule: its shaft and its two end spheres, nearest wins (the shaft on ties).

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    P : (3, N_PARAMS) float64
        The capsule's row (``CAP_*`` columns) followed by the rows of its end spheres (``ELL_*``).

    Returns
    -------
    t : (N,) float64
    normal : (N, 3) float64
    """
    row = P[0]
    t, n = hit_cylinder(O, D, row[CAP_P0:CAP_P0 + 3], row[CAP_AXIS:CAP_AXIS + 3], row[CAP_LENGTH],
                        row[CAP_RADIUS])
    for k in (1, 2):
        t1, n1 = _ellipsoid_of_row(O, D, P[k])
        closer = t1 < t
        t = np.where(closer, t1, t)
        n = np.where(closer[:, None], n1, n)
    return t, n


def entry_prim(O: np.ndarray, D: np.ndarray, kind: int, P: np.ndarray, pre_t=None, pre_n=None):
    """Entry parameter and outward normal of rays into one primitive (``sim.scene.kernel_entry``).

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    kind : int
        ``KIND_*`` of the primitive.
    P : (R, N_PARAMS) float64
        Its parameter rows, starting at row 0 (a capsule's end spheres follow it).
    pre_t, pre_n : (K, N) and (K, N, 3) float64, optional
        For ``KIND_PRE``: precomputed hits, row ``P[0, PRE_INDEX]``.

    Returns
    -------
    t : (N,) float64
        inf where missed.
    normal : (N, 3) float64
        Outward unit normal, NaN where missed (the kernel leaves whatever it computed there).
    """
    row = P[0]
    if kind == KIND_PLANE:
        n = row[PLANE_NORMAL:PLANE_NORMAL + 3]
        t = plane_t(O, D, n, row[PLANE_POINT:PLANE_POINT + 3])
        return t, np.where((t < np.inf)[:, None], -n, np.nan)
    if kind == KIND_ELLIPSOID:
        return _ellipsoid_of_row(O, D, row)
    if kind == KIND_LUMEN:
        return hit_lumen(O, D, row[LUMEN_AXIS:LUMEN_AXIS + 3], row[LUMEN_POINT:LUMEN_POINT + 3], row[LUMEN_RADIUS])
    if kind == KIND_STEP:
        return hit_step(O, D, row[STEP_NORMAL:STEP_NORMAL + 3], row[STEP_DIR:STEP_DIR + 3],
                        row[STEP_POINT:STEP_POINT + 3], row[STEP_HEIGHT], row[STEP_RAISED:STEP_RAISED + 3])
    if kind == KIND_CAPSULE:
        return hit_capsule(O, D, P[:3])
    if kind == KIND_PRE:
        k = int(row[PRE_INDEX])
        return pre_t[k].copy(), pre_n[k].copy()
    raise ValueError(f"unknown primitive kind {kind}")


def cast_scene(O: np.ndarray, D: np.ndarray, kinds: np.ndarray, rows: np.ndarray, P: np.ndarray,
               pre_t: np.ndarray | None = None, pre_n: np.ndarray | None = None):
    """First surface along each ray: the smallest entry over the primitives (``_kernels.cast_scene``).

    Free space is what lies outside every solid, so the first surface is the nearest entry; on a
    tie the earlier primitive wins. Rays with a non-finite direction hit nothing.

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    kinds : (M,) int
        ``KIND_*`` of each primitive.
    rows : (M,) int
        The row of P where each primitive's parameters start.
    P : (R, N_PARAMS) float64
        The parameter table (``sim.scene._scene_table``).
    pre_t, pre_n : (K, N), (K, N, 3) float64, optional
        Precomputed hits of the ``KIND_PRE`` primitives.

    Returns
    -------
    t : (N,) float64
        Distance (for unit D), inf where nothing is hit.
    normal : (N, 3) float64
        NaN where nothing is hit.
    prim : (N,) int64
        Index of the primitive hit, -1 where nothing.
    """
    N = D.shape[0]
    good = np.all(np.isfinite(D), axis=1)
    Og = O if O.shape[0] == 1 else O[good]
    Dg = D[good]
    best = np.full(Dg.shape[0], np.inf)
    bn = np.full((Dg.shape[0], 3), np.nan)
    bp = np.full(Dg.shape[0], -1, np.int64)
    for j, (kind, r0) in enumerate(zip(kinds, rows)):
        pt = None if pre_t is None else pre_t[:, good]
        pn = None if pre_n is None else pre_n[:, good]
        t, n = entry_prim(Og, Dg, int(kind), P[int(r0):], pt, pn)
        closer = t < best  # strict: the earlier primitive keeps a tie
        best = np.where(closer, t, best)
        bn = np.where(closer[:, None], n, bn)
        bp = np.where(closer, j, bp)
    t_out = np.full(N, np.inf)
    n_out = np.full((N, 3), np.nan)
    p_out = np.full(N, -1, np.int64)
    t_out[good], n_out[good], p_out[good] = best, bn, bp
    return t_out, n_out, p_out


def bumpy_tables(wall):
    """The kernels' view of a :class:`~endo3d.sim.scene.BumpyWall`: (host kind, host row (1, N_PARAMS),
    bumps (B, 5): centre, height, sigma, bounding spheres (B, N_PARAMS) as ellipsoid rows of radius
    sqrt((4.5 sigma)^2 + height^2)), as ``BumpyWall.entry`` builds them."""
    from endo3d.sim.scene import _ellipsoid_row
    host_kind, HP = wall.host._kernel_table()
    BP = np.array([[*b.centre, b.height_mm, b.sigma_mm] for b in wall.bumps], np.float64).reshape(-1, 5)
    SP = np.array([_ellipsoid_row(b.centre, np.eye(3), (math.sqrt((4.5 * b.sigma_mm) ** 2 + b.height_mm ** 2),) * 3)
                   for b in wall.bumps])
    return host_kind, HP, BP, SP


def scene_table(scene, origin: np.ndarray, dirs: np.ndarray):
    """The kernels' view of a scene, with the bumpy walls' hits from :func:`bumpy_entry`.

    Returns (kinds, rows, P, pre_t, pre_n) as ``sim.scene._scene_table`` does (same rows).
    """
    from endo3d.sim.scene import BumpyWall
    kinds, rows, tables, pre = [], [], [], []
    n_rows = 0
    O = np.asarray(origin, np.float64).reshape(1, 3)
    D = np.asarray(dirs, np.float64).reshape(-1, 3)
    for p in scene.primitives:
        if isinstance(p, BumpyWall):
            host_kind, HP, BP, SP = bumpy_tables(p)
            ok = np.all(np.isfinite(D), axis=1)
            pre.append(bumpy_entry(O, np.where(ok[:, None], D, np.array([0.0, 0.0, 1.0])), host_kind, HP, BP, SP))
            kind, T = KIND_PRE, np.zeros((1, HP.shape[1]))
            T[0, PRE_INDEX] = len(pre) - 1
        else:
            kind, T = p._kernel_table()
        kinds.append(kind)
        rows.append(n_rows)
        tables.append(T)
        n_rows += T.shape[0]
    pre_t = np.stack([h[0] for h in pre]) if pre else None
    pre_n = np.stack([h[1] for h in pre]) if pre else None
    return np.array(kinds), np.array(rows), np.concatenate(tables), pre_t, pre_n


def cast_rays(scene, origin: np.ndarray, dirs: np.ndarray):
    """:func:`endo3d.sim.scene.cast_rays` by the reference: (t (N,), normal (N, 3), prim (N,)).

    Parameters
    ----------
    scene : endo3d.sim.scene.Scene
    origin : (3,) float64, mm
        Common origin, in free space.
    dirs : (N, 3) float64
        Unit directions.
    """
    O = np.asarray(origin, np.float64).reshape(1, 3)
    D = np.asarray(dirs, np.float64).reshape(-1, 3)
    return cast_scene(O, D, *scene_table(scene, O[0], D))


# ====================================================================== 2. the pattern light
def _pattern_grid(d: np.ndarray, r: np.ndarray, R: np.ndarray, a0, da, b0, db, shape):
    """Where rays from the projector (offsets d (N, 3) from its centre, lengths r) fall on the pattern
    grid: (col, row) float64, and whether they lie on it (in front of the projector, inside the grid)."""
    rows_, cols = shape
    px, py, pz = (_dot(d, R[:, k]) for k in range(3))  # projector frame: R^T d
    with np.errstate(divide="ignore", invalid="ignore"):
        col = (px / r - a0) / da
        row = (py / r - b0) / db
    on = (r > 0.0) & (pz > 0.0) & (col >= 0.0) & (col <= cols - 1) & (row >= 0.0) & (row <= rows_ - 1)
    return col, row, on


def _bilinear(img: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear samples (float64) of img (rows, cols) at grid points inside it; the last cell is
    closed (a point on the last row or column uses the cell before it)."""
    rows_, cols = img.shape
    c0 = np.minimum(col.astype(np.int64), cols - 2)
    r0 = np.minimum(row.astype(np.int64), rows_ - 2)
    fc = col - c0
    fr = row - r0
    return ((img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc) * (1 - fr)
            + (img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc) * fr)


def pattern_light(X, normals, R, t, img, a0, da, b0, db, ref_mm):
    """Pattern irradiance at surface points, without shadows (``_kernels.pattern_light``).

    Each point's direction from the projector, in direction cosines of the projector frame (alpha,
    beta), picks the pattern's intensity I (bilinear on its grid); the irradiance of a point source
    is I cos(incidence) (ref_mm / r)^2.

    Parameters
    ----------
    X : (N, 3) float64, mm
        Surface points, camera frame.
    normals : (N, 3) float
        Outward unit normals.
    R : (3, 3) float64
        Camera-from-projector rotation.
    t : (3,) float64, mm
        The projector's centre in the camera frame.
    img : (rows, cols) float32
        Pattern intensity; columns <-> alpha, rows <-> beta.
    a0, da, b0, db : float
        alpha of column 0 and its step, beta of row 0 and its step.
    ref_mm : float
        Distance where the irradiance equals I (frontal).

    Returns
    -------
    E : (N,) float32
        Irradiance (0 off the pattern or facing away).
    I : (N,) float32
        Pattern intensity (0 off the pattern).
    r : (N,) float64, mm
        Distance to the projector.
    ldir : (N, 3) float64
        Unit vector from each point to the projector (0 where r = 0).
    """
    X = np.asarray(X, np.float64)
    n = X.shape[0]
    d = X - t
    r = np.sqrt(_dot(d, d))
    with np.errstate(divide="ignore", invalid="ignore"):
        ldir = np.where((r > 0.0)[:, None], -d / r[:, None], 0.0)
    col, row, on = _pattern_grid(d, r, R, a0, da, b0, db, img.shape)
    v = np.zeros(n)
    v[on] = _bilinear(img, col[on], row[on])
    cos_i = _dot(normals, ldir)
    lit = on & (cos_i > 0.0)
    E = np.zeros(n, F32)
    E[lit] = (v[lit] * cos_i[lit] * (ref_mm / r[lit]) ** 2).astype(F32)
    return E, v.astype(F32), r, ldir


# ====================================================================== 3. shading
_INV_2PI = 1.0 / (2.0 * np.pi)
_TWO_PI_32 = F32(2.0 * np.pi)
# odd Taylor coefficients of sin, float32
_S3, _S5, _S7, _S9, _S11 = (F32(c) for c in (-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0,
                                              -1.0 / 39916800.0))


def _sin_poly32(q: np.ndarray) -> np.ndarray:
    """sin(2 pi q) for float32 turns q in [-1/2, 1/2]: fold to [-1/4, 1/4], odd polynomial to x^11."""
    aq = np.abs(q)
    q = np.where(aq > F32(0.25), np.where(q > 0, F32(0.5) - aq, aq - F32(0.5)), q)
    z = q * _TWO_PI_32
    z2 = z * z
    return z * (F32(1.0) + z2 * (_S3 + z2 * (_S5 + z2 * (_S7 + z2 * (_S9 + z2 * _S11)))))


def sin32(x: np.ndarray) -> np.ndarray:
    """sin of float32 values as the kernels compute it (``_kernels._sin32``).

    The range reduction to turns is exact in float64; the polynomial runs in float32 (within 4e-7
    of ``np.sin``).

    Parameters
    ----------
    x : array of float32, radians

    Returns
    -------
    array of float32

    Examples
    --------
    >>> x = np.linspace(-100, 100, 1001, dtype=np.float32)
    >>> bool(np.max(np.abs(sin32(x) - np.sin(x.astype(np.float64)))) < 4e-7)
    True
    """
    q64 = np.asarray(x, F32).astype(F64) * _INV_2PI
    return _sin_poly32((q64 - np.floor(q64 + 0.5)).astype(F32))


def solid_noise(X: np.ndarray, kdirs: np.ndarray, phases: np.ndarray, amps: np.ndarray) -> np.ndarray:
    """Sum of plane waves at points (``_kernels.solid_noise_fast``, ``_noise_block``).

    out = sum_k amps[k] sin32(X . kdirs[k] + phases[k]), accumulated in float32 in the order of k.
    The kernel is compiled with fast-math contraction: its sums may round differently (compare
    with a tolerance of a few 1e-6 per unit amplitude and unit phase magnitude).

    Parameters
    ----------
    X : (N, 3) float32, mm
    kdirs : (K, 3) float32, rad/mm
    phases, amps : (K,) float32

    Returns
    -------
    (N,) float32
    """
    X = np.asarray(X, F32)
    out = np.zeros(X.shape[0], F32)
    for k in range(kdirs.shape[0]):
        arg = X[:, 0] * kdirs[k, 0] + X[:, 1] * kdirs[k, 1] + X[:, 2] * kdirs[k, 2] + phases[k]
        out += amps[k] * sin32(arg)
    return out


_LOG2E_32 = F32(1.4426950408889634)
_LN2_HI_32 = F32(0.693359375)
_LN2_LO_32 = F32(-2.12194440e-4)
_POW2_NEG_32 = np.ldexp(F32(1.0), -np.arange(128)).astype(F32)  # 2^-k, exact in float32
_EXP_C = [F32(1.0 / f) for f in (1.0, 1.0, 2.0, 6.0, 24.0, 120.0, 720.0, 5040.0)]


def exp_neg32(y: np.ndarray) -> np.ndarray:
    """exp(-y) of float32 y >= 0, 0 from 87 on (``_kernels._exp_neg32``).

    Cody-Waite reduction by ln 2 (split in two parts), degree-7 Taylor polynomial, times 2^-k.

    Examples
    --------
    >>> y = np.linspace(0, 20, 201, dtype=np.float32)
    >>> bool(np.max(np.abs(exp_neg32(y) / np.exp(-y.astype(np.float64)) - 1)) < 1e-6)
    True
    """
    y = np.asarray(y, F32)
    x = -np.minimum(y, F32(87.0))
    k = np.floor(x * _LOG2E_32 + F32(0.5))
    r = (x - k * _LN2_HI_32) - k * _LN2_LO_32
    p = _EXP_C[7]
    for c in _EXP_C[6::-1]:
        p = c + r * p
    e = p * _POW2_NEG_32[(-k).astype(np.int64)]
    return np.where(y < F32(87.0), e, F32(0.0)).astype(F32)


def defocus_sigma(depth: np.ndarray, blur_px: float, defocus_px_mm: float, focus_mm: float):
    """PSF sigma per pixel (``_kernels.defocus_sigma``): sqrt(blur^2 + (k |1/z - 1/f|)^2).

    Parameters
    ----------
    depth : array of float, mm
        Depth (or distance) per pixel; non-finite values count as in focus.
    blur_px : float, px
        In-focus blur sigma.
    defocus_px_mm : float, px mm
        Thin-lens defocus gain k.
    focus_mm : float, mm
        In-focus distance f.

    Returns
    -------
    sigma : float32, same shape as depth, px
    lo, hi : float
        Its minimum and maximum.

    Examples
    --------
    >>> s, lo, hi = defocus_sigma(np.array([30.0, np.nan]), 0.5, 0.0, 30.0)
    >>> s.tolist(), lo, hi
    ([0.5, 0.5], 0.5, 0.5)
    """
    z = np.asarray(depth).astype(F64)
    z = np.where(np.isfinite(z), z, focus_mm)
    df = defocus_px_mm * np.abs(1.0 / z - 1.0 / focus_mm)
    s = np.sqrt(blur_px * blur_px + df * df).astype(F32)
    return s, float(s.min()), float(s.max())


@dataclass
class Prepass:
    """What :func:`render_prepass` computes (flat arrays over the H W pixels, row-major)."""

    depth: np.ndarray  # (N,) float32 z of the hit point, mm; NaN where nothing
    w_film: np.ndarray | None  # (N,) float32 liquid-film noise (None when off)
    E: np.ndarray  # (N,) float32 pattern irradiance before shadows
    on_idx: np.ndarray  # (n_on,) int64 pixels where the pattern's intensity exceeds 1e-6, increasing
    sigma: np.ndarray | None  # (N,) float32 defocus sigma, px (None when off)
    srange: tuple[float, float]  # its minimum and maximum (inf, -inf when off)
    n_valid: int  # pixels that hit a surface


def render_prepass(rays, t, nrm, w_on, kd_w, ph_w, am_w, pat_on, R, tp, img, colmask, a0, da, b0, db, ref_mm,
                   sig_on, blur_px, defocus_px_mm, focus_mm) -> Prepass:
    """First per-pixel pass: depth, the film noise, the pattern irradiance (``_kernels.render_prepass``).

    Parameters
    ----------
    rays : (H, W, 3) float64
        Unit pixel rays (camera at the origin).
    t : (H W,) float64, mm
        Hit distance per pixel, inf where nothing.
    nrm : (H W, 3) float32 or float64
        Outward unit normals.
    w_on : bool
        Compute the liquid-film noise (:func:`solid_noise` of the float32 hit points; 0 where missed).
    kd_w, ph_w, am_w : float32 arrays
        Its wave vectors, phases, amplitudes.
    pat_on : bool
        There is a pattern.
    R, tp, img, a0, da, b0, db, ref_mm
        As :func:`pattern_light`.
    colmask : (cols,) bool
        Columns of ``img`` with a non-zero value: a point whose cell has none is dark (skipped).
    sig_on : bool
        Compute the defocus sigma (:func:`defocus_sigma` of the float32 depth).
    blur_px, defocus_px_mm, focus_mm : float

    Returns
    -------
    Prepass
    """
    H, W = rays.shape[:2]
    D = rays.reshape(-1, 3)
    hit = t < np.inf
    tv = np.where(hit, t, 0.0)
    X = D * tv[:, None]  # float64 hit points, the origin where missed
    X32 = X.astype(F32)  # the noise fields' points
    depth = np.where(hit, X32[:, 2], F32(np.nan))
    sigma, srange = None, (np.inf, -np.inf)
    if sig_on:
        sigma, lo, hi = defocus_sigma(depth, blur_px, defocus_px_mm, focus_mm)
        srange = (lo, hi)
    E = np.zeros(H * W, F32)
    on_idx = np.zeros(0, np.int64)
    if pat_on:
        d = X - tp
        r = np.sqrt(_dot(d, d))
        col, row, on = _pattern_grid(d, r, R, a0, da, b0, db, img.shape)
        on &= hit
        cols = img.shape[1]
        c0 = np.minimum(np.where(on, col, 0.0).astype(np.int64), cols - 2)
        on &= colmask[c0] | colmask[c0 + 1]  # a cell of dark columns gives I = 0: skipped
        I = np.zeros(H * W)
        I[on] = _bilinear(img, col[on], row[on])
        on &= I > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_i = _dot(nrm, -(D * t[:, None] - tp) / r[:, None])
        lit = on & (cos_i > 0.0)
        E[lit] = (I[lit] * cos_i[lit] * (ref_mm / r[lit]) ** 2).astype(F32)
        on_idx = np.nonzero(on)[0]
    w_film = solid_noise(X32, kd_w, ph_w, am_w) if w_on else None
    return Prepass(depth, w_film, E, on_idx, sigma, srange, int(hit.sum()))


def quantile_valid(w: np.ndarray, t: np.ndarray, q: float) -> float:
    """Linear quantile q of w over the pixels that hit a surface (``_kernels.quantile_valid``).

    The order statistics k0 = floor(q (n - 1)) and k0 + 1 of the hit pixels' values, blended
    x0 + (x1 - x0) frac in float64 (``np.quantile``'s linear method up to its rounding, which blends
    from the upper value when frac >= 1/2); NaN when no pixel hits.

    Parameters
    ----------
    w : (N,) float32
    t : (N,) float64
        Hit distances, inf where nothing.
    q : float
        In [0, 1].

    Examples
    --------
    >>> quantile_valid(np.array([4, 1, 3, 9], np.float32), np.array([1, 1, 1, np.inf]), 0.25)
    2.0
    """
    v = np.sort(w[t < np.inf]).astype(F64)
    n = v.size
    if n == 0:
        return float("nan")
    pos = q * (n - 1)
    k0 = min(max(int(np.floor(pos)), 0), n - 1)
    k1 = min(k0 + 1, n - 1)
    return float(v[k0] + (v[k1] - v[k0]) * (pos - k0))


def shadow_rays(rays: np.ndarray, t: np.ndarray, idx: np.ndarray, tp: np.ndarray):
    """Rays from the projector centre to the hit points of some pixels (``_kernels.shadow_rays``).

    Parameters
    ----------
    rays : (H, W, 3) float64
    t : (H W,) float64, mm
    idx : (M,) int
        Flat pixel indices (hits).
    tp : (3,) float64, mm
        Projector centre, camera frame.

    Returns
    -------
    dirs : (M, 3) float64
        Unit directions.
    r : (M,) float64, mm
        Distances.
    """
    d = rays.reshape(-1, 3)[idx] * t[idx][:, None] - tp
    r = np.sqrt(_dot(d, d))
    return d / r[:, None], r


def apply_shadows(idx, t_shadow, r, E):
    """Projector shadows (``_kernels.apply_shadows``): a point is lit when the projector's ray to it
    hits nothing before it (within 1e-7 relative and 1 um, for the rounding of t).

    Parameters
    ----------
    idx : (M,) int
        Flat pixel indices.
    t_shadow : (M,) float64, mm
        First hit of the projector's ray toward each.
    r : (M,) float64, mm
        Distance to each.
    E : (N,) float32
        Irradiance; a copy is returned with the shadowed points at 0.

    Returns
    -------
    E : (N,) float32
    vis : (M,) bool
        Lit (the kernel writes it at idx of its ``lit`` array).
    """
    vis = t_shadow >= r * (1 - 1e-7) - 1e-3
    E = E.copy()
    E[idx[~vis]] = 0.0
    return E, vis


def _pow_by_squares(c: np.ndarray, *powers: int) -> np.ndarray:
    """Product of c^p for the powers of two given, from repeated squaring, multiplied in that order
    (the kernels' cos^60 = c^32 c^16 c^8 c^4 and ch^80 = c^64 c^16)."""
    sq = {1: c}
    p = 1
    while p < max(powers):
        sq[2 * p] = sq[p] * sq[p]
        p *= 2
    out = sq[powers[0]]
    for q in powers[1:]:
        out = out * sq[q]
    return out


def render_shade(hits, films, texture, colours, scales):
    """Second per-pixel pass: albedo, specular strengths, white and laser radiance (``_kernels.render_shade``).

    The inputs are the kernel's bundles (``_kernels.ShadeHits``, ``ShadeFilms``, ``ShadeTexture``,
    ``ShadeColours``, ``ShadeScales``); see the kernel's docstring for each field. Albedo: tissue
    colour times (1 + 0.1 texture) and minus vessels exp(-(v / 0.05)^2) times the vessel colour,
    or the metal colour on metal primitives. White light from the tip: (albedo cos + gain s_w
    cos^60) (ref / r)^2; the laser: albedo at its wavelength times E, plus gain s_l E ch^80 of the
    half vector between the eye and the projector where the pattern lights a specular point.

    Returns
    -------
    white : (3, H, W) float32
        White-light radiance (times ``white_scale`` and ``snr``), 0 where nothing is hit.
    laser : (H, W) float32
        Laser radiance (times ``laser_scale`` and ``snr``), 0 where nothing is hit.
    bbox : (4,) int64
        (row0, row1, col0, col1), inclusive, of the pixels with laser light; (H, -1, W, -1): none.
    """
    rays, t, nrm, prim, metal, E, tp = hits
    w_wet, thr_wet, wet_on, w_liq, thr_liq, liq_on = films
    tex_on, kd1, ph1, am1, kd2, ph2, am2 = texture
    lw, tissue, metal_rgb, vessel_rgb = colours
    spec_on, spec_gain, ref_mm, white_scale, snr, laser_scale = scales
    H, W = rays.shape[:2]
    N = H * W
    D = rays.reshape(N, 3)
    hit = t < np.inf
    X = D * np.where(hit, t, 0.0)[:, None]
    rs = np.where(hit, np.sqrt(_dot(X, X)), 1.0)
    eye = -X / rs[:, None]  # unit vector to the camera
    n64 = nrm.astype(F64)
    cw = np.maximum(_dot(n64, eye), 0.0)
    fall = (ref_mm / rs) ** 2
    # albedo (float32): tissue with texture and vessels, or metal
    tissue = np.asarray(tissue, F32)
    if tex_on:
        X32 = X.astype(F32)
        f = F32(1.0) + F32(0.10) * solid_noise(X32, kd1, ph1, am1)
        q = solid_noise(X32, kd2, ph2, am2) / F32(0.05)
        ves = exp_neg32(q * q)
        alb = np.stack([tissue[c] * f * (F32(1.0) - ves * F32(vessel_rgb[c])) for c in range(3)])
    else:
        alb = np.repeat(tissue[:, None], N, axis=1)
    is_metal = np.zeros(N, bool)
    known = (prim >= 0) & (prim < metal.shape[0])
    is_metal[known] = metal[prim[known]]
    alb[:, is_metal] = np.asarray(metal_rgb, F32)[:, None]
    # specular strengths (float32) of the liquid film, metal and liquid blobs
    sw = np.zeros(N, F32)
    sl = np.zeros(N, F32)
    if spec_on:
        mf = is_metal.astype(F32)
        wet = np.clip((w_wet - F32(thr_wet)) / F32(0.08), F32(0), F32(1)) if wet_on else np.zeros(N, F32)
        liq = np.clip((w_liq - F32(thr_liq)) / F32(0.08), F32(0), F32(1)) if liq_on else np.zeros(N, F32)
        sw = F32(0.6) * wet + F32(0.35) * mf + F32(6.0) * liq
        sl = F32(2.5) * wet + F32(1.5) * mf + F32(25.0) * liq
    # white light: products of float32 factors are rounded to float32 where the kernel stores them
    spec = float(spec_gain) * sw.astype(F64) * _pow_by_squares(cw, 32, 16, 8, 4)  # cos^60
    white = np.zeros((3, N), F32)
    for c in range(3):
        lin = ((alb[c] * cw + spec) * fall).astype(F32)
        white[c] = np.where(hit, ((lin.astype(F64) * F64(white_scale)).astype(F32) * F32(snr)), F32(0))
    # laser: Lambertian part everywhere
    a_l = (alb[0].astype(F64) * F64(lw[0]) + alb[1].astype(F64) * F64(lw[1]) + alb[2].astype(F64) * F64(lw[2]))
    a_l = a_l.astype(F32).astype(F64)
    E64 = E.astype(F64)
    lz = a_l * E64
    # the highlight, where the pattern lights a specular point and the half vector faces the normal
    lobe = (E64 > 0.0) & hit & (sl > 0.0)
    j = np.nonzero(lobe)[0]
    Xj = D[j] * t[j][:, None]
    rj = np.sqrt(_dot(Xj, Xj))
    to_p = tp - Xj
    half = to_p / np.sqrt(_dot(to_p, to_p))[:, None] + (-Xj / rj[:, None])
    hn = np.sqrt(_dot(half, half))
    with np.errstate(divide="ignore", invalid="ignore"):
        ch = _dot(n64[j], half) / hn
    keep = (hn > 1e-12) & (ch > 0.0)
    j, ch = j[keep], ch[keep]
    lz[j] = a_l[j] * E64[j] + float(spec_gain) * sl[j].astype(F64) * E64[j] * _pow_by_squares(ch, 64, 16)
    laser = np.where(hit, (lz.astype(F32).astype(F64) * F64(laser_scale)).astype(F32) * F32(snr), F32(0))
    laser = laser.reshape(H, W)
    lit = (laser > 0) & (E.reshape(H, W) > 0) & hit.reshape(H, W)
    return white.reshape(3, H, W), laser, _bbox(lit)


def _bbox(mask: np.ndarray) -> np.ndarray:
    """(row0, row1, col0, col1), inclusive, of the True pixels of a (H, W) mask; (H, -1, W, -1) if none."""
    H, W = mask.shape
    rr, cc = np.nonzero(mask)
    if rr.size == 0:
        return np.array([H, -1, W, -1], np.int64)
    return np.array([rr.min(), rr.max(), cc.min(), cc.max()], np.int64)


# ====================================================================== 4. the sensor
def blur_positions(sigma: np.ndarray, levels: np.ndarray):
    """Position of each pixel's sigma among four blur levels (``_kernels.blur_positions``).

    pos = np.interp(sigma, levels, [0, 1, 2, 3]), written piece by piece as the kernel computes it
    ((x - l_k) / (l_{k+1} - l_k) + k, float64, then float32); level k weighs a pixel by
    max(1 - |pos - k|, 0).

    Parameters
    ----------
    sigma : (H, W) float32, px
    levels : (4,) float64, px
        Increasing blur sigmas.

    Returns
    -------
    pos : (H, W) float32
    boxes : (4, 4) int64
        Per level, (row0, row1, col0, col1) inclusive of the pixels with a positive weight
        (|pos - k| < 1); (H, -1, W, -1) where there are none.
    """
    x = sigma.astype(F64)
    l0, l1, l2, l3 = (float(v) for v in levels)
    pos = np.select([x <= l0, x >= l3, x < l1, x < l2],
                    [0.0, 3.0, (x - l0) / (l1 - l0), 1.0 + (x - l1) / (l2 - l1)],
                    2.0 + (x - l2) / (l3 - l2)).astype(F32)
    boxes = np.stack([_bbox(np.abs(pos - F32(k)) < 1) for k in range(4)])
    return pos, boxes


def add_level(out: np.ndarray | None, b: np.ndarray, pos: np.ndarray, k: int) -> np.ndarray:
    """One blur level's share (``_kernels.add_level``): out + max(1 - |pos - k|, 0) b, float32.

    ``out`` None stands for the kernel's ``first`` (no previous sum).
    """
    w = np.maximum(F32(1.0) - np.abs(pos - F32(k)), F32(0.0))
    return b * w if out is None else out + b * w


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's output function of uint64 values (``_kernels._mix64``); products wrap mod 2^64.

    Examples
    --------
    >>> hex(int(mix64(np.array([1], np.uint64))[0]))
    '0x5692161d100b05e5'
    """
    x = np.asarray(x, np.uint64)
    x = (x ^ (x >> np.uint64(30))) * _MIX1
    x = (x ^ (x >> np.uint64(27))) * _MIX2
    return x ^ (x >> np.uint64(31))


def _ln_mantissa(m: np.ndarray) -> np.ndarray:
    """ln m for m in [sqrt(2)/2, sqrt(2)]: 2 atanh((m - 1) / (m + 1)) by its series to a^11."""
    a = (m - 1.0) / (m + 1.0)
    a2 = a * a
    return 2.0 * a * (1.0 + a2 * (1.0 / 3.0 + a2 * (0.2 + a2 * (1.0 / 7.0 + a2 * (1.0 / 9.0 + a2 / 11.0)))))


def gauss_pairs(seed, start: int, n: int) -> np.ndarray:
    """Standard normals of counters start .. start + n - 1, two per counter (``_kernels.gauss_pairs``).

    Counter j gives 64 random bits x = mix64(seed + (j + 1) * golden gamma); the high 32 bits make
    a uniform U in (0, 1), the low 32 bits a uniform T in [0, 1]; Box-Muller gives
    sqrt(-2 ln U) (cos 2 pi T, sin 2 pi T). ln U is the exponent of U times ln 2 plus the series
    of its mantissa; the sines are :func:`sin32`'s polynomial in turns.

    Parameters
    ----------
    seed : uint64
    start, n : int

    Returns
    -------
    (2 n,) float32
        out[2 j] = r cos, out[2 j + 1] = r sin of counter start + j.

    Examples
    --------
    >>> z = gauss_pairs(np.uint64(3), 0, 50_000)
    >>> bool(abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.02)
    True
    """
    ctr = np.uint64(start + 1) + np.arange(n, dtype=np.uint64)
    x = mix64(np.uint64(seed) + ctr * _GOLDEN)
    U = ((x >> np.uint64(32)).astype(np.int64).astype(F64) + 0.5) * 2.0 ** -32  # in (0, 1)
    T = ((x & np.uint64(0xFFFFFFFF)).astype(np.int64).astype(F64) * 2.0 ** -32).astype(F32)  # in [0, 1]
    # ln U from its bits: exponent and mantissa in [1, 2), folded to [sqrt(2)/2, sqrt(2)]
    bits = U.view(np.int64)
    e = ((bits >> 52) - 1023).astype(F64)
    m = ((bits & np.int64((1 << 52) - 1)) | np.int64(1023 << 52)).view(F64)
    big = m > math.sqrt(2.0)
    m = np.where(big, 0.5 * m, m)
    e = np.where(big, e + 1.0, e)
    r = np.sqrt(-2.0 * (e * math.log(2.0) + _ln_mantissa(m))).astype(F32)
    out = np.empty(2 * n, F32)
    out[0::2] = r * sin_turns32(T + F32(0.25))
    out[1::2] = r * sin_turns32(T)
    return out


def sin_turns32(q: np.ndarray) -> np.ndarray:
    """sin(2 pi q) of float32 turns q (``_kernels._sin_turns32``): reduced to [-1/2, 1/2] in float32,
    then :func:`sin32`'s polynomial."""
    q = np.asarray(q, F32)
    return _sin_poly32(q - np.floor(q + F32(0.5)))


def gauss_fill(seed, n: int) -> np.ndarray:
    """The first n normals of a seed's stream (``_kernels.gauss_fill``): counters 0, 1, ..., two each."""
    return gauss_pairs(seed, 0, (n + 1) // 2)[:n]


def readout(s: np.ndarray, z: np.ndarray | None, fw, rn2, black, gain) -> np.ndarray:
    """Linear signal (share of full well) to DN, float32 (``_kernels._readout``).

    Electrons e = max(s, 0) fw; with noise, plus sqrt(e + read_noise^2) z (shot and read noise as
    one Gaussian); DN = black + e / fw gain.

    Parameters
    ----------
    s : float32 array
    z : float32 array or None
        Standard normals of the same shape (None: no noise).
    fw, rn2, black, gain : float32
        Full well (e-), read noise squared (e-^2), black level (DN), DN of full well above black.
    """
    fw, rn2, black, gain = F32(fw), F32(rn2), F32(black), F32(gain)
    e = np.maximum(s, F32(0.0)) * fw
    if z is not None:
        e = e + np.sqrt(e + rn2) * z
    return black + e / fw * gain


def _quantize(dn: np.ndarray) -> np.ndarray:
    """DN to uint8: rounded half to even, clipped to 0 .. 255."""
    return np.clip(np.rint(dn), F32(0), F32(255)).astype(np.uint8)


def readout_flat(sig, seed, noise, fw, rn2, black, gain, quantize):
    """Sensor readout of a flat float32 signal (``_kernels.readout_flat``): value i gets normal i of
    the seed's stream (:func:`gauss_fill`). Returns uint8 if ``quantize`` else float32 DN."""
    z = gauss_fill(seed, sig.shape[0]) if noise else None
    dn = readout(sig, z, fw, rn2, black, gain)
    return _quantize(dn) if quantize else dn


def compose_readout(white, wcoef, laser, lr0, lc0, lcoef, has_laser, vig, has_vig, seed, noise,
                    fw, rn2, black, gain, quantize):
    """Compose a frame and read it out (``_kernels.compose_readout``).

    Signal of channel c: (wcoef[c] white[min(c, P - 1)] + lcoef[c] laser (a crop at (lr0, lc0)))
    times vignetting, float32. Row v's normals are the counters v * ceil(3 W / 2) on, value
    c * W + u for channel c, column u.

    Parameters
    ----------
    white : (P, H, W) float32, P = 1 or 3
    wcoef, lcoef : (3,) float32
    laser : (h, w) float32
        A crop of the frame at (lr0, lc0), zero outside.
    has_laser, has_vig, noise, quantize : bool
    vig : (H, W) float32
    seed : uint64
    fw, rn2, black, gain : float32
        As :func:`readout`.

    Returns
    -------
    (H, W, 3) uint8 if ``quantize`` else float32 DN.
    """
    P, H, W = white.shape
    wcoef, lcoef = np.asarray(wcoef, F32), np.asarray(lcoef, F32)
    S = np.stack([wcoef[c] * white[min(c, P - 1)] for c in range(3)])  # (3, H, W)
    if has_laser:
        lh, lw_ = laser.shape
        v0, v1 = max(lr0, 0), min(lr0 + lh, H)
        for c in range(3):
            S[c, v0:v1, lc0:lc0 + lw_] = S[c, v0:v1, lc0:lc0 + lw_] + lcoef[c] * laser[v0 - lr0:v1 - lr0]
    if has_vig:
        S = S * vig
    z = None
    if noise:
        pairs = (3 * W + 1) // 2
        z = np.stack([gauss_pairs(seed, v * pairs, pairs)[:3 * W].reshape(3, W) for v in range(H)], axis=1)
    dn = readout(S, z, fw, rn2, black, gain)
    out = _quantize(dn) if quantize else dn
    return np.moveaxis(out, 0, -1)


def pupil_mask(Hp: int, Wp: int, lim: float) -> np.ndarray:
    """(Hp, Wp) bool: the FFT frequencies (``np.fft.fftfreq`` order) with fx^2 + fy^2 <= lim
    (``sim.render._pupil_count`` counts them): the imaging aperture in the frequency domain."""
    fy = np.fft.fftfreq(Hp)[:, None]
    fx = np.fft.fftfreq(Wp)[None, :]
    return fx * fx + fy * fy <= lim


def fill_pupil(shape: tuple[int, int], lim: float, z: np.ndarray):
    """A random pupil field (``_kernels.fill_pupil``): z[2 j] + i z[2 j + 1] at the j-th frequency
    of the aperture in row-major order, zero elsewhere. Returns (field complex64, count)."""
    mask = pupil_mask(shape[0], shape[1], lim)
    n = int(mask.sum())
    field = np.zeros(shape, np.complex64)
    field[mask] = z[0:2 * n:2] + 1j * z[1:2 * n:2].astype(np.complex64)
    return field, n


def speckle_from_field(u: np.ndarray, H: int, W: int, contrast: float) -> np.ndarray:
    """Speckle of a complex field (``_kernels.speckle_from_field``): S = |u|^2 on the top-left
    H x W, out = 1 + contrast (S / mean(S) - 1), float32 (mean 1).

    The mean is summed as the kernel does (float64, row by row, left to right) so it is bit-equal.
    """
    c = u[:H, :W]
    S = (c.real * c.real + c.imag * c.imag).astype(F32)
    rows = np.cumsum(S.astype(F64), axis=1)[:, -1]  # sequential sums, not numpy's pairwise ones
    mean = F32(np.cumsum(rows)[-1] / (H * W))
    return F32(1.0) + F32(contrast) * (S / mean - F32(1.0))


def multiply_speckle(laser: np.ndarray, S: np.ndarray, r0: int, c0: int) -> np.ndarray:
    """laser (a crop at (r0, c0) of the frame) times the frame's speckle S (``_kernels.multiply_speckle``)."""
    h, w = laser.shape
    return laser * S[r0:r0 + h, c0:c0 + w]


# ====================================================================== 5. calibration boards
@dataclass
class BoardPass:
    """What :func:`board_pass` computes, (H, W) each."""

    xb: np.ndarray  # float64 board coordinates, mm (NaN: not on the plane)
    yb: np.ndarray
    depth: np.ndarray  # float32 z, mm (NaN)
    wl: np.ndarray  # float32 white-light factor cos (ref / r)^2 (0 off the plane)
    E: np.ndarray | None  # float32 pattern irradiance without shadows (None without a pattern)


def board_pass(rays, R, t, pat_on, PR, pt, img, colmask, a0, da, b0, db, ref_mm) -> BoardPass:
    """The board's plane seen by every pixel (``_kernels.board_pass``).

    Parameters
    ----------
    rays : (H, W, 3) float64
        Unit pixel rays.
    R, t : (3, 3), (3,) float64
        Board pose: X = R X_b + t (mm); the plane's normal R[:, 2] points away from the camera.
    pat_on : bool
    PR, pt, img, colmask, a0, da, b0, db
        The projector and its pattern, as :func:`render_prepass`.
    ref_mm : float

    Returns
    -------
    BoardPass
    """
    H, W = rays.shape[:2]
    D = rays.reshape(-1, 3)
    n = R[:, 2]
    nd = _dot(D, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = _dot(t, n) / nd
    ok = (nd > 1e-9) & (tt > 0)
    X = D * tt[:, None]
    q = X - t
    r = np.sqrt(_dot(X, X))
    xb = np.where(ok, _dot(q, R[:, 0]), np.nan)
    yb = np.where(ok, _dot(q, R[:, 1]), np.nan)
    depth = np.where(ok, X[:, 2], np.nan).astype(F32)
    with np.errstate(divide="ignore", invalid="ignore"):
        wl = np.where(ok, np.minimum(nd, 1.0) * (ref_mm / r) ** 2, 0.0).astype(F32)
    E = None
    if pat_on:
        E = np.zeros(H * W, F32)
        e = X[ok] - pt
        re = np.sqrt(_dot(e, e))
        col, row, on = _pattern_grid(e, re, PR, a0, da, b0, db, img.shape)
        c0 = np.minimum(np.where(on, col, 0.0).astype(np.int64), img.shape[1] - 2)
        on &= colmask[c0] | colmask[c0 + 1]
        I = _bilinear(img, np.where(on, col, 0.0), np.where(on, row, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            cos_i = _dot(n, e) / re  # the board's outward normal is -n, the way to the projector -e / r
        lit = on & (cos_i > 0.0)
        Eo = np.zeros(e.shape[0], F32)
        Eo[lit] = (I[lit] * cos_i[lit] * (ref_mm / re[lit]) ** 2).astype(F32)
        E[ok] = Eo
        E = E.reshape(H, W)
    return BoardPass(xb.reshape(H, W), yb.reshape(H, W), depth.reshape(H, W), wl.reshape(H, W), E)


def board_footprint(xb: np.ndarray, yb: np.ndarray):
    """Pixel footprint on the board (``_kernels.board_footprint``).

    The length of the board-coordinate gradient across a pixel, max over x and y, from
    ``np.gradient`` (central differences, one-sided at the border); 1.0 where it is undefined.

    Parameters
    ----------
    xb, yb : (H, W) float64, mm

    Returns
    -------
    foot : (H, W) float64, mm
    fmax : float
        Its maximum where xb is finite (-inf if nowhere).
    """
    def grad(a, axis):
        return np.gradient(a, axis=axis) if a.shape[axis] >= 2 else np.zeros_like(a)

    with np.errstate(invalid="ignore"):
        gx = np.sqrt(grad(xb, 0) ** 2 + grad(xb, 1) ** 2)
        gy = np.sqrt(grad(yb, 0) ** 2 + grad(yb, 1) ** 2)
    foot = np.where(np.isnan(gx) | np.isnan(gy), 1.0, np.maximum(gx, gy))
    fin = np.isfinite(xb)
    return foot, float(foot[fin].max()) if fin.any() else -np.inf


def _level_sample(level: np.ndarray, x: np.ndarray, y: np.ndarray, border: float) -> np.ndarray:
    """Bilinear samples (float64) of one mip level at texel positions (x, y); texels outside = border."""
    h, w = level.shape
    x0f, y0f = np.floor(x), np.floor(y)
    far = (x0f < -1.0) | (y0f < -1.0) | (x0f > w) | (y0f > h)  # no tap inside: the border itself
    x0 = np.where(far, 0, x0f).astype(np.int64)
    y0 = np.where(far, 0, y0f).astype(np.int64)
    fx, fy = x - x0f, y - y0f

    def tap(xi, yi):
        inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        return np.where(inside, level[np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)].astype(F64), border)

    s = ((tap(x0, y0) * (1.0 - fx) + tap(x0 + 1, y0) * fx) * (1.0 - fy)
         + (tap(x0, y0 + 1) * (1.0 - fx) + tap(x0 + 1, y0 + 1) * fx) * fy)
    return np.where(far, border, s)


def sample_mip(levels, xb, yb, foot, margin_mm, tpm, border) -> np.ndarray:
    """Trilinear mip-map samples of a board texture (``_kernels.sample_mip``, ``_sample_points``).

    The level is log2 of the footprint in level-0 texels (clamped to the levels there are); the two
    levels around it are sampled bilinearly and blended linearly. Texel i of level k sits at level-0
    position 2^k i + 0.5; board coordinate 0 is ``margin_mm`` into the texture.

    Parameters
    ----------
    levels : sequence of (h_k, w_k) float32
        The mip levels (``BoardTexture.levels``).
    xb, yb : (N,) float64, mm
        Board coordinates.
    foot : (N,) float64, mm
        Footprints.
    margin_mm : float
        Paper margin of the texture around the board.
    tpm : float
        Level-0 texels per mm.
    border : float
        Albedo outside the texture.

    Returns
    -------
    (N,) float32
    """
    nl = len(levels)
    lvl = np.log2(np.maximum(foot * tpm, 1e-6))
    lvl = np.clip(lvl, 0.0, nl - 1.0).astype(F32)
    k0 = np.floor(lvl).astype(np.int64)
    bx = (xb + margin_mm) * tpm - 0.5
    by = (yb + margin_mm) * tpm - 0.5
    acc = np.zeros(xb.shape[0], F32)
    for k in range(nl):
        w = F32(1.0) - np.abs(lvl - F32(k))
        use = ((k == k0) | (k == k0 + 1)) & (w > 0)
        if not use.any():
            continue
        inv = 1.0 / F64(1 << k)  # exact: x / 2^k
        x = (bx[use] * inv).astype(F32).astype(F64)
        y = (by[use] * inv).astype(F32).astype(F64)
        s = _level_sample(levels[k], x, y, border).astype(F32)
        acc[use] = acc[use] + np.minimum(w[use], F32(1.0)) * s
    return acc


def board_shade(levels, xb, yb, foot, margin_mm, tpm, lim, bw, bh, background, wl, E, pat_on, laser_scale):
    """Board albedo and radiance (``_kernels.board_shade``).

    Albedo: the mip-mapped texture on the card and ``lim`` around it (``levels`` as
    :func:`sample_mip`), ``background`` elsewhere on the plane, 0 off it. White light wl albedo,
    laser E albedo laser_scale (float32; the product with laser_scale in float64, as the kernel).

    Returns
    -------
    white : (1, H, W) float32
    laser : (H, W) float32 or None (no pattern)
    mask : (H, W) bool
        The squares' area 0 <= xb <= bw, 0 <= yb <= bh.
    bbox : (4,) int64
        Of the pixels with laser light, as :func:`render_shade`'s.
    """
    H, W = xb.shape
    on = np.isfinite(xb)
    alb = np.where(on, F32(background), F32(0.0))
    card = on & (xb > -lim) & (xb < bw + lim) & (yb > -lim) & (yb < bh + lim)
    alb[card] = sample_mip(levels, xb[card], yb[card], foot[card], margin_mm, tpm, background)
    mask = (xb >= 0.0) & (xb <= bw) & (yb >= 0.0) & (yb <= bh)
    white = (wl * alb)[None]
    laser = None
    bbox = np.array([H, -1, W, -1], np.int64)
    if pat_on:
        laser = ((E * alb).astype(F64) * float(laser_scale)).astype(F32)
        bbox = _bbox(laser > 0)
    return white, laser, mask, bbox


# ====================================================================== 6. Gaussian bumps on a wall
def bumpy_f(X: np.ndarray, host_kind: int, HP: np.ndarray, BP: np.ndarray) -> np.ndarray:
    """Implicit function of a bumpy wall, positive inside the tissue (``_kernels._bumpy_eval``).

    The host's signed distance plus h exp(-|q|^2 / 2 sigma^2) per bump, q the offset from the bump's
    centre along the wall (projected on the plane; for a lumen, from the point's radial projection
    onto the cylinder).

    Parameters
    ----------
    X : (N, 3) float64, mm
    host_kind : int
        ``KIND_PLANE`` or ``KIND_LUMEN``.
    HP : (1, N_PARAMS) float64
        The host's row.
    BP : (B, 5) float64
        Per bump: centre (3, mm), height (mm), sigma (mm).

    Returns
    -------
    (N,) float64, mm-like
    """
    row = HP[0]
    if host_kind == KIND_PLANE:
        n, p = row[0:3], row[3:6]
        f = _dot(X - p, n)
    else:
        a, p, R = row[0:3], row[3:6], row[6]
        r = _radial(X - p, a)
        rn = np.sqrt(_dot(r, r))
        f = rn - R
        Xs = X - r + r * (R / np.maximum(rn, 1e-12))[:, None]  # onto the cylinder, radially
    for c0, c1, c2, h, s in BP:
        c = np.array([c0, c1, c2])
        q = _radial(X - c, n) if host_kind == KIND_PLANE else Xs - c  # the offset along the wall
        f = f + h * np.exp(-0.5 * _dot(q, q) / (s * s))
    return f


def bumpy_entry(O, D, host_kind, HP, BP, SP):
    """Entry into a bumpy wall (``_kernels.bumpy_entry``).

    Rays that meet a bump's bounding sphere (rows SP, as ellipsoid rows) are sampled at 48 evenly
    spaced points from the nearest sphere entry (0 if the ray starts inside a bound) to 1e-6 past
    the host's hit (or 1000 mm on), the first sample inside the tissue brackets the crossing with
    the one before, and 40 bisections refine it; their normal is the implicit function's
    central-difference gradient (step 1e-4 mm). Other rays, and near rays whose first sample is
    already inside or that find no crossing, keep the host's hit. The kernel's host-distance
    pre-filter (skip points farther outside than the bumps' total height) is left out.

    Parameters
    ----------
    O : (1, 3) or (N, 3) float64, mm
    D : (N, 3) float64
    host_kind : int
        ``KIND_PLANE`` or ``KIND_LUMEN``.
    HP : (1, N_PARAMS) float64
    BP : (B, 5) float64
    SP : (B, N_PARAMS) float64

    Returns
    -------
    t : (N,) float64
        inf where missed.
    normal : (N, 3) float64
    """
    N = D.shape[0]
    O = np.broadcast_to(O, (N, 3))
    t, normal = entry_prim(O, D, host_kind, HP)
    lo = np.full(N, np.inf)
    for row in SP:
        tb, _ = _ellipsoid_of_row(O, D, row)
        e = O - row[ELL_CENTRE:ELL_CENTRE + 3]
        tb = np.where(np.sqrt(_dot(e, e)) < row[ELL_BOUND], 0.0, tb)  # inside the bound: search from the start
        lo = np.minimum(lo, tb)
    near = np.nonzero(lo < np.inf)[0]
    On, Dn = O[near], D[near]
    hi = np.where(t[near] < np.inf, t[near], lo[near] + 1e3) + 1e-6
    t_lo, t_hi = np.minimum(lo[near], hi), hi
    ns = 48
    step = 1.0 / (ns - 1)
    frac = np.array([s * step for s in range(ns - 1)] + [1.0])
    first = np.full(near.size, -1, np.int64)
    for s in range(ns):  # the first sample inside the tissue
        ts = t_lo + (t_hi - t_lo) * frac[s]
        inside = bumpy_f(On + ts[:, None] * Dn, host_kind, HP, BP) > 0
        first = np.where((first < 0) & inside, s, first)
    b = np.nonzero(first > 0)[0]
    f0 = first[b]
    a_lo = t_lo[b] + (t_hi[b] - t_lo[b]) * ((f0 - 1) * step)
    a_hi = t_lo[b] + (t_hi[b] - t_lo[b]) * np.where(f0 < ns - 1, f0 * step, 1.0)
    for _ in range(40):
        mid = 0.5 * (a_lo + a_hi)
        inside = bumpy_f(On[b] + mid[:, None] * Dn[b], host_kind, HP, BP) > 0
        a_hi = np.where(inside, mid, a_hi)
        a_lo = np.where(inside, a_lo, mid)
    t[near[b]] = 0.5 * (a_lo + a_hi)
    # normals of all near rays, at their hit (the origin where there is none)
    Xn = _at(On, Dn, t[near])
    g = np.empty((near.size, 3))
    eps = 1e-4
    for c in range(3):
        dc = np.zeros(3)
        dc[c] = eps
        g[:, c] = (bumpy_f(Xn + dc, host_kind, HP, BP) - bumpy_f(Xn - dc, host_kind, HP, BP)) / (2 * eps)
    with np.errstate(divide="ignore", invalid="ignore"):
        normal[near] = -g / np.sqrt(_dot(g, g))[:, None]
    t = np.where(t > 0, t, np.inf)
    return t, normal
