"""Rays and light surfaces: intersections and two-ray triangulation.

Everything here is pure computation (numpy; the per-ray loop of the cone intersection in Numba). Units are millimetres, frames are whatever frame the
caller works in (usually the camera frame: x right, y down, z forward). A ray is an origin ``o``
(3,) or (N, 3) and a direction ``d`` (N, 3), not necessarily unit; points on it are
``X = o + t d`` with the ray parameter ``t`` (so ``t`` is in units of ``|d|``; it is in mm when
``d`` is unit).

The light surfaces of a laser + DOE projector are

* planes ``n . X = offset``;
* stripe cones: a stripe of constant direction cosine ``alpha`` is the set of points ``X`` with
  ``(X - apex) . axis = alpha |X - apex|``, where ``apex`` is the projector centre and ``axis`` its
  x axis. That is one nappe of a circular cone of half-angle ``arccos(alpha)``; for ``alpha = 0``
  it is the plane through ``apex`` with normal ``axis``.

Functions return ``NaN`` where there is no valid answer (no hit, hit behind the origin, parallel
rays, ...) rather than raising, so that whole images can be processed at once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from endo3d.geometry._kernels import ray_cone_t

__all__ = [
    "ConeSurface",
    "LightSurface",
    "PlaneSurface",
    "intersect_ray_cone",
    "intersect_ray_plane",
    "intersect_ray_surface",
    "points_on_rays",
    "triangulate_rays",
]

#: Rays whose direction makes an angle whose sine is below this with a plane are "parallel".
PARALLEL_TOL = 1e-9
#: Below this ``|alpha|`` a stripe cone is treated as the plane ``alpha = 0``.
ALPHA_PLANE_TOL = 1e-12

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _vec3(x: ArrayLike, name: str) -> FloatArray:
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {v.shape}")
    return v


def _rays(origins: ArrayLike, dirs: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Return origins and directions as (N, 3) float64 arrays, origins broadcast to dirs."""
    d = np.asarray(dirs, dtype=np.float64)
    if d.ndim == 1:
        d = d[None, :]
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"dirs: expected shape (N, 3), got {np.shape(dirs)}")
    o = np.asarray(origins, dtype=np.float64)
    if o.shape == (3,):
        o = np.broadcast_to(o, d.shape)
    elif o.shape != d.shape:
        raise ValueError(f"origins: expected shape (3,) or {d.shape}, got {o.shape}")
    return o, d


def _unit(v: FloatArray, name: str) -> FloatArray:
    n = float(np.linalg.norm(v))
    if not (n > 0 and np.isfinite(n)):
        raise ValueError(f"{name}: must be a finite non-zero vector, got {v.tolist()}")
    return v / n


def _dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.einsum("...i,...i->...", a, b)


# --------------------------------------------------------------------------------------------
# analytic intersections
# --------------------------------------------------------------------------------------------


def intersect_ray_plane(
    origins: ArrayLike,
    dirs: ArrayLike,
    normal: ArrayLike,
    offset: float,
) -> FloatArray:
    """Intersect rays with the plane ``normal . X = offset``.

    Parameters
    ----------
    origins : array_like, shape (3,) or (N, 3)
        Ray origins, mm.
    dirs : array_like, shape (N, 3)
        Ray directions, any non-zero length.
    normal : array_like, shape (3,)
        Plane normal, any non-zero length.
    offset : float
        Plane offset: the plane is ``normal . X = offset`` (mm times ``|normal|``).

    Returns
    -------
    t : ndarray, shape (N,)
        Ray parameter of the hit, ``X = o + t d``. ``NaN`` where the ray is parallel or grazing
        (``|n . d| < 1e-9 |n| |d|``), where the hit is not strictly in front (``t <= 0``), and
        where the inputs are not finite.

    Examples
    --------
    >>> import numpy as np
    >>> t = intersect_ray_plane(np.zeros(3), np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0]]),
    ...                         np.array([0.0, 0.0, 1.0]), 10.0)
    >>> t.tolist()
    [5.0, nan]
    """
    o, d = _rays(origins, dirs)
    n = _vec3(normal, "normal")
    n_norm = float(np.linalg.norm(n))
    if not (n_norm > 0 and np.isfinite(n_norm)):
        raise ValueError(f"normal: must be a finite non-zero vector, got {n.tolist()}")
    nd = d @ n
    d_norm = np.linalg.norm(d, axis=1)
    ok = np.abs(nd) >= PARALLEL_TOL * n_norm * d_norm
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (float(offset) - o @ n) / nd
    ok &= t > 0
    return np.where(ok, t, np.nan)


def intersect_ray_cone(
    origins: ArrayLike,
    dirs: ArrayLike,
    apex: ArrayLike,
    axis: ArrayLike,
    alpha: ArrayLike,
    *,
    front: ArrayLike | None = None,
) -> FloatArray:
    """Intersect rays with the stripe cone ``(X - apex) . axis = alpha |X - apex|``.

    Only the nappe where ``(X - apex) . axis`` has the sign of ``alpha`` is a solution (the
    equation itself excludes the other one). With ``front`` given, hits must also satisfy
    ``(X - apex) . front > 0`` (in front of the projector). For ``|alpha| < 1e-12`` the cone is
    the plane through ``apex`` with normal ``axis`` and :func:`intersect_ray_plane` is used.

    Parameters
    ----------
    origins, dirs :
        The rays, as for :func:`intersect_ray_plane`.
    apex : array_like, shape (3,)
        Cone apex (the projector centre), mm.
    axis : array_like, shape (3,)
        Cone axis (the projector x axis), normalised internally.
    alpha : float or array_like, shape (N,)
        Direction cosine of the stripe, ``-1 < alpha < 1``; one per ray or shared.
    front : array_like, shape (3,), optional
        Projector optical axis (its z axis); hits behind the projector are rejected. Normalised
        internally. ``None`` (default) means no such constraint.

    Returns
    -------
    t : ndarray, shape (N,)
        Smallest strictly positive ray parameter of a valid hit, ``X = o + t d``; ``NaN`` when
        there is none.

    Raises
    ------
    ValueError
        If ``|alpha| >= 1`` or shapes are wrong.

    Notes
    -----
    Squaring the cone equation gives ``A t^2 + 2 b t + c = 0`` with ``w = o - apex``,
    ``A = (d.a)^2 - alpha^2 |d|^2``, ``b = (w.a)(d.a) - alpha^2 (w.d)`` and
    ``c = (w.a)^2 - alpha^2 |w|^2``. The discriminant is evaluated as
    ``b^2 - A c = alpha^2 ((1 - alpha^2) |m|^2 - (a.m)^2)`` with ``m = w x d``, which stays
    accurate for small ``alpha`` where the two roots (one per nappe) are close. The roots are
    ``q / A`` and ``c / q`` with ``q = -(b + sign(b) sqrt(b^2 - A c))``, which avoids cancellation
    and also covers ``A = 0`` (a ray parallel to a generatrix). Roots of the squared equation
    that lie on the other nappe are rejected.

    Examples
    --------
    >>> import numpy as np
    >>> apex, axis = np.array([5.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    >>> t = intersect_ray_cone(np.zeros(3), np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]]), apex,
    ...                        axis, 0.0)
    >>> np.round(t, 9).tolist()
    [nan, 25.0]
    >>> t = intersect_ray_cone(np.zeros(3), np.array([[0.3, 0.0, 1.0]]), apex, axis, 0.1,
    ...                        front=np.array([0.0, 0.0, 1.0]))
    >>> X = t[:, None] * np.array([[0.3, 0.0, 1.0]])
    >>> bool(np.allclose((X - apex) @ axis, 0.1 * np.linalg.norm(X - apex, axis=1)))
    True
    """
    o, d = _rays(origins, dirs)
    n_rays = d.shape[0]
    p = _vec3(apex, "apex")
    a = _unit(_vec3(axis, "axis"), "axis")
    fr = None if front is None else _unit(_vec3(front, "front"), "front")
    al = np.asarray(alpha, dtype=np.float64)
    if al.ndim > 1 or (al.ndim == 1 and al.shape[0] != n_rays):
        raise ValueError(f"alpha: expected a scalar or shape ({n_rays},), got {al.shape}")
    al = np.broadcast_to(al, (n_rays,))
    if np.any(np.abs(al) >= 1):
        raise ValueError("alpha: a stripe direction cosine must satisfy |alpha| < 1")

    t = ray_cone_t(np.ascontiguousarray(o[:1] if np.ndim(origins) == 1 else o), np.ascontiguousarray(d), p, a,
                   np.ascontiguousarray(al, dtype=np.float64), fr if fr is not None else np.zeros(3),
                   fr is not None, PARALLEL_TOL, ALPHA_PLANE_TOL)
    return t


# --------------------------------------------------------------------------------------------
# light surfaces
# --------------------------------------------------------------------------------------------


@runtime_checkable
class LightSurface(Protocol):
    """A surface of light emitted by the projector (one stripe, one plane, ...).

    ``residual`` is a continuous signed function, in mm or close to it, that vanishes exactly on
    the surface; ``intersect`` gives the ray parameter of the first hit (``NaN`` when none).
    """

    def residual(self, points: ArrayLike) -> FloatArray:
        """Signed residual of ``points`` (N, 3) mm; returns (N,), zero on the surface."""
        ...

    def intersect(self, origins: ArrayLike, dirs: ArrayLike) -> FloatArray:
        """Ray parameter (N,) of the first hit of rays ``origins + t dirs``; ``NaN`` if none."""
        ...


@dataclass(frozen=True, eq=False)
class PlaneSurface:
    """The plane ``normal . X = offset``.

    Parameters
    ----------
    normal : array_like, shape (3,)
        Plane normal, any non-zero length.
    offset : float
        Offset in units of mm times ``|normal|``.

    Examples
    --------
    >>> import numpy as np
    >>> s = PlaneSurface(np.array([0.0, 0.0, 2.0]), 20.0)
    >>> s.residual(np.array([[1.0, 2.0, 12.0]])).tolist()
    [2.0]
    >>> s.intersect(np.zeros(3), np.array([[0.0, 0.0, 1.0]])).tolist()
    [10.0]
    >>> isinstance(s, LightSurface)
    True
    """

    normal: FloatArray
    offset: float

    def __post_init__(self) -> None:
        n = _vec3(self.normal, "normal").copy()
        _unit(n, "normal")
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "offset", float(self.offset))

    def residual(self, points: ArrayLike) -> FloatArray:
        """Signed distance in mm, positive on the side ``normal`` points to.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Points, mm.

        Returns
        -------
        ndarray, shape (N,)
            ``(normal . X - offset) / |normal|``, mm.
        """
        X = np.asarray(points, dtype=np.float64)
        n_norm = float(np.linalg.norm(self.normal))
        return (X @ self.normal - self.offset) / n_norm

    def intersect(self, origins: ArrayLike, dirs: ArrayLike) -> FloatArray:
        """Ray parameter (N,) of the hit, see :func:`intersect_ray_plane`."""
        return intersect_ray_plane(origins, dirs, self.normal, self.offset)


@dataclass(frozen=True, eq=False)
class ConeSurface:
    """The stripe cone ``(X - apex) . axis = alpha |X - apex|`` (one nappe).

    Parameters
    ----------
    apex : array_like, shape (3,)
        Projector centre, mm.
    axis : array_like, shape (3,)
        Projector x axis; normalised on construction.
    alpha : float
        Stripe direction cosine, ``|alpha| < 1``.
    front : array_like, shape (3,), optional
        Projector z axis; if given, :meth:`intersect` only accepts hits in front of the
        projector. :meth:`residual` ignores it.

    Examples
    --------
    >>> import numpy as np
    >>> s = ConeSurface(np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.0)
    >>> s.residual(np.array([[2.0, 0.0, 10.0]])).tolist()
    [2.0]
    >>> s.intersect(np.array([-1.0, 0.0, 0.0]), np.array([[0.5, 0.0, 1.0]])).tolist()
    [2.0]
    """

    apex: FloatArray
    axis: FloatArray
    alpha: float
    front: FloatArray | None = None

    def __post_init__(self) -> None:
        p = _vec3(self.apex, "apex").copy()
        a = _unit(_vec3(self.axis, "axis"), "axis")
        al = float(self.alpha)
        if not abs(al) < 1:
            raise ValueError(f"alpha: a stripe direction cosine must satisfy |alpha| < 1, got {al}")
        for arr in (p, a):
            arr.setflags(write=False)
        object.__setattr__(self, "apex", p)
        object.__setattr__(self, "axis", a)
        object.__setattr__(self, "alpha", al)
        if self.front is not None:
            f = _unit(_vec3(self.front, "front"), "front")
            f.setflags(write=False)
            object.__setattr__(self, "front", f)

    def residual(self, points: ArrayLike) -> FloatArray:
        """Signed distance-like residual in mm, zero exactly on the nappe.

        With ``v = X - apex``, ``h = v . axis`` and ``rho = |v - h axis|`` the residual is
        ``sqrt(1 - alpha^2) h - alpha rho``: the signed distance to the cone where the nearest
        cone point is not the apex; it is positive on the side of larger ``alpha``, and it is
        continuous everywhere (the other nappe is not a zero).

        Parameters
        ----------
        points : (N, 3) array_like, mm

        Returns
        -------
        residual : (N,) float64, mm
        """
        v = np.asarray(points, dtype=np.float64) - self.apex
        h = v @ self.axis
        rho = np.linalg.norm(v - h[..., None] * self.axis, axis=-1)
        return np.sqrt(1.0 - self.alpha**2) * h - self.alpha * rho

    def intersect(self, origins: ArrayLike, dirs: ArrayLike) -> FloatArray:
        """Ray parameter (N,) of the first hit, see :func:`intersect_ray_cone`."""
        return intersect_ray_cone(origins, dirs, self.apex, self.axis, self.alpha, front=self.front)


# --------------------------------------------------------------------------------------------
# generic implicit surfaces
# --------------------------------------------------------------------------------------------


def intersect_ray_surface(
    origins: ArrayLike,
    dirs: ArrayLike,
    residual_fn: Callable[[FloatArray], ArrayLike],
    t_min: ArrayLike,
    t_max: ArrayLike,
    n_samples: int = 64,
    *,
    max_iter: int = 200,
) -> FloatArray:
    """Intersect rays with any implicit surface ``residual_fn(X) = 0``.

    Each ray is sampled at ``n_samples`` evenly spaced ``t`` in ``[t_min, t_max]``; the first
    sign change of the residual brackets the root, which is then refined with the Illinois
    variant of regula falsi, safeguarded by bisection, until the bracket is narrower than
    ``1e-10 * |t_max|``. Two roots closer than the sampling step may be missed.

    Parameters
    ----------
    origins, dirs :
        The rays, as for :func:`intersect_ray_plane`.
    residual_fn : callable
        Vectorised ``f(points (M, 3)) -> (M,)``, continuous along the rays.
    t_min, t_max : float or array_like, shape (N,)
        Search interval per ray, ``t_min < t_max``.
    n_samples : int, default 64
        Number of samples per ray (at least 2).
    max_iter : int, default 200
        Cap on refinement iterations.

    Returns
    -------
    t : ndarray, shape (N,)
        Ray parameter of the first root, ``NaN`` where no sign change was found.

    Examples
    --------
    >>> import numpy as np
    >>> sphere = lambda X: np.linalg.norm(X, axis=1) - 10.0
    >>> t = intersect_ray_surface(np.array([0.0, 0.0, -20.0]), np.array([[0.0, 0.0, 1.0],
    ...                           [0.0, 1.0, 0.0]]), sphere, 0.0, 40.0)
    >>> np.round(t, 9).tolist()
    [10.0, nan]
    """
    if not callable(residual_fn):
        raise ValueError("residual_fn: must be callable")
    n_samples = int(n_samples)
    if n_samples < 2:
        raise ValueError(f"n_samples: need at least 2 samples, got {n_samples}")
    o, d = _rays(origins, dirs)
    n_rays = d.shape[0]
    lo_t = np.broadcast_to(np.asarray(t_min, dtype=np.float64), (n_rays,))
    hi_t = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (n_rays,))
    if np.any(~(hi_t > lo_t)):
        raise ValueError("t_max: must be greater than t_min for every ray")

    def f(oo: FloatArray, dd: FloatArray, tt: FloatArray) -> FloatArray:
        pts = oo + tt[..., None] * dd
        shape = tt.shape
        vals = np.asarray(residual_fn(pts.reshape(-1, 3)), dtype=np.float64)
        return vals.reshape(shape)

    s = np.linspace(0.0, 1.0, n_samples)
    ts = lo_t[:, None] + (hi_t - lo_t)[:, None] * s[None, :]  # (N, S)
    fs = f(o[:, None, :], d[:, None, :], ts)
    exact = fs == 0
    change = (fs[:, :-1] * fs[:, 1:] < 0) | exact[:, :-1]
    change = np.concatenate([change, exact[:, -1:]], axis=1)
    found = change.any(axis=1)
    k = np.argmax(change, axis=1)
    rows = np.arange(n_rays)
    out = np.full(n_rays, np.nan)

    is_zero = found & exact[rows, k]
    out[is_zero] = ts[rows, k][is_zero]
    todo = np.flatnonzero(found & ~is_zero)
    if todo.size == 0:
        return out

    kk = k[todo]
    a = ts[todo, kk].copy()
    b = ts[todo, kk + 1].copy()
    fa = fs[todo, kk].copy()
    fb = fs[todo, kk + 1].copy()
    tol = 1e-10 * np.abs(hi_t[todo])
    tol = np.where(tol > 0, tol, 1e-10 * np.abs(lo_t[todo]))
    tol = np.maximum(tol, 1e-300)
    wa, wb = fa.copy(), fb.copy()  # Illinois-weighted end values
    last = np.zeros(todo.size, dtype=np.int8)  # which end was kept last: -1 a, +1 b, 0 none
    width_prev2 = np.full(todo.size, np.inf)  # bracket width two iterations ago
    width_prev1 = np.full(todo.size, np.inf)  # bracket width one iteration ago
    active = np.ones(todo.size, dtype=bool)
    result = np.full(todo.size, np.nan)
    oo, dd = o[todo], d[todo]

    for _ in range(max_iter):
        act = np.flatnonzero(active)
        if act.size == 0:
            break
        aa, bb = a[act], b[act]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = (aa * wb[act] - bb * wa[act]) / (wb[act] - wa[act])
        mid = 0.5 * (aa + bb)
        width = bb - aa
        # Bisection when regula falsi leaves the bracket or has not halved it in two steps.
        stalled = width > 0.5 * width_prev2[act]
        bad = ~np.isfinite(c) | (c <= aa) | (c >= bb) | stalled
        c = np.where(bad, mid, c)
        fc = f(oo[act], dd[act], c)
        width_prev2[act] = width_prev1[act]
        width_prev1[act] = width
        hit = fc == 0
        same_a = (np.sign(fc) == np.sign(fa[act])) & ~hit
        # c replaces a: b is kept
        ia = act[same_a]
        a[ia], fa[ia], wa[ia] = c[same_a], fc[same_a], fc[same_a]
        halve_b = ia[last[ia] == 1]
        wb[halve_b] *= 0.5
        last[ia] = 1
        # c replaces b: a is kept
        rep_b = ~same_a & ~hit
        ib = act[rep_b]
        b[ib], fb[ib], wb[ib] = c[rep_b], fc[rep_b], fc[rep_b]
        halve_a = ib[last[ib] == -1]
        wa[halve_a] *= 0.5
        last[ib] = -1
        # NaN residual inside the bracket: give up on that ray.
        lost = ~np.isfinite(fc)
        ih = act[hit]
        result[ih] = c[hit]
        active[ih] = False
        active[act[lost]] = False
        done = act[~hit & ~lost & ((b[act] - a[act]) < tol[act])]
        result[done] = 0.5 * (a[done] + b[done])
        active[done] = False

    still = np.flatnonzero(active)
    result[still] = 0.5 * (a[still] + b[still])
    out[todo] = result
    return out


# --------------------------------------------------------------------------------------------
# triangulation
# --------------------------------------------------------------------------------------------


def triangulate_rays(
    o1: ArrayLike, d1: ArrayLike, o2: ArrayLike, d2: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Midpoint triangulation of two families of rays.

    Parameters
    ----------
    o1 : array_like, shape (3,) or (N, 3)
        Origins of the first rays, mm.
    d1 : array_like, shape (N, 3)
        Directions of the first rays, any non-zero length.
    o2 : array_like, shape (3,) or (N, 3)
        Origins of the second rays, mm.
    d2 : array_like, shape (N, 3)
        Directions of the second rays, any non-zero length.

    Returns
    -------
    points : ndarray, shape (N, 3)
        Midpoint of the shortest segment between ray 1 and ray 2, mm.
    gap_mm : ndarray, shape (N,)
        Length of that segment (the distance between the two lines), mm.

    Both are ``NaN`` where the rays are (near) parallel (sine of their angle below ``1e-9``) or
    where a closest point is not strictly in front of its origin.

    Examples
    --------
    >>> import numpy as np
    >>> X, gap = triangulate_rays(np.zeros(3), np.array([[0.0, 0.0, 1.0]]),
    ...                           np.array([10.0, 2.0, 0.0]), np.array([[-1.0, 0.0, 1.0]]))
    >>> np.round(X, 9).tolist(), np.round(gap, 9).tolist()
    ([[0.0, 1.0, 10.0]], [2.0])
    """
    a1, u1 = _rays(o1, d1)
    a2, u2 = _rays(o2, d2)
    if u1.shape != u2.shape:
        raise ValueError(f"d2: expected shape {u1.shape}, got {u2.shape}")
    n = np.cross(u1, u2)
    nn = _dot(n, n)
    sin = np.sqrt(nn) / (np.linalg.norm(u1, axis=1) * np.linalg.norm(u2, axis=1))
    ok = sin >= PARALLEL_TOL
    w = a2 - a1
    with np.errstate(divide="ignore", invalid="ignore"):
        s = _dot(np.cross(w, u2), n) / nn
        t = _dot(np.cross(w, u1), n) / nn
        gap = np.abs(_dot(w, n)) / np.sqrt(nn)
    ok &= (s > 0) & (t > 0)
    p1 = a1 + s[:, None] * u1
    p2 = a2 + t[:, None] * u2
    X = 0.5 * (p1 + p2)
    X = np.where(ok[:, None], X, np.nan)
    gap = np.where(ok, gap, np.nan)
    return X, gap


def points_on_rays(origins: ArrayLike, dirs: ArrayLike, t: ArrayLike) -> FloatArray:
    """Points ``o + t d`` on rays.

    Parameters
    ----------
    origins : array_like, shape (3,) or (N, 3)
        Ray origins, mm.
    dirs : array_like, shape (N, 3)
        Ray directions.
    t : float or array_like, shape (N,)
        Ray parameters; ``NaN`` gives ``NaN`` points.

    Returns
    -------
    ndarray, shape (N, 3)
        Points, mm.

    Examples
    --------
    >>> import numpy as np
    >>> points_on_rays(np.array([1.0, 0.0, 0.0]), np.array([[0.0, 0.0, 2.0]]), [3.0]).tolist()
    [[1.0, 0.0, 6.0]]
    """
    o, d = _rays(origins, dirs)
    tt = np.broadcast_to(np.asarray(t, dtype=np.float64), (d.shape[0],))
    return o + tt[:, None] * d
