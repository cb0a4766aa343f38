"""The projector model: a point source (laser + DOE) with a pose in the camera frame and a pattern.

``X_cam = R_cam_from_proj @ X_proj + t_cam_from_proj``; ``t_cam_from_proj`` is the projector's centre
in the camera frame (its length is the baseline). A ray leaves the projector in the projector-frame
direction (alpha, beta, sqrt(1 - alpha^2 - beta^2)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endo3d.geometry.rays import ConeSurface
from endo3d.patterns.pattern import Pattern, Stripe


def rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a rotation vector (axis times angle, radians), Rodrigues' formula.

    Examples
    --------
    >>> R = rotation_from_rotvec(np.array([0.0, 0.0, np.pi / 2]))
    >>> (R @ np.array([1.0, 0.0, 0.0])).round(12).tolist()
    [0.0, 1.0, 0.0]
    """
    rv = np.asarray(rotvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(rv))
    if theta < 1e-15:
        return np.eye(3)
    k = rv / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def rotvec_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a (3, 3) rotation matrix (inverse of :func:`rotation_from_rotvec`)."""
    R = np.asarray(R, dtype=np.float64)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = np.linalg.norm(w) / 2
    cos = (np.trace(R) - 1) / 2
    theta = float(np.arctan2(sin, cos))  # accurate at small angles, unlike arccos
    if theta < 1e-15:
        return w / 2
    if np.pi - theta < 1e-6:
        # near 180 degrees the skew part vanishes: take the axis from the symmetric part
        M = (R + np.eye(3)) / 2
        axis = M[np.argmax(np.diag(M))]
        axis = axis / np.linalg.norm(axis)
        if axis @ w < 0:
            axis = -axis
        return axis * theta
    return w / (2 * sin) * theta


@dataclass(frozen=True, eq=False)
class Projector:
    """A laser-DOE projector: pose in the camera frame and, optionally, its pattern.

    Parameters
    ----------
    R_cam_from_proj : (3, 3) float64
        Rotation taking projector-frame directions to the camera frame.
    t_cam_from_proj : (3,) float64, mm
        Projector centre in the camera frame.
    pattern : Pattern or None

    Examples
    --------
    >>> proj = Projector(np.eye(3), np.array([5.0, 0.0, 0.0]))
    >>> proj.dircos_from_cam(np.array([[5.0, 1.0, 10.0]])).round(6).tolist()
    [[0.0, 0.099504]]
    """

    R_cam_from_proj: np.ndarray
    t_cam_from_proj: np.ndarray
    pattern: Pattern | None = None

    def __post_init__(self) -> None:
        R = np.asarray(self.R_cam_from_proj, dtype=np.float64).reshape(3, 3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("R_cam_from_proj: must be a proper rotation matrix")
        t = np.asarray(self.t_cam_from_proj, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(t)):
            raise ValueError("t_cam_from_proj: must be finite")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R_cam_from_proj", R)
        object.__setattr__(self, "t_cam_from_proj", t)

    @classmethod
    def from_rotvec(cls, rotvec: np.ndarray, t_cam_from_proj: np.ndarray, pattern: Pattern | None = None) -> Projector:
        """A projector whose rotation is given as a rotation vector (radians)."""
        return cls(rotation_from_rotvec(rotvec), t_cam_from_proj, pattern)

    @property
    def centre_cam(self) -> np.ndarray:
        """(3,) projector centre in the camera frame, mm."""
        return self.t_cam_from_proj

    @property
    def baseline_mm(self) -> float:
        """Distance between the camera and projector centres, mm."""
        return float(np.linalg.norm(self.t_cam_from_proj))

    def with_pattern(self, pattern: Pattern | None) -> Projector:
        """The same pose with another pattern."""
        return Projector(self.R_cam_from_proj, self.t_cam_from_proj, pattern)

    def proj_from_cam(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) points in the projector frame from (N, 3) points in the camera frame."""
        X = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        R, t = self.R_cam_from_proj, self.t_cam_from_proj
        # component-wise: much faster than a (N, 3) @ (3, 3) product for large N
        x, y, z = X[:, 0] - t[0], X[:, 1] - t[1], X[:, 2] - t[2]
        return np.stack([R[0, 0] * x + R[1, 0] * y + R[2, 0] * z,
                         R[0, 1] * x + R[1, 1] * y + R[2, 1] * z,
                         R[0, 2] * x + R[1, 2] * y + R[2, 2] * z], axis=-1)

    def cam_from_proj(self, points_proj: np.ndarray) -> np.ndarray:
        """(N, 3) points in the camera frame from (N, 3) points in the projector frame."""
        X = np.asarray(points_proj, dtype=np.float64).reshape(-1, 3)
        return X @ self.R_cam_from_proj.T + self.t_cam_from_proj

    def rays_cam(self, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """(N, 3) unit ray directions, camera frame, of pattern points (alpha, beta); NaN if alpha^2+beta^2 >= 1."""
        a = np.asarray(alpha, dtype=np.float64).ravel()
        b = np.asarray(beta, dtype=np.float64).ravel()
        g2 = 1.0 - a * a - b * b
        ok = g2 > 0
        d = np.stack([a, b, np.sqrt(np.where(ok, g2, 0.0))], axis=-1)
        d[~ok] = np.nan
        return d @ self.R_cam_from_proj.T

    def dircos_from_cam(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 2) direction cosines (alpha, beta) under which the projector sees camera-frame points.

        NaN for points behind the projector (z_proj <= 0) or at its centre.
        """
        P = self.proj_from_cam(points_cam)
        n = np.sqrt(P[:, 0] ** 2 + P[:, 1] ** 2 + P[:, 2] ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            ab = P[:, :2] / n[:, None]
        ab[~(P[:, 2] > 0)] = np.nan
        return ab

    def stripe_surface(self, stripe: Stripe | float) -> ConeSurface:
        """The light surface of a stripe of constant alpha: a cone (a plane when alpha = 0), camera frame."""
        alpha = stripe.alpha if isinstance(stripe, Stripe) else float(stripe)
        return ConeSurface(apex=self.t_cam_from_proj.copy(), axis=self.R_cam_from_proj[:, 0].copy(),
                           alpha=alpha, front=self.R_cam_from_proj[:, 2].copy())
