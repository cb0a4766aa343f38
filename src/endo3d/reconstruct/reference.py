"""The reconstruction kernels in plain NumPy: the dense depth map, the triangulation on the
projector's cones and the checks of the points, readably.

This is the reference the Numba kernels of :mod:`endo3d.reconstruct._kernels` are tested against
(``tests/reconstruct/test_reconstruct_reference.py``, ``test_checks.py`` and ``test_dense.py``).
Each function is one kernel, written row by row, column by column or track by track as it is
defined rather than as it is made fast (no counting sorts, no runs of known pixels, no van Herk
extrema, no median networks), with the kernel's arguments less its output buffers, which it
returns instead. It does not import the kernels; the ray look-up and the cone hit come from
:mod:`endo3d.geometry.reference`, the plain NumPy form of the geometry kernels.

The steps of a frame's reconstruction (:class:`endo3d.reconstruct.pipeline.Reconstructor`):

1. the peaks of segments much fainter than their track (:func:`faint_segments`, mirrors
   ``faint_segments``) and the peaks to triangulate (:func:`select_points`, mirrors
   ``select_points``);
2. their points on their stripes' cones and the points' derivative along the row
   (:func:`cone_points`, mirrors ``cone_points``);
3. the checks of the points: range, depth jumps along the track (:func:`running_median9`, mirrors
   ``running_median9``), confidence and depth sigma (:func:`point_checks`, mirrors
   ``point_checks``); what is kept and the tally of what is not (:func:`kept_points`, mirrors
   ``kept_points``);
4. the dense depth map (:func:`endo3d.reconstruct.dense.dense_depth`): the rows filled between
   the points (:func:`fill_rows`, mirrors ``fill_rows`` and its ``_bridge`` and ``_fill_segment``),
   then the short gaps along the columns (:func:`fill_columns`, mirrors ``fill_columns`` and the
   ``_column_step`` that ``fill_rows`` runs with ``columns``; :func:`runs` and
   :func:`runs_minus` mirror its ``_runs_minus``).

Units: mm for depths and points, px for (u, v) = (column, row); maps are (rows, cols). The
interpolation is linear in inverse depth (exact on planes seen by a pinhole camera), in float32
as the map is.
"""

from __future__ import annotations

import math

import numpy as np

from endo3d.geometry import reference as geometry

# status codes of point_checks (the kernels' values)
POINT_OK, POINT_OUT_OF_RANGE, POINT_DEPTH_JUMP, POINT_VAGUE = 0, 1, 2, 3


# --------------------------------------------------------------------------------------------
# the dense depth map
# --------------------------------------------------------------------------------------------


def bridge(w0: float, w1: float, span: float, max_span: float, max_jump100: float) -> bool:
    """Whether two samples of inverse depth ``w0``, ``w1`` (1/mm), ``span`` px apart, may be joined.

    The gap must be at most ``max_span`` px, and the relative depth change
    ``|z1 - z0| / min(z0, z1) = |w1 - w0| / min(w0, w1)`` at most ``max_jump100`` per 100 px of
    span (a larger one is a depth edge, not a surface).

    >>> bridge(1 / 20, 1 / 21, 10.0, 50.0, 1.0), bridge(1 / 20, 1 / 30, 10.0, 50.0, 1.0)
    (True, False)
    """
    return bool((span <= max_span) & (abs(w1 - w0) * 100.0 <= max_jump100 * min(w0, w1) * span))


def _inverse_ramp(w_first: float, dw: float, n: int) -> np.ndarray:
    """(n,) float32 depths ``1 / (w_first + k dw)``, k = 0 .. n - 1, in float32 as the map is."""
    a, b = np.float32(w_first), np.float32(dw)
    return np.float32(1.0) / (a + np.arange(n, dtype=np.int32).astype(np.float32) * b)


def fill_rows(u, v, z, max_gap: float, max_jump100: float, shape: tuple[int, int], columns: bool = False,
              max_vgap: float = 0.0):
    """The dense depth map's row pass (and, with ``columns``, its column pass) from stripe points.

    Each point is rounded to its pixel; points of one pixel are merged (mean u, mean inverse
    depth); consecutive pixels of a row (by u) at least 2 apart are joined linearly in inverse
    depth when :func:`bridge` allows it (the span between their mean u's).

    Parameters
    ----------
    u, v : (N,) float
        The points' columns and rows, px. Points outside ``[-0.5, W - 0.5) x [-0.5, H - 0.5)``,
        or NaN, are left out.
    z : (N,) float
        Their depths, mm; not finite or <= 0: left out.
    max_gap : float
        Widest gap along a row that is filled, px.
    max_jump100 : float
        Largest relative depth change bridged, per 100 px of span.
    shape : (H, W) int
        The map's shape (rows, cols).
    columns : bool
        Then run :func:`fill_columns` with gaps up to ``max_vgap`` rows.

    Returns
    -------
    depth : (H, W) float32
        Depth, mm; NaN where unknown.
    measured, interp : (H, W) bool
        Pixels of a point; pixels filled.
    used : int
        The number of points used.
    """
    H, W = shape
    u, v, z = (np.asarray(x, np.float64) for x in (u, v, z))
    depth = np.full((H, W), np.nan, np.float32)
    measured = np.zeros((H, W), bool)
    interp = np.zeros((H, W), bool)
    with np.errstate(invalid="ignore"):
        ok = (z > 0) & (z < np.inf) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    row = np.floor(np.where(ok, v, 0.0) + 0.5).astype(np.int64)
    for r in np.unique(row[ok]):
        sel = np.nonzero(ok & (row == r))[0]  # in the points' order
        by_u = np.argsort(u[sel], kind="stable")
        bu, bw = u[sel][by_u], 1.0 / z[sel][by_u]
        col = np.floor(bu + 0.5).astype(np.int64)
        # the points of one pixel merged: sums in order, left to right (as the kernel adds them)
        cols, first = np.unique(col, return_index=True)
        ends = np.r_[first[1:], col.size]
        mu, mw = np.empty(cols.size), np.empty(cols.size)
        for k, (s, e) in enumerate(zip(first, ends)):
            su, sw = 0.0, 0.0
            for j in range(s, e):
                su += bu[j]
                sw += bw[j]
            mu[k], mw[k] = su / (e - s), sw / (e - s)
        depth[r, cols] = (1.0 / mw).astype(np.float32)
        measured[r, cols] = True
        for j in range(cols.size - 1):
            c0, c1 = int(cols[j]), int(cols[j + 1])
            if c1 - c0 < 2:
                continue
            span = mu[j + 1] - mu[j]
            if not bridge(mw[j], mw[j + 1], span, max_gap, max_jump100):
                continue
            dw = (mw[j + 1] - mw[j]) / span
            depth[r, c0 + 1:c1] = _inverse_ramp(mw[j] + (c0 + 1 - mu[j]) * dw, dw, c1 - c0 - 1)
            interp[r, c0 + 1:c1] = True
    if columns:
        depth, interp, _ = fill_columns(depth, interp, max_vgap, max_jump100)
    return depth, measured, interp, int(ok.sum())


def fill_columns(depth, interp, max_gap: float, max_jump100: float):
    """Short gaps along the columns of a depth map bridged, column by column.

    Two consecutive known (not NaN) pixels of a column, 2 to ``max_gap`` rows apart, are joined
    linearly in inverse depth (float32) when :func:`bridge` allows it.

    Parameters
    ----------
    depth : (H, W) float32
        Depth, mm; NaN where unknown (not changed: a copy is returned).
    interp : (H, W) bool
        The pixels filled so far (not changed).
    max_gap : float
        Longest gap bridged, rows.
    max_jump100 : float
        As in :func:`fill_rows`.

    Returns
    -------
    depth, interp : (H, W)
        The map and its filled pixels after the pass.
    filled : int
        The number of pixels written.

    Examples
    --------
    >>> d = np.array([[20.0], [np.nan], [np.nan], [20.0]], np.float32)
    >>> out, filled_mask, n = fill_columns(d, np.zeros((4, 1), bool), 5.0, 1.0)
    >>> out.ravel().tolist(), n
    ([20.0, 20.0, 20.0, 20.0], 2)
    """
    depth, interp = np.array(depth, np.float32), np.array(interp, bool)
    filled = 0
    for c in range(depth.shape[1]):
        rows = np.nonzero(~np.isnan(depth[:, c]))[0]
        for r0, r1 in zip(rows[:-1], rows[1:]):
            span = float(r1 - r0)
            if not 2 <= r1 - r0 <= max_gap:
                continue
            # the ends' inverse depths from the float32 map, in float64
            w0, w1 = 1.0 / float(depth[r0, c]), 1.0 / float(depth[r1, c])
            if not bridge(w0, w1, span, max_gap, max_jump100):
                continue
            a, b = np.float32(w0), np.float32((w1 - w0) / span)
            k = np.arange(1, r1 - r0, dtype=np.int32).astype(np.float32)
            depth[r0 + 1:r1, c] = np.float32(1.0) / (a + k * b)
            interp[r0 + 1:r1, c] = True
            filled += int(r1 - r0 - 1)
    return depth, interp, filled


def runs(mask) -> tuple[np.ndarray, np.ndarray]:
    """The runs ``[lo, hi)`` of True of a boolean (W,) mask: (lo (K,), hi (K,)) int64, in order.

    >>> [x.tolist() for x in runs(np.array([1, 1, 0, 1, 0, 0, 1], bool))]
    [[0, 3, 6], [2, 4, 7]]
    """
    d = np.diff(np.r_[0, np.asarray(mask).astype(np.int8), 0])
    return np.nonzero(d == 1)[0].astype(np.int64), np.nonzero(d == -1)[0].astype(np.int64)


def runs_minus(a_lo, a_hi, b_lo, b_hi, W: int) -> tuple[np.ndarray, np.ndarray]:
    """The columns in a run of ``a`` and in none of ``b`` (runs in ``[0, W)``), as :func:`runs`."""
    def mask(lo, hi):
        m = np.zeros(W, bool)
        for x, y in zip(lo, hi):
            m[x:y] = True
        return m

    return runs(mask(a_lo, a_hi) & ~mask(b_lo, b_hi))


# --------------------------------------------------------------------------------------------
# triangulation on the projector's cones
# --------------------------------------------------------------------------------------------


def cone_points(grid, nu, nv, step: float, uv, alpha, apex, axis, front, parallel_tol: float,
                plane_tol: float):
    """Points of stripe centres on their cones, and their derivative along the image row.

    The camera ray at ``uv[i]`` (bilinear in the ray grid: :func:`endo3d.geometry.reference.grid_ray_raw`)
    meets the cone ``(X - apex) . axis = alpha[i] |X - apex|`` in front of the projector
    (:func:`endo3d.geometry.reference.cone_hit`) at ``X = t d``. Its derivative along the row is
    that of the cone equation ``F(X) = 0`` with ``X = t(u) d(u)``: with ``n = grad F``,
    ``t' = -t (n . d') / (n . d)`` and ``X' = t' d + t d'``.

    Parameters
    ----------
    grid, nu, nv, step
        The camera's ray grid (:meth:`endo3d.geometry.camera.Camera.ray_grid`), step in px.
    uv : (N, 2) float
        Stripe centres (u, v), px.
    alpha : (N,) float
        Each point's cone (direction cosine).
    apex : (3,) float
        The projector's centre, mm (camera frame).
    axis, front : (3,) float
        The projector's unit x and z axes.
    parallel_tol, plane_tol : float
        As in :func:`endo3d.geometry.reference.cone_hit`.

    Returns
    -------
    pts : (N, 3) float
        Points, mm; NaN for no hit and outside (the kernel leaves the rows outside untouched).
    dX : (N, 3) float
        dX/du, mm/px; NaN likewise, inf or NaN at a grazing ray.
    outside : (N,) bool
        ``uv`` outside the grid's hull or not finite (left to the caller's exact lens inversion).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    apex, axis, front = (np.asarray(x, np.float64) for x in (apex, axis, front))
    x, g, ok = geometry.grid_ray_raw(grid, nu, nv, step, uv[:, 0], uv[:, 1])
    d, e = geometry.unit_ray(x, g)
    w = np.broadcast_to(-apex, d.shape)  # rays from the camera's centre
    al = np.asarray(alpha, np.float64)
    t = geometry.cone_hit(geometry.ray_terms(w, d, axis), al, w, d, axis, front, True, parallel_tol, plane_tol)
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = t[:, None] * d
        q = pts - apex
        qn = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2])
        n = axis - al[:, None] * q / qn[:, None]  # grad F, up to its length
        ne = n[:, 0] * e[:, 0] + n[:, 1] * e[:, 1] + n[:, 2] * e[:, 2]
        nd = n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]
        tu = -t * ne / nd
        dX = tu[:, None] * d + t[:, None] * e
    pts[~ok] = np.nan
    dX[~ok] = np.nan
    return pts, dX, ~ok


# --------------------------------------------------------------------------------------------
# the checks of the points
# --------------------------------------------------------------------------------------------


def _lower_median(x: np.ndarray) -> float:
    """The middle value of x, the lower of the two middle ones for an even count."""
    return float(np.sort(x)[(x.size - 1) // 2])


def running_median9(x, order, cuts) -> np.ndarray:
    """(P,) each sample's median of the 9 samples of its group around it, the window shifted inwards
    at the group's ends; NaN for samples of groups shorter than 9 and of no group.

    ``x`` (P,) finite; group g is the samples ``order[cuts[g]:cuts[g + 1]]``, in that order.

    >>> running_median9(np.r_[np.zeros(9), 5.0], np.arange(10), np.array([0, 10])).tolist()
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """
    x = np.asarray(x, np.float64)
    out = np.full(x.shape[0], np.nan)
    for g in range(len(cuts) - 1):
        members = order[cuts[g]:cuts[g + 1]]
        n = members.size
        if n < 9:
            continue
        vals = x[members]
        for k in range(n):
            s = min(max(k - 4, 0), n - 9)
            out[members[k]] = np.median(vals[s:s + 9])
    return out


def point_checks(idx, track, n_tracks: int, pts, dX, sigma_px, conf_id, z_lo: float, z_hi: float, tol_mm: float,
                 min_conf: float, window: int):
    """The checks of the triangulated stripe points: range, depth jumps, confidence, depth sigma.

    Parameters
    ----------
    idx : (N,) int
        The points' peak indices, ascending.
    track : (P,) int
        Each peak's track (-1: none), in ``[-1, n_tracks)``.
    pts, dX : (N, 3) float
        Points (mm) and their derivative along the row (mm/px); NaN: no hit.
    sigma_px, conf_id : (P,) float
        Each peak's centre sigma (px) and identity confidence.
    z_lo, z_hi : float
        Depths a point must be within, mm.
    tol_mm, min_conf : float
        The confidence is ``conf_id`` times the probability of being within ``tol_mm`` of the
        surface (Gaussian, sigma ``|dX| sigma_px``); below ``min_conf`` a point is vague.
    window : int
        Points of the depth-jump test's running median along a track.

    Returns
    -------
    status : (N,) int8
        ``POINT_OUT_OF_RANGE`` (not finite or outside [z_lo, z_hi]); ``POINT_DEPTH_JUMP`` (more
        than max(0.3 mm, 2 %) from the running median of the track's points in range, the
        window shifted inwards at the ends, lower middle of an even window; tracks with fewer
        than ``window`` such points are not judged); ``POINT_VAGUE`` (confidence below
        ``min_conf``); else ``POINT_OK``.
    conf : (N,) float
        The confidence.
    sig_z : (N,) float
        1-sigma depth uncertainty ``|dX_z| sigma_px``, mm.
    """
    idx = np.asarray(idx, np.int64)
    pts, dX = np.asarray(pts, np.float64).reshape(-1, 3), np.asarray(dX, np.float64).reshape(-1, 3)
    s = np.asarray(sigma_px, np.float64)[idx]
    with np.errstate(invalid="ignore"):
        good = np.isfinite(pts).all(axis=1) & np.isfinite(dX).all(axis=1) & (pts[:, 2] >= z_lo) & (pts[:, 2] <= z_hi)
    status = np.where(good, POINT_OK, POINT_OUT_OF_RANGE).astype(np.int8)
    e0, e1, e2 = dX[:, 0], dX[:, 1], dX[:, 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = tol_mm / (math.sqrt(2.0) * np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) * s)
    # erf is 1.0 to the bit from 5.92 on (the kernel skips it there)
    conf = np.asarray(conf_id, np.float64)[idx] * np.array([1.0 if xi >= 6.0 else math.erf(xi) for xi in x])
    trk = np.asarray(track)[idx]
    for t in range(n_tracks):
        members = np.nonzero(good & (trk == t))[0]  # along the track (idx ascending)
        n = members.size
        if n < window:
            continue
        z = pts[members, 2]
        for k in range(n):
            lo = min(max(k - window // 2, 0), n - window)
            med = _lower_median(z[lo:lo + window])
            if abs(z[k] - med) > max(0.3, 0.02 * med):
                status[members[k]] = POINT_DEPTH_JUMP
    status[(status == POINT_OK) & (conf < min_conf)] = POINT_VAGUE
    return status, conf, np.abs(e2) * s


def faint_segments(amplitude, order, cuts, segment, n_seg: int, window: int, share: float) -> np.ndarray:
    """(P,) True for the peaks of segments all of whose peaks are fainter than ``share`` times their
    track's running median amplitude.

    Parameters
    ----------
    amplitude : (P,) float
        The peaks' amplitudes.
    order, cuts : int arrays
        The peaks of track g are ``order[cuts[g]:cuts[g + 1]]``, by row
        (:meth:`endo3d.detect.stripes.StripeDetection.track_groups`).
    segment : (P,) int
        Each peak's segment, in ``[0, n_seg)``.
    window : int
        Peaks of the running median (shifted inwards at the track's ends; all of a shorter track;
        the lower middle of an even count).
    share : float
        A peak is faint below ``share`` times the median.

    Returns
    -------
    faint : (P,) bool
        Peaks on no track are never faint, nor are the other peaks of their segments.

    Examples
    --------
    >>> amp = np.array([100.0, 100.0, 100.0, 5.0, 5.0])
    >>> faint_segments(amp, np.arange(5), np.array([0, 5]), np.array([0, 0, 0, 1, 1]), 2, 5, 0.5).tolist()
    [False, False, False, True, True]
    """
    amplitude = np.asarray(amplitude, np.float64)
    P = amplitude.shape[0]
    below = np.zeros(P, bool)
    for g in range(len(cuts) - 1):
        members = order[cuts[g]:cuts[g + 1]]
        n = members.size
        if n == 0:
            continue
        w = min(window, n)
        a = amplitude[members]
        for k in range(n):
            s = min(max(k - w // 2, 0), n - w)
            # share times the median, as the lower middle of share times the window's values
            # (the product rounds the same either way round; this is the kernel's)
            below[members[k]] = a[k] < _lower_median(share * a[s:s + w])
    seg_faint = np.ones(n_seg, bool)
    seg_faint[np.asarray(segment)[~below]] = False  # one peak that is not faint clears its segment
    return seg_faint[segment]


def select_points(stripe, conf_id, sigma_px, faint, max_sigma: float, min_conf: float):
    """The peaks to triangulate: identified, confident, sharp and not faint.

    Parameters
    ----------
    stripe : (P,) int
        Each peak's stripe (-1: not identified).
    conf_id, sigma_px : (P,) float
        Identity confidence; centre sigma, px. NaN fails every comparison.
    faint : (P,) bool
        Peaks of faint segments (:func:`faint_segments`).
    max_sigma, min_conf : float
        Thresholds: sigma <= max_sigma, conf_id >= min_conf.

    Returns
    -------
    idx : (N,) int64
        The selected peaks, ascending.
    n_vague : int
        Identified peaks with conf_id < min_conf (NaN is not counted).
    n_faint : int
        Identified peaks with conf_id >= min_conf left out for their sigma or as faint.

    >>> idx, n_vague, n_faint = select_points(np.array([0, -1, 2, 1]), np.array([0.9, 0.9, 0.1, 0.9]),
    ...                                       np.array([0.1, 0.1, 0.1, 0.5]), np.zeros(4, bool), 0.25, 0.5)
    >>> idx.tolist(), n_vague, n_faint
    ([0], 1, 1)
    """
    stripe, conf_id, sigma_px = (np.asarray(x) for x in (stripe, conf_id, sigma_px))
    ident = stripe >= 0
    with np.errstate(invalid="ignore"):
        sure = ident & (conf_id >= min_conf)
        strong = (sigma_px <= max_sigma) & ~np.asarray(faint, bool)
        n_vague = int((ident & (conf_id < min_conf)).sum())
    idx = np.nonzero(sure & strong)[0].astype(np.int64)
    return idx, n_vague, int((sure & ~strong).sum())


def kept_points(idx, status, reason, n_reasons: int):
    """The points kept and the tally of the rest.

    Parameters
    ----------
    idx : (N,) int
        The checked points' peak indices.
    status : (N,) int
        Their :func:`point_checks` status.
    reason : (P,) int
        Every peak's decode reason, in ``[0, n_reasons)``.

    Returns
    -------
    rows : (K,) int64
        The positions in ``idx`` of the points with ``POINT_OK``.
    n_left : (n_reasons,) int64
        The reasons of every peak not kept.
    n_status : (4,) int64
        The count of each status among the N.
    """
    idx, status, reason = (np.asarray(x) for x in (idx, status, reason))
    rows = np.nonzero(status == POINT_OK)[0].astype(np.int64)
    kept = np.zeros(reason.shape[0], bool)
    kept[idx[rows]] = True
    return (rows, np.bincount(reason[~kept], minlength=n_reasons).astype(np.int64),
            np.bincount(status, minlength=4).astype(np.int64))
