"""Lens-model fits for the camera stage: the radial-tangential model (``cv2.calibrateCamera``), the
fisheye model (``cv2.fisheye.calibrate``, with endo3d's own least squares where OpenCV cannot
take a view, and its failures in plain words), a board's pose in a calibrated camera
(:func:`board_pose`) and the held-out comparison of the models.

The stage itself is :mod:`endo3d.calib.camera`; conventions there.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

from endo3d.calib.camera_types import CameraCalibOptions
from endo3d.geometry.camera import Camera


# ---------------------------------------------------------------------------------------------- fitting
@dataclass
class _Fit:
    model: str
    camera: Camera | None
    rms: float
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    reason: str | None = None
    notes: list[str] = field(default_factory=list)  # plain sentences on views OpenCV could not use


def _radtan_flags(options: CameraCalibOptions) -> int:
    flags = 0
    if options.fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if options.zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if options.fix_k3:
        flags |= cv2.CALIB_FIX_K3
    return flags


def _camera_or_reason(model: str, K: np.ndarray, D: np.ndarray, size: tuple[int, int],
                      circle: tuple[float, float, float] | None = None,
                      corners: np.ndarray | None = None) -> tuple[Camera | None, str | None]:
    """The fitted camera, or why it is not valid over the image.

    With an image circle and the board corners (M, 2) px it was fitted to, a lens model that folds
    over between the outermost corners and the rim (where nothing was measured: the polynomial is
    extrapolated) is kept with its circle shrunk to where it is one-to-one
    (:func:`_shrunk_circle`); a fold among the corners is a failure.
    """
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(D))):
        return None, f"{model}: the fit diverged (non-finite parameters)"
    try:
        return Camera.from_opencv(model, K, D, size, circle), None
    except ValueError as err:
        if circle is not None and corners is not None:
            cam = _shrunk_circle(model, K, D, size, circle, corners)
            if cam is not None:
                return cam, None
        return None, f"{model}: the fitted camera is not valid over the image ({err})"


def _shrunk_circle(model: str, K: np.ndarray, D: np.ndarray, size: tuple[int, int],
                   circle: tuple[float, float, float], corners: np.ndarray) -> Camera | None:
    """The camera with the largest image circle (same centre, radius at most ``circle``'s) over which
    its lens model is one-to-one, if that circle holds every board corner with a margin; else None."""
    u0, v0, r_max = circle
    c = np.asarray(corners, np.float64).reshape(-1, 2)
    r_need = float(np.max(np.hypot(c[:, 0] - u0, c[:, 1] - v0))) + 2.0  # the corners, and a margin

    def build(r: float) -> Camera | None:
        try:
            return Camera.from_opencv(model, K, D, size, (u0, v0, r))
        except ValueError:
            return None

    if r_need >= r_max or build(r_need) is None:
        return None
    lo, hi = r_need, r_max  # build(lo) works, build(hi) does not
    while hi - lo > 0.5:
        mid = 0.5 * (lo + hi)
        if build(mid) is not None:
            lo = mid
        else:
            hi = mid
    return build(math.floor(lo))


def _fit_radtan(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                options: CameraCalibOptions, circle: tuple[float, float, float] | None = None) -> _Fit:
    K0 = np.eye(3)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, np.finfo(float).eps)
    try:
        rms, K, D, rvecs, tvecs = cv2.calibrateCamera([o.astype(np.float32) for o in obj],
                                                      [p.astype(np.float32) for p in img], size, K0, None,
                                                      flags=_radtan_flags(options), criteria=crit)
    except cv2.error as err:
        return _Fit("radtan", None, float("nan"), [], [], "radtan: " + _cv_explained(err, "radial-tangential"))
    cam, reason = _camera_or_reason("radtan", K, D, size, circle, np.concatenate(img))
    return _Fit("radtan", cam, float(rms), [np.asarray(r, float).ravel() for r in rvecs],
                [np.asarray(t, float).ravel() for t in tvecs], reason)


#: What OpenCV's fisheye calibration says, in plain words: (fragment of its message, explanation).
_CV_FISHEYE_WHY = (
    ("ill-conditioned", "the board's pose in it is ill-conditioned (the board is seen too obliquely or covers too "
                        "little of the image)"),
    ("degenerate", "no first pose of the board could be computed in it (the board is seen nearly edge-on, or "
                   "reaches too near the rim of the image)"),
    ("too few image points can be undistorted", "its first guess of the lens cannot place the corners of a view "
                                                "(corners at or beyond 90 degrees from the lens axis, where its "
                                                "model stops)"),
)


def _cv_explained(err: cv2.error, what: str) -> str:
    """OpenCV's failure as a plain sentence (never its raw text, which names C++ internals)."""
    text = str(err).lower()
    for key, why in _CV_FISHEYE_WHY:
        if key in text:
            return f"OpenCV's {what} calibration stopped: {why}"
    why = ("usually a view whose corners its first guess of the lens cannot undistort" if what == "fisheye"
           else "the views do not fit this lens model")
    return f"OpenCV's {what} calibration stopped on one of its internal checks ({why})"


def _cv_view_index(err: cv2.error) -> int | None:
    """The view OpenCV names in its message ("... for input array 5 ..."), as an index into its input."""
    m = re.search(r"input array (\d+)", str(err))
    return int(m.group(1)) if m else None


def _field_angles_deg(obj: list[np.ndarray], rvecs: list[np.ndarray], tvecs: list[np.ndarray]) -> np.ndarray:
    """Largest field angle (degrees) of the board corners of each view at its pose."""
    out = []
    for o, r, t in zip(obj, rvecs, tvecs):
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            out.append(np.nan)
            continue
        X = o @ _rodrigues(r).T + t
        out.append(float(np.degrees(np.max(np.arctan2(np.hypot(X[:, 0], X[:, 1]), X[:, 2])))))
    return np.array(out)


def _fisheye_project(x: np.ndarray, obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                     jac: bool = False):
    """OpenCV's fisheye projection of board points (N, 3) at a pose, with its Jacobian.

    ``x = (fx, fy, cx, cy, k1, k2, k3, k4)``. The field angle is ``atan2(rho, z)`` as in
    :meth:`Camera.project`, so corners at or beyond 90 degrees project too (OpenCV's own
    ``atan(rho / z)`` folds them back). Returns uv (N, 2) and, with ``jac``, d uv / d x (N, 2, 8)
    and d uv / d (rvec, tvec) (N, 2, 6).
    """
    R, dR = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    X = obj @ R.T + np.asarray(tvec, np.float64).ravel()
    fx, fy, cx, cy, k1, k2, k3, k4 = x
    a, b, z = X[:, 0], X[:, 1], X[:, 2]
    rho2 = a * a + b * b
    rho = np.sqrt(rho2)
    tiny = rho < 1e-12
    rho_s = np.where(tiny, 1.0, rho)
    th = np.arctan2(rho, z)
    t2 = th * th
    poly = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
    thd = th * poly
    # scale from (a, b) to the distorted normalised position; 1/z on the axis (the limit of thd/rho)
    sc = np.where(tiny, 1.0 / np.where(z != 0, z, 1.0), thd / rho_s)
    uv = np.column_stack([fx * a * sc + cx, fy * b * sc + cy])
    if not jac:
        return uv
    n = len(obj)
    Ji = np.zeros((n, 2, 8))
    Ji[:, 0, 0] = a * sc
    Ji[:, 1, 1] = b * sc
    Ji[:, 0, 2] = 1.0
    Ji[:, 1, 3] = 1.0
    powers = th[:, None] ** np.array([3, 5, 7, 9])[None, :]  # d thd / d k
    Ji[:, 0, 4:] = (fx * a / rho_s)[:, None] * powers
    Ji[:, 1, 4:] = (fy * b / rho_s)[:, None] * powers
    # d sc / d X, with d theta / d (a, b, z) = (z a / rho, z b / rho, -rho) / (rho^2 + z^2)
    dthd = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + 9 * k4 * t2)))
    r2 = rho2 + z * z
    dth = np.column_stack([z * a / (rho_s * r2), z * b / (rho_s * r2), -rho / r2])
    dsc = dthd[:, None] * dth / rho_s[:, None]
    dsc[:, 0] -= thd * a / rho_s ** 3
    dsc[:, 1] -= thd * b / rho_s ** 3
    dsc[tiny] = 0.0
    dX = np.empty((n, 2, 3))
    dX[:, 0, :] = fx * a[:, None] * dsc
    dX[:, 1, :] = fy * b[:, None] * dsc
    dX[:, 0, 0] += fx * sc
    dX[:, 1, 1] += fy * sc
    # d X / d rvec: dR (3, 9) holds d R[i, j] / d r_k at [k, 3 i + j]
    dXr = np.einsum("kij,nj->nik", dR.reshape(3, 3, 3), obj)
    Jp = np.empty((n, 2, 6))
    Jp[:, :, :3] = dX @ dXr
    Jp[:, :, 3:] = dX
    return uv, Ji, Jp


def _refine_fisheye(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int], K: np.ndarray,
                    D: np.ndarray, rvecs: list[np.ndarray], tvecs: list[np.ndarray],
                    circle: tuple[float, float, float] | None) -> _Fit | None:
    """endo3d's own fisheye bundle adjustment: OpenCV's model and objective (fx, fy, cx, cy, k1..k4, no
    skew, a pose a view), Levenberg-Marquardt from the given start, corners beyond 90 degrees included.

    Returns None when it does not give a valid camera (e.g. the lens folds over inside the image).
    """
    n = len(obj)
    x0 = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.asarray(D, float).ravel()[:4]]
                        + [np.concatenate([np.asarray(r, float).ravel(), np.asarray(t, float).ravel()])
                           for r, t in zip(rvecs, tvecs)])
    if not np.all(np.isfinite(x0)):
        return None
    sizes = [len(o) for o in obj]
    rows = np.concatenate([[0], np.cumsum(sizes)]) * 2

    def resid(x: np.ndarray) -> np.ndarray:
        out = [(_fisheye_project(x[:8], obj[i], x[8 + 6 * i:11 + 6 * i], x[11 + 6 * i:14 + 6 * i]) - img[i]).ravel()
               for i in range(n)]
        return np.nan_to_num(np.concatenate(out), nan=1e6, posinf=1e6, neginf=-1e6)

    def jac(x: np.ndarray) -> np.ndarray:
        J = np.zeros((rows[-1], 8 + 6 * n))
        for i in range(n):
            _, Ji, Jp = _fisheye_project(x[:8], obj[i], x[8 + 6 * i:11 + 6 * i], x[11 + 6 * i:14 + 6 * i], jac=True)
            J[rows[i]:rows[i + 1], :8] = Ji.reshape(-1, 8)
            J[rows[i]:rows[i + 1], 8 + 6 * i:14 + 6 * i] = Jp.reshape(-1, 6)
        return np.nan_to_num(J)

    try:
        sol = least_squares(resid, x0, jac=jac, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                            max_nfev=200 * (8 + 6 * n))
    except (ValueError, np.linalg.LinAlgError):
        return None
    x = sol.x
    Kf = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
    cam, _ = _camera_or_reason("fisheye", Kf, x[4:8], size, circle, np.concatenate(img))
    if cam is None:
        return None
    r = resid(x)
    return _Fit("fisheye", cam, float(math.sqrt(2.0 * np.mean(r * r))),
                [x[8 + 6 * i:11 + 6 * i].copy() for i in range(n)], [x[11 + 6 * i:14 + 6 * i].copy() for i in range(n)])


@dataclass
class _Start:
    """A first guess of a fisheye lens: equidistant (k = 0) from the image circle or the frame."""

    K: np.ndarray
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    angles_deg: np.ndarray  # largest field angle of each view's corners


def _fisheye_start(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                   circle: tuple[float, float, float] | None) -> _Start | None:
    """The equidistant lens (principal point at the circle's centre or the frame's) whose focal length
    lets every view's board pose explain its corners best, over half-fields of 30-130 degrees across
    the circle's radius (or the half-diagonal). Independent of OpenCV's own first guess, which
    assumes a 180-degree lens across the frame's longer side.
    """
    w, h = size
    if circle is not None:
        cu, cv_, reach = circle
    else:
        cu, cv_, reach = (w - 1) / 2, (h - 1) / 2, 0.5 * math.hypot(w, h)

    def pnp(f: float, o: np.ndarray, uv: np.ndarray) -> float:
        """Squared reprojection error of a view's corners, posed by PnP through the equidistant lens."""
        xd = (uv - [cu, cv_]) / f
        th = np.hypot(xd[:, 0], xd[:, 1])
        ok = th < math.radians(80.0)  # the pinhole coordinates of PnP end at 90 degrees
        if np.count_nonzero(ok) < 6:
            return 1e6 * len(o)
        xy = xd[ok] * (np.tan(th[ok]) / np.where(th[ok] > 1e-12, th[ok], 1.0))[:, None]
        try:
            good, r, t = cv2.solvePnP(o[ok], xy, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            good = False
        if not good:
            return 1e6 * len(o)
        res = _fisheye_project(np.array([f, f, cu, cv_, 0.0, 0.0, 0.0, 0.0]), o, r.ravel(), t.ravel()) - uv
        return float(np.sum(np.nan_to_num(res * res, nan=1e6)))

    def score(f: float) -> float:
        return sum(pnp(f, o, uv) for o, uv in zip(obj, img))

    fs = [reach / math.radians(a) for a in range(30, 131, 10)]
    sse, f = min((score(f), f) for f in fs)
    coarse = f
    for k in (0.92, 0.96, 1.04, 1.08):  # the coarse steps are up to 30 % apart
        cand = score(coarse * k)
        if cand < sse:
            sse, f = cand, coarse * k
    try:
        cam = Camera("fisheye", w, h, f, f, cu, cv_, (0.0, 0.0, 0.0, 0.0), circle)
    except ValueError:
        return None
    poses = [board_pose(cam, o, uv)[:2] for o, uv in zip(obj, img)]
    rvecs = [r for r, _ in poses]
    tvecs = [t for _, t in poses]
    K = np.array([[f, 0.0, cu], [0.0, f, cv_], [0.0, 0.0, 1.0]])
    return _Start(K, rvecs, tvecs, _field_angles_deg(obj, rvecs, tvecs))


def _fit_fisheye(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                 K_guesses: Sequence[np.ndarray | str | None], good_rms: float = float("inf"),
                 names: Sequence[str] | None = None, circle: tuple[float, float, float] | None = None) -> _Fit:
    """cv2.fisheye.calibrate from the initial K's in turn (None: OpenCV's own start; "start": the
    equidistant guess of :func:`_fisheye_start`).

    The first valid fit with an RMS at most ``good_rms`` is taken; otherwise the best valid one. When
    OpenCV stops on a view (it names it, or its first guess cannot place a view's corners), the fit
    is retried without that view (at most a third of the views), whose pose is then found with the
    fitted camera, and all views are refined together by :func:`_refine_fisheye`; the fit's
    ``notes`` say so, naming the view. When OpenCV stops from every start, the equidistant guess is
    refined by :func:`_refine_fisheye` alone.
    """
    base = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    names = list(names) if names is not None else [f"view {i + 1}" for i in range(len(obj))]
    n = len(obj)
    o = [x.reshape(1, -1, 3).astype(np.float64) for x in obj]
    p = [x.reshape(1, -1, 2).astype(np.float64) for x in img]
    reasons: list[str] = []
    answered = [False]  # OpenCV returned a camera from some start (valid or not)
    start: list[_Start | None] = []  # computed once, when needed

    def get_start() -> _Start | None:
        if not start:
            start.append(_fisheye_start(obj, img, size, circle))
        return start[0]

    def widest(active: list[int], limit_deg: float, compute: bool = True) -> tuple[int, float] | None:
        """The active view whose board reaches farthest from the lens axis (by the equidistant start,
        computed now only with ``compute``), if that is at least ``limit_deg``."""
        st = get_start() if compute or start else None
        if st is None:
            return None
        ang = np.full(n, -1.0)
        ang[active] = np.nan_to_num(st.angles_deg[active], nan=-1.0)
        i = int(np.argmax(ang))
        return (i, float(ang[i])) if ang[i] >= limit_deg else None

    def beyond(angle: float) -> str:
        return (f"OpenCV's fisheye calibration cannot use it: its board reaches {angle:.0f} degrees from the lens "
                "axis, and OpenCV's fisheye model stops at 90 degrees")

    def opencv_from(K0: np.ndarray | None) -> _Fit | None:
        flags = base | (cv2.fisheye.CALIB_USE_INTRINSIC_GUESS if K0 is not None else 0)
        active = list(range(n))
        dropped: dict[int, str] = {}
        if start and start[0] is not None:
            # corners clearly beyond 90 degrees (by the equidistant start, a few degrees off): OpenCV's
            # model, on x/z and y/z, folds them back in front of the lens and cannot fit them
            for i in np.nonzero(np.nan_to_num(start[0].angles_deg) >= 95.0)[0][: max(1, n // 3)]:
                if len(active) > 3:
                    dropped[int(i)] = beyond(float(start[0].angles_deg[i]))
                    active.remove(int(i))
        while True:
            K = np.array(K0, np.float64) if K0 is not None else np.zeros((3, 3))
            bad, why, result = None, "", None
            try:
                result = cv2.fisheye.calibrate([o[i] for i in active], [p[i] for i in active], size, K,
                                               np.zeros((4, 1)), flags=flags, criteria=crit)
            except cv2.error as err:
                why = _cv_explained(err, "fisheye")
                idx = _cv_view_index(err)
                bad = active[idx] if idx is not None and 0 <= idx < len(active) else None
            if result is not None:
                cam, reason = _camera_or_reason("fisheye", result[1], result[2], size, circle,
                                                np.concatenate([img[i] for i in active]))
                answered[0] = True
                if cam is not None:
                    break
                why = reason.removeprefix("fisheye: ")
            if bad is None:  # OpenCV names no view (or diverged): the one reaching farthest from the axis
                # (a diverged fit of an ordinary lens does not pay for the start, unless it has a circle)
                wide = widest(active, 80.0, compute=result is None or circle is not None)
                if wide is not None:
                    bad, why = wide[0], beyond(wide[1])
            if bad is None or len(dropped) + 1 > max(1, n // 3) or len(active) - 1 < 3:
                reasons.append(why)
                return None
            dropped[bad] = why
            active.remove(bad)
        rms, K, D, rvecs, tvecs = result
        rv = dict(zip(active, (np.asarray(r, float).ravel() for r in rvecs)))
        tv = dict(zip(active, (np.asarray(t, float).ravel() for t in tvecs)))
        if not dropped:
            return _Fit("fisheye", cam, float(rms), [rv[i] for i in range(n)], [tv[i] for i in range(n)])
        for i in dropped:  # the left-out view's pose with the fitted camera, then all views together
            rv[i], tv[i], _ = board_pose(cam, obj[i], img[i])
        rl, tl = [rv[i] for i in range(n)], [tv[i] for i in range(n)]
        fit = _refine_fisheye(obj, img, size, K, D, rl, tl, circle)
        then = "then with it by endo3d's own least squares"
        if fit is None:
            sse = sum(_view_rms(cam, obj[i], img[i], rl[i], tl[i])[0] ** 2 * len(obj[i]) for i in range(n))
            fit = _Fit("fisheye", cam, float(math.sqrt(sse / sum(len(x) for x in obj))), rl, tl)
            then = "and its board pose found afterwards"
        fit.notes = [f"{names[i]}: {why}; the camera was fitted without it first, {then} (if it is refused, "
                     "retake it with the board tilted less and nearer the middle of the image)"
                     for i, why in dropped.items()]
        return fit

    best: _Fit | None = None
    tried_start = False
    for K0 in K_guesses:
        if isinstance(K0, str):
            tried_start = True
            st = get_start()
            if st is None:
                continue
            K0 = st.K
        fit = opencv_from(K0)
        if fit is not None and (best is None or fit.rms < best.rms):
            best = fit
        if best is not None and best.rms <= good_rms:
            break
    if best is None and not answered[0]:
        # OpenCV stopped from every start: from the equidistant guess, then by endo3d's own fit alone
        st = get_start()
        if st is not None and not tried_start:
            best = opencv_from(st.K)
        if best is None and st is not None:
            best = _refine_fisheye(obj, img, size, st.K, np.zeros(4), st.rvecs, st.tvecs, circle)
            if best is not None:
                whys = dict.fromkeys(r.removeprefix("OpenCV's fisheye calibration stopped: ") for r in reasons)
                best.notes = ["OpenCV's fisheye calibration could not start from any first guess of the lens ("
                              + "; ".join(whys) + "): endo3d fitted the same model by its own least squares, "
                              "from an equidistant lens matched to the image" + (" circle" if circle else "")]
    if best is None:
        return _Fit("fisheye", None, float("nan"), [], [], "fisheye: " + "; ".join(dict.fromkeys(reasons)))
    return best


def _fit(model: str, obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
         options: CameraCalibOptions, radtan: _Fit | None = None, names: Sequence[str] | None = None,
         circle: tuple[float, float, float] | None = None) -> _Fit:
    if model == "radtan":
        return _fit_radtan(obj, img, size, options, circle)
    w, h = size
    guesses: list[np.ndarray | str | None] = []
    if circle is not None:
        # the lens images a disc: a first guess matched to it (OpenCV's own assumes 180 degrees
        # across the frame's longer side, and a pinhole guess does not place wide views at all)
        guesses.append("start")
    if radtan is not None and radtan.camera is not None:
        guesses.append(radtan.camera.K)
    elif radtan is None:
        rt = _fit_radtan(obj, img, size, CameraCalibOptions(models=("radtan",), fix_k3=True), circle)
        if rt.camera is not None:
            guesses.append(rt.camera.K)
    try:
        K2 = cv2.initCameraMatrix2D([o.astype(np.float32) for o in obj], [q.astype(np.float32) for q in img], size)
        if np.all(np.isfinite(K2)) and K2[0, 0] > 0:
            guesses.append(np.array([[K2[0, 0], 0, (w - 1) / 2], [0, K2[1, 1], (h - 1) / 2], [0, 0, 1.0]]))
    except cv2.error:
        pass
    guesses.append(None)
    good = 1.2 * radtan.rms if radtan is not None and radtan.camera is not None else float("inf")
    if circle is not None:
        # every start, the best kept: wide circular views have poor local minima, and the radtan fit
        # is no yardstick there
        good = -float("inf")
    return _fit_fisheye(obj, img, size, guesses, good, names, circle)


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def _project(camera: Camera, obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    X = obj @ _rodrigues(rvec).T + np.asarray(tvec).ravel()
    uv, _ = camera.project(X)
    return uv


def board_pose(camera: Camera, object_points: np.ndarray,
               image_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose of the board seen by a calibrated camera (any model), by PnP then pixel refinement.

    Parameters
    ----------
    camera : Camera
    object_points : (N, 3) float64, mm, board frame (z = 0)
    image_points : (N, 2) float64, px

    Returns
    -------
    rvec : (3,) float64
        ``R_cam_from_board`` as a rotation vector, radians.
    tvec : (3,) float64, mm
        ``t_cam_from_board``.
    rms_px : float
        Reprojection RMS of the corners, px (NaN when no pose could be found).

    Examples
    --------
    >>> import numpy as np
    >>> from endo3d.geometry.camera import Camera
    >>> from endo3d.io.board import Board
    >>> cam = Camera("fisheye", 640, 480, 300.0, 300.0, 319.5, 239.5, (0.02, -0.01, 0.0, 0.0))
    >>> obj = Board(type="chessboard", inner_corners=(9, 6), square_mm=2.0).corner_points_mm()
    >>> uv = _project(cam, obj, np.array([0.2, -0.1, 0.05]), np.array([-10.0, -6.0, 30.0]))
    >>> r, t, rms = board_pose(cam, obj, uv)
    >>> bool(np.allclose(t, [-10.0, -6.0, 30.0], atol=1e-6)), rms < 1e-6
    (True, True)
    """
    obj = np.asarray(object_points, np.float64).reshape(-1, 3)
    uv = np.asarray(image_points, np.float64).reshape(-1, 2)
    xy = camera.undistort_points(uv)
    good = np.all(np.isfinite(xy), axis=1)
    if np.count_nonzero(good) < 4:
        return np.full(3, np.nan), np.full(3, np.nan), float("nan")
    flags = cv2.SOLVEPNP_IPPE if np.allclose(obj[:, 2], 0.0) else cv2.SOLVEPNP_ITERATIVE
    try:
        ok, rvec, tvec = cv2.solvePnP(obj[good], xy[good], np.eye(3), None, flags=flags)
    except cv2.error:
        ok = False
    if not ok:
        return np.full(3, np.nan), np.full(3, np.nan), float("nan")
    x0 = np.concatenate([rvec.ravel(), tvec.ravel()])

    def resid(x: np.ndarray) -> np.ndarray:
        r = _project(camera, obj, x[:3], x[3:]) - uv
        return np.nan_to_num(r, nan=1e3).ravel()

    sol = least_squares(resid, x0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    x = sol.x if np.all(np.isfinite(sol.x)) else x0
    r = _project(camera, obj, x[:3], x[3:]) - uv
    return x[:3].copy(), x[3:].copy(), float(np.sqrt(np.nanmean(np.sum(r * r, axis=1))))


def _view_rms(camera: Camera, obj: np.ndarray, uv: np.ndarray, rvec: np.ndarray,
              tvec: np.ndarray) -> tuple[float, np.ndarray]:
    res = uv - _project(camera, obj, rvec, tvec)
    d2 = np.sum(res * res, axis=1)
    rms = float(np.sqrt(np.mean(d2))) if np.all(np.isfinite(d2)) else float("inf")
    return rms, res


def _folds(n: int, k: int) -> list[np.ndarray]:
    k = min(k, n)
    idx = np.arange(n)
    return [idx[idx % k == f] for f in range(k)]


def _heldout(models: Sequence[str], obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
             options: CameraCalibOptions, names: Sequence[str] | None = None,
             circle: tuple[float, float, float] | None = None) -> tuple[dict[str, float], dict[str, str]]:
    """Held-out reprojection RMS of each model, k-fold over the views.

    For each fold the intrinsics are fitted on the other views; each held-out view gets its own pose
    (PnP on the undistorted corners, refined in pixels) and its corners' residuals are pooled.
    Returns (RMS by model, failure reason by model).
    """
    sse = {m: 0.0 for m in models}
    npts = {m: 0 for m in models}
    failed: dict[str, list[str]] = {m: [] for m in models}
    folds = _folds(len(obj), options.folds)
    for test in folds:
        train = np.setdiff1d(np.arange(len(obj)), test)
        o_tr = [obj[i] for i in train]
        p_tr = [img[i] for i in train]
        n_tr = [names[i] for i in train] if names is not None else None
        radtan = _fit("radtan", o_tr, p_tr, size, options, circle=circle)
        fits = {"radtan": radtan}
        if "fisheye" in models:
            fits["fisheye"] = _fit("fisheye", o_tr, p_tr, size, options, radtan=radtan, names=n_tr, circle=circle)
        for m in models:
            fit = fits[m]
            if fit.camera is None:
                failed[m].append(fit.reason or f"{m}: the fit failed")
                continue
            for i in test:
                _, _, rms = board_pose(fit.camera, obj[i], img[i])
                rms = rms if math.isfinite(rms) else 1e3
                sse[m] += rms * rms * len(obj[i])
                npts[m] += len(obj[i])
    out: dict[str, float] = {}
    why: dict[str, str] = {}
    for m in models:
        if len(failed[m]) > len(folds) // 2 or npts[m] == 0:
            why[m] = (f"{failed[m][0]} (in {len(failed[m])} of {len(folds)} cross-validation folds)"
                      if failed[m] else f"{m}: no held-out view could be evaluated")
            continue
        out[m] = float(math.sqrt(sse[m] / npts[m]))
    return out, why
