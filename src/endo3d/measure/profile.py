"""The ruler's 3D line profile: detected line pixels lifted to millimetres, each with its uncertainty.

The triangulation model (``RulerModel``) comes from a calibration: the camera and either the
stripe's light surface (plane or cone) or the model-free depth spline. Every point's 3D
uncertainty is the detection uncertainty ``sigma_px`` propagated through the model (numerical
Jacobian along the image axis that crosses the line), next to the calibration's own held-out error.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from endo3d.calib.laser import DepthSpline
from endo3d.geometry.camera import Camera
from endo3d.geometry.error_model import extrapolation_factor
from endo3d.geometry.rays import PlaneSurface

#: Reasons a profile point has no 3D position (beyond the detector's own reasons).
PROFILE_REASONS = {
    0: "ok",
    10: "no laser line here",
    11: "the pixel's ray does not meet the light surface",
    12: "beyond the depths where the calibrated model holds",
    13: "low detection confidence",
}

#: What a profile point's reason code means, as the end of a sentence for people ("the line near
#: (u, v) is not usable: ..."): the detector's codes 1-5 (:data:`endo3d.detect.line.REASONS`) and
#: the profile's own 10-13. See :func:`reason_message`.
REASON_MESSAGES = {
    1: "it is hidden, outside the pattern or too dark there",
    2: "it falls on a bright blob there (a reflection on liquid), not on a line",
    3: "the light there is not the laser's colour (a white highlight, or the tissue's own colour)",
    4: "it is too faint there to be located",
    5: "it is ambiguous there (two lines of similar strength, an edge, or a jump along it)",
    10: "no laser line was found there",
    11: "the camera's view there does not meet the laser's light sheet",
    12: "it is too far beyond the calibrated depth range (the calibration's error there would be more than "
        "3 times its error within the range)",
    13: "it is detected with too little confidence there",
}


def reason_message(code: int) -> str:
    """The plain sentence for a profile point's reason code (never a bare number).

    >>> reason_message(5)
    'it is ambiguous there (two lines of similar strength, an edge, or a jump along it)'
    >>> reason_message(99)
    'it cannot be measured there'
    """
    return REASON_MESSAGES.get(int(code), "it cannot be measured there")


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
    depth_margin: float = 0.05  # a depth spline is not extrapolated beyond this share of the range
    # a light surface (plane, cone) is used beyond the boards' depths while its error, growing as it
    # extrapolates (geometry.error_model.extrapolation_factor), stays within this many times its
    # error within the range (the held-out RMS)
    max_model_growth: float = 3.0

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

    def model_factor(self, points: np.ndarray) -> np.ndarray:
        """(N,) how many times its in-range error (``calib_rms_mm``) the model's error is at these
        points' depths (:func:`~endo3d.geometry.error_model.extrapolation_factor`; NaN where not finite)."""
        return np.asarray(extrapolation_factor(points[:, 2], self.depth_range_mm), np.float64).reshape(-1)

    def in_range(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: where the model holds: a light surface while its extrapolation error stays within
        ``max_model_growth`` times its in-range error; a depth spline within the range and its margin."""
        z0, z1 = self.depth_range_mm
        z = points[:, 2]
        if self.method == "spline" and self.spline is not None:
            m = self.depth_margin * (z1 - z0)
            return np.isfinite(z) & (z >= z0 - m) & (z <= z1 + m)
        with np.errstate(invalid="ignore"):
            return np.isfinite(z) & (z > 0) & (self.model_factor(points) <= self.max_model_growth)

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
    corr_rows : float — the detection errors of neighbouring points are correlated: each is white
        noise smoothed along the line by a Gaussian of this sigma (scan lines; the detector's
        ``smooth_along_px``); 0: independent
    model_factor : (M,) or None — per point, the calibration's error there in units of its in-range
        error (1 within the calibrated depth range, more beyond it: :meth:`RulerModel.model_factor`);
        None: 1 everywhere
    """

    uv: np.ndarray
    points: np.ndarray
    sigma_px: np.ndarray
    jac_mm_px: np.ndarray
    confidence: np.ndarray
    reason: np.ndarray
    corr_rows: float = 0.0
    model_factor: np.ndarray | None = None

    def calib_factor(self, i: int) -> float:
        """The calibration error's factor at point ``i`` (1 where none is known)."""
        if self.model_factor is None or not np.isfinite(self.model_factor[i]):
            return 1.0
        return float(self.model_factor[i])

    @property
    def valid(self) -> np.ndarray:
        return self.reason == 0

    def __len__(self) -> int:
        return int(self.uv.shape[0])


def line_profile(uv: np.ndarray, sigma_px: np.ndarray, confidence: np.ndarray, det_reason: np.ndarray,
                 model: RulerModel, min_confidence: float = 0.2, corr_rows: float = 0.0) -> LineProfile:
    """Lift a line detection to 3D with the calibration model.

    Parameters
    ----------
    uv : (M, 2) px, sigma_px : (M,), confidence : (M,), det_reason : (M,) int
        The detector's output (``det_reason == 0`` where it found the line).
    model : RulerModel
    min_confidence : float
        Points below this confidence are kept out (reason 13).
    corr_rows : float
        Correlation of the detection errors along the line (see :class:`LineProfile`).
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
    g = np.ones(uv.shape[0])
    if not (model.method == "spline" and model.spline is not None):
        g[~bad] = model.model_factor(X[~bad])
    return LineProfile(uv, X, sig, J, np.asarray(confidence, dtype=np.float64), reason, float(corr_rows), g)


# ------------------------------------------------------------------------ along the surface
def profile_runs(profile: LineProfile, max_gap_px: float, split_jumps: bool = True,
                 jump_mm: float = 0.3, jump_factor: float = 8.0) -> list[np.ndarray]:
    """Index runs (in line order) of the valid points with no image gap longer than ``max_gap_px``
    and (with ``split_jumps``) no jump in 3D: a step longer than ``jump_mm`` and ``jump_factor``
    times the median step (an occlusion or a shadow edge: the surface between is hidden)."""
    idx = np.nonzero(profile.valid)[0]
    if idx.size == 0:
        return []
    cut = np.linalg.norm(np.diff(profile.uv[idx], axis=0), axis=1) > max_gap_px
    if split_jumps and idx.size > 3:
        step = np.linalg.norm(np.diff(profile.points[idx], axis=0), axis=1)
        cut |= step > max(jump_mm, jump_factor * float(np.median(step)))
    return np.split(idx, np.nonzero(cut)[0] + 1)


@lru_cache(maxsize=64)
def _quadratic_taps(h: int) -> tuple[np.ndarray, np.ndarray]:
    """Local quadratic (uniform weights) over 2h + 1 points: the taps at the window's centre (2h+1,)
    and, for the first h points of a run, the taps of the window that starts there (h, 2h+1)."""
    from scipy.signal import savgol_coeffs

    N = 2 * h + 1
    centre = savgol_coeffs(N, 2, use="dot")
    edge = np.stack([savgol_coeffs(N, 2, pos=p, use="dot") for p in range(h)]) if h else np.zeros((0, N))
    for a in (centre, edge):
        a.setflags(write=False)
    return centre, edge


def smooth_run(P: np.ndarray, h: int) -> np.ndarray:
    """The run's points P (n, 3) smoothed by a local quadratic over +-h points (a Savitzky-Golay
    filter; the first and last h points take the window at the run's end). h = 0: P itself.

    In the interior the fit at the centre is ``A sum_m x_{i+m} - B sum_m m^2 x_{i+m}``, computed from
    running sums of x, k x and k^2 x (the cost does not grow with h).

    Examples
    --------
    >>> t = np.arange(12.0)
    >>> P = np.c_[t, 0.5 * t ** 2 - t, np.zeros(12)]   # a quadratic is kept exactly
    >>> bool(np.allclose(smooth_run(P, 3), P))
    True
    """
    n = P.shape[0]
    N = 2 * h + 1
    if h == 0 or n < N:
        return P.copy()
    centre, edge = _quadratic_taps(h)
    Q = P - P.mean(axis=0)  # running sums of centred values lose less to rounding
    k = np.arange(n, dtype=np.float64)[:, None] - 0.5 * (n - 1)
    c0 = np.vstack([np.zeros((1, 3)), np.cumsum(Q, axis=0)])
    c1 = np.vstack([np.zeros((1, 3)), np.cumsum(k * Q, axis=0)])
    c2 = np.vstack([np.zeros((1, 3)), np.cumsum(k * k * Q, axis=0)])
    i = np.arange(h, n - h)
    s0 = c0[i + h + 1] - c0[i - h]
    s1 = c1[i + h + 1] - c1[i - h]
    s2 = c2[i + h + 1] - c2[i - h]
    ki = k[i]
    m2 = s2 - 2.0 * ki * s1 + ki * ki * s0  # sum_m m^2 x_{i+m}
    S = np.empty_like(P)
    # the centre taps are a - b m^2: two of them give a and b
    b = (centre[h] - centre[h + 1])
    a = centre[h]
    S[h:n - h] = a * s0 - b * m2 + P.mean(axis=0)
    S[:h] = edge @ P[:N]
    S[n - h:] = (edge @ P[n - N:][::-1])[::-1]
    return S


def _corr_kernel(corr_rows: float) -> np.ndarray:
    """The Gaussian the detection errors are smoothed by along the line (unit sum), [1] for none."""
    if corr_rows <= 0.05:
        return np.ones(1)
    r = int(np.ceil(3.0 * corr_rows))
    g = np.exp(-0.5 * (np.arange(-r, r + 1) / corr_rows) ** 2)
    return g / g.sum()


@lru_cache(maxsize=256)
def _noise_gains(h: int, corr_rows: float) -> tuple[float, float, np.ndarray]:
    """How the smoothing over +-h points passes the detection noise (variance factors).

    Returns ``(G1, G2, E)``: the variance of the difference of two consecutive smoothed points, once
    and twice smoothed (interior), and of a smoothed point at each position of the run's first
    window (h + 1,: the run's end ... the window's centre), each in units of one point's variance.
    The noise is white noise smoothed by the detector's Gaussian ``g`` along the line, so a filter
    ``c`` passes ``|c * g|^2 / |g|^2`` of it.
    """
    g = _corr_kernel(corr_rows)
    gg = float(g @ g)
    centre, edge = _quadratic_taps(h) if h else (np.ones(1), np.zeros((0, 1)))

    def gain(c: np.ndarray) -> float:
        cg = np.convolve(c, g)
        return float(cg @ cg) / gg

    twice = np.convolve(centre, centre)
    G1 = gain(np.r_[0.0, centre] - np.r_[centre, 0.0])
    G2 = gain(np.r_[0.0, twice] - np.r_[twice, 0.0])
    E = np.array([gain(row) for row in edge] + [gain(centre)])
    E.setflags(write=False)
    return G1, G2, E


@dataclass(frozen=True)
class SurfaceLength:
    """The distance along the surface between two points of the line (see :func:`surface_length`).

    Attributes
    ----------
    length_mm : float or None
        None when refused.
    sigma_mm : float or None
        1 sigma from the detection noise and the remaining biases (the calibration's term is added
        by the measurement).
    half_window : int
        Points on each side of the local quadratic the profile was smoothed with (0: none).
    noise_bias_mm : float
        The length the noise still adds to the smoothed profile, taken off.
    relief_mm : float
        The length the smoothing took off the surface's relief, estimated and put back.
    refused : str or None
    """

    length_mm: float | None
    sigma_mm: float | None
    half_window: int
    noise_bias_mm: float
    relief_mm: float
    refused: str | None = None


@dataclass(frozen=True)
class _Smoothed:
    """One smoothing of a run of n points: the curve once and twice smoothed, with each segment's
    length less its noise bias (cumulative, (n,) from 0), the bias and the noise's roughness."""

    h: int
    S: np.ndarray  # (n, 3) smoothed once
    S2: np.ndarray  # (n, 3) smoothed twice
    C1: np.ndarray  # (n,) cumulative corrected length along S
    C2: np.ndarray  # (n,) cumulative corrected length along S2
    bias: np.ndarray  # (n - 1,) noise bias of each segment of S
    rough: np.ndarray  # (n - 1,) variance of a segment's noise across the curve over its length^2


def _smoothed(P: np.ndarray, g: np.ndarray, h: int, corr_rows: float) -> _Smoothed:
    """A run's points P (n, 3), noise vectors g (n, 3) (1 sigma, mm) smoothed over +-h points
    (compiled: :func:`smooth_run` and :func:`endo3d.measure.reference.segment_terms` are its
    definitions)."""
    from endo3d.measure import _kernels as _k

    G1, G2, _ = _noise_gains(h, corr_rows)
    n = P.shape[0]
    P = np.ascontiguousarray(P, dtype=np.float64)
    g = np.ascontiguousarray(g, dtype=np.float64)
    if h and n >= 2 * h + 1:
        centre, edge = _quadratic_taps(h)
        a, b = float(centre[h]), float(centre[h] - centre[h + 1])
    else:
        a, b, edge = 1.0, 0.0, np.zeros((0, 1))
    S = np.empty_like(P)
    S2 = np.empty_like(P)
    _k.smooth_run(P, h, a, b, edge, S)
    _k.smooth_run(S, h, a, b, edge, S2)
    c1, c2, bias, rough = (np.empty(max(n - 1, 0)) for _ in range(4))
    _k.segment_terms(S, S2, g, G1, G2, c1, c2, bias, rough)
    return _Smoothed(h, S, S2, np.r_[0.0, np.cumsum(c1)], np.r_[0.0, np.cumsum(c2)], bias, rough)


def _between(x: np.ndarray, fa: float, fb: float) -> float:
    """Sum of the per-segment values x (n - 1,) between fractional indices 0 <= fa <= fb <= n - 1
    (the ends' segments in proportion).

    >>> _between(np.array([1.0, 2.0, 4.0]), 0.5, 2.25)
    3.5
    """
    last = x.size - 1
    ka, kb = min(int(fa), last), min(int(fb), last)
    if ka == kb:
        return float(x[ka] * (fb - fa))
    return float(x[ka] * (1.0 - (fa - ka)) + x[ka + 1:kb].sum() + x[kb] * (fb - kb))


#: Half-windows tried by :func:`surface_length` (points on each side).
HALF_WINDOWS = (0, 2, 3, 4, 6, 8, 11, 16, 23, 32, 45, 64, 90, 128)
#: How far along the run (points) an anchor's foot on a smoothed curve is looked for.
_REACH = 8


@dataclass(frozen=True)
class _Choice:
    sm: _Smoothed
    feet: np.ndarray  # (m,) fractional indices of the anchors on S
    coords: np.ndarray  # (m,) mm: the anchors' corrected distance along the surface from the first
    bias: float
    relief: float
    var: float  # of the corrections, and of the relief the trend says is still lost (mm^2)


def _anchored(sm: _Smoothed, X: np.ndarray, hint: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(feet on S (m,), corrected coordinates (m,) mm from the first anchor, the relief the second
    pass takes off up to each anchor (m,) mm) of anchor points X (m, 3) near run points ``hint``.

    Each anchor is placed on each curve by its foot (the nearest point), so the smoothing's drift
    of the points along the curve (its parametrisation) changes no length; the coordinate is
    ``2 C1(foot on S) - C2(foot on S2)`` (the relief a second pass takes off, put back)."""
    from endo3d.measure import _kernels as _k

    f1 = np.empty(X.shape[0])
    f2 = np.empty(X.shape[0])
    _k.feet(sm.S, X, hint, _REACH, sm.h + 1, f1)
    _k.feet(sm.S2, X, hint, _REACH, 2 * sm.h + 1, f2)
    k = np.arange(sm.C1.size, dtype=np.float64)
    c1 = np.interp(f1, k, sm.C1)
    c2 = np.interp(f2, k, sm.C2)
    c1, c2 = c1 - c1[0], c2 - c2[0]
    return f1, 2.0 * c1 - c2, c1 - c2


def _choose_smoothing(P: np.ndarray, g: np.ndarray, corr_rows: float, X: np.ndarray, hint: np.ndarray,
                      half_windows: tuple[int, ...], doubt: float, z: float = 2.0,
                      max_rough: float = 0.1) -> _Choice | None:
    """The smoothing of a run for the stretch between the first and the last anchor X (m, 3) (near
    run points ``hint`` (m,), in order); see :func:`surface_length`. None when the noise is not
    small against the spacing of the points at any smoothing."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    hint = np.ascontiguousarray(hint, dtype=np.int64)
    cands: list[tuple[int, _Choice]] = []
    for h in half_windows:
        if h and 2 * h + 1 > P.shape[0]:
            break
        sm = _smoothed(P, g, h, corr_rows)
        feet, coords, relief = _anchored(sm, X, hint)
        lo, hi = float(feet[0]), float(feet[-1])
        if hi <= lo:
            continue
        # the bias is a small-noise expansion: where the noise is not small against the spacing of
        # the smoothed points it does not hold, and this smoothing is no answer (nor a reference)
        if _between(sm.rough, lo, hi) > max_rough * (hi - lo):
            continue
        A, B, R = float(coords[-1]), _between(sm.bias, lo, hi), float(relief[-1])
        # the noise's length scatters about its mean B: each segment's share is chi-square (sd
        # sqrt(2) times its mean), correlated over the smoothing's span
        span = 2 * h + 2 + 4 * corr_rows
        scatter = np.sqrt(2.0 * min(1.0, span / (hi - lo))) * B
        u2 = (doubt * B) ** 2 + (doubt * R) ** 2 + scatter ** 2
        # a wider smoothing is kept only while it agrees with every narrower one (Lepski)
        if any(abs(A - float(c.coords[-1])) > z * np.sqrt(u2 + c.var) for _, c in cands):
            break
        cands.append((h, _Choice(sm, feet, coords, B, R, u2)))
    if not cands:
        return None
    k = min(range(len(cands)), key=lambda q: cands[q][1].var)
    h, best = cands[k]
    if k == 0:
        return best
    # the relief the narrower smoothings still see: the trend of the lengths with the window
    # (a kink, a polyp's base, loses length in proportion to the window), weighted by precision
    hs = np.array([c[0] for c in cands[:k + 1]], float)
    As = np.array([float(c[1].coords[-1]) for c in cands[:k + 1]])
    w = 1.0 / np.maximum([c[1].var for c in cands[:k + 1]], 1e-18)
    M = np.c_[np.ones_like(hs), hs]
    cov = np.linalg.pinv(M.T @ (w[:, None] * M))
    slope = float((cov @ (M.T @ (w * As)))[1])
    return _Choice(best.sm, best.feet, best.coords, best.bias, best.relief,
                   best.var + (slope * h) ** 2 + cov[1, 1] * h * h)


def surface_length(profile: LineProfile, i: int, j: int, Xa: np.ndarray | None = None, Xb: np.ndarray | None = None,
                   max_gap_px: float = 25.0, max_half_window: int = 128, doubt: float = 1.0) -> SurfaceLength:
    """Distance along the surface between profile points ``i`` and ``j``: the arc length of the
    profile smoothed at the scale of its own noise.

    The arc length of noisy points is too long: a segment ``ds`` whose ends move by ``e`` across
    the curve grows by ``|e_perp|^2 / (2 ds)``, so the raw sum over a line gains
    ``sum var_perp / (2 ds)`` (13 mm over 150 mm on a real board). So the run of valid points
    around the two ends (no image gap over ``max_gap_px``, no jump in depth: across an occlusion
    the surface is hidden and the length is refused) is smoothed by a local quadratic over +-h
    points, and for each h of :data:`HALF_WINDOWS` (at most ``max_half_window``):

    - ``L1``: the arc length of the smoothed points between the ends: the feet on the smoothed
      curve of ``Xa`` and ``Xb`` (the measurement's end positions) when given, else points i, j;
    - noise bias ``B1 = sum_k G1 var_perp,k / (2 |dS_k|)``, with ``var_perp`` the variance of a
      point across the curve (``g = sigma_px * jac_mm_px`` minus its part along the tangent) and
      ``G1`` the share of it that reaches the difference of two smoothed points (the detection
      noise is correlated along the line: white noise smoothed by a Gaussian of ``corr_rows``);
    - relief ``R = (L1 - B1) - (L2 - B2)``: what a second pass of the same smoothing takes off
      (``L2``, ``B2``), about what the first pass took off the surface's own relief;
    - (a smoothing whose noise is not small against its points' spacing, ``mean G1 var_perp /
      |dS|^2 > 0.1``, is left out: the expansion above does not hold there);
    - the answer ``A_h = L1 - B1 + R`` and the variance of its corrections
      ``u_h^2 = doubt^2 (B1^2 + R^2) + 2 min(1, span / n) B1^2`` (a share ``doubt`` of each,
      whose model is approximate, and the scatter of the noise's length about its mean B1).

    Wider windows are tried while their answer agrees with every narrower one,
    ``|A_h - A_j| <= 2 sqrt(u_h^2 + u_j^2)`` (Lepski's rule: on a smooth surface the noise
    averages out, at a polyp's base the wide windows cut the corner and disagree); of those, the
    h with the smallest ``u_h`` is kept. The relief it may still cut is read off the trend of
    ``A_j`` with j (a line fitted with weights ``1 / u_j^2``, slope ``c``): ``c h`` and its error
    enter the uncertainty,

        sigma^2 = (t_a . g_a)^2 + (t_b . g_b)^2 + u_h^2 + (c h)^2 + var(c) h^2,

    with each end's detection error along the curve (``t`` the tangent; the error across the
    curve does not change the length). When sigma exceeds a quarter of the length the relief
    cannot be told from the noise and the answer is refused.

    Parameters
    ----------
    profile : LineProfile
    i, j : int
        Valid profile points (either order).
    Xa, Xb : (3,) mm, optional
        The measurement's positions of the two ends (:func:`endo3d.measure.ruler.endpoint_position`);
        the length is then the one between them along the smoothed profile.
    max_gap_px, max_half_window, doubt
        See above.
    """
    (i, Xa), (j, Xb) = sorted(((int(i), Xa), (int(j), Xb)), key=lambda q: q[0])
    run = next((r for r in profile_runs(profile, max_gap_px) if r[0] <= i <= r[-1]), None)
    if run is None or not (run[0] <= j <= run[-1]):
        joined = next((r for r in profile_runs(profile, max_gap_px, split_jumps=False) if r[0] <= i <= r[-1]), None)
        if joined is not None and joined[0] <= j <= joined[-1]:
            return SurfaceLength(None, None, 0, 0.0, 0.0, "the line jumps in depth between the points (an occlusion "
                                 "or a shadow): the surface there is hidden")
        return SurfaceLength(None, None, 0, 0.0, 0.0, f"the line is interrupted between the points (a gap over "
                             f"{max_gap_px:g} px)")
    a = int(np.searchsorted(run, i))
    b = int(np.searchsorted(run, j))
    if run[a] != i or run[b] != j:
        return SurfaceLength(None, None, 0, 0.0, 0.0, "an end of the distance is not a valid line point")
    P = profile.points[run]
    g = profile.jac_mm_px[run] * profile.sigma_px[run, None]
    hw = tuple(h for h in HALF_WINDOWS if h <= max_half_window)
    X = np.array([P[a] if Xa is None else Xa, P[b] if Xb is None else Xb], dtype=np.float64)
    ch = _choose_smoothing(P, g, profile.corr_rows, X, np.array([a, b]), hw, doubt)
    if ch is None:
        return SurfaceLength(None, None, 0, 0.0, 0.0, "the surface between the points cannot be told from the noise")
    var = ch.var
    for f, k in zip(ch.feet, (a, b)):
        s = int(np.clip(np.floor(f), 0, len(run) - 2))
        t = ch.sm.S[s + 1] - ch.sm.S[s]
        t = t / max(float(np.linalg.norm(t)), 1e-12)
        var += float(t @ g[k]) ** 2
    sig = float(np.sqrt(var))
    L = float(ch.coords[-1])
    if not sig <= 0.25 * L:
        return SurfaceLength(None, sig, ch.sm.h, ch.bias, ch.relief, "the surface between the points cannot be told "
                             f"from the noise (uncertainty {sig:.2f} mm on {L:.2f} mm)")
    return SurfaceLength(L, sig, ch.sm.h, ch.bias, ch.relief)


#: Half-windows :func:`along_coordinates` chooses from.
TICK_HALF_WINDOWS = (0, 2, 3, 4, 6, 8, 11, 16, 23, 32, 45)


def along_coordinates(profile: LineProfile, run: np.ndarray, half_windows: tuple[int, ...] = TICK_HALF_WINDOWS,
                      max_bias_share: float = 0.003) -> np.ndarray:
    """Distance along the surface (n,) mm of each point of a run (indices, in line order) from its
    first point, for the scale drawn on every frame (:mod:`endo3d.measure.overlay`).

    The run is smoothed once, by the narrowest local quadratic of ``half_windows`` whose noise
    bias is at most ``max_bias_share`` of the length, predicted before smoothing from the points'
    spacing ``ds`` and errors ``g``: ``G1 median(|g|^2) / (2 ds^2)`` (see :func:`surface_length`,
    which also tries the wider ones and weighs the relief; this is its fast form). Each point's
    coordinate is that of its foot on the smoothed curve, less the noise bias up to there, never
    decreasing.
    """
    from endo3d.measure import _kernels as _k

    n = len(run)
    if n < 2:
        return np.zeros(n)
    P = np.ascontiguousarray(profile.points[run], dtype=np.float64)
    g = profile.jac_mm_px[run] * profile.sigma_px[run, None]
    m = max(1, min(8, n - 1))  # the spacing over a few points, little moved by the noise
    ds = float(np.median(np.linalg.norm(P[m:] - P[:-m], axis=1))) / m
    noise = float(np.median(np.einsum("ij,ij->i", g, g)))
    usable = [h for h in half_windows if h == 0 or 2 * h + 1 <= n]
    h = next((h for h in usable if _noise_gains(h, profile.corr_rows)[0] * noise / (2.0 * ds * ds) <= max_bias_share),
             usable[-1])
    sm = _smoothed(P, g, h, profile.corr_rows)
    f = np.empty(n)
    _k.feet(sm.S, P, np.arange(n), _REACH, h + 1, f)
    c = np.interp(f, np.arange(n, dtype=np.float64), sm.C1)
    return np.maximum.accumulate(c - c[0])
