"""One pattern frame of a coded pattern to a 3D point cloud (and, on request, a dense depth map).

pattern frame -> stripe centres and tracks (:mod:`endo3d.detect.stripes`) -> stripe identities
(:mod:`endo3d.decode`) -> each identified point triangulated on its stripe's calibrated light surface
(or its depth spline, whichever the calibration chose for that stripe) -> points with stripe id,
confidence and the depth uncertainty propagated from the detection (``sigma_z_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from endo3d.calib.laser import DepthSpline, triangulate_spline
from endo3d.decode.stripes import CodedModel, DecodeOptions, decode_stripes
from endo3d.detect.stripes import StripeDetectOptions, detect_stripes
from endo3d.geometry.rays import ConeSurface, intersect_ray_cone
from endo3d.io.errors import InputError
from endo3d.io.system import SystemFile, check_frame_size, pattern_fingerprint
from endo3d.patterns.pattern import Pattern
from endo3d.reconstruct.dense import DenseDepth, DenseOptions, dense_depth


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of ``endo3d reconstruct`` (detection, decoding and densification stages)."""

    detect: StripeDetectOptions = field(default_factory=StripeDetectOptions)
    decode: DecodeOptions = field(default_factory=DecodeOptions)
    dense: DenseOptions = field(default_factory=DenseOptions)
    min_confidence: float = 0.5  # points below are dropped from the cloud
    max_sigma_px: float = 0.25  # peaks whose centre is this uncertain (faint light at dash ends, dark tissue) are dropped
    min_identified_share: float = 0.05  # fewer identified points than this share of the detected: refused


@dataclass
class Reconstruction:
    """The 3D points of one pattern frame.

    Attributes
    ----------
    points : (N, 3) float64, mm, camera frame
    uv : (N, 2) float64, px
    stripe_id : (N,) int32
    confidence : (N,) float64 in [0, 1]
    sigma_z_mm : (N,) float64 — depth uncertainty from the detection
    n_detected : int — stripe points detected in the frame
    reasons : dict[str, int] — why the other detected points gave no 3D point
    refused : str or None — why the frame gave no result at all
    """

    points: np.ndarray
    uv: np.ndarray
    stripe_id: np.ndarray
    confidence: np.ndarray
    sigma_z_mm: np.ndarray
    n_detected: int
    reasons: dict[str, int]
    refused: str | None = None

    def summary(self) -> dict:
        return {"n_points": int(self.points.shape[0]), "n_detected": int(self.n_detected),
                "identified_share": float(self.points.shape[0] / max(self.n_detected, 1)),
                "n_stripes": int(np.unique(self.stripe_id).size), "refused": self.refused,
                "depth_mm": (None if self.points.shape[0] == 0 else
                             [float(np.min(self.points[:, 2])), float(np.max(self.points[:, 2]))]),
                "left_out": self.reasons}


class Reconstructor:
    """A calibrated 3D endoscope: everything needed to reconstruct pattern frames of one device."""

    def __init__(self, system: SystemFile, pattern: Pattern, options: ReconstructOptions = ReconstructOptions(),
                 source: str = "system.json"):
        if system.pattern.fingerprint != pattern_fingerprint(pattern):
            raise InputError(f"{source}: pattern: this calibration was made for pattern {system.pattern.name!r}, "
                             f"not for {pattern.name!r}")
        if system.pattern.n_stripes < 2:
            raise InputError(f"{source}: pattern: a single-line (ruler) calibration; use endo3d measure")
        if system.projector is None:
            raise InputError(f"{source}: projector: the calibration has no projector pose (needed to decode)")
        self.system = system
        self.pattern = pattern
        self.options = options
        self.source = source
        self.camera = system.camera.to_camera()
        self.weights = np.asarray(system.laser.channel_weights, float)
        pe = system.projector
        self.model = CodedModel(self.camera, pe.to_projector(), pattern, float(pe.alpha_scale),
                                tuple(system.depth_range_mm))
        by_id = {s.id: s for s in system.stripes}
        self._surfaces = []
        self._splines = []
        for st in pattern.stripes:
            e = by_id.get(st.id)
            self._surfaces.append(e.surface.to_surface() if e is not None else None)
            sp = None
            if e is not None and e.spline is not None and e.default_method == "spline":
                s = e.spline
                sp = DepthSpline(np.array(s.tx), np.array(s.ty), np.array(s.coeffs), s.kx, s.ky, tuple(s.bbox),
                                 s.rms_mm)
            self._splines.append(sp)
        # the cones that share the projector's apex and axis (within 1 um / 1e-9): one batched intersection
        P = self.model.projector
        apex, axis = P.centre_cam, P.R_cam_from_proj[:, 0]
        self._cone_common = (apex, axis, P.R_cam_from_proj[:, 2])
        self._cone_group = []
        self._cone_alpha = np.zeros(len(pattern.stripes))
        for k, (surf, sp) in enumerate(zip(self._surfaces, self._splines)):
            same = (sp is None and isinstance(surf, ConeSurface) and np.linalg.norm(surf.apex - apex) < 1e-3
                    and np.linalg.norm(surf.axis - axis) < 1e-9)
            self._cone_group.append(bool(same))
            if same:
                self._cone_alpha[k] = surf.alpha
        _ = self.camera.pixel_rays

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.system.image_size)  # type: ignore[return-value]

    def check_frame(self, image: np.ndarray, name: str = "frame") -> None:
        check_frame_size(image, self.system, self.source, name)

    def reconstruct(self, image: np.ndarray, name: str = "frame") -> Reconstruction:
        """Points of one pattern frame (refused with the reason when nothing could be decoded)."""
        from endo3d.decode.stripes import DECODE_REASONS

        self.check_frame(image, name)
        opt = self.options
        det = detect_stripes(image, self.weights, opt.detect)
        dec = decode_stripes(det, self.model, opt.decode)
        P = det.uv.shape[0]
        pts = np.full((P, 3), np.nan)
        strong = det.sigma_px <= opt.max_sigma_px
        sel = (dec.stripe >= 0) & (dec.confidence >= opt.min_confidence) & strong
        # stripes whose surfaces are cones of one apex and axis (the fitted projector's) are
        # triangulated in one batched intersection; the others (own surfaces, splines) one by one
        rays_all = self.camera.rays_at(det.uv[sel]) if sel.any() else np.zeros((0, 3))
        sel_i = np.nonzero(sel)[0]
        lab = dec.stripe[sel]
        shared = np.array([self._cone_group[k] for k in lab], bool) if lab.size else np.zeros(0, bool)
        if shared.any():
            apex, axis, front = self._cone_common
            t = intersect_ray_cone(np.zeros(3), rays_all[shared], apex, axis, self._cone_alpha[lab[shared]],
                                   front=front)
            pts[sel_i[shared]] = rays_all[shared] * t[:, None]
        for k in np.unique(lab[~shared]):
            m = ~shared & (lab == k)
            sp = self._splines[k]
            if sp is not None:
                pts[sel_i[m]] = triangulate_spline(self.camera, det.uv[sel_i[m]], sp)
            elif self._surfaces[k] is not None:
                t = self._surfaces[k].intersect(np.zeros(3), rays_all[m])
                pts[sel_i[m]] = rays_all[m] * t[:, None]
        z0, z1 = self.system.depth_range_mm
        span = z1 - z0
        ok = sel & np.isfinite(pts).all(axis=1) & (pts[:, 2] >= z0 - 0.1 * span) & (pts[:, 2] <= z1 + 0.1 * span)
        jump = _depth_jumps(det, pts, ok)
        ok &= ~jump
        reasons: dict[str, int] = {}
        for code, txt in DECODE_REASONS.items():
            n = int(((dec.reason == code) & ~ok).sum()) if code else 0
            if n:
                reasons[txt] = n
        n_range = int((sel & ~ok & ~jump).sum())
        if n_range:
            reasons["outside the calibrated depth range or no light-surface hit"] = n_range
        if jump.any():
            reasons["off its track's depth trend (an occlusion edge)"] = int(jump.sum())
        n_low = int(((dec.stripe >= 0) & (dec.confidence < opt.min_confidence)).sum())
        if n_low:
            reasons["confidence below the minimum"] = n_low
        n_faint = int(((dec.stripe >= 0) & (dec.confidence >= opt.min_confidence) & ~strong).sum())
        if n_faint:
            reasons[f"centre uncertainty above {opt.max_sigma_px:g} px (faint light)"] = n_faint
        # depth uncertainty: the stripe spacing in depth per pixel of disparity, times sigma_px
        z = pts[ok, 2]
        b = float(np.linalg.norm(self.model.projector.centre_cam))
        sig_z = z * z / (b * self.camera.fx) * det.sigma_px[ok] if z.size else np.zeros(0)
        refused = None
        if P == 0:
            refused = "no stripe found in the frame"
        elif ok.sum() < opt.min_identified_share * P:
            refused = (f"no stripe decoded: {int(ok.sum())} of {P} stripe points identified "
                       "(a frame of another pattern, or the scene outside the calibrated range)")
        if refused:
            return Reconstruction(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, np.int32), np.zeros(0),
                                  np.zeros(0), P, reasons, refused)
        return Reconstruction(pts[ok], det.uv[ok], dec.stripe_id[ok], dec.confidence[ok], sig_z, P, reasons, None)

    def dense(self, rec: Reconstruction) -> DenseDepth:
        """Dense depth map (H, W) between the stripes, with the measured/interpolated masks."""
        w, h = self.image_size
        return dense_depth(rec.uv, rec.points[:, 2], (h, w), self.options.dense)


def _depth_jumps(det, pts: np.ndarray, ok: np.ndarray, window: int = 9) -> np.ndarray:
    """(P,) True for points whose depth leaves their track's running median by more than 0.3 mm or
    2 % (a peak of another surface picked up at an occlusion edge, a specular glint on the stripe)."""
    from scipy.ndimage import median_filter

    out = np.zeros(pts.shape[0], bool)
    for idx in det.track_indices():
        idx = idx[ok[idx]]
        if idx.size < window:
            continue
        z = pts[idx, 2]
        med = median_filter(z, size=window, mode="nearest")
        out[idx] = np.abs(z - med) > np.maximum(0.3, 0.02 * med)
    return out
