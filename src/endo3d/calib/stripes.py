"""Calibration of every stripe of a multi-stripe DOE pattern, from light-sheet points labelled by stripe.

The input is what :mod:`endo3d.calib.laser` gets for one stripe, once per stripe: for each board pose and
each stripe id seen in it, the stripe's pixels and their 3D points on the board plane (a
:class:`~endo3d.calib.laser.PoseSheet`). The stripe ids come from the decoder; here they are given.

Three ways to turn a pixel of stripe ``k`` into millimetres are fitted and compared on held-out poses:

* ``"projector"``: the DOE model. All stripes are cones ``(X - c) . a = s alpha_k |X - c|`` sharing one
  apex ``c`` (the projector centre) and one axis ``a`` (the projector x axis), with the designed
  ``alpha_k`` times one common scale ``s`` (a laser's wavelength tolerance scales all diffraction angles
  of a DOE alike). Six numbers for the whole pattern, fitted jointly (:func:`fit_projector_pose`), so a
  stripe seen in few poses still gets a good surface, and one never seen gets one at all;
* ``"surface"``: an independent plane or cone per stripe (:func:`endo3d.calib.laser.fit_plane`,
  :func:`~endo3d.calib.laser.fit_cone`), the better one on held-out poses;
* ``"spline"``: the model-free depth spline per stripe (:func:`~endo3d.calib.laser.fit_depth_spline`).

The rotation about the projector x axis (the roll) is not observable: cones sharing one axis are
symmetric about it, so stripe points fix the centre and the x axis only. The fitted pose takes, by
convention, the projector z axis as the direction perpendicular to x closest to a reference (``init``'s
z axis, else the camera's optical axis). This does not change any stripe surface; only the beta of a
point (:meth:`~endo3d.geometry.projector.Projector.dircos_from_cam`) depends on it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from endo3d.calib.laser import (ConeFit, DepthSpline, LaserCalibOptions, PlaneFit, PoseSheet, fit_cone,
                                fit_depth_spline, fit_plane, triangulate_spline, triangulate_surface)
from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector, rotvec_from_rotation
from endo3d.geometry.rays import ConeSurface, PlaneSurface
from endo3d.io.system import ProjectorEntry, SplineEntry, StripeEntry, SurfaceEntry

__all__ = [
    "METHODS",
    "ProjectorPoseFit",
    "StripeCalib",
    "StripesCalibOptions",
    "StripesCalibResult",
    "calibrate_stripes",
    "fit_projector_pose",
    "projector_entry",
    "to_stripe_entries",
]

#: The calibration methods, from the stiffest (fewest parameters) to the most flexible.
METHODS = ("projector", "surface", "spline")

_MAD_TO_SIGMA = 1.4826


# ------------------------------------------------------------------------------------ the joint DOE fit
@dataclass(frozen=True, eq=False)
class ProjectorPoseFit:
    """The DOE projector fitted jointly to the points of all stripes.

    Attributes
    ----------
    ok : bool
        False when the points do not determine the projector; ``reason`` says why.
    reason : str or None
    projector : Projector or None
        Fitted pose (no pattern); the roll about the x axis is a convention (see the module notes).
        ``None`` only when no fit was attempted.
    alpha_scale : float
        Common scale of the designed alphas (1.0 when not fitted).
    rms_mm : float
        RMS residual of the inliers, mm.
    rms_by_stripe : dict of int to float
        The same per stripe, mm.
    n_points, n_inliers : int
        Finite points used, and those within ``outlier_mm`` of their cone.
    residuals_by_stripe : dict of int to (M,) float64
        Signed distance of each input point to its stripe's cone, mm (NaN for non-finite input rows).
    inliers_by_stripe : dict of int to (M,) bool
    centre_std_mm : (3,) float64
        Standard deviation of the centre, mm, from the Gauss-Newton covariance.
    axis_std_deg : float
        Standard deviation of the x-axis direction, degrees.
    alpha_scale_std : float
    warnings : list of str
    """

    ok: bool
    reason: str | None
    projector: Projector | None = None
    alpha_scale: float = 1.0
    rms_mm: float = float("inf")
    rms_by_stripe: dict[int, float] = field(default_factory=dict)
    n_points: int = 0
    n_inliers: int = 0
    residuals_by_stripe: dict[int, np.ndarray] = field(default_factory=dict)
    inliers_by_stripe: dict[int, np.ndarray] = field(default_factory=dict)
    centre_std_mm: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    axis_std_deg: float = float("inf")
    alpha_scale_std: float = float("inf")
    warnings: list[str] = field(default_factory=list)

    def surface(self, alpha: float) -> ConeSurface:
        """The light surface (camera frame) of the stripe of designed direction cosine ``alpha``."""
        if self.projector is None:
            raise ValueError(f"no projector was fitted: {self.reason}")
        return self.projector.stripe_surface(float(alpha) * self.alpha_scale)


def _fail(reason: str, **kw) -> ProjectorPoseFit:
    return ProjectorPoseFit(False, reason, **kw)


def _tangent_basis(a: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to the unit vector ``a``."""
    helper = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return np.c_[e1, np.cross(a, e1)]


class _ConeFamily:
    """Residuals and Jacobian of the shared-apex, shared-axis cone family.

    Parameters are ``x = (c (3), u (2), s)``, or without ``s`` when the scale is fixed; the axis is
    ``a = normalise(a0 + E u)`` with ``E`` a basis perpendicular to ``a0`` (two dof, no gimbal issues
    near any start).
    """

    def __init__(self, P: np.ndarray, alpha: np.ndarray, a0: np.ndarray, fit_scale: bool, scale: float = 1.0):
        self.P, self.alpha, self.fit_scale, self.scale = P, alpha, fit_scale, scale
        self.a0 = a0 / np.linalg.norm(a0)
        self.E = _tangent_basis(self.a0)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        b = self.a0 + self.E @ x[3:5]
        nb = float(np.linalg.norm(b))
        s = float(x[5]) if self.fit_scale else self.scale
        return x[:3], b / nb, s, nb

    def residual(self, x: np.ndarray) -> np.ndarray:
        c, a, s, _ = self.unpack(x)
        V = self.P - c
        h = V @ a
        rho = np.linalg.norm(V - h[:, None] * a, axis=1)
        al = s * self.alpha
        # signed distance to the cone's generatrix in the point's meridian plane (ConeSurface.residual)
        return np.sqrt(1.0 - al * al) * h - al * rho

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        c, a, s, nb = self.unpack(x)
        V = self.P - c
        h = V @ a
        W = V - h[:, None] * a
        rho = np.maximum(np.linalg.norm(W, axis=1), 1e-12)
        al = s * self.alpha
        k = np.sqrt(1.0 - al * al)
        J = np.empty((self.P.shape[0], 6 if self.fit_scale else 5))
        J[:, :3] = -k[:, None] * a + (al / rho)[:, None] * W
        # d(rho)/da = -h V / rho; only the part perpendicular to a moves a unit axis
        J[:, 3:5] = ((k + al * h / rho)[:, None] * W) @ self.E / nb
        if self.fit_scale:
            J[:, 5] = self.alpha * (-al / k * h - rho)
        return J


def _robust_plane(P: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Plane (unit normal, offset) through points, refitted without its worst residuals; None if the
    points do not span a plane (a single pose sees a stripe as a near-line)."""
    if P.shape[0] < 6:
        return None
    sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if sv[1] / np.sqrt(P.shape[0]) < 1.0:  # spread across the stripe below 1 mm: the normal is not defined
        return None
    pf = fit_plane(P)
    r = P @ pf.normal - pf.offset
    mad = float(np.median(np.abs(r - np.median(r))))
    keep = np.abs(r) <= max(3 * _MAD_TO_SIGMA * mad, 0.05)
    if keep.sum() >= 6:
        pf = fit_plane(P[keep])
    return pf.normal, pf.offset


def _initial_starts(P_by: dict[int, np.ndarray], al_by: dict[int, float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Starting (centre, axis) pairs from per-stripe plane fits.

    A stripe's plane is close to the tangent plane of its cone along the central generatrix, whose
    normal is ``sqrt(1 - alpha^2) a - alpha z'`` (``z'`` the mean direction of the lit part) and which
    contains the apex. So the normals give the axis by linear least squares, and the planes a common
    point, determined only across the stripes: along them (the projector y axis) it is left at the
    camera centre's level, since a usable baseline lies mostly across the stripes. Two more starts
    3 mm either way along the stripes are for the cases where that guess is poor.
    """
    planes = {i: _robust_plane(P_by[i]) for i in P_by}
    planes = {i: p for i, p in planes.items() if p is not None}
    if len({round(al_by[i], 12) for i in planes}) < 2:
        return []
    sids = sorted(planes)
    N = np.array([planes[i][0] for i in sids])
    d = np.array([planes[i][1] for i in sids])
    al = np.array([al_by[i] for i in sids])
    # SVD signs are arbitrary: orient all normals like the dominant one
    _, _, vt = np.linalg.svd(N, full_matrices=False)
    sg = np.where(N @ vt[0] < 0, -1.0, 1.0)
    N, d = N * sg[:, None], d * sg
    # n_i = k_i a + alpha_i q, 6 unknowns (a, q), 3 equations per stripe
    k = np.sqrt(1 - al * al)
    A = np.zeros((3 * len(sids), 6))
    for j in range(3):
        A[j::3, j] = k
        A[j::3, 3 + j] = al
    sol, *_ = np.linalg.lstsq(A, N.ravel(), rcond=None)
    a0 = sol[:3] / np.linalg.norm(sol[:3])
    q = sol[3:] - (sol[3:] @ a0) * a0
    if np.linalg.norm(q) < 1e-9:
        q = _tangent_basis(a0)[:, 0]
    B = np.c_[a0, q / np.linalg.norm(q)]  # the well-determined directions of the common point
    coef, *_ = np.linalg.lstsq(N @ B, d, rcond=None)
    c0 = B @ coef
    starts = []
    for c in (c0, c0 + 3.0 * np.cross(B[:, 0], B[:, 1]), c0 - 3.0 * np.cross(B[:, 0], B[:, 1])):
        # the axis' sign: stripes of larger alpha lie at larger (X - c) . a
        m = np.array([np.median((P_by[i] - c) @ a0 / np.linalg.norm(P_by[i] - c, axis=1)) for i in sids])
        starts.append((c, a0 if m @ al >= 0 else -a0))
    return starts


def _pose_from_axis(centre: np.ndarray, axis: np.ndarray, z_ref: np.ndarray) -> Projector:
    """The projector with x axis ``axis`` and z axis the unit vector perpendicular to it closest to ``z_ref``."""
    x = axis / np.linalg.norm(axis)
    z = z_ref - (z_ref @ x) * x
    if np.linalg.norm(z) < 1e-6:  # the reference is along the axis: any perpendicular will do
        z = _tangent_basis(x)[:, 0]
    z /= np.linalg.norm(z)
    return Projector(np.c_[x, np.cross(z, x), z], centre)


def _solve(fam: _ConeFamily, x0: np.ndarray, f_scale: float, s_hi: float):
    lo = np.r_[[-np.inf] * 3, -1.0, -1.0] if not fam.fit_scale else np.r_[[-np.inf] * 3, -1.0, -1.0, 0.5]
    hi = np.r_[[np.inf] * 3, 1.0, 1.0] if not fam.fit_scale else np.r_[[np.inf] * 3, 1.0, 1.0, s_hi]
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    return least_squares(fam.residual, x0, jac=fam.jacobian, bounds=(lo, hi), method="trf", loss="soft_l1",
                         f_scale=f_scale, x_scale="jac", max_nfev=200)


def _run_start(P, al, c0, a0, s0, fit_scale, f_scale_mm, s_hi):
    """Coarse (f_scale 1 mm, robust to a poor start) then fine robust fit; re-based between stages."""
    c, a, s = np.asarray(c0, float), np.asarray(a0, float), float(s0)
    sol = None
    for fs in (max(1.0, f_scale_mm), f_scale_mm):
        fam = _ConeFamily(P, al, a, fit_scale, s)
        x0 = np.r_[c, 0.0, 0.0, s] if fit_scale else np.r_[c, 0.0, 0.0]
        sol = _solve(fam, x0, fs, s_hi)
        c, a, s, _ = fam.unpack(sol.x)
    return c, a, s, sol, fam


def fit_projector_pose(points_by_stripe: Mapping[int, np.ndarray], alpha_by_stripe: Mapping[int, float],
                       init: Projector | None = None, fit_alpha_scale: bool = True, *, f_scale_mm: float = 0.05,
                       outlier_mm: float = 0.5, min_points: int = 10,
                       max_centre_std_mm: float = 0.5) -> ProjectorPoseFit:
    """Fit the DOE projector (centre, x axis, alpha scale) jointly to the light-sheet points of all stripes.

    Every stripe ``k`` is the cone ``(X - c) . a = s alpha_k |X - c|``; ``c``, ``a`` and ``s`` are found
    by robust least squares (``soft_l1``) on the signed orthogonal distance of each point to its cone.
    Without ``init`` the start comes from the data alone (per-stripe planes, see the module notes), with
    a few alternative starts; the lowest robust cost wins.

    Parameters
    ----------
    points_by_stripe : mapping of int to (M, 3) float64, mm
        Camera-frame light-sheet points of each stripe id; non-finite rows are ignored.
    alpha_by_stripe : mapping of int to float
        Designed direction cosine of each stripe; stripes missing here are ignored (with a warning).
    init : Projector, optional
        Starting pose (e.g. a previous fit); its z axis also fixes the roll convention.
    fit_alpha_scale : bool, default True
        Fit the common scale ``s`` of the alphas; else ``s = 1``.
    f_scale_mm : float, default 0.05
        Soft-l1 scale: residuals beyond it weigh less and less.
    outlier_mm : float, default 0.5
        Points farther from their cone count as outliers in ``rms_mm`` and ``inliers_by_stripe``.
    min_points : int, default 10
        Stripes with fewer finite points are ignored (with a warning).
    max_centre_std_mm : float, default 0.5
        A fit whose centre is less certain than this is refused (the poses do not determine it).

    Returns
    -------
    ProjectorPoseFit
        ``ok=False`` with a reason (never an exception) when the points cannot determine the projector:
        fewer than two usable stripes or alphas, all points on one plane, no convergence, poor conditioning.

    Examples
    --------
    >>> from endo3d.geometry.rays import intersect_ray_plane
    >>> true = Projector.from_rotvec(np.array([0.0, -0.15, 0.0]), np.array([5.0, 0.0, 0.0]))
    >>> beta = np.linspace(-0.3, 0.3, 40)
    >>> pts = {}
    >>> for k, a in enumerate([-0.2, -0.1, 0.1, 0.2]):
    ...     d = true.rays_cam(np.full(beta.size, a), beta)
    ...     P = [true.centre_cam + intersect_ray_plane(true.centre_cam, d, [0.1 * z / 30, 0, 1], z)[:, None] * d
    ...          for z in (20.0, 30.0, 45.0)]
    ...     pts[k] = np.concatenate(P)
    >>> fit = fit_projector_pose(pts, {0: -0.2, 1: -0.1, 2: 0.1, 3: 0.2})
    >>> fit.ok, (np.round(fit.projector.centre_cam, 6) + 0.0).tolist(), round(fit.alpha_scale, 6)
    (True, [5.0, 0.0, 0.0], 1.0)
    """
    warnings: list[str] = []
    P_by: dict[int, np.ndarray] = {}
    keep_by: dict[int, np.ndarray] = {}
    n_in: dict[int, int] = {}
    for sid, pts in points_by_stripe.items():
        sid = int(sid)
        P = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        n_in[sid] = P.shape[0]
        if sid not in alpha_by_stripe:
            warnings.append(f"stripe {sid}: no designed alpha, ignored")
            continue
        if not abs(float(alpha_by_stripe[sid])) < 1:
            warnings.append(f"stripe {sid}: alpha {alpha_by_stripe[sid]} is not a direction cosine, ignored")
            continue
        fin = np.isfinite(P).all(axis=1)
        if fin.sum() < min_points:
            warnings.append(f"stripe {sid}: only {int(fin.sum())} points (need {min_points}), ignored")
            continue
        P_by[sid], keep_by[sid] = P[fin], fin
    al_by = {i: float(alpha_by_stripe[i]) for i in P_by}
    if len(P_by) < 2:
        return _fail(f"need at least 2 stripes with {min_points} or more points, got {len(P_by)}", warnings=warnings)
    if len({round(a, 12) for a in al_by.values()}) < 2:
        return _fail("all stripes have the same alpha: their cones do not meet in one apex", warnings=warnings)
    sids = sorted(P_by)
    P = np.concatenate([P_by[i] for i in sids])
    al = np.concatenate([np.full(P_by[i].shape[0], al_by[i]) for i in sids])
    sv = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if sv[2] / np.sqrt(P.shape[0]) < 0.5:
        return _fail("all points lie on one plane (a single board pose?): capture the board at several "
                     "distances and tilts", n_points=int(P.shape[0]), warnings=warnings)

    s_hi = min(2.0, 0.999 / float(np.max(np.abs(al))))
    if init is not None:
        starts = [(np.asarray(init.centre_cam, float), np.asarray(init.R_cam_from_proj[:, 0], float))]
        z_ref = np.asarray(init.R_cam_from_proj[:, 2], float)
    else:
        starts = _initial_starts(P_by, al_by)
        z_ref = np.array([0.0, 0.0, 1.0])
        if not starts:
            return _fail("the stripes' points do not span planes (each stripe seen in one pose only?): "
                         "capture the board at several distances", n_points=int(P.shape[0]), warnings=warnings)
    best = None
    for c0, a0 in starts:
        try:
            c, a, s, sol, fam = _run_start(P, al, c0, a0, 1.0, fit_alpha_scale, f_scale_mm, s_hi)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError) as err:
            warnings.append(f"a start failed: {err}")
            continue
        if np.all(np.isfinite(sol.x)) and (best is None or sol.cost < best[3].cost):
            best = (c, a, s, sol, fam)
            if np.mean(np.abs(fam.residual(sol.x)) < outlier_mm) > 0.8:
                break  # a clean fit: the other starts are only for hard cases
    if best is None:
        return _fail("the fit did not converge from any start", n_points=int(P.shape[0]), warnings=warnings)
    c, a, s, sol, fam = best
    far = np.abs(fam.residual(sol.x)) >= outlier_mm
    if far.any() and (~far).sum() >= 10:
        # gross outliers still pull a soft-l1 fit by about f_scale each: refit without them
        sub = _ConeFamily(P[~far], al[~far], a, fit_alpha_scale, s)
        sol2 = _solve(sub, np.r_[c, 0.0, 0.0, s] if fit_alpha_scale else np.r_[c, 0.0, 0.0], f_scale_mm, s_hi)
        if np.all(np.isfinite(sol2.x)):
            c, a, s, _ = sub.unpack(sol2.x)
    fam = _ConeFamily(P, al, a, fit_alpha_scale, s)  # based at the solution: x = (c, 0, 0[, s])
    x_fin = np.r_[c, 0.0, 0.0, s] if fit_alpha_scale else np.r_[c, 0.0, 0.0]
    r = fam.residual(x_fin)
    proj = _pose_from_axis(c, a, z_ref)

    # Gauss-Newton covariance, noise level from the inliers
    inl = np.abs(r) < outlier_mm
    sigma = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf")
    J = fam.jacobian(x_fin)[inl]
    try:
        cov = np.linalg.inv(J.T @ J) * sigma**2
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(J.shape[1], np.inf)
    centre_std = std[:3]
    axis_std = float(np.degrees(np.hypot(std[3], std[4])))
    s_std = float(std[5]) if fit_alpha_scale else 0.0

    res_by, inl_by, rms_by = {}, {}, {}
    start = 0
    for i in sids:
        m = P_by[i].shape[0]
        full = np.full(n_in[i], np.nan)
        full[keep_by[i]] = r[start:start + m]
        res_by[i] = full
        inl_by[i] = np.abs(np.nan_to_num(full, nan=np.inf)) < outlier_mm
        ri = r[start:start + m][inl[start:start + m]]
        rms_by[i] = float(np.sqrt(np.mean(ri**2))) if ri.size else float("inf")
        start += m
    kw = {"projector": proj, "alpha_scale": s, "rms_mm": sigma, "rms_by_stripe": rms_by, "n_points": int(P.shape[0]),
          "n_inliers": int(inl.sum()), "residuals_by_stripe": res_by, "inliers_by_stripe": inl_by,
          "centre_std_mm": centre_std, "axis_std_deg": axis_std, "alpha_scale_std": s_std, "warnings": warnings}
    if inl.mean() < 0.5:
        return _fail(f"only {100 * inl.mean():.0f} % of the points lie within {outlier_mm} mm of one DOE "
                     "projector's cones: check the stripe labels and their alphas", **kw)
    if not np.all(np.isfinite(centre_std)) or float(np.max(centre_std)) > max_centre_std_mm:
        return _fail(f"the projector centre is not determined by these points (std {np.max(centre_std):.3g} mm): "
                     "spread the board poses in depth and tilt", **kw)
    if fit_alpha_scale and not (0.5 + 1e-6 < s < s_hi - 1e-6):
        return _fail(f"the alpha scale ran to its bound ({s:.4f}): check the stripes' alphas", **kw)
    if fit_alpha_scale and abs(s - 1) > 0.03:
        warnings.append(f"alpha scale {s:.4f} is more than 3 % from the design: check the laser wavelength "
                        "and the pattern")
    return ProjectorPoseFit(True, None, **kw)


# ------------------------------------------------------------------------------------ the whole stage
@dataclass(frozen=True)
class StripesCalibOptions:
    """Options of the multi-stripe calibration."""

    holdout_every: int = 4  # every k-th pose (sorted by depth, starting with the 2nd) is held out
    min_poses: int = 4  # usable poses needed in all
    min_points_per_sheet: int = 10  # a stripe's points in one pose below this are dropped
    min_poses_per_stripe: int = 3  # fewer: the stripe gets the projector model only
    fit_alpha_scale: bool = True
    f_scale_mm: float = 0.02  # soft-l1 scale of the joint fit
    outlier_mm: float = 0.1  # points farther from their surface are outliers (good ones lie within ~20 um)
    heldout_outlier_mm: float = 0.5  # held-out points no method brings this close are bad data, not a method's error
    method_min_gain: float = 0.05  # a more flexible method must lower the held-out RMS by 5 % to be chosen
    cone_min_gain: float = 0.05  # a stripe's own cone replaces its own plane only if held-out RMS drops by 5 %
    spline_knots: tuple[int, int] = (1, 1)
    spline_degree: int = 3
    max_centre_std_mm: float = 0.5
    # how the boards' stripes get their identities: "zero_order" (the spot and the stripe through it,
    # on 2 or more boards), "code" (the pattern's dashes), "auto" (the zero order where it is seen)
    identity: str = "auto"

    def __post_init__(self) -> None:
        if self.identity not in ("auto", "zero_order", "code"):
            raise ValueError(f"identity must be 'auto', 'zero_order' or 'code', got {self.identity!r}")


def seen_depth_range(depths_by_pose: list[np.ndarray]) -> tuple[float, float]:
    """The depth range (mm) that the calibration covers: from the second nearest board's nearest
    point to the second farthest board's farthest (with one board, its own extent).

    A depth seen by one board only is fitted but not validated by any other, and one steeply tilted
    board near the tip would stretch the range far beyond the others (a decoder then weighs
    hypotheses at depths the pattern's code was not designed to tell apart).

    >>> seen_depth_range([np.array([9.7, 26.0]), np.array([15.8, 27.4]), np.array([43.5, 56.5]),
    ...                   np.array([47.8, 56.2])])
    (15.8, 56.2)
    """
    lo = sorted(float(np.min(z)) for z in depths_by_pose if z.size)
    hi = sorted((float(np.max(z)) for z in depths_by_pose if z.size), reverse=True)
    if not lo:
        raise ValueError("no calibration points")
    return lo[min(1, len(lo) - 1)], hi[min(1, len(hi) - 1)]


@dataclass
class StripeCalib:
    """The calibration of one stripe.

    ``surface_model`` is what its file entry's surface holds: ``"projector"`` (the fitted projector's
    cone for ``alpha * alpha_scale``), or its own ``"plane"`` / ``"cone"``. ``default_method`` is the
    :class:`~endo3d.io.system.StripeEntry` one: ``"surface"`` or ``"spline"``.
    """

    id: int
    alpha: float  # designed
    n_points: int
    n_poses: int
    plane: PlaneFit | None
    cone: ConeFit | None
    own_model: str | None  # "plane" or "cone": the better own surface, None without own fits
    spline: DepthSpline | None
    spline_reason: str | None
    surface_model: str
    default_method: str
    surface: PlaneSurface | ConeSurface
    surface_rms_mm: float
    heldout_rms_mm: dict[str, float] = field(default_factory=dict)  # "projector", "plane", "cone", "surface", "spline"
    notes: list[str] = field(default_factory=list)


def id_list(ids: list[int]) -> str:
    """``stripes 0-6, 9, 32-36`` (``stripe 4`` for one).

    Examples
    --------
    >>> id_list([0, 1, 2, 9, 32, 33]), id_list([4])
    ('stripes 0-2, 9, 32-33', 'stripe 4')
    """
    ids = sorted(ids)
    runs, start = [], 0
    for k in range(1, len(ids) + 1):
        if k == len(ids) or ids[k] != ids[k - 1] + 1:
            a, b = ids[start], ids[k - 1]
            runs.append(str(a) if a == b else f"{a}-{b}")
            start = k
    return ("stripes " if len(ids) > 1 else "stripe ") + ", ".join(runs)


@dataclass
class StripesCalibResult:
    """All stripes of a pattern, calibrated by three methods compared on held-out poses."""

    projector: ProjectorPoseFit | None  # the joint fit on all poses (None or not ok: see warnings)
    stripes: dict[int, StripeCalib]
    default_method: str  # "projector", "surface" or "spline"
    surface_method: str  # "projector" or "surface": the better model-based one, held by the file's surfaces
    heldout_rms_mm: dict[str, float]  # per method, over the held-out points of the stripes it covers
    heldout_rms_common_mm: dict[str, float]  # per method, on the held-out points all methods triangulate
    heldout_errors_mm: dict[str, np.ndarray]  # per method, mm, the points of heldout_rms_mm
    train_poses: list[str]
    heldout_poses: list[str]
    depth_range_mm: tuple[float, float]
    n_points: int
    left_out: dict[int, str] = field(default_factory=dict)  # stripe id -> why it has no calibration
    warnings: list[str] = field(default_factory=list)

    @property
    def alpha_scale(self) -> float:
        return self.projector.alpha_scale if self.projector is not None and self.projector.ok else 1.0


@dataclass
class _Own:
    """A stripe's own fits (plane, cone, spline) on some poses."""

    plane: PlaneFit
    cone: ConeFit | None
    spline: DepthSpline | None
    spline_reason: str | None


def _rms(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("inf")


def _fit_own(camera: Camera, sheets: list[PoseSheet], apex_guess: np.ndarray | None, inlier_masks: list | None,
             options: StripesCalibOptions) -> _Own:
    P = np.concatenate([s.points for s in sheets])
    uv = np.concatenate([s.uv for s in sheets])
    keep = np.isfinite(P).all(axis=1) & np.isfinite(uv).all(axis=1)
    if inlier_masks is not None:  # the joint robust fit knows the outliers best
        keep &= np.concatenate(inlier_masks)
    plane = fit_plane(P[keep])
    if inlier_masks is None:
        # as calib.laser does: drop far points (a curved cone's plane RMS keeps this loose), then the
        # cone's own outliers
        keep &= np.abs(P @ plane.normal - plane.offset) < max(options.outlier_mm, 4 * plane.rms_mm)
        plane = fit_plane(P[keep])
    cone = fit_cone(P[keep], plane, apex_guess)
    if cone.ok and inlier_masks is None:
        keep &= np.abs(cone.surface().residual(P)) < max(options.outlier_mm, 4 * cone.rms_mm)
        plane = fit_plane(P[keep])
        cone = fit_cone(P[keep], plane, apex_guess)
    lo = LaserCalibOptions(spline_knots=options.spline_knots, spline_degree=options.spline_degree)
    spl = fit_depth_spline(camera.undistort_points(uv[keep]), P[keep, 2], lo)
    return _Own(plane, cone if cone.ok else None, spl if isinstance(spl, DepthSpline) else None,
                None if isinstance(spl, DepthSpline) else str(spl))


def _choose(rms: dict[str, float], order: Sequence[str], gain: float) -> str | None:
    """The stiffest method unless a more flexible one lowers the RMS by the share ``gain``."""
    best = None
    for m in order:
        if m in rms and np.isfinite(rms[m]) and (best is None or rms[m] < (1 - gain) * rms[best]):
            best = m
    return best


def _pose_name(i: int, pose: Mapping[int, PoseSheet]) -> str:
    names = sorted({s.name for s in pose.values() if s.name})
    return "+".join(names) if names else f"pose{i}"


def calibrate_stripes(camera: Camera, poses: Sequence[Mapping[int, PoseSheet]], alpha_by_stripe: Mapping[int, float],
                      options: StripesCalibOptions = StripesCalibOptions()) -> StripesCalibResult:
    """Calibrate every stripe of a pattern: the joint DOE fit, per-stripe surfaces and depth splines.

    Poses are sorted by depth; every ``holdout_every``-th (from the second) is held out, all methods
    are fitted on the others and compared by the 3D distance between their triangulation of the
    held-out pixels and the board-plane points there (per method, per stripe, and on the points all
    methods triangulate, which decides). A more flexible method (order: projector, surface, spline)
    must beat a stiffer one by ``method_min_gain``. Everything is then refitted on all poses.

    Stripes seen in fewer than ``min_poses_per_stripe`` poses get the projector model only; stripes in
    ``alpha_by_stripe`` never seen get it too (a warning says they are not validated); stripes without a
    designed alpha, or without any model, are left out (``left_out`` says why). The joint fit's inliers
    (within ``outlier_mm`` of their cone) are the points of the per-stripe fits too, and its centre is the
    per-stripe cones' starting apex.

    Parameters
    ----------
    camera : Camera
        The calibrated camera.
    poses : sequence of mapping of int to PoseSheet
        Per board pose, each stripe id's pixels (M, 2) px and board-plane points (M, 3) mm.
    alpha_by_stripe : mapping of int to float
        Designed direction cosine of each stripe.
    options : StripesCalibOptions

    Returns
    -------
    StripesCalibResult

    Raises
    ------
    ValueError
        When fewer than ``min_poses`` usable poses remain, or no method could be fitted (the message
        says what to capture; the caller turns it into an input error).
    """
    warnings: list[str] = []
    left_out: dict[int, str] = {}
    alphas: dict[int, float] = {}
    for k, v in alpha_by_stripe.items():
        if np.isfinite(v) and abs(float(v)) < 0.95:  # leaves room for the fitted scale
            alphas[int(k)] = float(v)
        else:
            left_out[int(k)] = f"designed alpha {v} is not a usable direction cosine"
    usable: list[tuple[str, dict[int, PoseSheet]]] = []
    for i, pose in enumerate(poses):
        name = _pose_name(i, pose)
        kept: dict[int, PoseSheet] = {}
        for sid, sh in pose.items():
            sid = int(sid)
            if sid not in alphas:
                left_out.setdefault(sid, "no designed alpha for this stripe id")
                continue
            uv = np.asarray(sh.uv, dtype=np.float64).reshape(-1, 2)
            X = np.asarray(sh.points, dtype=np.float64).reshape(-1, 3)
            ok = np.isfinite(uv).all(axis=1) & np.isfinite(X).all(axis=1)
            if ok.sum() >= options.min_points_per_sheet:
                kept[sid] = PoseSheet(sh.name, uv[ok], X[ok], None if sh.sigma_px is None else np.asarray(sh.sigma_px)[ok])
        if kept:
            usable.append((name, kept))
    if len(usable) < options.min_poses:
        raise ValueError(f"only {len(usable)} usable board poses with labelled stripes (need {options.min_poses}): "
                         f"capture the board with the pattern across it at {options.min_poses} or more distances "
                         "spread over the working range")
    usable.sort(key=lambda p: float(np.median(np.concatenate([s.points[:, 2] for s in p[1].values()]))))
    held = [p for i, p in enumerate(usable) if i % options.holdout_every == 1] or [usable[len(usable) // 2]]
    held_names = {p[0] for p in held}
    train = [p for p in usable if p[0] not in held_names]

    def fit_on(sub: list[tuple[str, dict[int, PoseSheet]]], init: Projector | None):
        by: dict[int, list[PoseSheet]] = {}
        for _, pose in sub:
            for sid, sh in pose.items():
                by.setdefault(sid, []).append(sh)
        proj = fit_projector_pose({sid: np.concatenate([s.points for s in shs]) for sid, shs in by.items()}, alphas,
                                  init=init, fit_alpha_scale=options.fit_alpha_scale, f_scale_mm=options.f_scale_mm,
                                  outlier_mm=options.outlier_mm, min_points=options.min_points_per_sheet,
                                  max_centre_std_mm=options.max_centre_std_mm)
        own: dict[int, _Own] = {}
        for sid, shs in by.items():
            if len(shs) < options.min_poses_per_stripe:
                continue
            masks = None
            apex = None
            if proj.ok and sid in proj.inliers_by_stripe:
                m = proj.inliers_by_stripe[sid]
                bounds = np.cumsum([0] + [s.points.shape[0] for s in shs])
                masks = [m[bounds[j]:bounds[j + 1]] for j in range(len(shs))]
                apex = proj.projector.centre_cam
            own[sid] = _fit_own(camera, shs, apex, masks, options)
        return proj, own, by

    # ---- fit on the training poses, compare on the held-out ones
    proj_t, own_t, _ = fit_on(train, None)
    if not proj_t.ok:
        warnings.append(f"projector model (training poses): {proj_t.reason}")
    err: dict[str, dict[int, list[np.ndarray]]] = {m: {} for m in ("projector", "plane", "cone", "spline")}
    n_bad = 0
    for _, pose in held:
        for sid, sh in pose.items():
            tri = {}
            if proj_t.ok:
                tri["projector"] = triangulate_surface(camera, sh.uv, proj_t.surface(alphas[sid]))
            if sid in own_t:
                o = own_t[sid]
                tri["plane"] = triangulate_surface(camera, sh.uv, o.plane.surface())
                if o.cone is not None:
                    tri["cone"] = triangulate_surface(camera, sh.uv, o.cone.surface())
                if o.spline is not None:
                    tri["spline"] = triangulate_spline(camera, sh.uv, o.spline)
            if not tri:
                continue
            e = {m: np.linalg.norm(X - sh.points, axis=1) for m, X in tri.items()}
            # a held-out point that no method brings within outlier_mm is bad data (a stray detection, a
            # board-pose error), not a model error: it would only blur the comparison
            best = np.min(np.where(np.isfinite(np.stack(list(e.values()))), np.stack(list(e.values())), np.inf), axis=0)
            good = best <= options.heldout_outlier_mm
            n_bad += int((~good).sum())
            for m, v in e.items():
                err[m].setdefault(sid, []).append(v[good])
    e_by = {m: {sid: np.concatenate(v) for sid, v in d.items()} for m, d in err.items()}
    # each stripe's own surface: the cone only if it clearly beats the plane (held-out, else training RMS)
    own_model: dict[int, str] = {}
    for sid, o in own_t.items():
        if o.cone is None:
            own_model[sid] = "plane"
        elif sid in e_by["plane"] and sid in e_by["cone"]:
            better = _rms(e_by["cone"][sid]) < (1 - options.cone_min_gain) * _rms(e_by["plane"][sid])
            own_model[sid] = "cone" if better else "plane"
        else:
            own_model[sid] = "cone" if o.cone.rms_mm < (1 - options.cone_min_gain) * o.plane.rms_mm else "plane"
    e_by["surface"] = {sid: e_by[own_model[sid]][sid] for sid in own_model if sid in e_by[own_model[sid]]}
    heldout = {m: _rms(np.concatenate(list(e_by[m].values()))) for m in METHODS if e_by[m]}
    # the choice: on the points every available method triangulates
    avail = [m for m in METHODS if e_by[m]]
    common_ids = sorted(set.intersection(*(set(e_by[m]) for m in avail))) if avail else []
    common: dict[str, float] = {}
    if common_ids:
        fin = np.concatenate([np.all([np.isfinite(e_by[m][sid]) for m in avail], axis=0) for sid in common_ids])
        for m in avail:
            common[m] = _rms(np.concatenate([e_by[m][sid] for sid in common_ids])[fin])
    gain = options.method_min_gain
    fallback = "projector" if proj_t.ok else "surface"
    default = _choose(common, METHODS, gain) or _choose(heldout, METHODS, gain)
    if default is None:
        warnings.append("no held-out pose has points of a calibrated stripe: the methods were not compared")
    default = default or fallback
    surface_method = _choose(common, METHODS[:2], gain) or _choose(heldout, METHODS[:2], gain) or fallback

    if n_bad:
        warnings.append(f"{n_bad} held-out point(s) no method brings within {options.heldout_outlier_mm} mm of the board "
                        "were left out of the comparison")

    # ---- refit on all poses
    proj, own, by_all = fit_on(usable, proj_t.projector if proj_t.ok else None)
    if not proj.ok:
        warnings.append(f"projector model (all poses): {proj.reason}")
        if proj_t.ok:  # refit from scratch before giving up on the model
            proj2, _, _ = fit_on(usable, None)
            if proj2.ok:
                proj = proj2
    if not proj.ok and not own:
        raise ValueError(f"no stripe could be calibrated: {proj.reason}; capture more board poses with the "
                         "pattern across the board")
    if not proj.ok:
        if default == "projector":
            default = "surface"
        surface_method = "surface"

    stripes: dict[int, StripeCalib] = {}
    by_note: dict[str, list[int]] = {}
    for sid in sorted(set(alphas) | set(by_all)):
        if sid in left_out:
            continue
        n_pts = int(sum(s.points.shape[0] for s in by_all.get(sid, [])))
        n_poses = len(by_all.get(sid, []))
        notes: list[str] = []
        o = own.get(sid)
        if o is None and n_poses:
            notes.append(f"seen in {n_poses} pose(s) (need {options.min_poses_per_stripe} for its own surface and "
                         "spline): projector model only")
        if n_poses == 0:
            notes.append("not seen in any calibration pose: its surface comes from the projector model alone "
                         "(not validated)")
        if o is not None and o.spline is None:
            notes.append(f"spline unavailable: {o.spline_reason}")
        om = own_model.get(sid) if o is not None else None
        if o is not None and om is None:  # own fits now, but none on the training poses
            om = "cone" if o.cone is not None and o.cone.rms_mm < (1 - options.cone_min_gain) * o.plane.rms_mm \
                else "plane"
        if om == "cone" and (o is None or o.cone is None):
            om = "plane"
            notes.append("own cone refit failed; own surface is the plane")
        use_proj = proj.ok and (surface_method == "projector" or o is None)
        if use_proj and not abs(alphas[sid] * proj.alpha_scale) < 1:
            left_out[sid] = f"alpha {alphas[sid]} times the fitted scale {proj.alpha_scale:.4f} is not below 1"
            continue
        if use_proj:
            surf, smodel = proj.surface(alphas[sid]), "projector"
            srms = proj.rms_by_stripe.get(sid, proj.rms_mm)  # an unseen stripe: the model's typical residual
        elif o is not None:
            smodel = om or "plane"
            fit = o.cone if smodel == "cone" else o.plane
            surf, srms = fit.surface(), fit.rms_mm
        else:
            left_out[sid] = "seen in too few poses for its own surface, and no projector model: " + "; ".join(notes)
            continue
        dm = "spline" if default == "spline" and o is not None and o.spline is not None else "surface"
        h = {m: _rms(e_by[m][sid]) for m in ("projector", "plane", "cone", "surface", "spline") if sid in e_by[m]}
        stripes[sid] = StripeCalib(
            id=sid, alpha=alphas[sid], n_points=n_pts, n_poses=n_poses, plane=o.plane if o else None,
            cone=o.cone if o else None, own_model=om, spline=o.spline if o else None,
            spline_reason=o.spline_reason if o else "too few poses", surface_model=smodel, default_method=dm,
            surface=surf, surface_rms_mm=float(srms), heldout_rms_mm={k: v for k, v in h.items() if np.isfinite(v)},
            notes=notes)
        for n in notes:
            by_note.setdefault(n, []).append(sid)
    # one line per kind of note, naming its stripes (a pattern has dozens)
    warnings += [f"{id_list(ids)}: {n}" for n, ids in by_note.items()]
    for sid, why in sorted(left_out.items()):
        warnings.append(f"stripe {sid} left out: {why}")
    if not stripes:
        raise ValueError("no stripe could be calibrated: " + "; ".join(warnings))

    # calibrated depth range: the inlier points of all poses, each end reached by two boards
    z_by_pose: dict[str, list[np.ndarray]] = {}
    for sid, shs in by_all.items():
        at = np.cumsum([0] + [s.points.shape[0] for s in shs])
        keep = proj.inliers_by_stripe[sid] if proj.ok and sid in proj.inliers_by_stripe else np.ones(at[-1], bool)
        for sh, a, b in zip(shs, at[:-1], at[1:]):
            z_by_pose.setdefault(sh.name, []).append(sh.points[keep[a:b], 2])
    z_pose = [np.concatenate(v) for v in z_by_pose.values()]
    zr = seen_depth_range(z_pose)
    n_in = int(sum(z.size for z in z_pose))
    if zr[1] / max(zr[0], 1e-6) < 1.5:
        warnings.append(f"the calibration poses span only {zr[0]:.1f}-{zr[1]:.1f} mm: capture nearer and farther poses")
    if proj.ok:
        warnings += [f"projector model: {w}" for w in proj.warnings]
    return StripesCalibResult(
        projector=proj, stripes=stripes, default_method=default, surface_method=surface_method,
        heldout_rms_mm=heldout, heldout_rms_common_mm=common,
        heldout_errors_mm={m: np.concatenate(list(e_by[m].values())) for m in METHODS if e_by[m]},
        train_poses=[p[0] for p in train], heldout_poses=[p[0] for p in held], depth_range_mm=zr,
        n_points=n_in, left_out=left_out, warnings=warnings)


# ------------------------------------------------------------------------------------ calibration file
def _surface_entry(st: StripeCalib) -> SurfaceEntry:
    s = st.surface
    rms = float(st.surface_rms_mm) if np.isfinite(st.surface_rms_mm) else 0.0
    if isinstance(s, ConeSurface):
        return SurfaceEntry(model="cone", apex_mm=tuple(map(float, s.apex)), axis=tuple(map(float, s.axis)),
                            alpha=float(s.alpha), rms_mm=rms)
    return SurfaceEntry(model="plane", normal=tuple(map(float, s.normal)), offset_mm=float(s.offset), rms_mm=rms)


def to_stripe_entries(result: StripesCalibResult) -> list[StripeEntry]:
    """The calibration file's stripe list (by id): each stripe's surface, its spline and default method.

    The surface is the fitted projector's cone (``surface_model == "projector"``) or the stripe's own
    plane or cone; ``heldout_rms_mm`` holds the stripe's held-out RMS per method (finite ones only).
    """
    out = []
    for sid in sorted(result.stripes):
        st = result.stripes[sid]
        spl = None
        if st.spline is not None:
            s = st.spline
            spl = SplineEntry(tx=list(map(float, s.tx)), ty=list(map(float, s.ty)), coeffs=list(map(float, s.coeffs)),
                              kx=s.kx, ky=s.ky, bbox=tuple(map(float, s.bbox)), rms_mm=float(s.rms_mm))
        out.append(StripeEntry(id=sid, alpha=st.alpha, surface=_surface_entry(st), spline=spl,
                               default_method=st.default_method,
                               heldout_rms_mm={k: float(v) for k, v in st.heldout_rms_mm.items()}))
    return out


def projector_entry(result: StripesCalibResult) -> ProjectorEntry | None:
    """The fitted projector (pose, alpha scale, quality) for ``SystemFile.projector``; None without one."""
    p = result.projector
    if p is None or not p.ok or p.projector is None:
        return None
    h = result.heldout_rms_mm.get("projector")
    return ProjectorEntry(rotvec_rad=tuple(map(float, rotvec_from_rotation(p.projector.R_cam_from_proj))),
                          t_mm=tuple(map(float, p.projector.t_cam_from_proj)), alpha_scale=float(p.alpha_scale),
                          rms_mm=float(p.rms_mm), heldout_rms_mm=float(h) if h is not None and np.isfinite(h) else None,
                          n_points=int(p.n_points), n_stripes=len(p.rms_by_stripe))
