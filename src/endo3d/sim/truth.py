"""Ground-truth helpers for tests and benches: where the geometry says a stripe must appear."""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.sim.scene import Plane


def stripe_u_on_plane(camera: Camera, projector: Projector, plane: Plane, alpha: float, v: float,
                      u_guess: float, search_px: float = 8.0) -> float:
    """Column u (px) where the stripe of direction cosine ``alpha`` crosses image row ``v`` on a plane.

    Solved from the device geometry alone: along the row, the pixel ray meets the plane at a point
    the projector sees under ``alpha``. NaN when no crossing lies within ``search_px`` of ``u_guess``.
    """
    n = np.asarray(plane.normal, float)
    n = n / np.linalg.norm(n)
    offset = float(np.asarray(plane.point, float) @ n)

    def f(u: float) -> float:
        ray = camera.unproject(np.array([[u, v]]))[0]
        X = ray * (offset / (ray @ n))
        return float(projector.dircos_from_cam(X[None])[0, 0] - alpha)

    a, b = u_guess - search_px, u_guess + search_px
    try:
        fa, fb = f(a), f(b)
        if not (np.isfinite(fa) and np.isfinite(fb)) or fa * fb > 0:
            return float("nan")
        return float(brentq(f, a, b, xtol=1e-10))
    except ValueError:
        return float("nan")


def row_centroids(img: np.ndarray, half: int = 6, min_share: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the intensity-weighted centroid (px) within ``half`` px of the row's peak.

    Returns (rows (K,) int, u (K,) float) for the rows whose peak exceeds ``min_share`` of the image max.
    A simple reference estimator for checking rendered stripes, not the product's line detector.
    """
    rows, cols = [], []
    top = float(img.max())
    for v in range(img.shape[0]):
        r = img[v]
        k = int(np.argmax(r))
        if r[k] <= min_share * top or k < half or k >= img.shape[1] - half:
            continue
        w = r[k - half:k + half + 1].astype(np.float64)
        rows.append(v)
        cols.append(k - half + float((w * np.arange(2 * half + 1)).sum() / w.sum()))
    return np.array(rows, dtype=np.int64), np.array(cols)


def stripe_point_on_row(camera: Camera, projector: Projector, scene, alpha: float, v: float, u_guess: float,
                        search_px: float = 6.0) -> tuple[float, np.ndarray]:
    """Where the stripe ``alpha`` truly lies on image row ``v`` of any scene: (u px, 3D point (3,) mm).

    Solves, along the row, for the pixel whose ray meets the scene surface at a point the projector
    sees under ``alpha`` (the true lit line, from the device geometry and the analytic scene). Returns
    (nan, nan point) when the crossing is not within ``search_px`` of ``u_guess`` or is occluded.
    """
    from endo3d.sim.scene import cast_rays

    nan = (float("nan"), np.full(3, np.nan))

    def X_of(u: float) -> np.ndarray:
        ray = camera.unproject(np.array([[u, v]]))
        h = cast_rays(scene, np.zeros(3), ray)
        return ray[0] * h.t[0]

    def f(u: float) -> float:
        X = X_of(u)
        if not np.all(np.isfinite(X)):
            return float("nan")
        return float(projector.dircos_from_cam(X[None])[0, 0] - alpha)

    us = np.linspace(u_guess - search_px, u_guess + search_px, 13)
    fs = np.array([f(u) for u in us])
    for i in range(len(us) - 1):
        if np.isfinite(fs[i]) and np.isfinite(fs[i + 1]) and fs[i] * fs[i + 1] <= 0:
            try:
                u = float(brentq(f, us[i], us[i + 1], xtol=1e-9))
            except ValueError:
                return nan
            return u, X_of(u)
    return nan


def stripe_index_at_pixels(camera, projector, depth_mm: np.ndarray, uv: np.ndarray,
                           max_offset: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth for decoding: the pattern stripe (index into ``projector.pattern.stripes``) lit at pixels.

    Parameters
    ----------
    camera, projector : the true device (the projector with its pattern)
    depth_mm : (H, W) true depth (``depth.npy``)
    uv : (P, 2) px — detected stripe points

    Returns
    -------
    index : (P,) int — nearest stripe by projector direction cosine, -1 where the pixel is more than
        ``max_offset`` of the local stripe spacing away from every stripe, or has no depth
    points : (P, 3) mm — the true surface point at each pixel (camera frame)
    """
    H, W = depth_mm.shape
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    rays = camera.unproject(uv)
    z = depth_mm[vi, ui].astype(np.float64)
    X = rays * (z / rays[:, 2])[:, None]
    alpha = projector.dircos_from_cam(X)[:, 0]
    al = np.array([s.alpha for s in projector.pattern.stripes])
    order = np.argsort(al)
    j = np.clip(np.searchsorted(al[order], alpha), 1, len(al) - 1)
    lo, hi = order[j - 1], order[j]
    near = np.where(np.abs(alpha - al[lo]) < np.abs(alpha - al[hi]), lo, hi)
    spacing = np.abs(al[hi] - al[lo])
    ok = np.isfinite(alpha) & (np.abs(alpha - al[near]) <= max_offset * spacing)
    return np.where(ok, near, -1), X
