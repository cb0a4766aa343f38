"""Laser (light-surface) calibration from 3D points of the light sheet.

Two ways to turn a line pixel into millimetres, both fitted here and both compared on held-out
board poses:

* **model-based**: a light surface, the plane or the DOE cone ``(X - apex) . axis = alpha |X - apex|``
  (the apex is the projector centre), chosen by held-out residual; a pixel's ray meets it;
* **model-free**: a smooth cubic spline (SciPy's least-squares bivariate spline) of the inverse depth
  ``w = 1/z`` over the undistorted normalised image coordinates ``(x, y) = (X/Z, Y/Z)``. For a plane
  light sheet ``w`` is exactly affine in ``(x, y)``, so the spline only has to absorb what the plane
  cannot (a cone, a DOE's imperfections), which keeps it stable with a few poses.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import LSQBivariateSpline
from scipy.optimize import least_squares

from endo3d.geometry.camera import Camera
from endo3d.geometry.rays import ConeSurface, PlaneSurface


@dataclass(frozen=True)
class LaserCalibOptions:
    """Options of the laser calibration (shared by the API and ``endo3d calibrate``)."""

    holdout_every: int = 4  # every k-th pose (sorted by depth, starting with the 2nd) is held out
    min_poses: int = 4  # usable poses needed in all
    min_points_per_pose: int = 20
    cone_min_gain: float = 0.05  # the cone replaces the plane only if held-out RMS drops by 5 %
    spline_knots: tuple[int, int] = (1, 1)  # interior knots along x and y (more knots overfit between poses)
    spline_degree: int = 3
    outlier_mm: float = 0.5  # light-sheet points farther than this from a first plane fit are dropped
    depth_margin: float = 0.05  # share of the calibrated depth range still accepted outside it


# ------------------------------------------------------------------------------------ fits
@dataclass(frozen=True)
class PlaneFit:
    normal: np.ndarray  # (3,) unit, oriented so that offset >= 0
    offset: float  # n . X = offset, mm
    rms_mm: float

    def surface(self) -> PlaneSurface:
        return PlaneSurface(self.normal, self.offset)


def fit_plane(points: np.ndarray, weights: np.ndarray | None = None) -> PlaneFit:
    """Least-squares plane (total least squares, SVD) through (N, 3) points in mm.

    ``weights`` (N,): inverse variances of the points' distances to the plane (a weighted
    centroid and scatter matrix; the RMS is then the weighted one). None: all equal.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> P = np.c_[rng.uniform(-5, 5, (50, 2)), np.zeros(50)] + [0, 0, 30]
    >>> f = fit_plane(P)
    >>> np.round(np.abs(f.normal), 6).tolist(), round(f.offset, 6)
    ([0.0, 0.0, 1.0], 30.0)
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if weights is None:
        c = P.mean(axis=0)
        _, _, vt = np.linalg.svd(P - c, full_matrices=False)
        n = vt[-1]
        wn = None
    else:
        wn = np.asarray(weights, np.float64).ravel() / np.sum(weights)
        c = wn @ P
        _, vecs = np.linalg.eigh((P - c).T @ ((P - c) * wn[:, None]))
        n = vecs[:, 0]
    off = float(n @ c)
    if off < 0:
        n, off = -n, -off
    res = (P - c) @ n
    rms = np.sqrt(np.mean(res ** 2)) if wn is None else np.sqrt(wn @ res ** 2)
    return PlaneFit(n, off, float(rms))


@dataclass(frozen=True)
class ConeFit:
    apex: np.ndarray  # (3,) mm
    axis: np.ndarray  # (3,) unit
    alpha: float
    rms_mm: float
    ok: bool
    reason: str | None = None

    def surface(self) -> ConeSurface:
        return ConeSurface(self.apex, self.axis, self.alpha)


def _axis_from_angles(a: float, b: float) -> np.ndarray:
    return np.array([np.cos(a) * np.cos(b), np.sin(b), np.sin(a) * np.cos(b)])


def fit_cone(points: np.ndarray, plane: PlaneFit, apex_guess: np.ndarray | None = None,
             weights: np.ndarray | None = None) -> ConeFit:
    """Fit the DOE stripe cone ``(X - apex) . axis = alpha |X - apex|`` to (N, 3) points (mm).

    Started from the plane fit (a cone with alpha = 0 whose apex is the foot of ``apex_guess``, by
    default the camera centre, on the plane); Levenberg-Marquardt on the signed distance to the cone.
    The apex of a nearly flat cone is poorly determined; a soft prior keeps it within ~30 mm of the
    guess. ``weights`` (N,): inverse variances of the points' distances (None: equal). A failed fit
    returns ``ok=False`` and the reason.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    sw = None if weights is None else np.sqrt(np.asarray(weights, np.float64) / np.mean(weights))
    g = np.zeros(3) if apex_guess is None else np.asarray(apex_guess, float)
    apex0 = g - (g @ plane.normal - plane.offset) * plane.normal
    n = plane.normal
    a0, b0 = float(np.arctan2(n[2], n[0])), float(np.arcsin(np.clip(n[1], -1, 1)))
    prior_mm = 30.0

    def resid(p):
        apex, axis, alpha = p[:3], _axis_from_angles(p[3], p[4]), p[5]
        s = ConeSurface(apex, axis, float(np.clip(alpha, -0.99, 0.99)))
        r = s.residual(P) if sw is None else s.residual(P) * sw
        return np.r_[r, (apex - apex0) / prior_mm * 1e-3]

    try:
        sol = least_squares(resid, np.r_[apex0, a0, b0, 0.0], method="lm", x_scale="jac", max_nfev=4000)
    except (ValueError, np.linalg.LinAlgError) as err:
        return ConeFit(apex0, n, 0.0, float("inf"), False, f"cone fit failed: {err}")
    apex, axis, alpha = sol.x[:3], _axis_from_angles(sol.x[3], sol.x[4]), float(sol.x[5])
    if not (np.all(np.isfinite(sol.x)) and abs(alpha) < 0.99):
        return ConeFit(apex0, n, 0.0, float("inf"), False, "cone fit diverged")
    surf = ConeSurface(apex, axis, alpha)
    r = surf.residual(P)
    rms = float(np.sqrt(np.mean(r ** 2) if sw is None else np.mean((r * sw) ** 2)))
    return ConeFit(apex, surf.axis, alpha, rms, True, None)


@dataclass(frozen=True)
class DepthSpline:
    """Inverse depth ``1/z`` as a cubic spline of undistorted normalised coordinates (x, y)."""

    tx: np.ndarray
    ty: np.ndarray
    coeffs: np.ndarray
    kx: int
    ky: int
    bbox: tuple[float, float, float, float]  # x0, x1, y0, y1 of the fitted domain
    rms_mm: float

    def inverse_depth(self, xy: np.ndarray) -> np.ndarray:
        """(N,) 1/z in 1/mm at (N, 2) normalised coordinates; NaN outside the fitted domain."""
        from scipy.interpolate import NdBSpline

        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x0, x1, y0, y1 = self.bbox
        inside = (np.isfinite(xy).all(axis=1) & (xy[:, 0] >= x0) & (xy[:, 0] <= x1)
                  & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
        out = np.full(xy.shape[0], np.nan)
        if inside.any():
            nx, ny = len(self.tx) - self.kx - 1, len(self.ty) - self.ky - 1
            spl = NdBSpline((self.tx, self.ty), self.coeffs.reshape(nx, ny), (self.kx, self.ky), extrapolate=False)
            out[inside] = spl(xy[inside])
        return out


def fit_depth_spline(xy: np.ndarray, z: np.ndarray, options: LaserCalibOptions = LaserCalibOptions(),
                     weights: np.ndarray | None = None) -> DepthSpline | str:
    """Least-squares cubic spline of 1/z over (x, y); the reason (str) when the data cannot support it.

    ``weights`` (N,): inverse variances of the points (None: equal).
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    w = 1.0 / np.asarray(z, dtype=np.float64).ravel()
    ok = np.isfinite(xy).all(axis=1) & np.isfinite(w)
    xy, w, z = xy[ok], w[ok], np.asarray(z, float).ravel()[ok]
    sw = None if weights is None else np.sqrt(np.asarray(weights, np.float64).ravel()[ok] / np.mean(weights))
    k = options.spline_degree
    nx, ny = options.spline_knots
    if xy.shape[0] < (nx + k + 1) * (ny + k + 1) * 2:
        return f"too few light-sheet points for the spline ({xy.shape[0]})"
    x0, x1 = float(xy[:, 0].min()), float(xy[:, 0].max())
    y0, y1 = float(xy[:, 1].min()), float(xy[:, 1].max())
    # 1/z of a plane light sheet is affine in (x, y): fit that first, then let the spline absorb only
    # the rest (cone, DOE imperfections), which keeps it stable between the poses
    A = np.c_[xy, np.ones(len(w))]
    if sw is None:
        aff, *_ = np.linalg.lstsq(A, w, rcond=None)
    else:
        aff, *_ = np.linalg.lstsq(A * sw[:, None], w * sw, rcond=None)
    resid = w - A @ aff
    tx = np.quantile(xy[:, 0], np.linspace(0, 1, nx + 2)[1:-1])
    ty = np.quantile(xy[:, 1], np.linspace(0, 1, ny + 2)[1:-1])
    try:
        with warnings.catch_warnings():
            # a rank-deficient fit (the poses leave a direction unconstrained) is a failure, not a warning
            warnings.simplefilter("error")
            corr = LSQBivariateSpline(xy[:, 0], xy[:, 1], resid, tx, ty, w=sw, bbox=[x0, x1, y0, y1], kx=k, ky=k)
        # one spline for the sum: the B-spline basis reproduces affine functions exactly, so a fit
        # to the sum on a dense grid with the same knots represents it without loss
        gx, gy = np.meshgrid(np.linspace(x0, x1, 60), np.linspace(y0, y1, 60))
        gx, gy = gx.ravel(), gy.ravel()
        total = corr.ev(gx, gy) + aff[0] * gx + aff[1] * gy + aff[2]
        spl = LSQBivariateSpline(gx, gy, total, tx, ty, bbox=[x0, x1, y0, y1], kx=k, ky=k)
    except UserWarning:
        return "the poses do not constrain the spline in every direction (rank deficient): capture more distances"
    except (ValueError, RuntimeError) as err:
        return f"spline fit failed: {err}"
    tck_tx, tck_ty = spl.get_knots()
    ds = DepthSpline(tck_tx, tck_ty, spl.get_coeffs(), k, k, (x0, x1, y0, y1), 0.0)
    zf = 1.0 / ds.inverse_depth(xy)
    rms = float(np.sqrt(np.nanmean((zf - z) ** 2)))
    return DepthSpline(tck_tx, tck_ty, spl.get_coeffs(), k, k, (x0, x1, y0, y1), rms)


# ------------------------------------------------------------------------------------ triangulation
def triangulate_surface(camera: Camera, uv: np.ndarray, surface) -> np.ndarray:
    """(N, 3) camera-frame points where the rays of pixels (N, 2) meet a light surface; NaN where none."""
    rays = camera.unproject(uv)
    t = surface.intersect(np.zeros(3), rays)
    return rays * t[:, None]


def triangulate_spline(camera: Camera, uv: np.ndarray, spline: DepthSpline) -> np.ndarray:
    """(N, 3) camera-frame points from the model-free depth spline; NaN outside its domain."""
    xy = camera.undistort_points(uv)
    w = spline.inverse_depth(xy)
    z = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), np.nan)
    return np.c_[xy * z[:, None], z]


# ------------------------------------------------------------------------------------ the whole stage
@dataclass
class PoseSheet:
    """The light-sheet points of one board pose: pixels and their 3D points on the board plane."""

    name: str
    uv: np.ndarray  # (M, 2) px
    points: np.ndarray  # (M, 3) mm, camera frame
    sigma_px: np.ndarray | None = None
    weights: np.ndarray | None = None  # (M,) inverse variances of the points' distances, 1/mm^2 (None: equal)


@dataclass
class LaserCalibResult:
    """Both calibrations of one stripe, compared on held-out poses."""

    plane: PlaneFit
    cone: ConeFit | None
    surface_model: str  # "plane" or "cone"
    spline: DepthSpline | None
    spline_reason: str | None
    train_poses: list[str]
    heldout_poses: list[str]
    heldout_rms_mm: dict[str, float]  # "plane", "cone", "spline"
    heldout_errors_mm: dict[str, np.ndarray]
    default_method: str  # "surface" or "spline"
    depth_range_mm: tuple[float, float]
    n_points: int
    warnings: list[str] = field(default_factory=list)

    @property
    def surface(self):
        return self.cone.surface() if self.surface_model == "cone" and self.cone is not None else self.plane.surface()


def _errors_on(camera: Camera, sheets: list[PoseSheet], fn) -> np.ndarray:
    err = []
    for s in sheets:
        X = fn(s.uv)
        err.append(np.linalg.norm(X - s.points, axis=1))
    return np.concatenate(err) if err else np.zeros(0)


def _rms(e: np.ndarray) -> float:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e ** 2))) if e.size else float("inf")


def calibrate_light_sheet(camera: Camera, sheets: list[PoseSheet],
                          options: LaserCalibOptions = LaserCalibOptions()) -> LaserCalibResult:
    """Fit the plane, the cone and the depth spline to the light-sheet points of several board poses.

    Poses are sorted by depth; every ``holdout_every``-th (from the second) is held out, the models
    are fitted on the others and compared by the 3D distance between their triangulation of the
    held-out pixels and the board-plane points there. The chosen models are then refitted on all
    poses. Raises ValueError when too few usable poses remain (the caller turns it into an
    input error saying what to capture).
    """
    usable = [s for s in sheets if s.points.shape[0] >= options.min_points_per_pose]
    if len(usable) < options.min_poses:
        raise ValueError(f"only {len(usable)} usable board/pattern pairs (need {options.min_poses}): capture "
                         f"the board with the line across it at {options.min_poses} or more distances "
                         "spread over the working range")
    usable.sort(key=lambda s: float(np.median(s.points[:, 2])))
    held = [s for i, s in enumerate(usable) if i % options.holdout_every == 1]
    if len(held) < 1:
        held = [usable[len(usable) // 2]]
    train = [s for s in usable if s not in held]
    warnings: list[str] = []

    def fit_all(sub: list[PoseSheet]):
        P = np.concatenate([s.points for s in sub])
        W = None
        if all(s.weights is not None for s in sub):
            W = np.concatenate([s.weights for s in sub])
        plane = fit_plane(P, W)
        keep = np.abs(P @ plane.normal - plane.offset) < max(options.outlier_mm, 4 * plane.rms_mm)
        P = P[keep]
        W = None if W is None else W[keep]
        plane = fit_plane(P, W)
        cone = fit_cone(P, plane, weights=W)
        uv = np.concatenate([s.uv for s in sub])[keep]
        xy = camera.undistort_points(uv)
        spl = fit_depth_spline(xy, P[:, 2], options, weights=W)
        return plane, cone, spl, P

    plane, cone, spl, _ = fit_all(train)
    errs = {"plane": _errors_on(camera, held, lambda uv: triangulate_surface(camera, uv, plane.surface()))}
    if cone.ok:
        errs["cone"] = _errors_on(camera, held, lambda uv: triangulate_surface(camera, uv, cone.surface()))
    if isinstance(spl, DepthSpline):
        errs["spline"] = _errors_on(camera, held, lambda uv: triangulate_spline(camera, uv, spl))
    rms = {k: _rms(v) for k, v in errs.items()}
    surface_model = "cone" if "cone" in rms and rms["cone"] < (1 - options.cone_min_gain) * rms["plane"] else "plane"
    best_surface = rms[surface_model]
    default = "spline" if "spline" in rms and rms["spline"] < best_surface else "surface"

    plane_all, cone_all, spl_all, P_all = fit_all(usable)
    if not isinstance(spl_all, DepthSpline):
        warnings.append(f"spline calibration unavailable: {spl_all}")
        default = "surface"
    if surface_model == "cone" and not cone_all.ok:
        surface_model = "plane"
        warnings.append(f"cone refit failed ({cone_all.reason}); using the plane")
    z = P_all[:, 2]
    zr = (float(np.min(z)), float(np.max(z)))
    if zr[1] / max(zr[0], 1e-6) < 1.5:
        warnings.append(f"the calibration poses span only {zr[0]:.1f}-{zr[1]:.1f} mm: capture nearer and farther poses")
    return LaserCalibResult(
        plane=plane_all, cone=cone_all if cone_all.ok else None, surface_model=surface_model,
        spline=spl_all if isinstance(spl_all, DepthSpline) else None,
        spline_reason=None if isinstance(spl_all, DepthSpline) else str(spl_all),
        train_poses=[s.name for s in train], heldout_poses=[s.name for s in held],
        heldout_rms_mm=rms, heldout_errors_mm=errs, default_method=default, depth_range_mm=zr,
        n_points=int(P_all.shape[0]), warnings=warnings)
