"""Camera-projector epipolar geometry.

The projector is a central device like the camera, so the two share an epipolar geometry. With
``X_cam = R X_proj + t`` (``R = R_cam_from_proj``, ``t = t_cam_from_proj``, mm) a camera point
in normalised homogeneous coordinates ``x_cam = X_cam / z_cam`` and the projector direction of the
same point in projector tangent-space coordinates ``x_proj = X_proj / z_proj`` satisfy
``x_cam^T E x_proj = 0`` with the essential matrix ``E = [t]_x R``.

A projector ray is given by its direction cosines ``(alpha, beta)``; its tangent-space coordinates
are ``(alpha / g, beta / g, 1)`` with ``g = sqrt(1 - alpha^2 - beta^2)``.

The camera and projector arguments are duck-typed:

* a camera has ``project(points (N, 3)) -> (uv (N, 2), valid (N,))`` and
  ``unproject(uv (N, 2)) -> rays (N, 3)`` (unit, camera frame, ``NaN`` where invalid);
* a projector has ``R_cam_from_proj (3, 3)``, ``t_cam_from_proj (3,)`` (mm),
  ``rays_cam(alpha (N,), beta (N,)) -> dirs (N, 3)`` and
  ``dircos_from_cam(points (N, 3)) -> (N, 2)``.

With lens distortion the image of a projector ray is a curve, which is why the curves here are
computed by sampling the ray and projecting, not from ``E``.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CameraLike",
    "ProjectorLike",
    "dircos_from_proj_tangent",
    "epipolar_curve_px",
    "epipolar_dircos_of_pixel",
    "epipolar_residual",
    "epipole_px",
    "essential_cam_from_proj",
    "proj_tangent_from_dircos",
]

FloatArray = NDArray[np.float64]

#: The epipole is "at infinity" (reported as NaN) when the projector centre's depth is below
#: this fraction of its distance to the camera centre.
EPIPOLE_Z_TOL = 1e-12


class CameraLike(Protocol):
    """What the epipolar functions need from a camera."""

    def project(self, points: Any) -> tuple[Any, Any]:
        """(N, 3) camera-frame points, mm -> (uv (N, 2) px, valid (N,) bool)."""
        ...

    def unproject(self, uv: Any) -> Any:
        """(N, 2) pixels -> (N, 3) unit rays in the camera frame (NaN where invalid)."""
        ...


class ProjectorLike(Protocol):
    """What the epipolar functions need from a projector."""

    R_cam_from_proj: Any
    t_cam_from_proj: Any

    def rays_cam(self, alpha: Any, beta: Any) -> Any:
        """(N,), (N,) direction cosines -> (N, 3) unit directions in the camera frame."""
        ...

    def dircos_from_cam(self, points: Any) -> Any:
        """(N, 3) camera-frame points, mm -> (N, 2) direction cosines (alpha, beta)."""
        ...


def _skew(t: FloatArray) -> FloatArray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def _depth_range(depth_min_mm: float, depth_max_mm: float, n: int) -> FloatArray:
    zmin, zmax = float(depth_min_mm), float(depth_max_mm)
    if not (zmin > 0 and np.isfinite(zmin)):
        raise ValueError(f"depth_min_mm: must be > 0, got {zmin}")
    if not (zmax > zmin and np.isfinite(zmax)):
        raise ValueError(f"depth_max_mm: must be finite and > depth_min_mm, got {zmax}")
    n = int(n)
    if n < 2:
        raise ValueError(f"n: need at least 2 samples, got {n}")
    return np.linspace(zmin, zmax, n)


def essential_cam_from_proj(R_cam_from_proj: ArrayLike, t_cam_from_proj: ArrayLike) -> FloatArray:
    """Essential matrix ``E = [t]_x R`` of the camera-projector pair.

    Parameters
    ----------
    R_cam_from_proj : array_like, shape (3, 3)
        Rotation from the projector frame to the camera frame.
    t_cam_from_proj : array_like, shape (3,)
        Projector centre in the camera frame, mm.

    Returns
    -------
    E : ndarray, shape (3, 3)
        ``x_cam^T E x_proj = 0`` for ``x_cam = X_cam / z_cam`` and ``x_proj = X_proj / z_proj``
        (or any other scaling of the two homogeneous vectors). Units of ``t`` (mm).

    Examples
    --------
    >>> import numpy as np
    >>> E = essential_cam_from_proj(np.eye(3), np.array([5.0, 0.0, 0.0]))
    >>> X_cam = np.array([1.0, 2.0, 20.0])
    >>> X_proj = X_cam - np.array([5.0, 0.0, 0.0])
    >>> bool(np.isclose((X_cam / X_cam[2]) @ E @ (X_proj / X_proj[2]), 0.0))
    True
    """
    R = np.asarray(R_cam_from_proj, dtype=np.float64)
    t = np.asarray(t_cam_from_proj, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R_cam_from_proj: expected shape (3, 3), got {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"t_cam_from_proj: expected shape (3,), got {t.shape}")
    return _skew(t) @ R


def epipolar_residual(E: ArrayLike, x_cam: ArrayLike, x_proj: ArrayLike) -> FloatArray:
    """Algebraic epipolar residual ``x_cam^T E x_proj`` per correspondence.

    Parameters
    ----------
    E : array_like, shape (3, 3)
        Essential matrix from :func:`essential_cam_from_proj`.
    x_cam : array_like, shape (N, 3)
        Homogeneous normalised camera coordinates ``X_cam / z_cam``.
    x_proj : array_like, shape (N, 3)
        Homogeneous projector tangent coordinates ``X_proj / z_proj``.

    Returns
    -------
    ndarray, shape (N,)
        Residuals, zero for exact correspondences (units of ``E``, mm).

    Examples
    --------
    >>> import numpy as np
    >>> E = essential_cam_from_proj(np.eye(3), np.array([5.0, 0.0, 0.0]))
    >>> epipolar_residual(E, np.array([[0.0, 0.0, 1.0], [0.0, 0.1, 1.0]]),
    ...                   np.array([[0.1, 0.0, 1.0], [0.1, 0.0, 1.0]])).round(9).tolist()
    [0.0, -0.5]
    """
    Em = np.asarray(E, dtype=np.float64)
    if Em.shape != (3, 3):
        raise ValueError(f"E: expected shape (3, 3), got {Em.shape}")
    xc = np.atleast_2d(np.asarray(x_cam, dtype=np.float64))
    xp = np.atleast_2d(np.asarray(x_proj, dtype=np.float64))
    if xc.ndim != 2 or xc.shape[1] != 3:
        raise ValueError(f"x_cam: expected shape (N, 3), got {np.shape(x_cam)}")
    if xp.shape != xc.shape:
        raise ValueError(f"x_proj: expected shape {xc.shape}, got {np.shape(x_proj)}")
    return np.einsum("ni,ij,nj->n", xc, Em, xp)


def proj_tangent_from_dircos(alpha: ArrayLike, beta: ArrayLike) -> FloatArray:
    """Homogeneous projector tangent coordinates of direction cosines.

    Parameters
    ----------
    alpha, beta : float or array_like, shape (N,)
        Direction cosines of projector rays (projector frame x and y components).

    Returns
    -------
    ndarray, shape (N, 3)
        ``(alpha / g, beta / g, 1)`` with ``g = sqrt(1 - alpha^2 - beta^2)``; ``NaN`` rows where
        ``alpha^2 + beta^2 >= 1`` (no forward ray).

    Examples
    --------
    >>> proj_tangent_from_dircos([0.6, 0.0], [0.0, 0.8]).round(9).tolist()
    [[0.75, 0.0, 1.0], [0.0, 1.333333333, 1.0]]
    """
    a = np.atleast_1d(np.asarray(alpha, dtype=np.float64))
    b = np.atleast_1d(np.asarray(beta, dtype=np.float64))
    a, b = np.broadcast_arrays(a, b)
    if a.ndim != 1:
        raise ValueError(f"alpha: expected a scalar or shape (N,), got {a.shape}")
    g2 = 1.0 - a * a - b * b
    ok = g2 > 0
    g = np.sqrt(np.where(ok, g2, 1.0))
    out = np.stack([a / g, b / g, np.ones_like(a)], axis=1)
    out[~ok] = np.nan
    return out


def dircos_from_proj_tangent(x_proj: ArrayLike) -> FloatArray:
    """Direction cosines of projector tangent coordinates (inverse of
    :func:`proj_tangent_from_dircos`).

    Parameters
    ----------
    x_proj : array_like, shape (N, 3) or (N, 2)
        Homogeneous tangent coordinates (divided by their third component, which must be > 0,
        i.e. a forward ray) or the inhomogeneous pair ``(x, y) = (X / Z, Y / Z)``.

    Returns
    -------
    ndarray, shape (N, 2)
        ``(alpha, beta) = (x, y) / sqrt(1 + x^2 + y^2)``; ``NaN`` where the third component is
        not > 0.

    Examples
    --------
    >>> dircos_from_proj_tangent([[0.75, 0.0, 1.0], [0.0, 2.0, 2.0]]).round(9).tolist()
    [[0.6, 0.0], [0.0, 0.707106781]]
    """
    x = np.atleast_2d(np.asarray(x_proj, dtype=np.float64))
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"x_proj: expected shape (N, 3) or (N, 2), got {np.shape(x_proj)}")
    if x.shape[1] == 3:
        w = x[:, 2]
        ok = w > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = x[:, :2] / np.where(ok, w, 1.0)[:, None]
        xy[~ok] = np.nan
    else:
        xy = x
    n = np.sqrt(1.0 + np.einsum("ni,ni->n", xy, xy))
    return xy / n[:, None]


def epipolar_curve_px(
    camera: CameraLike,
    projector: ProjectorLike,
    alpha: float,
    beta: float,
    depth_min_mm: float,
    depth_max_mm: float,
    n: int = 64,
) -> FloatArray:
    """Image of the projector ray ``(alpha, beta)`` between two camera depths, as a polyline.

    The ray ``t_cam_from_proj + s d`` (``d = projector.rays_cam``) is sampled at ``n`` camera
    depths ``z_cam`` evenly spaced in ``[depth_min_mm, depth_max_mm]`` and projected with
    ``camera.project`` (so lens distortion curves it).

    Parameters
    ----------
    camera : CameraLike
        Has ``project``.
    projector : ProjectorLike
        Has ``t_cam_from_proj`` and ``rays_cam``.
    alpha, beta : float
        Direction cosines of the projector ray.
    depth_min_mm, depth_max_mm : float
        Camera depth range, mm, ``0 < depth_min_mm < depth_max_mm``.
    n : int, default 64
        Number of samples (at least 2).

    Returns
    -------
    ndarray, shape (n, 2)
        Distorted pixels (u, v). ``NaN`` rows where the ray does not reach that depth in front of
        the projector (or never changes depth), or where ``camera.project`` reports invalid.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> cam = SimpleNamespace(project=lambda X: (500.0 * X[:, :2] / X[:, 2:3] + 320.0,
    ...                                          X[:, 2] > 0))
    >>> proj = SimpleNamespace(t_cam_from_proj=np.array([5.0, 0.0, 0.0]), R_cam_from_proj=np.eye(3),
    ...                        rays_cam=lambda a, b: np.stack([a, b, np.sqrt(1 - a**2 - b**2)], 1))
    >>> epipolar_curve_px(cam, proj, 0.0, 0.0, 10.0, 50.0, n=3).round(6).tolist()
    [[570.0, 320.0], [403.333333, 320.0], [370.0, 320.0]]
    """
    z = _depth_range(depth_min_mm, depth_max_mm, n)
    c = np.asarray(projector.t_cam_from_proj, dtype=np.float64).reshape(3)
    d = np.asarray(
        projector.rays_cam(np.array([float(alpha)]), np.array([float(beta)])), dtype=np.float64
    ).reshape(3)
    out = np.full((z.size, 2), np.nan)
    if not (np.all(np.isfinite(d)) and abs(d[2]) > 1e-12 * np.linalg.norm(d)):
        return out
    s = (z - c[2]) / d[2]
    ok = s > 0
    if not np.any(ok):
        return out
    X = c + s[ok, None] * d
    uv, valid = camera.project(X)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    valid = np.asarray(valid, dtype=bool).reshape(-1)
    uv = np.where(valid[:, None], uv, np.nan)
    out[ok] = uv
    return out


def epipole_px(camera: CameraLike, projector: ProjectorLike) -> FloatArray:
    """Image of the projector centre in the camera (distorted pixels).

    Parameters
    ----------
    camera : CameraLike
        Has ``project``.
    projector : ProjectorLike
        Has ``t_cam_from_proj``.

    Returns
    -------
    ndarray, shape (2,)
        (u, v) pixels; may lie far outside the image. ``NaN`` when the centre is not in front of
        the camera (``z <= 1e-12 |t_cam_from_proj|``, i.e. behind, or so close to ``z = 0`` that
        the epipole is at infinity) or ``camera.project`` reports invalid.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> cam = SimpleNamespace(project=lambda X: (500.0 * X[:, :2] / X[:, 2:3] + 320.0, X[:, 2] > 0))
    >>> epipole_px(cam, SimpleNamespace(t_cam_from_proj=np.array([5.0, 0.0, 1.0]))).tolist()
    [2820.0, 320.0]
    >>> epipole_px(cam, SimpleNamespace(t_cam_from_proj=np.array([5.0, 0.0, -1.0]))).tolist()
    [nan, nan]
    """
    c = np.asarray(projector.t_cam_from_proj, dtype=np.float64).reshape(3)
    if not c[2] > EPIPOLE_Z_TOL * np.linalg.norm(c):
        return np.full(2, np.nan)
    uv, valid = camera.project(c[None, :])
    uv = np.asarray(uv, dtype=np.float64).reshape(2)
    if not bool(np.asarray(valid).reshape(-1)[0]):
        return np.full(2, np.nan)
    return uv


def epipolar_dircos_of_pixel(
    camera: CameraLike,
    projector: ProjectorLike,
    uv: ArrayLike,
    depth_min_mm: float,
    depth_max_mm: float,
    n: int = 64,
) -> FloatArray:
    """Direction cosines under which the projector sees the camera ray of a pixel.

    The camera ray of ``uv`` (``camera.unproject``) is sampled at ``n`` camera depths evenly
    spaced in ``[depth_min_mm, depth_max_mm]`` and each point is passed to
    ``projector.dircos_from_cam``: the result is the epipolar curve of the pixel in the
    projector's pattern space.

    Parameters
    ----------
    camera : CameraLike
        Has ``unproject``.
    projector : ProjectorLike
        Has ``dircos_from_cam``.
    uv : array_like, shape (2,)
        Distorted pixel (u, v).
    depth_min_mm, depth_max_mm, n :
        The camera depth range (mm) and the number of samples, as for :func:`epipolar_curve_px`.

    Returns
    -------
    alpha_beta : (n, 2) float64
        The projector's direction cosines per sample; ``NaN`` where the pixel has no forward ray or the projector
        cannot see the point.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> cam = SimpleNamespace(unproject=lambda uv: np.array([[0.0, 0.0, 1.0]]))
    >>> proj = SimpleNamespace(dircos_from_cam=lambda X: (X - [5.0, 0.0, 0.0])[:, :2]
    ...                        / np.linalg.norm(X - [5.0, 0.0, 0.0], axis=1)[:, None])
    >>> epipolar_dircos_of_pixel(cam, proj, [320.0, 240.0], 5.0, 10.0, n=2).round(6).tolist()
    [[-0.707107, 0.0], [-0.447214, 0.0]]
    """
    z = _depth_range(depth_min_mm, depth_max_mm, n)
    p = np.asarray(uv, dtype=np.float64).reshape(-1)
    if p.shape != (2,):
        raise ValueError(f"uv: expected shape (2,), got {np.shape(uv)}")
    ray = np.asarray(camera.unproject(p[None, :]), dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(ray)) and ray[2] > 0):
        return np.full((z.size, 2), np.nan)
    X = (z / ray[2])[:, None] * ray[None, :]
    ab = np.asarray(projector.dircos_from_cam(X), dtype=np.float64).reshape(z.size, 2)
    return ab
