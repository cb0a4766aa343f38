"""The ruler's 3D line profile: detected line pixels lifted to millimetres, each with its uncertainty.

The triangulation model (``RulerModel``) comes from a calibration: the camera and either the
stripe's light surface (plane or cone) or the model-free depth spline. Every point's 3D
uncertainty is the detection uncertainty ``sigma_px`` propagated through the model (numerical
Jacobian along the image axis that crosses the line), next to the calibration's own held-out error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endo3d.calib.laser import DepthSpline
from endo3d.geometry.camera import Camera
from endo3d.geometry.rays import PlaneSurface

#: Reasons a profile point has no 3D position (beyond the detector's own reasons).
PROFILE_REASONS = {
    0: "ok",
    10: "no laser line here",
    11: "the pixel's ray does not meet the light surface",
    12: "outside the calibrated depth range",
    13: "low detection confidence",
}


@dataclass(frozen=True)
class RulerModel:
    """How pixels of one stripe become 3D points (camera frame, mm)."""

    camera: Camera
    surface: object  # a LightSurface (PlaneSurface or ConeSurface)
    spline: DepthSpline | None
    method: str  # "surface" or "spline"
    depth_range_mm: tuple[float, float]
    calib_rms_mm: float  # held-out triangulation RMS of the chosen method
    line_axis: str = "rows"  # the detector scans rows (the line crosses each row) or columns
    depth_margin: float = 0.05

    @classmethod
    def from_system(cls, system, stripe_index: int = 0) -> RulerModel:
        """Build from a validated ``SystemFile`` (see :mod:`endo3d.io.system`)."""
        st = system.stripes[stripe_index]
        spl = None
        if st.spline is not None:
            s = st.spline
            spl = DepthSpline(np.array(s.tx), np.array(s.ty), np.array(s.coeffs), s.kx, s.ky, tuple(s.bbox), s.rms_mm)
        method = st.default_method if (st.default_method == "surface" or spl is not None) else "surface"
        rms = st.heldout_rms_mm.get("spline" if method == "spline" else st.surface.model, st.surface.rms_mm)
        return cls(system.camera.to_camera(), st.surface.to_surface(), spl, method, tuple(system.depth_range_mm),
                   float(rms), system.laser.line_axis)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """(N, 3) unit rays of pixels (see :meth:`Camera.rays_at`)."""
        return self.camera.rays_at(uv)

    def triangulate(self, uv: np.ndarray, rays: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) points in mm for pixels (N, 2); NaN where the model gives none.

        ``rays`` (N, 3), when given, are the pixels' rays already computed by :meth:`rays`.
        """
        rays = self.rays(uv) if rays is None else rays
        if self.method == "spline" and self.spline is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                xy = rays[:, :2] / rays[:, 2:3]
            xy[~(rays[:, 2] > 1e-12)] = np.nan
            w = self.spline.inverse_depth(xy)
            z = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), np.nan)
            return np.c_[xy * z[:, None], z]
        t = self.surface.intersect(np.zeros(3), rays)
        return rays * t[:, None]

    def in_range(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: depth inside the calibrated range (with the margin)."""
        z0, z1 = self.depth_range_mm
        m = self.depth_margin * (z1 - z0)
        z = points[:, 2]
        return np.isfinite(z) & (z >= z0 - m) & (z <= z1 + m)

    def jacobian_across(self, uv: np.ndarray, step_px: float = 0.25, rays: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) mm/px: derivative of the 3D point with respect to the pixel coordinate that crosses the line.

        For a plane light surface it is analytic: with ``X = t r`` and ``t = offset / (n . r)``,
        ``dX = t dr - t (n . dr) / (n . r) r``; otherwise a central difference.
        """
        e = np.array([step_px, 0.0]) if self.line_axis == "rows" else np.array([0.0, step_px])
        if self.method == "surface" and isinstance(self.surface, PlaneSurface):
            r0 = self.rays(uv) if rays is None else rays
            dr = (self.rays(uv + e) - r0) / step_px
            n = self.surface.normal
            with np.errstate(invalid="ignore", divide="ignore"):
                nr = r0 @ n
                t = self.surface.offset / nr
                return t[:, None] * dr - (t * (dr @ n) / nr)[:, None] * r0
        return (self.triangulate(uv + e) - self.triangulate(uv - e)) / (2 * step_px)


@dataclass
class LineProfile:
    """The 3D profile of the line in one frame.

    Attributes
    ----------
    uv : (M, 2) float64, px — detected centres (NaN rows where none)
    points : (M, 3) float64, mm — camera frame (NaN where no valid 3D point)
    sigma_px : (M,) — detection uncertainty
    jac_mm_px : (M, 3) — derivative of the 3D point along the detection's uncertain axis (mm per px);
        a detection error e px moves the point by ``e * jac_mm_px``
    confidence : (M,)
    reason : (M,) int — 0 for valid points, else a detector code (1-9) or a PROFILE_REASONS code
    """

    uv: np.ndarray
    points: np.ndarray
    sigma_px: np.ndarray
    jac_mm_px: np.ndarray
    confidence: np.ndarray
    reason: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.reason == 0

    def __len__(self) -> int:
        return int(self.uv.shape[0])


def line_profile(uv: np.ndarray, sigma_px: np.ndarray, confidence: np.ndarray, det_reason: np.ndarray,
                 model: RulerModel, min_confidence: float = 0.2) -> LineProfile:
    """Lift a line detection to 3D with the calibration model.

    Parameters
    ----------
    uv : (M, 2) px, sigma_px : (M,), confidence : (M,), det_reason : (M,) int
        The detector's output (``det_reason == 0`` where it found the line).
    model : RulerModel
    min_confidence : float
        Points below this confidence are kept out (reason 13).
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    reason = np.where(np.asarray(det_reason) != 0, np.asarray(det_reason), 0).astype(np.int32)
    reason[(reason == 0) & ~np.isfinite(uv).all(axis=1)] = 10
    reason[(reason == 0) & (np.asarray(confidence) < min_confidence)] = 13
    X = np.full((uv.shape[0], 3), np.nan)
    J = np.full((uv.shape[0], 3), np.nan)
    ok = reason == 0
    if ok.any():
        rays = model.rays(uv[ok])
        X[ok] = model.triangulate(uv[ok], rays)
        J[ok] = model.jacobian_across(uv[ok], rays=rays)
    miss = ok & ~np.isfinite(X).all(axis=1)
    reason[miss] = 11
    out = ok & ~miss & ~model.in_range(np.nan_to_num(X, nan=-1e9))
    reason[out] = 12
    bad = reason != 0
    X[bad] = np.nan
    sig = np.asarray(sigma_px, dtype=np.float64)
    J[bad] = np.nan
    return LineProfile(uv, X, sig, J, np.asarray(confidence, dtype=np.float64), reason)
