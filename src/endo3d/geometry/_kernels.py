"""Numba kernels of the geometry module: the per-point loops of ray-cone intersections and of the
camera's ray look-up, for the hundreds of thousands of points of a coded pattern frame.

The public functions (:func:`endo3d.geometry.rays.intersect_ray_cone`,
:meth:`endo3d.geometry.camera.Camera.rays_at`) validate their inputs and call these. Other
modules' kernels that intersect one ray with many cones (:mod:`endo3d.decode._kernels`) call
:func:`ray_terms` once per ray and :func:`cone_hit` per cone, which give bit for bit what
:func:`ray_cone_t` gives.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy", nogil=True)
def ray_terms(w0, w1, w2, d0, d1, d2, a0, a1, a2):
    """The terms of the cone equation that do not depend on the cone's ``alpha``.

    ``w`` = ray origin minus apex (mm), ``d`` the ray direction, ``a`` the unit cone axis.
    Returns ``(w.a, d.a, |w|, |d|, w.d, |m|^2, a.m)`` with the moment ``m = w x d``.
    """
    wa = w0 * a0 + w1 * a1 + w2 * a2
    da = d0 * a0 + d1 * a1 + d2 * a2
    wn = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    dn = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    wd = w0 * d0 + w1 * d1 + w2 * d2
    m0 = w1 * d2 - w2 * d1
    m1 = w2 * d0 - w0 * d2
    m2 = w0 * d1 - w1 * d0
    mm = m0 * m0 + m1 * m1 + m2 * m2
    am = m0 * a0 + m1 * a1 + m2 * a2
    return wa, da, wn, dn, wd, mm, am


@numba.njit(cache=True, error_model="numpy", inline="always")
def _front_hit(t, al, w0, w1, w2, d0, d1, d2, a0, a1, a2, f0, f1, f2, use_front):
    """Whether the ray parameter ``t`` is a hit: finite and strictly positive, on the nappe of
    ``al``'s sign, and (when ``use_front``) in front of the projector."""
    v0 = w0 + t * d0
    v1 = w1 + t * d1
    v2 = w2 + t * d2
    in_front = (v0 * f0 + v1 * f1 + v2 * f2) > 0
    return (t > 0) & math.isfinite(t) & (al * (v0 * a0 + v1 * a1 + v2 * a2) > 0) & (in_front | (not use_front))


@numba.njit(cache=True, error_model="numpy", inline="always")
def cone_hit(terms, al, w0, w1, w2, d0, d1, d2, a0, a1, a2, f0, f1, f2, use_front, parallel_tol, plane_tol):
    """Smallest strictly positive ray parameter of the hit of one ray with the cone of ``alpha = al``,
    NaN if none (``terms``: :func:`ray_terms` of the ray; ``f`` the unit front axis, used when
    ``use_front``). The mathematics and the root selection are those documented in
    :func:`endo3d.geometry.rays.intersect_ray_cone`.

    Written without branches (both cases computed, the answer selected), so that a loop over
    cones vectorises.
    """
    wa, da, wn, dn, wd, mm, am = terms
    # the plane through the apex with normal ``axis``
    t_plane = -wa / da
    plane_ok = (abs(da) >= parallel_tol * dn) & (t_plane > 0)
    v0, v1, v2 = w0 + t_plane * d0, w1 + t_plane * d1, w2 + t_plane * d2
    plane_ok &= ((v0 * f0 + v1 * f1 + v2 * f2) > 0) | (not use_front)
    # the cone: the roots of the squared equation, on the nappe of al's sign
    al2 = al * al
    A = (da - al * dn) * (da + al * dn)
    c = (wa - al * wn) * (wa + al * wn)
    b = wa * da - al2 * wd
    inner = (1.0 - al2) * mm - am * am
    inner = 0.0 if (inner < 0) & (inner > -1e-14 * mm) else inner  # a tangent ray, rounded below zero
    real = inner >= 0
    sq = abs(al) * math.sqrt(inner if real else 0.0)
    q = -(b + (sq if b >= 0 else -sq))
    t1 = q / A if A != 0 else np.nan
    t2 = c / q if q != 0 else np.nan
    ok1 = _front_hit(t1, al, w0, w1, w2, d0, d1, d2, a0, a1, a2, f0, f1, f2, use_front)
    ok2 = _front_hit(t2, al, w0, w1, w2, d0, d1, d2, a0, a1, a2, f0, f1, f2, use_front)
    t_cone = t1 if ok1 else np.inf
    t_cone = t2 if ok2 & (t2 < t_cone) else t_cone
    cone_ok = real & (t_cone < np.inf)
    if abs(al) < plane_tol:
        return t_plane if plane_ok else np.nan
    return t_cone if cone_ok else np.nan


@numba.njit(cache=True, error_model="numpy", nogil=True)
def ray_cone_t(o, d, apex, axis, alpha, front, use_front, parallel_tol, plane_tol):
    """(N,) smallest positive ray parameter of the hit of each ray with its stripe cone, NaN if none.

    o : (N, 3) or (1, 3) origins (one row: shared), d : (N, 3) directions, apex (3,), axis (3,) unit,
    alpha (N,) with |alpha| < 1, front (3,) unit (used when ``use_front``). See :func:`cone_hit`.
    """
    N = d.shape[0]
    out = np.empty(N)
    shared = o.shape[0] == 1
    a0, a1, a2 = axis[0], axis[1], axis[2]
    for i in range(N):
        j = 0 if shared else i
        w0 = o[j, 0] - apex[0]
        w1 = o[j, 1] - apex[1]
        w2 = o[j, 2] - apex[2]
        d0, d1, d2 = d[i, 0], d[i, 1], d[i, 2]
        terms = ray_terms(w0, w1, w2, d0, d1, d2, a0, a1, a2)
        out[i] = cone_hit(terms, alpha[i], w0, w1, w2, d0, d1, d2, a0, a1, a2, front[0], front[1], front[2],
                          use_front, parallel_tol, plane_tol)
    return out


@numba.njit(cache=True, error_model="numpy", nogil=True)
def grid_steps(nodes):
    """(n - 1,) ``1 / (nodes[k + 1] - nodes[k])`` for each cell k: what :func:`grid_ray_raw`
    multiplies by instead of dividing (the spacing is the grid's step but in the last cell; for a
    power-of-two step the products are the quotients to the bit)."""
    n = nodes.shape[0]
    inv = np.empty(max(n - 1, 0))
    for k in range(n - 1):
        inv[k] = 1.0 / (nodes[k + 1] - nodes[k])
    return inv


@numba.njit(cache=True, inline="always", error_model="numpy")
def grid_ray_raw(grid, nu, nv, inv_step, inv_du, inv_dv, u, v):
    """The ray ``x`` at (u, v) px by bilinear interpolation of the rays ``grid`` (Gv, Gu, 3) at the
    nodes ``nu`` (Gu,), ``nv`` (Gv,) (every ``step`` px, then the last pixel centre; see
    :meth:`endo3d.geometry.camera.Camera.ray_grid`), and its derivative along the row, dx/du
    (1/px), before normalisation (:func:`unit_ray`); ``ok`` False outside the nodes' hull.
    ``inv_step``: 1 / step; ``inv_du``, ``inv_dv``: :func:`grid_steps` of ``nu`` and ``nv``. No divisions
    or square roots: a loop of these gathers is not held up by them, and the normalisation
    vectorises in a pass of its own."""
    Gu, Gv = nu.shape[0], nv.shape[0]
    if not (u >= 0 and u <= nu[Gu - 1] and v >= 0 and v <= nv[Gv - 1]):
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
    # unsigned cell indices (>= 0 here): numba then leaves out its negative-index wraparound of
    # each of the 16 loads (~15 % of a look-up)
    i = np.uint64(min(int(u * inv_step), Gu - 2))
    j = np.uint64(min(int(v * inv_step), Gv - 2))
    i1 = i + np.uint64(1)
    j1 = j + np.uint64(1)
    iw = inv_du[i]
    fu = (u - nu[i]) * iw
    fv = (v - nv[j]) * inv_dv[j]
    # the two node rows' values at u, and their slopes along u, blended in v
    a0 = grid[j, i, 0] + fu * (grid[j, i1, 0] - grid[j, i, 0])
    a1 = grid[j, i, 1] + fu * (grid[j, i1, 1] - grid[j, i, 1])
    a2 = grid[j, i, 2] + fu * (grid[j, i1, 2] - grid[j, i, 2])
    b0 = grid[j1, i, 0] + fu * (grid[j1, i1, 0] - grid[j1, i, 0])
    b1 = grid[j1, i, 1] + fu * (grid[j1, i1, 1] - grid[j1, i, 1])
    b2 = grid[j1, i, 2] + fu * (grid[j1, i1, 2] - grid[j1, i, 2])
    x0 = a0 + fv * (b0 - a0)
    x1 = a1 + fv * (b1 - a1)
    x2 = a2 + fv * (b2 - a2)
    g0 = ((1 - fv) * (grid[j, i1, 0] - grid[j, i, 0]) + fv * (grid[j1, i1, 0] - grid[j1, i, 0])) * iw
    g1 = ((1 - fv) * (grid[j, i1, 1] - grid[j, i, 1]) + fv * (grid[j1, i1, 1] - grid[j1, i, 1])) * iw
    g2 = ((1 - fv) * (grid[j, i1, 2] - grid[j, i, 2]) + fv * (grid[j1, i1, 2] - grid[j1, i, 2])) * iw
    return x0, x1, x2, g0, g1, g2, True


@numba.njit(cache=True, inline="always", error_model="numpy")
def unit_ray(x0, x1, x2, g0, g1, g2):
    """The unit ray ``d = x / |x|`` and its derivative ``(g - d (d . g)) / |x|`` from a ray ``x`` and
    its derivative ``g`` (:func:`grid_ray_raw`)."""
    s = 1.0 / math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    d0, d1, d2 = x0 * s, x1 * s, x2 * s
    dg = d0 * g0 + d1 * g1 + d2 * g2
    return d0, d1, d2, (g0 - d0 * dg) * s, (g1 - d1 * dg) * s, (g2 - d2 * dg) * s


@numba.njit(cache=True, error_model="numpy", nogil=True)
def grid_rays(grid, nu, nv, step, uv, out):
    """Unit rays (N, 3) into ``out`` by :func:`grid_ray_raw` at ``uv`` (N, 2); returns (N,) bool: True
    where ``uv`` is outside the grid nodes' hull (or not finite) and ``out`` was left untouched."""
    N = uv.shape[0]
    rest = np.zeros(N, np.bool_)
    inv_step, inv_du, inv_dv = 1.0 / step, grid_steps(nu), grid_steps(nv)
    for i in range(N):
        x0, x1, x2, g0, g1, g2, ok = grid_ray_raw(grid, nu, nv, inv_step, inv_du, inv_dv, uv[i, 0], uv[i, 1])
        if ok:
            d0, d1, d2, _, _, _ = unit_ray(x0, x1, x2, g0, g1, g2)
            out[i, 0] = d0
            out[i, 1] = d1
            out[i, 2] = d2
        else:
            rest[i] = True
    return rest
