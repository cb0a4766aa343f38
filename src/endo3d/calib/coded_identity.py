"""Stripe identities on the boards from the pattern's own code, where no zero order is seen.

A real DOE may suppress its zero order, or the spot may fall off the board. The boards' stripes then
carry no anchor, but they still fix the projector: every stripe point lies on a cone of constant
direction cosine ``alpha`` about the projector's x axis, with the apex at its centre, so a pose
under which the points' ``alpha`` cluster on the pattern's comb of stripe alphas is the projector's,
up to a whole number of stripes (turning the x axis by one stripe spacing about the projector's y
axis maps the comb onto itself, nearly). The dash code then settles that count and the roll about
the x axis: read along a stripe in the projector's ``beta``, each stripe's dashes (period, duty,
phase) are its own.

1. :func:`search_cone_axis`: a grid over the projector's centre along the baseline and the x axis's
   tilts (the conventions: the baseline along the camera's x, on either side, a toe-in of up to
   ~0.3 rad), the best few refined by robust least squares on the residuals to the nearest alpha.
2. :func:`code_search`: every count shift and roll scored by the agreement of the dashes seen along
   the boards' tracks with the dashes the shifted stripes predict there.
3. :func:`fit_cone_axis`: the centre and axis again, with the identities now fixed.

All in the camera frame, mm; the boards' points come lifted onto their planes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from endo3d.patterns.pattern import Pattern


@dataclass
class CodeTrack:
    """One track of a board view, sampled for its code.

    Attributes
    ----------
    board : str, the pair's name
    points : (M, 3) float64, mm — the sampled rows lifted onto the board's plane (camera frame)
    lit : (M,) bool — whether the track has a strong peak at that row (a dash) or not (a gap)
    """

    board: str
    points: np.ndarray
    lit: np.ndarray


@dataclass
class CodeIdentity:
    """Result of :func:`identify_by_code`.

    Attributes
    ----------
    ok : bool
    reason : str or None — why not, in words
    R_cam_from_proj : (3, 3) or None — the projector's axes (x: across the stripes; z: its optical axis)
    centre_cam : (3,) mm or None
    agreement : float — share of the sampled rows where the dashes agree with the identities found
    runner_up : float — the same for the best other count shift or roll
    n_tracks : int — tracks that took part
    """

    ok: bool
    reason: str | None = None
    R_cam_from_proj: np.ndarray | None = None
    centre_cam: np.ndarray | None = None
    agreement: float = 0.0
    runner_up: float = 0.0
    n_tracks: int = 0


def cone_alpha(points: np.ndarray, centre: np.ndarray, x_axis: np.ndarray) -> np.ndarray:
    """Direction cosine ``alpha`` of points from a projector centre about its x axis.

    Parameters
    ----------
    points : (N, 3) mm; centre : (3,) mm; x_axis : (3,) unit

    Returns
    -------
    (N,) float64

    Examples
    --------
    >>> cone_alpha(np.array([[3.0, 0, 4.0]]), np.zeros(3), np.array([1.0, 0, 0])).tolist()
    [0.6]
    """
    V = points - centre
    return (V @ x_axis) / np.linalg.norm(V, axis=1)


def comb_residual(alpha: np.ndarray, comb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of each alpha to the nearest tooth of a sorted comb, and that tooth's index.

    Examples
    --------
    >>> r, k = comb_residual(np.array([-0.09, 0.01, 0.3]), np.array([-0.1, 0.0, 0.1]))
    >>> np.round(r, 3).tolist(), k.tolist()
    ([0.01, 0.01, 0.2], [0, 1, 2])
    """
    d = np.diff(comb)
    if d.size and np.allclose(d, d[0], rtol=1e-9, atol=1e-12):  # an even comb: no search
        k = np.clip(np.rint((alpha - comb[0]) / d[0]), 0, comb.size - 1).astype(np.intp)
        return alpha - comb[k], k
    j = np.clip(np.searchsorted(comb, alpha), 1, comb.size - 1)
    lo, hi = comb[j - 1], comb[j]
    k = np.where(alpha - lo < hi - alpha, j - 1, j)
    return alpha - comb[k], k


def _x_from_angles(sign: float, a: float, b: float) -> np.ndarray:
    x = np.array([sign, b, a * sign])
    return x / np.linalg.norm(x)


def _angles_from_x(x: np.ndarray) -> tuple[float, float, float]:
    """(sign, a, b) with ``_x_from_angles(sign, a, b)`` parallel to ``x``."""
    s = 1.0 if x[0] >= 0 else -1.0
    return s, float(x[2] / x[0]), float(x[1] / abs(x[0]))


def track_teeth(tracks: list[CodeTrack], centre: np.ndarray, x_axis: np.ndarray, comb: np.ndarray) -> np.ndarray:
    """(n_tracks,) int: each track's tooth of the sorted ``comb``, from its points' median alpha."""
    med = np.array([np.median(cone_alpha(t.points, centre, x_axis)) for t in tracks])
    return comb_residual(med, comb)[1]


def search_cone_axis(points: np.ndarray, comb: np.ndarray, baseline_mm: tuple[float, float] = (1.0, 14.0),
                     toe_rad: float = 0.32, tilt_rad: float = 0.08, n_best: int = 8,
                     rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """The projector centre and x axis under which the points' alphas fall on the comb.

    A grid over the centre along the camera's x (either side, ``baseline_mm``) and the axis's
    tilts toward the camera's z (``toe_rad``) and y (``tilt_rad``), scored by the mean squared
    distance to the nearest tooth, clipped at half a spacing. The grid's steps move the nearest
    points' alphas by a quarter of the comb's spacing at most (a finer comb, a finer grid). The
    ``n_best`` centres (at least 1 mm apart) are refined with a robust least squares over centre
    (3) and axis (2), each tooth re-assigned between rounds.

    Parameters
    ----------
    points : (N, 3) mm, stripe points on the boards (camera frame)
    comb : (K,) sorted stripe alphas

    Returns
    -------
    centre : (3,) mm, x_axis : (3,) unit, cost : float (rms distance to the comb, alpha units,
    clipped at half a spacing)
    """
    rng = np.random.default_rng(0) if rng is None else rng
    P = points if points.shape[0] <= 4000 else points[rng.choice(points.shape[0], 4000, replace=False)]
    G = P[rng.choice(P.shape[0], min(600, P.shape[0]), replace=False)]  # the grid on fewer points, the refinement on all
    spacing = float(np.median(np.diff(comb)))
    half = 0.5 * spacing
    z_near = max(float(np.percentile(np.linalg.norm(G, axis=1), 5)), 1.0)
    a_grid = np.arange(-toe_rad, toe_rad + 1e-9, 0.25 * spacing)
    b_grid = np.arange(-tilt_rad, tilt_rad + 1e-9, 0.5 * spacing)
    cands = []  # (cost, sign, cx, a, b): the best axis for each centre
    for sign in (1.0, -1.0):
        for cx in np.arange(baseline_mm[0], baseline_mm[1] + 1e-9, 0.25 * spacing * z_near):
            c = np.array([sign * cx, 0.0, 0.0])
            Vn = G - c
            Vn /= np.linalg.norm(Vn, axis=1, keepdims=True)
            best_c = None
            for b in b_grid:
                X = np.stack([np.full(a_grid.size, sign), np.full(a_grid.size, b), a_grid * sign])
                X /= np.linalg.norm(X, axis=0, keepdims=True)
                al = Vn @ X  # (points, a)
                r, _ = comb_residual(al.ravel(), comb)
                cost = np.mean(np.minimum(np.abs(r.reshape(al.shape)), half) ** 2, axis=0)
                k = int(np.argmin(cost))
                if best_c is None or cost[k] < best_c[0]:
                    best_c = (float(cost[k]), sign, float(cx), float(a_grid[k]), float(b))
            cands.append(best_c)
    cands.sort(key=lambda t: t[0])
    chosen: list[tuple] = []
    for cnd in cands:  # distinct centres
        if all(cnd[1] != o[1] or abs(cnd[2] - o[2]) >= 1.0 for o in chosen):
            chosen.append(cnd)
        if len(chosen) == n_best:
            break
    best = None
    for _, sign, cx, a, b in chosen:
        p = np.r_[sign * cx, 0.0, 0.0, a, b]
        for _ in range(4):  # assign the teeth, fit, again
            _, k = comb_residual(cone_alpha(P, p[:3], _x_from_angles(sign, p[3], p[4])), comb)
            p = least_squares(lambda q: cone_alpha(P, q[:3], _x_from_angles(sign, q[3], q[4])) - comb[k], p,
                              loss="soft_l1", f_scale=0.25 * half).x
        r, _ = comb_residual(cone_alpha(P, p[:3], _x_from_angles(sign, p[3], p[4])), comb)
        cost = float(np.sqrt(np.mean(np.minimum(np.abs(r), half) ** 2)))
        if best is None or cost < best[0]:
            best = (cost, p[:3].copy(), _x_from_angles(sign, p[3], p[4]))
    return best[1], best[2], best[0]


def fit_cone_axis(points: np.ndarray, alphas: np.ndarray, centre: np.ndarray,
                  x_axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and x axis from points of known stripes (``alphas`` (N,) their stripes' alphas), robustly.

    Returns
    -------
    centre : (3,) mm, x_axis : (3,) unit
    """
    sign, a, b = _angles_from_x(x_axis)
    p = least_squares(lambda q: cone_alpha(points, q[:3], _x_from_angles(sign, q[3], q[4])) - alphas,
                      np.r_[centre, a, b], loss="soft_l1", f_scale=2e-3).x
    return p[:3], _x_from_angles(sign, p[3], p[4])


def projector_axes(x_axis: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """R_cam_from_proj (3, 3) with the given x axis: y the camera's y made perpendicular to x, turned
    by ``roll_rad`` about x; z = x cross y (toward the scene)."""
    x = x_axis / np.linalg.norm(x_axis)
    y = np.array([0.0, 1.0, 0.0]) - x[1] * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    if z[2] < 0:  # keep z toward the scene (x along -x of the camera: y turns over)
        y, z = -y, -z
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    return np.stack([x, c * y + s * z, -s * y + c * z], axis=1)


def _stripe_table(pattern: Pattern) -> np.ndarray:
    """(n_stripes, 5) period, duty, phase, beta_min, beta_max."""
    return np.array([[s.period, s.duty, s.phase, s.beta_min, s.beta_max] for s in pattern.stripes])


def dash_prediction(table: np.ndarray, beta: np.ndarray, tol: float) -> np.ndarray:
    """Per sample: +1 where its stripe is lit at ``beta``, -1 dark, 0 not counted (within ``tol`` of
    a dash end, or off the stripe's length).

    Parameters
    ----------
    table : (N, 5) period, duty, phase, beta_min, beta_max of each sample's stripe
    beta : (N,) direction cosines along the stripe
    tol : float, direction cosines

    Examples
    --------
    >>> t = np.array([[0.1, 0.5, 0.0, -0.5, 0.5]] * 4)
    >>> dash_prediction(t, np.array([0.0, 0.05, 0.03, 0.6]), 0.002).tolist()
    [1, -1, -1, 0]
    """
    per, duty, ph, bmin, bmax = table.T
    dashed = (per > 0) & (duty < 1)
    safe = np.where(dashed, per, 1.0)
    off = np.abs((beta - ph + 0.5 * safe) % safe - 0.5 * safe)
    lit = ~dashed | (off < 0.5 * duty * safe)
    out = np.where(lit, 1, -1).astype(np.int8)
    out[(beta < bmin + tol) | (beta > bmax - tol) | (dashed & (np.abs(off - 0.5 * duty * safe) < tol))] = 0
    return out


def code_search(tracks: list[CodeTrack], pattern: Pattern, centre: np.ndarray, x_axis: np.ndarray,
                shifts: range = range(-4, 5), roll_max_rad: float = 0.12, roll_step_rad: float = 0.005,
                edge_tol: float = 0.003, max_rows: int = 12000) -> tuple[int, float, np.ndarray]:
    """Score every count shift and roll by the dashes: the share of sampled rows where the track is
    lit where its (shifted) stripe has a dash and dark in its gaps (rows a shift moves off the
    pattern count as disagreeing). The rolls on a grid of ``roll_step_rad``; the best refined to a
    fifth of that.

    Returns
    -------
    best_shift : int, best_roll_rad : float, scores : (n_shifts, n_rolls) float — agreement shares on the grid
    """
    comb = np.array([s.alpha for s in pattern.stripes])
    order = np.argsort(comb)
    sc = comb[order]
    table = _stripe_table(pattern)
    R0 = projector_axes(x_axis)
    P = np.concatenate([t.points for t in tracks])
    obs = np.where(np.concatenate([t.lit for t in tracks]), 1, -1)
    k = np.repeat(track_teeth(tracks, centre, x_axis, sc), [t.points.shape[0] for t in tracks])
    if P.shape[0] > max_rows:  # a share is read as well from a random subset of the rows
        keep = np.random.default_rng(0).choice(P.shape[0], max_rows, replace=False)
        P, obs, k = P[keep], obs[keep], k[keep]
    Vn = P - centre
    Vn /= np.linalg.norm(Vn, axis=1, keepdims=True)
    by, bz = Vn @ R0[:, 1], Vn @ R0[:, 2]

    def score(s: int, phi: float) -> float:
        j = k + s
        ok = (j >= 0) & (j < sc.size)
        pred = dash_prediction(table[order[j[ok]]], np.cos(phi) * by[ok] + np.sin(phi) * bz[ok], edge_tol)
        m = pred != 0
        return float(np.sum(pred[m] == obs[ok][m])) / max(int(np.sum(m) + np.sum(~ok)), 1)

    rolls = np.arange(-roll_max_rad, roll_max_rad + 1e-12, roll_step_rad)
    scores = np.array([[score(s, phi) for phi in rolls] for s in shifts])
    i, r = np.unravel_index(int(np.argmax(scores)), scores.shape)
    # the agreement is flat near its peak (the dash ends are not counted): the middle of the top
    fine = rolls[r] + np.linspace(-2 * roll_step_rad, 2 * roll_step_rad, 41)
    fs = np.array([score(shifts[i], f) for f in fine])
    phi = float(np.mean(fine[fs >= fs.max() - 0.1 * (fs.max() - np.median(fs))]))
    return int(shifts[i]), phi, scores


def identify_by_code(tracks: list[CodeTrack], pattern: Pattern, min_tracks: int = 6,
                     min_agreement: float = 0.65, min_error_ratio: float = 1.3, min_on_comb: float = 0.5) -> CodeIdentity:
    """The projector's pose, with its stripe count and roll, from the boards' tracks and their dashes.

    Parameters
    ----------
    tracks : the boards' tracks sampled for their code (:class:`CodeTrack`)
    pattern : the coded pattern (stripes with dashes)
    min_tracks : fewer tracks than this give no answer
    min_agreement : the best share of agreeing rows must reach this
    min_error_ratio : the best other stripe count shift must disagree on this many times as many rows
    min_on_comb : share of the points that must lie within 0.15 stripe spacings of a stripe's alpha

    Returns
    -------
    CodeIdentity — ``ok`` False with the reason when the evidence is weak
    """
    tracks = [t for t in tracks if t.points.shape[0] >= 8]
    if len(tracks) < min_tracks:
        return CodeIdentity(False, f"only {len(tracks)} stripe tracks on the boards (at least {min_tracks} needed)",
                            n_tracks=len(tracks))
    comb = np.sort([s.alpha for s in pattern.stripes])
    P = np.concatenate([t.points for t in tracks])
    centre, x, _ = search_cone_axis(P, comb)
    spacing = float(np.median(np.diff(comb)))
    r, _ = comb_residual(cone_alpha(P, centre, x), comb)
    near = float(np.mean(np.abs(r) < 0.15 * spacing))
    if near < min_on_comb:
        return CodeIdentity(False, f"the boards' stripes do not fall on the pattern's stripe directions from any "
                                   f"projector pose near the camera (only {near:.0%} of their points within 0.15 "
                                   "spacings of a stripe)", n_tracks=len(tracks))
    shift, roll, scores = code_search(tracks, pattern, centre, x)
    shifts = list(range(-4, 5))
    i_best = shifts.index(shift)
    best = float(scores.max())
    other = float(np.delete(scores, i_best, axis=0).max())
    if best < min_agreement or (1.0 - other) < min_error_ratio * (1.0 - best):
        return CodeIdentity(False, f"the dashes on the boards do not tell the stripes apart (best agreement "
                                   f"{best:.0%}, next {other:.0%})", agreement=best, runner_up=other,
                            n_tracks=len(tracks))
    # the identities fixed: centre and axis again from every track's points, then the roll once more
    pts, als = [], []
    for t, k in zip(tracks, track_teeth(tracks, centre, x, comb)):
        j = int(k) + shift
        if 0 <= j < comb.size:
            pts.append(t.points)
            als.append(np.full(t.points.shape[0], comb[j]))
    centre2, x2 = fit_cone_axis(np.concatenate(pts), np.concatenate(als), centre, x)
    shift2, roll2, scores2 = code_search(tracks, pattern, centre2, x2)
    if shift2 != 0:  # the refit took up the shift: it must now read as no shift
        return CodeIdentity(False, f"the stripe count read from the dashes is not stable (shift {shift2} after "
                                   "the refit)", agreement=best, runner_up=other, n_tracks=len(tracks))
    return CodeIdentity(True, None, projector_axes(x2, roll2), centre2, float(scores2.max()), other, len(tracks))
