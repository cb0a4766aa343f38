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
from endo3d.decode.stripes import RAY_GRID_PX, CodedModel, DecodeOptions, decode_stripes
from endo3d.detect.stripes import StripeDetectOptions, detect_stripes
from endo3d.geometry.rays import ALPHA_PLANE_TOL, PARALLEL_TOL, ConeSurface, intersect_ray_cone
from endo3d.io.errors import InputError
from endo3d.io.system import SystemFile, check_frame_size, pattern_fingerprint
from endo3d.patterns.pattern import Pattern
from endo3d.reconstruct._kernels import (POINT_DEPTH_JUMP, POINT_OUT_OF_RANGE, POINT_VAGUE, cone_points,
                                         faint_segments, kept_points, point_checks, select_points)
from endo3d.reconstruct.dense import DenseDepth, DenseOptions, dense_depth
from endo3d.geometry.error_model import extrapolation_factor
from endo3d.reconstruct.confidence import point_confidence


FAINT_WINDOW = 41  # peaks along a track: the running median amplitude a segment is compared with
DEPTH_JUMP_WINDOW = 9  # points along a track: the running median a point's depth is checked against


@dataclass(frozen=True)
class ReconstructOptions:
    """Options of ``endo3d reconstruct`` (detection, decoding and densification stages)."""

    detect: StripeDetectOptions = field(default_factory=StripeDetectOptions)
    decode: DecodeOptions = field(default_factory=DecodeOptions)
    dense: DenseOptions = field(default_factory=DenseOptions)
    # points whose confidence (Reconstruction.confidence: the calibrated probability of lying within
    # 0.5 mm of the surface) is below this are dropped from the cloud
    min_confidence: float = 0.5
    # the decoder's evidence (posterior x code score x the dash's agreement) times the probability of
    # being within position_tol_mm given the centre's noise: points below this are dropped before the
    # confidence is computed (what the confidence model was fitted on)
    min_evidence: float = 0.5
    max_sigma_px: float = 0.25  # peaks whose centre is this uncertain (faint light at dash ends, dark tissue) are dropped
    # segments (runs of peaks) whose brightest peak is this much fainter than their track's running
    # median are dropped too: light leaking past an occluder, a remnant in a dash gap (the faint
    # ends of a bright dash stay)
    min_relative_amplitude: float = 0.1
    position_tol_mm: float = 0.5  # the evidence's position term: the probability of being within this of the surface
    min_identified_share: float = 0.05  # fewer identified points than this share of the detected: refused

    def __post_init__(self) -> None:
        for name in ("min_confidence", "min_evidence"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be within 0-1, got {v}")


@dataclass
class Reconstruction:
    """The 3D points of one pattern frame.

    Attributes
    ----------
    points : (N, 3) float64, mm, camera frame
    uv : (N, 2) float64, px
    stripe_id : (N,) int32
    confidence : (N,) float64 in [0, 1] — the probability that the point lies within 0.5 mm of the
        surface, calibrated on the bench (:mod:`endo3d.reconstruct.confidence`)
    sigma_z_mm : (N,) float64 — 1-sigma depth uncertainty from the stripe centre's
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
        front = P.R_cam_from_proj[:, 2]
        self._cone_common = (np.ascontiguousarray(apex, float), np.ascontiguousarray(axis / np.linalg.norm(axis)),
                             np.ascontiguousarray(front / np.linalg.norm(front)))
        group = []
        self._cone_alpha = np.zeros(len(pattern.stripes))
        for k, (surf, sp) in enumerate(zip(self._surfaces, self._splines)):
            same = (sp is None and isinstance(surf, ConeSurface) and np.linalg.norm(surf.apex - apex) < 1e-3
                    and np.linalg.norm(surf.axis - axis) < 1e-9)
            group.append(bool(same))
            if same:
                self._cone_alpha[k] = surf.alpha
        self._cone_group = np.array(group, bool)
        # the model's own error, for the confidence: the calibration's held-out RMS of its default
        # method (0.1 mm, conservative, for a calibration that does not say)
        q = system.quality or {}
        rms = q.get(f"stripes_heldout_rms_mm_{q.get('stripes_default_method')}")
        self._model_rms_mm = float(rms) if isinstance(rms, (int, float)) and np.isfinite(rms) and rms > 0 else 0.1
        grid, nu, nv = self.camera.ray_grid(RAY_GRID_PX)
        self._ray_grid = (grid, nu, nv, float(RAY_GRID_PX))

    @property
    def accepted_depths_mm(self) -> tuple[float, float]:
        """(nearest, farthest) depth, mm, at which points are kept: the calibrated range with a 10 %
        margin. Beyond it the direct code cannot tell the stripes apart well enough: kept as far as
        the projector model's extrapolated error allows (3 times its own, within the decoder's
        hypotheses, 7.9-78.7 mm on the bench's default), the adverse set's points more than 2 mm off
        rose from 91 to 257, with no lit stripe point of the bench's scenes won back."""
        z0, z1 = map(float, self.system.depth_range_mm)
        span = z1 - z0
        return z0 - 0.1 * span, z1 + 0.1 * span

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
        if opt.min_relative_amplitude > 0 and P:
            faint = faint_segments(det.amplitude, *det.track_groups(), det.segment, int(det.segment.max()) + 1,
                                   FAINT_WINDOW, float(opt.min_relative_amplitude))
        else:
            faint = np.zeros(P, bool)
        conf_id = np.ascontiguousarray(dec.confidence, np.float64)
        sel_i, n_vague_id, n_faint = select_points(dec.stripe, conf_id, det.sigma_px, faint, float(opt.max_sigma_px),
                                                   float(opt.min_evidence))
        lab = dec.stripe[sel_i]
        # np.take: numpy's fancy indexing of rows of a 2D array is ~10x slower
        pts, dX_du = self._points_and_slopes(np.take(det.uv, sel_i, axis=0), lab)
        z_lo, z_hi = self.accepted_depths_mm
        # uncertainty: the position's derivative along the row times the centre's sigma (the larger
        # of the noise model's and the scatter realised along the track); confidence: the
        # identity's, times the probability that the point is within position_tol_mm of the
        # surface given that uncertainty (the seed's "well-positioned" measure)
        sig_px = det.sigma_px if det.scatter_px is None else np.maximum(det.sigma_px, det.scatter_px)
        N = sel_i.size
        status = np.empty(N, np.int8)
        conf, sig_z = np.empty(N), np.empty(N)
        point_checks(sel_i, det.track, det.n_tracks, pts, dX_du, np.ascontiguousarray(sig_px, np.float64),
                     conf_id, z_lo, z_hi,
                     float(opt.position_tol_mm), float(opt.min_evidence), DEPTH_JUMP_WINDOW, status, conf, sig_z)
        good, n_reason, n_status = kept_points(sel_i, status, dec.reason, len(DECODE_REASONS))
        # the confidence: the evidence turned into the probability of lying within 0.5 mm
        kept = sel_i[good]
        tr = det.track[kept]
        post, score = dec.track_posterior[tr], dec.track_score[tr]
        via = dec.track_via[tr] if dec.track_via is not None else np.zeros(kept.size, bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            dash = np.where(post * score > 0, conf_id[kept] / (post * score), 0.0)  # the decoder's product
        rms = self._model_rms_mm * np.asarray(extrapolation_factor(pts[good, 2], self.system.depth_range_mm)).reshape(-1)
        confidence = point_confidence(post, score, dash, via, sig_z[good], rms)
        sure = confidence >= opt.min_confidence
        n_unsure = int(kept.size - sure.sum())
        if n_unsure:
            good, confidence = good[sure], confidence[sure]
        reasons: dict[str, int] = {}
        for code, txt in DECODE_REASONS.items():
            if code and n_reason[code]:
                reasons[txt] = int(n_reason[code])
        if n_status[POINT_OUT_OF_RANGE]:
            reasons["outside the calibrated depth range or no light-surface hit"] = int(n_status[POINT_OUT_OF_RANGE])
        if n_status[POINT_DEPTH_JUMP]:
            reasons["off its track's depth trend (an occlusion edge)"] = int(n_status[POINT_DEPTH_JUMP])
        n_low = int(n_vague_id + n_status[POINT_VAGUE])
        if n_low:
            reasons["too little evidence (code, dash or centre)"] = n_low
        if n_unsure:
            reasons[f"confidence below {opt.min_confidence:g}"] = n_unsure
        if n_faint:
            reasons[f"faint light: centre uncertainty above {opt.max_sigma_px:g} px, or below "
                    f"{opt.min_relative_amplitude:g} of its track's amplitude"] = int(n_faint)
        # whether the frame decoded at all: the points identified and checked, whatever confidence
        # the caller keeps (a strict --min-confidence thins the cloud, it does not refuse the frame)
        n_ok = int(good.size) + n_unsure
        refused = None
        if P == 0:
            refused = "no stripe found in the frame"
        elif n_ok < opt.min_identified_share * P:
            refused = (f"no stripe decoded: {n_ok} of {P} stripe points identified "
                       "(a frame of another pattern, or the scene outside the calibrated range)")
        if refused:
            return Reconstruction(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, np.int32), np.zeros(0),
                                  np.zeros(0), P, reasons, refused)
        keep = sel_i[good]
        return Reconstruction(np.take(pts, good, axis=0), np.take(det.uv, keep, axis=0), dec.stripe_id[keep], confidence,
                              sig_z[good], P, reasons, None)

    def _points_and_slopes(self, uv: np.ndarray, lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) mm of ``uv`` (N, 2) on the light surfaces of stripes ``lab`` (N,) and their
        derivative dX/du (N, 3) mm/px along the image row (across the stripe), NaN where the ray
        misses. The derivative is the position's sensitivity to the stripe centre: at the edge of a
        wide-angle view it is several times the centre's.

        The stripes on the fitted projector's cones (all of them, unless the calibration chose a
        spline or an own surface for some) go through one fused kernel, with the derivative in
        closed form; the others, and points in the outer half pixel (beyond the ray table), through
        :meth:`_triangulate`, the derivative from the ray half a pixel on (or, where that ray
        leaves the surface, half a pixel back)."""
        N = uv.shape[0]
        slow = ~self._cone_group[lab]
        everyone = not slow.any()
        # every row is written below when all the stripes are on the shared cones (by the kernel, or
        # for the points outside its grid by _triangulate)
        pts = np.empty((N, 3)) if everyone else np.full((N, 3), np.nan)
        dX = np.empty((N, 3)) if everyone else np.full((N, 3), np.nan)
        if N == 0:
            return pts, dX
        fast = np.arange(N) if everyone else np.nonzero(~slow)[0]
        if fast.size:
            apex, axis, front = self._cone_common
            uv_f = np.ascontiguousarray(uv if everyone else uv[fast], dtype=np.float64)
            p_f = pts if everyone else np.full((fast.size, 3), np.nan)
            d_f = dX if everyone else np.full((fast.size, 3), np.nan)
            outside = cone_points(*self._ray_grid, uv_f, self._cone_alpha[lab if everyone else lab[fast]],
                                  apex, axis, front, PARALLEL_TOL, ALPHA_PLANE_TOL, p_f, d_f)
            if not everyone:
                pts[fast], dX[fast] = p_f, d_f
            slow[fast[outside]] = True
        if slow.any():
            uv_s, lab_s = uv[slow], lab[slow]
            X = self._triangulate(uv_s, lab_s)
            X1 = self._triangulate(uv_s + np.array([0.5, 0.0]), lab_s)
            miss = ~np.isfinite(X1).all(axis=1)
            if miss.any():  # the ray half a pixel on leaves the surface: the other side
                X1[miss] = 2 * X[miss] - self._triangulate(uv_s[miss] - np.array([0.5, 0.0]), lab_s[miss])
            pts[slow], dX[slow] = X, (X1 - X) / 0.5
        return pts, dX

    def _triangulate(self, uv: np.ndarray, lab: np.ndarray) -> np.ndarray:
        """(N, 3) points, mm: the camera rays of ``uv`` (N, 2) on the light surfaces of stripes ``lab``
        (N,) (pattern order); NaN where the ray misses. Stripes whose surfaces are cones of one apex
        and axis (the fitted projector's) go through one batched intersection, the others (own
        surfaces, splines) stripe by stripe."""
        out = np.full((uv.shape[0], 3), np.nan)
        if uv.shape[0] == 0:
            return out
        rays = self.camera.rays_at(uv)
        shared = self._cone_group[lab]
        if shared.any():
            apex, axis, front = self._cone_common
            t = intersect_ray_cone(np.zeros(3), rays[shared], apex, axis, self._cone_alpha[lab[shared]], front=front)
            out[shared] = rays[shared] * t[:, None]
        for k in np.unique(lab[~shared]):
            m = ~shared & (lab == k)
            sp = self._splines[k]
            if sp is not None:
                out[m] = triangulate_spline(self.camera, uv[m], sp)
            elif self._surfaces[k] is not None:
                t = self._surfaces[k].intersect(np.zeros(3), rays[m])
                out[m] = rays[m] * t[:, None]
        return out

    def dense(self, rec: Reconstruction, stride_px: int = 1) -> DenseDepth:
        """Dense depth map (H, W) between the stripes, with the measured/interpolated masks (of every
        ``stride_px``-th row and column only: see :func:`~endo3d.reconstruct.dense.dense_depth`)."""
        w, h = self.image_size
        return dense_depth(rec.uv, rec.points[:, 2], (h, w), self.options.dense, stride_px)
