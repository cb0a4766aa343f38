"""Measurements on the ruler's line: snapped endpoints, straight and along-surface distances with
uncertainties, refusals with reasons, and polyp sizing (the bump a polyp makes in the profile).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from endo3d.measure.profile import LineProfile, surface_length


@dataclass(frozen=True)
class MeasureOptions:
    """Options of ``endo3d measure`` (shared by the API and the command line).

    Parameters
    ----------
    max_snap_px : float
        A clicked point farther than this from the line is refused (px).
    max_gap_px : float
        The along-surface distance is refused across a longer gap in the line (px).
    min_confidence : float
        Endpoints below this detection confidence are refused.
    max_relative_uncertainty : float
        Refuse when the 1-sigma uncertainty exceeds this share of the distance.
    min_polyp_height_mm : float
        Smaller bumps are not proposed as polyps.
    along_max_half_window : int
        Widest smoothing of the profile before its arc length, points on each side
        (:func:`endo3d.measure.profile.surface_length`).
    along_doubt : float
        Share of the along-surface length's estimated corrections (the noise's bias, the relief the
        smoothing takes off) counted in its uncertainty.
    polyp_max_model_factor : float
        The polyp search keeps to the line's points where the calibration's error is at most this
        many times its in-range error (:attr:`LineProfile.model_factor`; 1.08: the calibrated depths
        and 5 % of the range beyond them). Beyond, the wall of a lumen seen along its axis reaches
        far out, and no wall trend fits the line.
    """

    max_snap_px: float = 12.0
    max_gap_px: float = 25.0
    min_confidence: float = 0.2
    max_relative_uncertainty: float = 0.25
    min_polyp_height_mm: float = 0.25
    along_max_half_window: int = 128
    along_doubt: float = 1.0
    polyp_max_model_factor: float = 1.08

    def __post_init__(self) -> None:
        for name, val, lo, hi in (("max_snap_px", self.max_snap_px, 0.0, 1e4),
                                  ("max_gap_px", self.max_gap_px, 0.0, 1e4),
                                  ("min_confidence", self.min_confidence, 0.0, 1.0),
                                  ("max_relative_uncertainty", self.max_relative_uncertainty, 0.0, 10.0),
                                  ("min_polyp_height_mm", self.min_polyp_height_mm, 0.0, 100.0),
                                  ("along_doubt", self.along_doubt, 0.0, 10.0),
                                  ("polyp_max_model_factor", self.polyp_max_model_factor, 1.0, 100.0)):
            if not (isinstance(val, (int, float)) and lo <= float(val) <= hi):
                raise ValueError(f"{name}: must be within {lo:g}-{hi:g}, got {val!r}")
        if not (isinstance(self.along_max_half_window, int) and self.along_max_half_window >= 0):
            raise ValueError(f"along_max_half_window: must be an integer >= 0, got {self.along_max_half_window!r}")


@dataclass
class Measurement:
    """One measurement (see SPEC.md, ``endo3d measure --json``)."""

    distance_mm: float | None
    along_surface_mm: float | None
    uncertainty_mm: float | None
    along_uncertainty_mm: float | None
    from_px: tuple[float, float] | None
    to_px: tuple[float, float] | None
    from_mm: tuple[float, float, float] | None
    to_mm: tuple[float, float, float] | None
    refused: str | None
    along_refused: str | None = None  # why along_surface_mm is None while distance_mm is not

    def to_json(self) -> dict:
        return {
            "distance_mm": self.distance_mm, "along_surface_mm": self.along_surface_mm,
            "uncertainty_mm": self.uncertainty_mm, "along_surface_uncertainty_mm": self.along_uncertainty_mm,
            "from_px": self.from_px, "to_px": self.to_px, "from_mm": self.from_mm, "to_mm": self.to_mm,
            "refused": self.refused, "along_surface_refused": self.along_refused,
        }


def format_length(value_mm: float | None, sigma_mm: float | None, unit: str = "mm", pm: str = "±") -> str:
    """A length with the digits its uncertainty supports: the uncertainty rounded to one
    significant digit (two when that digit is a 1), the value to the same decimal place.

    Examples
    --------
    >>> format_length(16.8612, 0.0213)
    '16.86 ± 0.02 mm'
    >>> format_length(16.8612, 0.0153)
    '16.861 ± 0.015 mm'
    >>> format_length(7.488, 0.31), format_length(7.488, 0.96)
    ('7.5 ± 0.3 mm', '7.5 ± 1.0 mm')
    >>> format_length(123.4, 12.0), format_length(123.4, 36.0, pm="+/-")
    ('123 ± 12 mm', '120 +/- 40 mm')
    >>> format_length(3.14159, None), format_length(None, None)
    ('3.14 mm', '-')
    """
    if value_mm is None or not math.isfinite(value_mm):
        return "-"
    if sigma_mm is None or not (math.isfinite(sigma_mm) and sigma_mm > 0):
        return f"{value_mm:.2f} {unit}"
    e = math.floor(math.log10(sigma_mm))
    digits = 2 if sigma_mm / 10 ** e < 2 else 1
    dec = digits - 1 - e
    s = round(sigma_mm, dec)
    if s >= 10 ** (e + 1) and digits == 1:  # rounded up to a leading 1: two digits of it
        dec = 1 - (e + 1)
        s = round(sigma_mm, dec)
    if dec > 0:
        return f"{value_mm:.{dec}f} {pm} {s:.{dec}f} {unit}"
    q = 10 ** (-dec)
    return f"{int(round(value_mm / q) * q)} {pm} {int(round(s / q) * q)} {unit}"


def _refuse(reason: str, a=None, b=None) -> Measurement:
    return Measurement(None, None, None, None, a, b, None, None, reason)


def snap(profile: LineProfile, uv: np.ndarray, max_snap_px: float) -> tuple[int | None, str | None]:
    """Index of the valid profile point nearest to the image point ``uv`` (2,), or the refusal reason."""
    from endo3d.measure.profile import reason_message

    uv = np.asarray(uv, float)
    d_all = np.linalg.norm(profile.uv - uv, axis=1)
    if not np.isfinite(d_all).any():
        return None, "no laser line found"
    d = np.where(profile.valid, d_all, np.inf)
    i = int(np.argmin(d))
    if d[i] <= max_snap_px:
        return i, None
    j = int(np.argmin(np.where(np.isfinite(d_all), d_all, np.inf)))
    if d_all[j] <= max_snap_px:
        why = reason_message(int(profile.reason[j]))
        return None, f"the line near ({uv[0]:.0f}, {uv[1]:.0f}) is not usable: {why}"
    if not profile.valid.any():
        return None, "no usable laser line in the frame"
    return None, f"point ({uv[0]:.0f}, {uv[1]:.0f}) is {d[i]:.1f} px from the laser line (max {max_snap_px:g})"


def endpoint_position(profile: LineProfile, i: int, half: int = 4) -> np.ndarray:
    """Robust 3D position of profile point ``i``: a local quadratic fit to its valid neighbours along the line.

    A single line point can be an outlier the detector did not flag (a neighbour segment at a depth
    edge, a speckle grain): its neighbours within ``half`` scan lines, with outliers (beyond 3 robust
    sigmas) dropped, give a local quadratic fit evaluated at ``i`` (3,), mm.
    """
    lo, hi = max(0, i - half), min(len(profile), i + half + 1)
    idx = np.arange(lo, hi)
    idx = idx[profile.valid[idx]]
    if idx.size < 5:
        return profile.points[i]
    s = (idx - i).astype(np.float64)
    X = profile.points[idx]
    A = np.c_[np.ones(idx.size), s, s * s]
    keep = np.ones(idx.size, bool)
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(A[keep], X[keep], rcond=None)
        r = np.linalg.norm(X - A @ coef, axis=1)
        mad = 1.4826 * np.median(r[keep]) + 1e-6
        new = r <= max(3 * mad, 0.01)
        if new.sum() < 4 or np.array_equal(new, keep):
            break
        keep = new
    return coef[0]


def at_depth_edge(profile: LineProfile, i: int, half: int = 6) -> bool:
    """True when profile point ``i`` sits next to a jump of the line in 3D (an occlusion or shadow edge).

    There, a detected point may belong to either side of the edge; a measurement from it would carry
    an error its detection uncertainty does not describe.
    """
    lo, hi = max(0, i - half), min(len(profile), i + half + 1)
    idx = np.arange(lo, hi)
    idx = idx[profile.valid[idx]]
    if idx.size < 3:
        return False
    steps = np.linalg.norm(np.diff(profile.points[idx], axis=0), axis=1) / np.maximum(np.diff(idx), 1)
    all_idx = np.nonzero(profile.valid)[0]
    typical = np.median(np.linalg.norm(np.diff(profile.points[all_idx], axis=0), axis=1)) if all_idx.size > 3 else 0.05
    return bool(np.max(steps) > max(0.3, 8.0 * typical))


def _sigma_point_along(profile: LineProfile, i: int, e: np.ndarray) -> float:
    """1-sigma of the projection on unit vector e of point i's position error from detection."""
    return float(abs(profile.jac_mm_px[i] @ e) * profile.sigma_px[i])


def measure(profile: LineProfile, from_uv, to_uv, calib_rms_mm: float = 0.0,
            options: MeasureOptions = MeasureOptions()) -> Measurement:
    """Distance between two image points snapped to the laser line.

    Returns the straight 3D distance and the distance along the surface, each with a 1-sigma
    uncertainty. Straight: ``d = |X_b - X_a|`` with ``sigma^2 = (e . J_a s_a)^2 + (e . J_b s_b)^2
    + 2 rms_calib^2`` (``e`` the unit chord, ``J s`` an endpoint's detection error carried through
    the calibration, ``rms_calib`` the calibration's held-out triangulation RMS, times
    :attr:`LineProfile.model_factor` at each end beyond the calibrated depths). Along the surface:
    the arc length of the profile smoothed at the scale of its own noise, its noise bias taken off
    and its uncertainty from :func:`endo3d.measure.profile.surface_length`, plus the same
    calibration term; when the relief cannot be told from the noise it is None with the reason in
    ``along_refused``. Refuses, with the reason, when a point is not near the line, the line there
    is unusable or outside the calibrated depth range, or the uncertainty is too large for the
    distance.
    """
    a_uv, b_uv = np.asarray(from_uv, float), np.asarray(to_uv, float)
    ia, ra = snap(profile, a_uv, options.max_snap_px)
    if ra:
        return _refuse(f"from: {ra}")
    ib, rb = snap(profile, b_uv, options.max_snap_px)
    if rb:
        return _refuse(f"to: {rb}")
    if profile.confidence[ia] < options.min_confidence or profile.confidence[ib] < options.min_confidence:
        return _refuse("detection confidence too low at an endpoint")
    fa = (float(profile.uv[ia, 0]), float(profile.uv[ia, 1]))
    fb = (float(profile.uv[ib, 0]), float(profile.uv[ib, 1]))
    for name, i, f in (("from", ia, fa), ("to", ib, fb)):
        if at_depth_edge(profile, i):
            return _refuse(f"{name}: the point is at a depth edge of the line (occlusion or shadow); "
                           "move it a little along the line", fa, fb)
    Xa = endpoint_position(profile, ia)
    Xb = endpoint_position(profile, ib)
    d = float(np.linalg.norm(Xb - Xa))
    if ia == ib or d < 1e-9:
        return _refuse("both points snap to the same place on the line", fa, fb)
    e = (Xb - Xa) / d
    var_det = _sigma_point_along(profile, ia, e) ** 2 + _sigma_point_along(profile, ib, e) ** 2
    # the calibration's error at each end: its held-out RMS, grown where the model extrapolates
    var_cal = (calib_rms_mm * profile.calib_factor(ia)) ** 2 + (calib_rms_mm * profile.calib_factor(ib)) ** 2
    sigma = float(np.sqrt(var_det + var_cal))
    # along the surface: the arc length of the profile smoothed at the scale of its noise
    sl = surface_length(profile, ia, ib, Xa, Xb, options.max_gap_px, options.along_max_half_window,
                        options.along_doubt)
    along = along_sigma = None
    if sl.length_mm is not None:
        along = sl.length_mm
        along_sigma = float(np.sqrt(sl.sigma_mm ** 2 + var_cal))
        if along_sigma > options.max_relative_uncertainty * along:
            along = along_sigma = None
            along_why = "the surface between the points cannot be told from the noise"
        else:
            along_why = None
    else:
        along_why = sl.refused
    Xa_t, Xb_t = tuple(map(float, Xa)), tuple(map(float, Xb))
    if sigma > options.max_relative_uncertainty * d:
        return Measurement(None, None, None, None, fa, fb, Xa_t, Xb_t,
                           f"uncertainty {sigma:.2f} mm is too large for a {d:.2f} mm distance")
    return Measurement(d, along, sigma, along_sigma, fa, fb, Xa_t, Xb_t, None, along_why)


# ------------------------------------------------------------------------------------ polyps
#: Systematic uncertainty of a proposed base point, as a share of the polyp's size (see find_polyp).
BASE_MODEL_REL = 0.04

@dataclass
class PolypProposal:
    """The bump a polyp makes in the profile, and its extent along the line (the two base points)."""

    found: bool
    reason: str | None
    base_from_px: tuple[float, float] | None = None
    base_to_px: tuple[float, float] | None = None
    size_mm: float | None = None
    uncertainty_mm: float | None = None
    height_mm: float | None = None
    apex_px: tuple[float, float] | None = None
    base_from_mm: tuple[float, float, float] | None = None
    base_to_mm: tuple[float, float, float] | None = None

    def as_measurement(self) -> Measurement:
        """The proposal as a measurement between its two base points (refused with its reason if none)."""
        if not self.found:
            return _refuse(self.reason or "no polyp on the line")
        return Measurement(self.size_mm, None, self.uncertainty_mm, None, self.base_from_px, self.base_to_px,
                           self.base_from_mm, self.base_to_mm, None)


def find_polyp(profile: LineProfile, calib_rms_mm: float = 0.0, options: MeasureOptions = MeasureOptions(),
               camera=None) -> PolypProposal:
    """Propose a polyp's base points on the line: the bump toward the camera above the wall's trend.

    The profile lies in the light sheet; in that plane the wall under the line is a smooth curve
    (a plane's trace or the lumen's), fitted robustly as a quadratic ``y_w(t)`` to the points that are
    not raised (``t`` along the profile's chord, ``y`` toward the camera). The bump is the connected
    raised region around its highest point. On each side the base is where the flank (points between
    15 % and 60 % of the height, fitted by a line) meets the wall; where the flank disappears behind
    the polyp (the line jumps to the wall), the base lies between the foot of the last point seen on
    the polyp and the first point on the wall: the middle is taken, with half that span as uncertainty.

    A line that crosses a lumen seen along its axis falls apart into branches (the two walls, the far
    middle unseen or out of range) that no single smooth trace fits: when the whole profile shows no
    polyp, each branch longer than 20 points is searched on its own and the clearest bump is proposed.
    """
    v = profile.valid
    if profile.model_factor is not None:
        with np.errstate(invalid="ignore"):
            v = v & ~(profile.model_factor > options.polyp_max_model_factor)
    if not np.isfinite(profile.uv).any():
        return PolypProposal(False, "no laser line found")
    if v.sum() < 20:
        return PolypProposal(False, "too few line points to look for a polyp")
    P = profile.points[v]
    uv = profile.uv[v]
    # the calibration's error where the line lies beyond the calibrated depths (the largest, to be safe)
    if profile.model_factor is not None and np.isfinite(profile.model_factor[v]).any():
        calib_rms_mm = calib_rms_mm * max(1.0, float(np.nanmax(profile.model_factor[v])))
    whole = _find_polyp_in(P, uv, calib_rms_mm, options, camera)
    if whole.found:
        return whole
    # branches: split where the line skips more than a tenth of the image along its length
    step = np.linalg.norm(np.diff(uv, axis=0), axis=1)
    span = float(np.ptp(uv, axis=0).max())
    cuts = np.nonzero(step > max(100.0, 0.1 * span))[0]
    if cuts.size == 0:
        return whole
    bounds = np.r_[0, cuts + 1, len(uv)]
    best: PolypProposal | None = None
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < 20:
            continue
        prop = _find_polyp_in(P[a:b], uv[a:b], calib_rms_mm, options, camera)
        if prop.found and (best is None or (prop.height_mm or 0) > (best.height_mm or 0)):
            best = prop
    return best if best is not None else whole


def _ransac_line_inliers(t: np.ndarray, y: np.ndarray, n_trials: int = 300) -> np.ndarray:
    """Inliers (N,) bool of the straight trace y = a t + b with the most points within the noise.

    The noise is estimated from second differences of ``y`` (insensitive to the trace's shape);
    the trials are drawn from a fixed seed, so the same profile gives the same answer.
    """
    d2 = np.diff(y, 2)
    noise = 1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0) if d2.size else 0.0
    thr = max(3.0 * noise, 0.05)
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(t), size=(2, n_trials))
    ok = np.abs(t[j] - t[i]) > 1e-6
    i, j = i[ok], j[ok]
    if i.size == 0:
        return np.ones(len(t), bool)
    a = (y[j] - y[i]) / (t[j] - t[i])
    b = y[i] - a * t[i]
    inl = np.abs(y[None, :] - (a[:, None] * t[None, :] + b[:, None])) < thr
    return inl[int(np.argmax(inl.sum(axis=1)))]


def _find_polyp_in(P: np.ndarray, uv: np.ndarray, calib_rms_mm: float, options: MeasureOptions,
                   camera) -> PolypProposal:
    """find_polyp on one run of valid line points: P (N, 3) mm, uv (N, 2) px, in line order."""
    if P.shape[0] < 20:
        return PolypProposal(False, "too few line points to look for a polyp")
    P0 = P[0]
    chord = P[-1] - P0
    if np.linalg.norm(chord) < 1.0:
        return PolypProposal(False, "the line is too short to look for a polyp")
    e1 = chord / np.linalg.norm(chord)
    _, _, vt = np.linalg.svd(P - P.mean(axis=0), full_matrices=False)
    e2 = np.cross(vt[-1], e1)
    e2 /= np.linalg.norm(e2)
    if e2 @ (-P.mean(axis=0)) < 0:
        e2 = -e2  # toward the camera
    t = (P - P0) @ e1
    y = (P - P0) @ e2
    def robust_wall(deg: int, keep: np.ndarray):
        sd = 0.05
        for _ in range(12):
            c = np.polyfit(t[keep], y[keep], deg)
            h = y - np.polyval(c, t)
            sd = 1.4826 * np.median(np.abs(h[keep] - np.median(h[keep]))) + 1e-6
            new = h < max(3 * sd, 0.05)
            if np.array_equal(new, keep) or new.sum() < 10:
                break
            keep = new
        return c, h, sd, keep

    # the wall is the lower envelope (a bump only ever raises points). A least-squares start is pulled
    # by whatever the line crosses (a step in the wall tilts it through both levels), so the start is
    # the straight trace with the most points within the noise (RANSAC), refined as a straight trace
    # (a wall's trace in the light sheet) and as a curved one (the lumen), which is taken only if it
    # explains the wall points clearly better
    # the least-squares start (the lowest 40 % of points around a fitted trace) is kept as a second
    # start: on a strongly curved wall the straight RANSAC inliers are a short stretch
    starts = [_ransac_line_inliers(t, y)]
    best: dict[int, tuple] = {}

    def offer(deg: int, f: tuple) -> None:
        if f[3].sum() >= 0.3 * len(t) and (deg not in best or f[2] < best[deg][2]):
            best[deg] = f

    # the RANSAC trace itself (before the envelope iteration, which a step in the wall drags across
    # both levels) is a candidate too
    ci = np.polyfit(t[starts[0]], y[starts[0]], 1)
    hi = y - np.polyval(ci, t)
    offer(1, (ci, hi, 1.4826 * np.median(np.abs(hi[starts[0]])) + 1e-6, starts[0]))
    for deg in (1, 2):
        r0 = y - np.polyval(np.polyfit(t, y, deg), t)
        for st in starts + [r0 <= np.quantile(r0, 0.4)]:
            offer(deg, robust_wall(deg, st.copy()))
    if not best:
        return PolypProposal(False, "no wall trace fits the line (too little of it is wall)")
    c, h, sd, keep = best.get(1, best.get(2))
    if 2 in best and 1 in best:
        c2, h2, sd2, keep2 = best[2]
        if sd2 < 0.7 * sd and keep2.sum() >= 0.5 * keep.sum():
            c, h, sd, keep = c2, h2, sd2, keep2
    k = int(np.argmax(h))
    hmax = float(h[k])
    if hmax < max(options.min_polyp_height_mm, 5 * sd):
        return PolypProposal(False, f"no polyp on the line (highest bump {hmax:.2f} mm)")
    step = np.median(np.abs(np.diff(t))) + 1e-9

    def base(direction: int) -> tuple[float, float] | None:
        j = k
        while 0 <= j + direction < len(t) and h[j + direction] > 0.15 * hmax:
            j += direction
        nxt = j + direction
        if not 0 <= nxt < len(t):
            return None  # the bump runs off the end of the line
        idx = np.arange(min(j, k), max(j, k) + 1)
        fl = idx[(h[idx] >= 0.15 * hmax) & (h[idx] <= 0.6 * hmax)]
        jump = abs(t[nxt] - t[j]) > 6 * step or (h[j] - h[nxt]) > 0.3 * hmax
        if jump and h[j] > 0.3 * hmax:
            # the flank is hidden: between the foot of the last point on the polyp and the wall
            return 0.5 * (t[j] + t[nxt]), 0.5 * abs(t[nxt] - t[j])
        if fl.size >= 2:
            a, b = np.polyfit(t[fl], h[fl], 1)
            if a != 0 and np.isfinite(a):
                tb = float(-b / a)
                return float(np.clip(tb, min(t[j], t[nxt]) - 2 * step, max(t[j], t[nxt]) + 2 * step)), \
                    float(sd / abs(a))
        return float(0.5 * (t[j] + t[nxt])), float(0.5 * abs(t[nxt] - t[j]))

    b0, b1 = base(-1), base(+1)
    if b0 is None or b1 is None:
        return PolypProposal(False, "the polyp is not fully on the line (a base point is outside the profile)")
    (t0, s0), (t1, s1) = b0, b1

    def on_wall(tq: float) -> np.ndarray:
        return P0 + tq * e1 + np.polyval(c, tq) * e2

    Xa, Xb = on_wall(t0), on_wall(t1)
    if camera is not None:
        uva, _ = camera.project(np.array([Xa, Xb]))
        pa, pb = tuple(map(float, uva[0])), tuple(map(float, uva[1]))
    else:
        pa = (float(np.interp(t0, t, uv[:, 0])), float(np.interp(t0, t, uv[:, 1])))
        pb = (float(np.interp(t1, t, uv[:, 0])), float(np.interp(t1, t, uv[:, 1])))
    size = float(np.linalg.norm(Xb - Xa))
    # where a polyp "ends" on the wall is a model choice: on the simulator's caps, ellipsoids and
    # Gaussian lesions the flank-meets-wall rule lands within about 4 % of the size per base point,
    # which is stated as a systematic term next to the base localisation and the calibration
    sys_base = BASE_MODEL_REL * size
    sig = float(np.sqrt(s0 ** 2 + s1 ** 2 + 2 * sys_base ** 2 + 2 * calib_rms_mm ** 2))
    return PolypProposal(True, None, pa, pb, size, sig, hmax, (float(uv[k, 0]), float(uv[k, 1])),
                         tuple(map(float, Xa)), tuple(map(float, Xb)))
