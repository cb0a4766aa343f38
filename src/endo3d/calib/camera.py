"""Camera calibration from views of a chessboard or ChArUco board (issue 3, part 1).

The stage takes white-light views of the calibration board (``calib/camera/*.png``), finds the board
in each, rejects the views that would spoil the fit (board not found, blurred, too few corners,
outlier residuals) with a reason each, fits every candidate lens model with OpenCV
(``cv2.calibrateCamera`` for ``"radtan"``, ``cv2.fisheye.calibrate`` for ``"fisheye"``), picks the
model by its **held-out** reprojection error (k-fold over the views: a model that only fits the views
it was fitted on loses) and refits the chosen one on all the accepted views.

A lens with an image circle (a circular fisheye, black outside a disc inside the frame) is
recognised from the views (:func:`endo3d.calib.circle.find_image_circle`): the lens model is then
checked for fold-over inside the circle, the coverage and reach warnings look inside it, and the
fisheye fit starts from a lens matched to it. Views OpenCV's fisheye calibration cannot take
(boards beyond 90 degrees from the axis, or a view it stops on) are left out of OpenCV's fit and
brought back by endo3d's own least squares on the same model; OpenCV's failures are said in plain
words, naming the view's file, never in OpenCV's own text.

Conventions (``docs/conventions.md``): pixels (u, v) = (column, row), (0, 0) the centre of the top-left
pixel; millimetres; board poses ``X_cam = R_cam_from_board @ X_board + t_cam_from_board`` given as
OpenCV rotation vectors. Board frame (``docs/formats.md``): origin at the top-left outer corner of the
squares, x along a row, y down, z into the board.

Examples
--------
A synthetic check of the whole chain on exact corners (no images needed):

>>> import numpy as np
>>> from endo3d.geometry.camera import Camera
>>> from endo3d.io.board import Board
>>> cam = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.2, 0.05, 0.0, 0.0, 0.0))
>>> board = Board(type="chessboard", inner_corners=(9, 6), square_mm=5.0)
>>> dets = synthetic_detections(cam, board, n_views=8, seed=1)
>>> res = calibrate_detections(dets, board, (640, 480), CameraCalibOptions(models=("radtan",)))
>>> res.model, len(res.accepted), res.rms_px < 1e-3
('radtan', 8, True)
>>> bool(abs(res.camera.fx - 500.0) < 0.01)
True
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from scipy.optimize import least_squares

from endo3d.calib.camera_types import (
    CAPTURE_ADVICE,
    BoardDetection,
    CameraCalibError,
    CameraCalibOptions,
    CameraCalibResult,
)
from endo3d.calib.circle import find_image_circle
from endo3d.calib.detection import detect_board, image_sharpness, load_camera_views
from endo3d.calib.lens import _Fit, _fit, _heldout, _project, _rodrigues, _view_rms, board_pose
from endo3d.geometry.camera import Camera
from endo3d.io.board import Board, load_board
from endo3d.io.errors import InputError

__all__ = [
    "BoardDetection",
    "CameraCalibError",
    "CameraCalibOptions",
    "CameraCalibResult",
    "board_pose",
    "calibrate_camera",
    "calibrate_camera_folder",
    "calibrate_detections",
    "detect_board",
    "coverage_cells",
    "image_sharpness",
    "imaged_cells",
    "load_camera_views",
    "reprojection_difference",
    "synthetic_detections",
]

# ---------------------------------------------------------------------------------------------- the stage
def _category(reason: str) -> str:
    return reason.split(" (")[0].split(":")[0].strip()


def _too_few(n_ok: int, n_total: int, rejected: list[tuple[str, str]], board: Board,
             options: CameraCalibOptions) -> CameraCalibError:
    counts = Counter(_category(r) for _, r in rejected)
    why = ", ".join(f"{c} in {k}" for c, k in counts.most_common())
    what = "of the whole board" if board.type == "chessboard" else "of the board"
    return CameraCalibError(
        f"only {n_ok} usable view{'s' if n_ok != 1 else ''} of {n_total}" + (f" ({why})" if why else "")
        + ": " + CAPTURE_ADVICE.format(n=options.min_views).replace("of the whole board", what))


_CELL_NAMES_3 = (("top-left", "top", "top-right"), ("left", "centre", "right"),
                 ("bottom-left", "bottom", "bottom-right"))


def _cell_name(r: int, c: int, g: int) -> str:
    if g == 3:
        return _CELL_NAMES_3[r][c]
    return f"cell (row {r + 1}, column {c + 1}) of a {g}x{g} grid"


def coverage_cells(points: Sequence[np.ndarray], image_size: tuple[int, int], grid: int = 3) -> np.ndarray:
    """Number of corners in each cell of a ``grid`` x ``grid`` split of the image, (grid, grid) int.

    Examples
    --------
    >>> import numpy as np
    >>> coverage_cells([np.array([[10.0, 10.0], [630.0, 470.0]])], (640, 480)).tolist()
    [[1, 0, 0], [0, 0, 0], [0, 0, 1]]
    """
    w, h = image_size
    counts = np.zeros((grid, grid), np.int64)
    for uv in points:
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        c = np.clip(((uv[:, 0] + 0.5) / w * grid).astype(int), 0, grid - 1)
        r = np.clip(((uv[:, 1] + 0.5) / h * grid).astype(int), 0, grid - 1)
        np.add.at(counts, (r, c), 1)
    return counts


def imaged_cells(image_size: tuple[int, int], grid: int = 3, circle: tuple[float, float, float] | None = None,
                 min_share: float = 0.25) -> np.ndarray:
    """Which cells of a ``grid`` x ``grid`` split of the image hold image, (grid, grid) bool.

    Every cell without an image circle; with one (u, v, radius px), the cells of which at least
    ``min_share`` of the area lies inside it (the rest images nothing: no board corner can be seen
    there, so no warning asks for one).

    Examples
    --------
    >>> imaged_cells((900, 900), 3, (449.5, 449.5, 300.0)).astype(int).tolist()
    [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    """
    w, h = image_size
    if circle is None:
        return np.ones((grid, grid), bool)
    u0, v0, rad = circle
    k = 32  # samples a side of a cell
    out = np.zeros((grid, grid), bool)
    for r in range(grid):
        for c in range(grid):
            us = (c + (np.arange(k) + 0.5) / k) * w / grid - 0.5
            vs = (r + (np.arange(k) + 0.5) / k) * h / grid - 0.5
            U, V = np.meshgrid(us, vs)
            out[r, c] = np.mean(np.hypot(U - u0, V - v0) <= rad) >= min_share
    return out


_RIM_DIRECTIONS = (("right", 0), ("bottom-right", 45), ("bottom", 90), ("bottom-left", 135), ("left", 180),
                   ("top-left", 225), ("top", 270), ("top-right", 315))


def _rim_points(image_size: tuple[int, int], circle: tuple[float, float, float]) -> list[tuple[str, np.ndarray]]:
    """The farthest imaged point from the circle's centre in eight directions (v down): on the rim, or
    where the frame cuts the circle off before it."""
    w, h = image_size
    u0, v0, rad = circle
    out = []
    for label, deg in _RIM_DIRECTIONS:
        d = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        reach = rad
        for k in range(2):  # distance along d to the frame's edges
            if d[k] > 1e-12:
                reach = min(reach, ((w, h)[k] - 0.5 - (u0, v0)[k]) / d[k])
            elif d[k] < -1e-12:
                reach = min(reach, (-0.5 - (u0, v0)[k]) / d[k])
        if reach > 0:
            out.append((label, np.array([u0, v0]) + reach * d))
    return out


def _join(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _capture_warnings(image_points: dict[str, np.ndarray], object_points: dict[str, np.ndarray],
                      poses: dict[str, tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int],
                      options: CameraCalibOptions, circle: tuple[float, float, float] | None = None) -> list[str]:
    out = []
    g = options.coverage_grid
    counts = coverage_cells(list(image_points.values()), image_size, g)
    imaged = imaged_cells(image_size, g, circle, options.coverage_inside_share)
    empty = [_cell_name(r, c, g) for r in range(g) for c in range(g) if counts[r, c] == 0 and imaged[r, c]]
    if empty:
        where = "of the image" if circle is None else "of the image circle"
        out.append(f"no board corners in the {_join(empty)} {where}: add views there "
                   "(the lens model is extrapolated where no corner was seen)")
    pts = np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in image_points.values()])
    w, h = image_size
    far = []
    if circle is None:
        reach = options.corner_reach * 0.5 * math.hypot(w, h)
        ends = [("top-left", np.array([-0.5, -0.5])), ("top-right", np.array([w - 0.5, -0.5])),
                ("bottom-left", np.array([-0.5, h - 0.5])), ("bottom-right", np.array([w - 0.5, h - 0.5]))]
    else:  # the image ends at the circle's rim: the frame's corners image nothing
        reach = options.corner_reach * circle[2]
        ends = _rim_points(image_size, circle)
    for label, c in ends:
        dmin = float(np.min(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])))
        if dmin > reach:
            far.append(f"{label} ({dmin:.0f} px)")
    if far and circle is None:
        out.append(f"the nearest board corners are far from the image corners {_join(far)}: the lens model is "
                   "extrapolated there; add views with the board reaching into the corners of the image")
    elif far:
        out.append(f"the nearest board corners are far from the rim of the image circle at the {_join(far)}: the "
                   "lens model is extrapolated there; add views with the board reaching toward the rim")
    dists, tilts = [], []
    for name, (rvec, tvec) in poses.items():
        R = _rodrigues(rvec)
        centre = R @ object_points[name].mean(axis=0) + tvec
        dists.append(float(np.linalg.norm(centre)))
        cosang = abs(float(R[:, 2] @ centre)) / max(float(np.linalg.norm(centre)), 1e-12)
        tilts.append(math.degrees(math.acos(min(1.0, cosang))))
    if dists:
        lo, hi = min(dists), max(dists)
        if hi < options.min_depth_ratio * lo:
            out.append(f"the board distances span only {lo:.3g}-{hi:.3g} mm (a factor {hi / lo:.2f}): add views nearer "
                       f"and farther, over the working range (a factor {options.min_depth_ratio:g} or more)")
        if max(tilts) < options.min_tilt_deg:
            out.append(f"every board faces the camera (tilt at most {max(tilts):.0f} degrees): tilt the board by "
                       "20-45 degrees in some views (the focal length is poorly determined otherwise)")
    return out


def calibrate_detections(detections: Sequence[tuple[str, BoardDetection]], board: Board, image_size: tuple[int, int],
                         options: CameraCalibOptions = CameraCalibOptions(),
                         image_circle: tuple[float, float, float] | None = None) -> CameraCalibResult:
    """Calibrate the camera from board detections (the second half of :func:`calibrate_camera`).

    Parameters
    ----------
    detections : list of (name, BoardDetection)
        One per view, in order; failed detections are reported as rejected.
    board : Board
    image_size : (width, height)
    options : CameraCalibOptions
    image_circle : (u, v, radius) px, optional
        The lens's image circle (:func:`endo3d.calib.circle.find_image_circle`): the camera is then
        checked for fold-over inside it only, the fisheye fit starts from a lens matched to it, and
        the coverage and reach warnings look inside it.

    Returns
    -------
    CameraCalibResult

    Raises
    ------
    CameraCalibError (an InputError)
        Fewer than ``options.min_views`` usable views (the message says what to capture), or no
        candidate model could be fitted (the message gives each model's reason).
    """
    size = (int(image_size[0]), int(image_size[1]))
    items = list(detections)
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise InputError(f"views: names must be unique, got {len(names) - len(set(names))} repeated")
    det_map = dict(items)
    rejected: list[tuple[str, str]] = []
    found = [(n, d) for n, d in items if d.ok]
    # set-relative blur: boards that were found, then views where none was found but that look blurred
    widths = [d.edge_width_px for _, d in found if math.isfinite(d.edge_width_px)]
    if widths:
        med = float(np.median(widths))
        limit = max(options.blur_min_px, options.blur_rel * med)
        keep = []
        for n, d in found:
            if math.isfinite(d.edge_width_px) and d.edge_width_px > limit:
                rejected.append((n, f"blurred (edge width {d.edge_width_px:.1f} px > {options.blur_rel:g} x the "
                                    f"median {med:.1f} px of the views)"))
            else:
                keep.append((n, d))
        found = keep
    img_w = [d.image_edge_width_px for _, d in found if math.isfinite(d.image_edge_width_px)]
    img_detail = [d.fine_detail for _, d in found if math.isfinite(d.fine_detail)]
    med_w = float(np.median(img_w)) if img_w else float("nan")
    med_detail = float(np.median(img_detail)) if img_detail else float("nan")
    found_names = {n for n, _ in found}
    for n, d in items:
        if d.ok:
            continue
        reason = d.reason or "board not found"
        if (reason == "board not found" and math.isfinite(med_w) and math.isfinite(d.image_edge_width_px)
                and d.image_edge_width_px > max(options.blur_min_px, options.blur_rel * med_w)
                and math.isfinite(d.fine_detail) and d.fine_detail < 0.1 * med_detail):
            reason = (f"blurred (edge width {d.image_edge_width_px:.1f} px, the sharp views have {med_w:.1f} px): "
                      "the board could not be found")
        rejected.append((n, reason))
    current = [n for n in names if n in found_names]
    if len(current) < options.min_views:
        raise _too_few(len(current), len(items), rejected, board, options)

    def arrays(sel: list[str]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        return [det_map[n].object_points for n in sel], [det_map[n].image_points for n in sel]

    circle = None if image_circle is None else tuple(float(x) for x in image_circle)
    failures: dict[str, str] = {}
    fits: dict[str, _Fit] = {}
    fitted_on: list[str] = []
    notes: dict[str, None] = {}  # what OpenCV could not use, in plain words (kept in order, once each)
    for _round in range(options.max_outlier_rounds + 1):
        obj, img = arrays(current)
        fits = _fit_all(options.models, obj, img, size, options, current, circle)
        fitted_on = list(current)
        valid = [f for f in fits.values() if f.camera is not None]
        if not valid:
            raise CameraCalibError("the camera could not be calibrated: "
                                   + "; ".join(f.reason or f"{f.model}: fit failed" for f in fits.values()))
        best = min(valid, key=lambda f: f.rms)
        notes.update(dict.fromkeys(best.notes))
        rms = np.array([_view_rms(best.camera, obj[i], img[i], best.rvecs[i], best.tvecs[i])[0]
                        for i in range(len(current))])
        med = float(np.median(rms))
        bad = [i for i in range(len(current))
               if rms[i] > options.outlier_factor * med and rms[i] > options.outlier_min_px]
        if not bad or _round == options.max_outlier_rounds:
            break
        for i in bad:
            if math.isfinite(rms[i]):
                rejected.append((current[i], f"outlier residuals (RMS {rms[i]:.2f} px > {options.outlier_factor:g} x "
                                             f"the median {med:.2f} px of the views)"))
            else:
                rejected.append((current[i], "outlier residuals (the fitted lens does not reach some of its corners): "
                                             "retake it with the board nearer the middle of the image"))
        current = [n for i, n in enumerate(current) if i not in set(bad)]
        if len(current) < options.min_views:
            raise _too_few(len(current), len(items), rejected, board, options)

    obj, img = arrays(current)
    heldout: dict[str, float] = {}
    if len(options.models) > 1:
        heldout, why = _heldout(options.models, obj, img, size, options, current, circle)
        failures.update(why)
        order = sorted(heldout, key=lambda m: heldout[m])
    else:
        order = list(options.models)
    final: _Fit | None = None
    if fitted_on != current:
        fits = _fit_all(options.models, obj, img, size, options, current, circle)
    for m in order:
        f = fits[m]
        if f.camera is None:
            failures[m] = f.reason or f"{m}: the fit failed"
            continue
        final = f
        break
    for m in options.models:
        if fits[m].camera is None and m not in failures:
            failures[m] = fits[m].reason or f"{m}: the fit failed"
    if final is None:
        raise CameraCalibError("the camera could not be calibrated: " + "; ".join(failures.values()))
    cam = final.camera
    per_view, residuals, poses, ips, ops, idss = {}, {}, {}, {}, {}, {}
    sse, npts = 0.0, 0
    for i, n in enumerate(current):
        r, res = _view_rms(cam, obj[i], img[i], final.rvecs[i], final.tvecs[i])
        per_view[n] = r
        residuals[n] = res
        poses[n] = (final.rvecs[i].copy(), final.tvecs[i].copy())
        ips[n] = img[i]
        ops[n] = obj[i]
        idss[n] = det_map[n].ids
        sse += float(np.sum(res * res))
        npts += len(res)
    warnings = _capture_warnings(ips, ops, poses, size, options, circle)
    if circle is not None and cam.circle is not None and cam.circle[2] < circle[2] - 0.5:
        lim = float(np.degrees(np.max(np.arccos(np.clip(cam.unproject(
            np.array([[cam.circle[0] + cam.circle[2] * math.cos(a), cam.circle[1] + cam.circle[2] * math.sin(a)]
                      for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)]))[:, 2], -1, 1)))))
        warnings.append(f"the fitted lens model is one-to-one only out to {cam.circle[2]:.0f} px from the centre of "
                        f"the {circle[2]:.0f} px image circle (about {lim:.0f} degrees from the lens axis): beyond, "
                        "where no board corner was seen, its polynomial folds over and the image is not used; add "
                        "views with the board reaching toward the rim")
    if final.model == "fisheye":
        notes.update(dict.fromkeys(final.notes))
        warnings += list(notes)
    if final.model == "fisheye" and options.fix_aspect_ratio:
        warnings.append("fix_aspect_ratio: OpenCV's fisheye calibration cannot fix the aspect ratio; fx and fy were "
                        "fitted separately")
    med_width = np.median([det_map[n].edge_width_px for n in current])
    if math.isfinite(med_width) and med_width > 2 * options.blur_min_px:
        warnings.append(f"the views are soft (median edge width {med_width:.1f} px): focus on the board or add light")
    order_rejected = {n: i for i, n in enumerate(names)}
    rejected.sort(key=lambda nr: order_rejected[nr[0]])
    return CameraCalibResult(
        camera=cam, model=final.model, rms_px=float(math.sqrt(sse / max(npts, 1))), per_view_rms_px=per_view,
        heldout_rms_px=heldout, model_failures=failures, rejected=rejected, accepted=current, poses=poses,
        image_points=ips, object_points=ops, ids=idss, residuals=residuals, detections=det_map,
        warnings=warnings, image_size=size, board=board, options=options, image_circle=circle)


def _fit_all(models: Sequence[str], obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
             options: CameraCalibOptions, names: Sequence[str] | None = None,
             circle: tuple[float, float, float] | None = None) -> dict[str, _Fit]:
    radtan = _fit("radtan", obj, img, size, options, circle=circle)
    out = {}
    for m in models:
        out[m] = radtan if m == "radtan" else _fit(m, obj, img, size, options, radtan=radtan, names=names,
                                                   circle=circle)
    return out


def calibrate_camera(views: Sequence[tuple[str, np.ndarray]], board: Board,
                     options: CameraCalibOptions = CameraCalibOptions()) -> CameraCalibResult:
    """Calibrate the camera from views of the board.

    Parameters
    ----------
    views : list of (name, image)
        The views, e.g. from :func:`load_camera_views`; images (H, W) or (H, W, 3), uint8 or uint16,
        all of one size.
    board : Board
        The target (``calib/board.json``).
    options : CameraCalibOptions

    Returns
    -------
    CameraCalibResult
        The camera of the model with the lowest held-out reprojection error, refitted on all the
        accepted views; every rejected view with its reason; warnings on the capture; the image
        circle when the lens images a disc smaller than the frame (found in the views themselves).

    Raises
    ------
    InputError
        Views of different sizes (naming the view), or (:class:`CameraCalibError`) fewer than
        ``options.min_views`` usable views, with what to capture.
    """
    views = list(views)
    if not views:
        raise CameraCalibError("no views: " + CAPTURE_ADVICE.format(n=options.min_views))
    size = None
    dets = []
    for name, image in views:
        arr = np.asarray(image)
        s = (int(arr.shape[1]), int(arr.shape[0])) if arr.ndim >= 2 else (0, 0)
        if size is None:
            size = s
        elif s != size:
            raise InputError(f"{name}: image is {s[0]}x{s[1]}, the other views are {size[0]}x{size[1]} "
                             "(all views must come from the same camera mode)")
        dets.append((name, detect_board(arr, board, options)))
    circle = find_image_circle([np.asarray(im) for _, im in views]) if options.find_circle else None
    return calibrate_detections(dets, board, size, options, circle)


def calibrate_camera_folder(folder: str | Path, options: CameraCalibOptions = CameraCalibOptions(),
                            board: Board | None = None) -> CameraCalibResult:
    """:func:`calibrate_camera` on a folder of views (``SET/calib/camera``).

    The board is read from ``board.json`` in the folder itself (``calib/camera_charuco/``) or in its
    parent (``calib/``) unless given.
    """
    folder = Path(folder)
    if board is None:
        for cand in (folder / "board.json", folder.parent / "board.json"):
            if cand.is_file():
                board = load_board(cand)
                break
        else:
            raise InputError(f"{folder}: no board.json beside the views or in {folder.parent} "
                             "(it describes the calibration target)")
    return calibrate_camera(load_camera_views(folder), board, options)


# ---------------------------------------------------------------------------------------------- checks
def reprojection_difference(a: Camera, b: Camera, step_px: float = 4.0, within: np.ndarray | None = None,
                            align_rotation: bool = False) -> tuple[float, float, np.ndarray]:
    """How far apart two cameras put the same rays, over the image of ``a``.

    A grid of pixels of ``a`` (every ``step_px``, borders included) is unprojected by ``a`` and
    projected by ``b``.

    Parameters
    ----------
    a, b : Camera
    step_px : float
        Grid spacing, px.
    within : (M, 2) float64, optional
        Pixels (e.g. all the detected corners): only the grid points inside their convex hull count,
        i.e. where the lens model was measured rather than extrapolated.
    align_rotation : bool
        Rotate the rays of ``a`` by the best-fitting rotation before projecting them with ``b``.
        What remains is the difference no rigid rotation of the camera frame explains; a rotation
        (e.g. a principal point traded against the board poses, a poorly determined pair) changes
        no distance measured with a projector calibrated against the same camera.

    Returns
    -------
    max_px, mean_px : float
        Largest and mean distance (px) over the grid points both cameras see.
    diff : (rows, cols) float64
        The distance at each grid point (NaN where one camera does not see, or outside ``within``).

    Examples
    --------
    >>> from endo3d.geometry.camera import Camera
    >>> a = Camera("radtan", 640, 480, 500.0, 500.0, 320.0, 240.0, (-0.2, 0.05, 0.0, 0.0, 0.0))
    >>> b = Camera("radtan", 640, 480, 500.0, 500.0, 320.5, 240.0, (-0.2, 0.05, 0.0, 0.0, 0.0))
    >>> mx, mean, _ = reprojection_difference(a, b)
    >>> round(mx, 6), round(mean, 6)
    (0.5, 0.5)
    """
    us = np.unique(np.append(np.arange(-0.5, a.width - 0.5, step_px), a.width - 0.5))
    vs = np.unique(np.append(np.arange(-0.5, a.height - 0.5, step_px), a.height - 0.5))
    U, V = np.meshgrid(us, vs)
    uv = np.column_stack([U.ravel(), V.ravel()])
    rays = a.unproject(uv)
    uv2, ok = b.project(rays)
    if align_rotation and np.count_nonzero(ok) >= 3:
        sel = np.nonzero(ok)[0][:: max(1, int(np.count_nonzero(ok) // 4000))]

        def resid(x: np.ndarray) -> np.ndarray:
            q, _ = b.project(rays[sel] @ _rodrigues(x).T)
            return np.nan_to_num(q - uv[sel], nan=1e3).ravel()

        x = least_squares(resid, np.zeros(3), method="lm", x_scale=1e-3).x
        uv2, ok = b.project(rays @ _rodrigues(x).T)
    d = np.linalg.norm(uv2 - uv, axis=1)
    d[~ok] = np.nan
    if within is not None:
        hull = cv2.convexHull(np.asarray(within, np.float32).reshape(-1, 1, 2)).reshape(-1, 2).astype(np.float64)
        # a convex polygon (OpenCV returns it in one orientation): inside = same side of every edge
        e = np.roll(hull, -1, axis=0) - hull
        cross = (e[None, :, 0] * (uv[:, None, 1] - hull[None, :, 1])
                 - e[None, :, 1] * (uv[:, None, 0] - hull[None, :, 0]))
        inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
        d[~inside] = np.nan
    d = d.reshape(U.shape)
    if not np.any(np.isfinite(d)):
        return float("nan"), float("nan"), d
    return float(np.nanmax(d)), float(np.nanmean(d)), d


def synthetic_detections(camera: Camera, board: Board, n_views: int = 10, seed: int = 0, noise_px: float = 0.0,
                         max_tilt_deg: float = 40.0, region: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0),
                         span: tuple[float, float] = (0.3, 0.7)) -> list[tuple[str, BoardDetection]]:
    """Exact (or noisy) board detections of random views, for tests and examples (no images).

    Parameters
    ----------
    camera : Camera
    board : Board
    n_views : int
    seed : int
    noise_px : float
        Standard deviation of the Gaussian noise added to each coordinate, px.
    max_tilt_deg : float
        Largest tilt of a board from facing the camera.
    region : (u0, v0, u1, v1)
        Part of the image the boards must stay in, as fractions of its width and height; the board
        centres are spread over a 3 x 3 grid of it.
    span : (min, max)
        Board width as a fraction of the region's width.

    Returns
    -------
    list of (name, BoardDetection)
        Names "00", "01", ...; every board wholly inside the region.
    """
    rng = np.random.default_rng(seed)
    obj = board.corner_points_mm()
    bw, bh = board.size_mm
    centre = np.array([bw / 2, bh / 2, 0.0])
    u0, v0, u1, v1 = (region[0] * camera.width, region[1] * camera.height, region[2] * camera.width,
                      region[3] * camera.height)
    out = []
    tries = 0
    while len(out) < n_views and tries < 1000 * n_views:
        tries += 1
        k = len(out)
        gx = (k % 3 + rng.uniform(0.2, 0.8)) / 3
        gy = ((k // 3) % 3 + rng.uniform(0.2, 0.8)) / 3
        ray = camera.unproject(np.array([[u0 + gx * (u1 - u0), v0 + gy * (v1 - v0)]]))[0]
        z = camera.fx * bw / (rng.uniform(*span) * (u1 - u0))
        tilt = math.radians(rng.uniform(10.0, max_tilt_deg))
        ax = rng.uniform(0, 2 * np.pi)
        rv_tilt = tilt * np.array([math.cos(ax), math.sin(ax), 0.0])
        R = _rodrigues(rv_tilt) @ _rodrigues(np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))
        t = ray / ray[2] * z - R @ centre
        uv = _project(camera, obj, cv2.Rodrigues(R)[0].ravel(), t)
        if not (np.all(np.isfinite(uv)) and np.all((uv[:, 0] >= u0 + 3) & (uv[:, 0] <= u1 - 4)
                                                   & (uv[:, 1] >= v0 + 3) & (uv[:, 1] <= v1 - 4))):
            continue
        uv = uv + rng.normal(0.0, noise_px, uv.shape) if noise_px > 0 else uv
        ids = np.arange(len(obj), dtype=np.int64)
        out.append((f"{k:02d}", BoardDetection(True, None, uv, obj.copy(), ids, 2.0, 2.0, 1.0, camera.size)))
    if len(out) < n_views:
        raise ValueError(f"could not place {n_views} board views in the image")
    return out
