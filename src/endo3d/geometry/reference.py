"""The geometry kernels in plain NumPy: ray-cone hits and the camera's ray look-up, readably.

This is the reference the Numba kernels of :mod:`endo3d.geometry._kernels` are tested against
(``tests/geometry/test_geometry_reference.py``). Each function is one kernel, vectorised over the
rays instead of looping over them, with the same arguments (less the output buffers) and the same
arithmetic, so that the two agree to the last bit or nearly. It does not import the kernels:
:func:`endo3d.geometry.rays.intersect_ray_cone` calls :func:`~endo3d.geometry._kernels.ray_cone_t`,
so it is not used here either.

The steps:

1. a ray's terms of the cone equation that do not depend on the cone (:func:`ray_terms`, mirrors
   ``ray_terms``);
2. the ray parameter of the hit with one cone, the plane ``alpha = 0`` below ``plane_tol``
   (:func:`cone_hit`, mirrors ``cone_hit`` and its ``_front_hit``), for rays with an origin each or
   a shared one (:func:`ray_cone_t`, mirrors ``ray_cone_t``);
3. the camera's ray at (u, v) px by bilinear interpolation of a grid of unit rays, with its
   derivative along the row (:func:`grid_steps`, :func:`grid_ray_raw`, mirror ``grid_steps`` and
   ``grid_ray_raw``), normalised (:func:`unit_ray`, mirrors ``unit_ray``), for many pixels
   (:func:`grid_rays`, mirrors ``grid_rays``).

Units: mm for points and ray parameters of unit rays, px for (u, v) = (column, row).
"""

from __future__ import annotations

import numpy as np


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (N, 3) arrays, summed left to right as the kernels do."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def ray_terms(w: np.ndarray, d: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, ...]:
    """The terms of the cone equation that do not depend on the cone's alpha.

    Parameters
    ----------
    w : (N, 3) float
        Ray origin minus the cone's apex, mm.
    d : (N, 3) float
        Ray directions (any length).
    a : (3,) float
        Unit cone axis.

    Returns
    -------
    wa, da, wn, dn, wd, mm, am : (N,) float
        ``w.a``, ``d.a``, ``|w|``, ``|d|``, ``w.d``, ``|m|^2`` and ``a.m`` with the moment
        ``m = w x d``.

    Examples
    --------
    >>> t = ray_terms(np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 2.0]]), np.array([1.0, 0.0, 0.0]))
    >>> [float(x[0]) for x in t]
    [1.0, 0.0, 1.0, 2.0, 0.0, 4.0, 0.0]
    """
    w = np.atleast_2d(np.asarray(w, np.float64))
    d = np.atleast_2d(np.asarray(d, np.float64))
    a = np.broadcast_to(np.asarray(a, np.float64), d.shape)
    # the moment's components written out (np.cross sums in another order)
    m = np.stack([w[:, 1] * d[:, 2] - w[:, 2] * d[:, 1],
                  w[:, 2] * d[:, 0] - w[:, 0] * d[:, 2],
                  w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]], axis=1)
    return (_dot(w, a), _dot(d, a), np.sqrt(_dot(w, w)), np.sqrt(_dot(d, d)), _dot(w, d), _dot(m, m),
            _dot(m, a))


def _front_hit(t, al, w, d, a, f, use_front):
    """Where the ray parameter ``t`` (N,) is a hit: finite and > 0, on the nappe of ``al``'s sign and
    (with ``use_front``) in front of the projector (``(w + t d) . f > 0``)."""
    with np.errstate(invalid="ignore", over="ignore"):
        v = w + t[:, None] * d
        in_front = _dot(v, np.broadcast_to(f, v.shape)) > 0
        on_nappe = al * _dot(v, np.broadcast_to(a, v.shape)) > 0
        return (t > 0) & np.isfinite(t) & on_nappe & (in_front | (not use_front))


def cone_hit(terms, al, w, d, a, f, use_front: bool, parallel_tol: float, plane_tol: float) -> np.ndarray:
    """Smallest strictly positive ray parameter of each ray's hit with its cone, NaN if none.

    The cone is ``(X - apex) . a = al |X - apex|``, one nappe; for ``|al| < plane_tol`` the plane
    through the apex with normal ``a``. The squared equation ``A t^2 + 2 b t + c = 0`` is solved
    with the stable roots ``q / A`` and ``c / q`` and the discriminant written through the moment
    (see :func:`endo3d.geometry.rays.intersect_ray_cone`).

    Parameters
    ----------
    terms : tuple of (N,) float
        :func:`ray_terms` of the rays.
    al : (N,) float or float
        The cones' direction cosines, ``|al| < 1``.
    w, d : (N, 3) float
        Ray origins minus the apex (mm) and directions.
    a, f : (3,) float
        Unit cone axis and unit front axis (used when ``use_front``).
    use_front : bool
        Reject hits behind the projector.
    parallel_tol, plane_tol : float
        A ray within ``parallel_tol`` (sine) of the plane misses it; below ``plane_tol`` a cone
        is that plane.

    Returns
    -------
    t : (N,) float
        Ray parameter of the hit (mm for unit rays); NaN when there is none.
    """
    wa, da, wn, dn, wd, mm, am = terms
    al = np.broadcast_to(np.asarray(al, np.float64), wa.shape)
    w = np.atleast_2d(w)
    d = np.atleast_2d(d)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # the plane through the apex with normal a
        t_plane = -wa / da
        v = w + t_plane[:, None] * d
        plane_ok = (np.abs(da) >= parallel_tol * dn) & (t_plane > 0)
        plane_ok &= (_dot(v, np.broadcast_to(f, v.shape)) > 0) | (not use_front)
        # the cone: the roots of the squared equation
        al2 = al * al
        A = (da - al * dn) * (da + al * dn)
        c = (wa - al * wn) * (wa + al * wn)
        b = wa * da - al2 * wd
        inner = (1.0 - al2) * mm - am * am
        # a tangent ray's discriminant rounded just below zero counts as zero
        inner = np.where((inner < 0) & (inner > -1e-14 * mm), 0.0, inner)
        real = inner >= 0
        sq = np.abs(al) * np.sqrt(np.where(real, inner, 0.0))
        q = -(b + np.where(b >= 0, sq, -sq))
        t1 = np.where(A != 0, q / np.where(A != 0, A, 1.0), np.nan)
        t2 = np.where(q != 0, c / np.where(q != 0, q, 1.0), np.nan)
        ok1 = _front_hit(t1, al, w, d, a, f, use_front)
        ok2 = _front_hit(t2, al, w, d, a, f, use_front)
        t_cone = np.where(ok1, t1, np.inf)
        t_cone = np.where(ok2 & (t2 < t_cone), t2, t_cone)
        cone_ok = real & (t_cone < np.inf)
    return np.where(np.abs(al) < plane_tol, np.where(plane_ok, t_plane, np.nan), np.where(cone_ok, t_cone, np.nan))


def ray_cone_t(o, d, apex, axis, alpha, front, use_front: bool, parallel_tol: float,
               plane_tol: float) -> np.ndarray:
    """(N,) smallest positive ray parameter of each ray's hit with its stripe cone, NaN if none.

    Parameters
    ----------
    o : (N, 3) or (1, 3) float
        Ray origins, mm (one row: shared by all rays).
    d : (N, 3) float
        Ray directions.
    apex, axis, front : (3,) float
        Cone apex (mm), unit axis, unit front axis (used when ``use_front``).
    alpha : (N,) float
        Each ray's cone, ``|alpha| < 1``.
    use_front, parallel_tol, plane_tol
        As in :func:`cone_hit`.

    Returns
    -------
    t : (N,) float
        ``X = o + t d`` is the hit.

    Examples
    --------
    >>> apex, axis, front = np.array([5.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    >>> ray_cone_t(np.zeros((1, 3)), np.array([[0.2, 0.0, 1.0]]), apex, axis, np.zeros(1), front, True,
    ...            1e-9, 1e-12).round(9).tolist()
    [25.0]
    """
    d = np.asarray(d, np.float64).reshape(-1, 3)
    w = np.broadcast_to(np.asarray(o, np.float64) - apex, d.shape)
    terms = ray_terms(w, d, axis)
    return cone_hit(terms, alpha, w, d, np.asarray(axis, np.float64), np.asarray(front, np.float64), use_front,
                    parallel_tol, plane_tol)


def grid_steps(nodes: np.ndarray) -> np.ndarray:
    """(n - 1,) inverse spacing ``1 / (nodes[k + 1] - nodes[k])`` of a grid's cells (1/px).

    >>> grid_steps(np.array([0.0, 4.0, 8.0, 9.0])).tolist()
    [0.25, 0.25, 1.0]
    """
    return 1.0 / np.diff(np.asarray(nodes, np.float64))


def grid_ray_raw(grid, nu, nv, step: float, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rays at (u, v) px by bilinear interpolation of a grid of rays, before normalisation.

    Parameters
    ----------
    grid : (Gv, Gu, 3) float
        Unit rays at the nodes (``nu[i]``, ``nv[j]``) (:meth:`endo3d.geometry.camera.Camera.ray_grid`).
    nu, nv : (Gu,), (Gv,) float
        The nodes' columns and rows, px: every ``step`` px from 0, then the last pixel centre.
    step : float
        The grid's step, px.
    u, v : (N,) float
        Pixel positions, px.

    Returns
    -------
    x : (N, 3) float
        The interpolated ray (not unit); zero outside the nodes' hull.
    g : (N, 3) float
        Its derivative along the row, dx/du (1/px); zero outside.
    ok : (N,) bool
        False outside the hull ``0 <= u <= nu[-1]``, ``0 <= v <= nv[-1]`` (and where u or v is NaN).
    """
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    Gu, Gv = nu.shape[0], nv.shape[0]
    with np.errstate(invalid="ignore"):
        ok = (u >= 0) & (u <= nu[-1]) & (v >= 0) & (v <= nv[-1])
    uu, vv = np.where(ok, u, 0.0), np.where(ok, v, 0.0)
    inv_step = 1.0 / step
    # the cell: by the step (truncation, u >= 0), the last cell taking the last node's column
    i = np.minimum((uu * inv_step).astype(np.int64), Gu - 2)
    j = np.minimum((vv * inv_step).astype(np.int64), Gv - 2)
    iw = grid_steps(nu)[i]
    fu = ((uu - nu[i]) * iw)[:, None]
    fv = ((vv - nv[j]) * grid_steps(nv)[j])[:, None]
    g00, g01, g10, g11 = grid[j, i], grid[j, i + 1], grid[j + 1, i], grid[j + 1, i + 1]
    # along u on the two node rows, then blended in v
    top = g00 + fu * (g01 - g00)
    bottom = g10 + fu * (g11 - g10)
    x = top + fv * (bottom - top)
    g = ((1 - fv) * (g01 - g00) + fv * (g11 - g10)) * iw[:, None]
    x[~ok] = 0.0
    g[~ok] = 0.0
    return x, g, ok


def unit_ray(x: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unit rays ``d = x / |x|`` (N, 3) and their derivatives ``(g - d (d . g)) / |x|`` (1/px).

    >>> d, e = unit_ray(np.array([[0.0, 0.0, 2.0]]), np.array([[1.0, 0.0, 1.0]]))
    >>> d.tolist(), e.tolist()
    ([[0.0, 0.0, 1.0]], [[0.5, 0.0, 0.0]])
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (1.0 / np.sqrt(_dot(x, x)))[:, None]
        d = x * s
        dg = _dot(d, g)[:, None]
        return d, (g - d * dg) * s


def grid_rays(grid, nu, nv, step: float, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (N, 3) of pixels ``uv`` (N, 2) px from the ray grid; NaN outside its hull.

    Returns
    -------
    rays : (N, 3) float
        Unit rays; NaN where ``outside`` (the kernel leaves its output untouched there).
    outside : (N,) bool
        True outside the nodes' hull or where ``uv`` is not finite.
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    x, g, ok = grid_ray_raw(grid, nu, nv, step, uv[:, 0], uv[:, 1])
    d, _ = unit_ray(x, g)
    d[~ok] = np.nan
    return d, ~ok
