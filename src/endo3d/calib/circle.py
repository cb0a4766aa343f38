"""The image circle of a lens that images a disc smaller than the frame (a circular fisheye).

Outside its image circle such a lens images nothing: those pixels hold the sensor's dark level and
its noise in every view. :func:`find_image_circle` finds the circle from the calibration views
themselves: the per-pixel maximum over the views (so a dark board square or a dark part of the
scene in one view is lit in another), a threshold between the dark level and the lit image, the
boundary of the lit region, and a robust circle fit to it (RANSAC, then a least-squares fit to the
threshold crossings along radial lines at full resolution). A boundary that is no circle, or a lit
region that fills the frame, gives None.

Conventions (``docs/conventions.md``): pixels (u, v) = (column, row), (0, 0) the centre of the
top-left pixel.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ImageCircleOptions", "find_image_circle", "max_image"]


@dataclass(frozen=True)
class ImageCircleOptions:
    """How :func:`find_image_circle` decides.

    Attributes
    ----------
    work_px : int
        The maximum image is shrunk to at most this many pixels along its longer side to find the
        boundary (the final fit is made at full resolution).
    level : float
        Threshold between the dark level (1st percentile of the maximum image) and the lit level
        (its 90th percentile), as a share of the step: low enough for a vignetted rim, high enough
        for flare and noise outside the circle.
    tolerance_px : float
        A boundary point within this distance (px, full resolution) of the circle is an inlier.
    min_inlier_share : float
        Share of the boundary points (those not on the frame's edge) that must lie on the circle.
    min_arc_deg : float
        The inliers must spread over at least this much of the circle (a short arc fixes no circle).
    min_outside_share : float
        The frame outside the circle must be at least this share of the frame; a circle that only
        cuts off the frame's corners by less is taken as a frame-filling image.
    min_lit_share : float
        Share of the pixels well inside the circle that must be lit in some view.
    """

    work_px: int = 1000
    level: float = 0.1
    tolerance_px: float = 3.0
    min_inlier_share: float = 0.5
    min_arc_deg: float = 180.0
    min_outside_share: float = 0.02
    min_lit_share: float = 0.8

    def __post_init__(self) -> None:
        if self.work_px < 64:
            raise ValueError(f"work_px: must be at least 64, got {self.work_px}")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"level: must lie strictly between 0 and 1, got {self.level}")
        if not self.tolerance_px > 0:
            raise ValueError(f"tolerance_px: must be positive, got {self.tolerance_px}")
        for name in ("min_inlier_share", "min_outside_share", "min_lit_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must lie within 0-1, got {getattr(self, name)}")
        if not 0.0 < self.min_arc_deg <= 360.0:
            raise ValueError(f"min_arc_deg: must lie within (0, 360], got {self.min_arc_deg}")


def _gray(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1]: the brightest channel (a lens images nothing in any channel outside its circle)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].max(axis=2)
    if img.dtype == np.uint8:
        return img.astype(np.float32) * np.float32(1 / 255)
    if img.dtype == np.uint16:
        return img.astype(np.float32) * np.float32(1 / 65535)
    return img.astype(np.float32)


def max_image(images: Iterable[np.ndarray]) -> np.ndarray:
    """(H, W) float32 in [0, 1]: the per-pixel maximum over the views (brightest channel of colour views).

    Examples
    --------
    >>> a = np.zeros((2, 3), np.uint8); b = a.copy(); a[0, 0] = 255; b[1, 2] = 51
    >>> max_image([a, b]).astype(float).round(2).tolist()
    [[1.0, 0.0, 0.0], [0.0, 0.0, 0.2]]
    """
    out = None
    for img in images:
        g = _gray(img)
        if out is None:
            out = g.copy()
        elif g.shape != out.shape:
            raise ValueError(f"views of different sizes: {g.shape[1]}x{g.shape[0]} and {out.shape[1]}x{out.shape[0]}")
        else:
            np.maximum(out, g, out=out)
    if out is None:
        raise ValueError("no views")
    return out


def _circle_from_3(p: np.ndarray) -> tuple[np.ndarray, float] | None:
    a, b, c = p
    A = 2.0 * np.array([b - a, c - a])
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    if abs(det) < 1e-9:
        return None
    rhs = np.array([b @ b - a @ a, c @ c - a @ a])
    centre = np.linalg.solve(A, rhs)
    return centre, float(np.linalg.norm(a - centre))


def _fit_circle(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares circle through points (N, 2): algebraic (Kasa) start, then geometric Gauss-Newton."""
    A = np.column_stack([2 * p, np.ones(len(p))])
    sol = np.linalg.lstsq(A, (p * p).sum(axis=1), rcond=None)[0]
    c = sol[:2]
    r = math.sqrt(max(sol[2] + c @ c, 1e-12))
    for _ in range(10):
        d = p - c
        n = np.linalg.norm(d, axis=1)
        n = np.where(n > 1e-12, n, 1e-12)
        res = n - r
        J = np.column_stack([-d[:, 0] / n, -d[:, 1] / n, -np.ones(len(p))])
        step = np.linalg.lstsq(J, -res, rcond=None)[0]
        c = c + step[:2]
        r = r + step[2]
        if np.max(np.abs(step)) < 1e-6:
            break
    return c, float(r)


def _ransac(p: np.ndarray, tol: float, rng: np.random.Generator, iters: int = 400):
    best = None
    for _ in range(iters):
        sample = _circle_from_3(p[rng.choice(len(p), 3, replace=False)])
        if sample is None:
            continue
        c, r = sample
        inl = np.abs(np.linalg.norm(p - c, axis=1) - r) < tol
        if best is None or inl.sum() > best.sum():
            best = inl
    return best


def _arc_deg(p: np.ndarray, c: np.ndarray) -> float:
    """Angular extent (degrees) of the points around c: 360 minus the largest empty gap."""
    ang = np.sort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    return float(360.0 - np.degrees(gaps.max()))


def _radial_edges(M: np.ndarray, c: np.ndarray, r: float, phi: np.ndarray, t: float, reach: float) -> np.ndarray:
    """The rim along radial lines from c at angles phi: where M falls fastest, (K, 2) px.

    On each line, samples every 0.25 px over [r - reach, r + reach]; the rim is the steepest fall of
    M between the last sample above ``t`` and the first of the samples that stay below it (the
    middle of a sharp edge; the steepest part of a soft, vignetted one), refined by a parabola.
    Lines that leave the frame or show no such fall are left out.
    """
    h, w = M.shape
    step = 0.25
    s = np.arange(r - reach, r + reach, step)
    U = (c[0] + np.outer(np.cos(phi), s)).astype(np.float32)
    V = (c[1] + np.outer(np.sin(phi), s)).astype(np.float32)
    vals = cv2.remap(M, U, V, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    inside = ((U >= 0) & (U <= w - 1) & (V >= 0) & (V <= h - 1)).all(axis=1)
    out = []
    for k in np.nonzero(inside)[0]:
        above = vals[k] > t
        if not above[0] or above[-1]:
            continue
        j = int(np.nonzero(above)[0][-1])  # the last lit sample
        g = np.diff(vals[k])
        lo, hi = max(0, j - int(2.0 / step)), min(len(g), j + int(2.0 / step) + 1)
        m = lo + int(np.argmin(g[lo:hi]))
        off = 0.0
        if 0 < m < len(g) - 1:
            a, b, d = g[m - 1], g[m], g[m + 1]
            den = a - 2 * b + d
            off = float(np.clip(0.5 * (a - d) / den, -0.5, 0.5)) if den != 0 else 0.0
        rad = s[m] + step * (0.5 + off)  # g[m] is the fall between samples m and m + 1
        out.append((c[0] + rad * math.cos(phi[k]), c[1] + rad * math.sin(phi[k])))
    return np.array(out, np.float64).reshape(-1, 2)


def find_image_circle(images: Iterable[np.ndarray] | np.ndarray,
                      options: ImageCircleOptions = ImageCircleOptions()) -> tuple[float, float, float] | None:
    """The image circle of the lens, from views it took.

    Parameters
    ----------
    images : iterable of (H, W) or (H, W, 3) arrays, or one (H, W) float maximum image
        The views (uint8, uint16, or float in [0, 1]), all of one size; or :func:`max_image` of them.
    options : ImageCircleOptions

    Returns
    -------
    (u, v, radius) float, px, or None
        The circle's centre and radius (the rim: where the lit image falls fastest to the dark level);
        None when the image fills the frame (no dark, noise-only region around a circular boundary).

    Examples
    --------
    >>> v, u = np.mgrid[0:300, 0:400]
    >>> view = np.where(np.hypot(u - 210.0, v - 140.0) < 120.0, 180, 3).astype(np.uint8)
    >>> view[100:130, 150:300] = 10  # a dark board square, in this view only
    >>> other = view.copy(); other[100:130, 150:300] = 200
    >>> u0, v0, r = find_image_circle([view, other])
    >>> round(u0, 1), round(v0, 1), round(r)
    (210.0, 140.0, 120)
    >>> find_image_circle([np.full((300, 400), 120, np.uint8)]) is None
    True
    """
    if isinstance(images, np.ndarray) and images.ndim == 2 and np.issubdtype(images.dtype, np.floating):
        M = images.astype(np.float32)
    else:
        M = max_image(images)
    h, w = M.shape
    s = max(1, math.ceil(max(h, w) / options.work_px))
    small = cv2.resize(M, (w // s, h // s), interpolation=cv2.INTER_AREA) if s > 1 else M
    small = cv2.medianBlur(small, 5)
    lo, hi = (float(x) for x in np.percentile(small, [1.0, 90.0]))
    if hi - lo < 0.05:
        return None  # nothing lit, or no contrast: no boundary to find
    t = lo + options.level * (hi - lo)
    mask = (small > t).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n < 2:
        return None
    mask = (lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    hs, ws = mask.shape
    pts = pts[(pts[:, 0] > 1) & (pts[:, 0] < ws - 2) & (pts[:, 1] > 1) & (pts[:, 1] < hs - 2)]
    if len(pts) < 30:
        return None  # the lit region reaches the frame's edge all round: it fills the frame
    pts = (pts + 0.5) * s - 0.5  # full-resolution pixels
    rng = np.random.default_rng(0)  # the same views give the same circle
    inl = _ransac(pts, max(options.tolerance_px, 1.5 * s), rng)
    if inl is None or inl.mean() < options.min_inlier_share:
        return None
    c, r = _fit_circle(pts[inl])
    # refine on the threshold crossings of the full-resolution maximum image, along radial lines
    phi = np.arctan2(pts[inl, 1] - c[1], pts[inl, 0] - c[0])
    phi = np.unique(np.round(phi, 3))
    edge = _radial_edges(cv2.GaussianBlur(M, (0, 0), 1.0), c, r, phi, t, reach=4.0 * s + 4.0)
    if len(edge) >= 30:
        keep = np.abs(np.linalg.norm(edge - c, axis=1) - r) < 2.0 * max(options.tolerance_px, 1.5 * s)
        if keep.sum() >= 30:
            c, r = _fit_circle(edge[keep])
            pts_arc = edge[keep]
        else:
            pts_arc = pts[inl]
    else:
        pts_arc = pts[inl]
    if not (-0.5 <= c[0] <= w - 0.5 and -0.5 <= c[1] <= h - 0.5) or r < 0.1 * min(w, h):
        return None
    if _arc_deg(pts_arc, c) < options.min_arc_deg:
        return None
    # the frame outside the circle: large enough, and dark in every view
    vv, uu = np.mgrid[0:hs, 0:ws]
    d = np.hypot((uu + 0.5) * s - 0.5 - c[0], (vv + 0.5) * s - 0.5 - c[1])
    margin = 0.05 * r + 2.0 * s  # a soft, vignetted rim fades over a few per cent of the radius
    outside = d > r + margin
    if outside.mean() < options.min_outside_share:
        return None
    if np.count_nonzero(small[outside] > t) > 0.01 * np.count_nonzero(outside):
        return None
    well_inside = d < r - margin
    if not np.any(well_inside) or np.mean(mask[well_inside]) < options.min_lit_share:
        return None
    return float(c[0]), float(c[1]), float(r)
