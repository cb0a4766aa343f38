"""Identify the stripes of a coded pattern: which stripe of the pattern each track of the frame is.

For each track (:mod:`endo3d.detect.stripes`) the **epipolar constraint** leaves only the stripes
whose light surface the track's rays meet within the calibrated depth range. For each of those
candidates the track is triangulated and the projector's direction cosine ``beta`` of every row is
computed: there the candidate predicts whether the stripe is lit (a dash) or dark (a gap). Read in
``beta``, the dash code is the same at any depth and tilt. The **code score** of a candidate is the
share of the track's rows where prediction and observation agree (with soft steps at the predicted
dash ends), normalised by what a perfect observation would score.

Neighbouring tracks then constrain each other (the **neighbourhood constraint**): tracks that are
immediate neighbours along image rows are linked with the stripe step read from the image spacing,
if their depths agree under it. Linked tracks form patches of surface with known relative positions,
and each patch is identified as a whole, by the offset that maximises the sum of its tracks' code
evidence; for the De Bruijn pattern, this is where the window of two dashed lines identifies a line,
and where a continuous line gets its identity from the dashed lines beside it. A track is identified
when its patch's best offset is clearly better than the others (``min_posterior``) and its own code
agrees with it (``min_score``); otherwise it is left out, not guessed. Last checks drop tracks whose
identity contradicts a linked neighbour's, and continuous lines not next to an identified dashed one.

The per-track and per-pair work runs in Numba kernels (:mod:`endo3d.decode._kernels`); their
results are bit for bit those of the former numpy implementation.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from endo3d.decode import _kernels as K
from endo3d.detect.stripes import StripeDetection
from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.geometry.rays import ALPHA_PLANE_TOL, PARALLEL_TOL, intersect_ray_cone
from endo3d.numerics import exp_inplace
from endo3d.patterns.pattern import Pattern

#: Why a detected point has no identity (``Decoded.reason``).
DECODE_REASONS = {
    0: "identified",
    1: "track too short to read its code",
    2: "no stripe of the pattern fits within the calibrated depth range",
    3: "ambiguous: two or more stripes fit about as well",
    4: "the code read along the track does not match its best stripe",
    5: "contradicts a confidently identified neighbour",
    6: "not on a track (segment too short)",
}


#: The camera rays of scattered stripe points (the identified points in :mod:`endo3d.reconstruct`;
#: the tracks' sub-sampled rows here: ``DecodeOptions.ray_grid_px``): bilinear on the camera's ray
#: grid this fine, which stays in the cache where the per-pixel table does not
#: (:meth:`~endo3d.geometry.camera.Camera.ray_grid`).
RAY_GRID_PX = 4


@dataclass(frozen=True)
class DecodeOptions:
    """Settings of :func:`decode_stripes`."""

    min_track_rows: int = 20  # shorter tracks are not identified
    depth_margin: float = 0.1  # share of the calibrated depth range still accepted outside it
    # stripes are also considered as hypotheses this far beyond the calibrated range (nearer: times
    # the first, farther: times the second), so that a surface out of range is recognised as such and
    # not taken for another stripe in range; such points are identified but left out of the 3D result
    hypothesis_range: tuple[float, float] = (0.5, 1.4)
    # rows sampled along a track for the code score: every 4th, within the ~6 rows over which
    # neighbouring rows are correlated (rows_per_observation); every 2nd gives the same identities
    # on the bench sets at ~1.6x the cost of the code score
    row_step: int = 4
    # the rays of the tracks' sub-sampled rows: bilinear on the camera's ray grid this fine (px;
    # 1: between the per-pixel rays, as the decoder did until 2026-12-18)
    ray_grid_px: int = RAY_GRID_PX
    rel_lit: float = 0.35  # a row is lit if its peak is at least this share of the track's running median
    edge_tol_beta: float = 0.0035  # width (direction cosines) of the soft step at a predicted dash end
    error_rate: float = 0.08  # share of rows expected to disagree on the right stripe (noise, texture)
    # the likelihood of a row that a candidate puts out of the depth range: a coin toss, so that a
    # stripe which explains few rows is not preferred to one which explains them all (at 1, such
    # rows counted as agreeing; on unseen devices, long tracks were then taken two stripes off)
    outside_likelihood: float = 0.5
    rows_per_observation: float = 6.0  # correlated rows that count as one independent observation
    min_score: float = 0.9  # code agreement (normalised) below this: the track is left out
    min_periods: float = 1.5  # a track must span this many of the longest dash periods (in beta) to be read
    min_posterior: float = 0.99
    neighbour_depth_rel: float = 0.15  # largest relative depth change between neighbouring tracks
    skip_penalty: float = 3.0  # log-odds cost of a hidden stripe between two neighbours
    # a track too short to read, or ambiguous, next to an identified one: the stripe under which it
    # continues that surface, if its own dashes agree with that stripe's code (min_score)
    fill_from_neighbours: bool = True
    fill_min_shared: int = 4  # sampled rows the two tracks must share
    fill_min_rows: int = 5  # sampled rows in range the track's own code is read on
    fill_rounds: int = 1  # rounds of the fill: from the second on, tracks filled before serve as neighbours
    # a filled track's posterior is its neighbours' times this: the probability that it continues their
    # surface. Across an occlusion edge (an instrument) a track can continue it under a wrong stripe
    # whose dashes happen to agree; on the bench's adverse set 96.0 % of the filled points lay within
    # 0.5 mm, on its clean set 99.8 % (2026-12-20), so 0.85 errs on the safe side
    fill_confidence: float = 0.85
    # no fill where a nearer candidate's dashes agree too (min_score): the track may lie on an object in front
    fill_nearer_guard: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.outside_likelihood <= 1.0:
            raise ValueError(f"outside_likelihood must be in (0, 1], got {self.outside_likelihood}")

    def hypothesis_depths_mm(self, depth_range_mm: tuple[float, float]) -> tuple[float, float]:
        """(nearest, farthest) depth (mm) at which a stripe is still a hypothesis, for a calibrated
        depth range: the range with its margin, or the ``hypothesis_range`` factors, whichever is wider.

        >>> DecodeOptions().hypothesis_depths_mm((20.0, 50.0))
        (10.0, 70.0)
        """
        z0, z1 = depth_range_mm
        span = z1 - z0
        return (min(z0 - self.depth_margin * span, self.hypothesis_range[0] * z0),
                max(z1 + self.depth_margin * span, self.hypothesis_range[1] * z1))


@dataclass(frozen=True)
class CodedModel:
    """What decoding needs of a calibrated system: camera, projector pose, the pattern and depth range."""

    camera: Camera
    projector: Projector
    pattern: Pattern
    alpha_scale: float
    depth_range_mm: tuple[float, float]

    @property
    def alphas(self) -> np.ndarray:
        return np.array([s.alpha for s in self.pattern.stripes]) * self.alpha_scale

    def cone_points(self, rays: np.ndarray, stripe_index: np.ndarray) -> np.ndarray:
        """(N, 3) points where camera rays (N, 3) meet the cones of stripes (N,) (pattern order); NaN if none."""
        P = self.projector
        axis = P.R_cam_from_proj[:, 0]
        front = P.R_cam_from_proj[:, 2]
        t = intersect_ray_cone(np.zeros(3), rays, P.centre_cam, axis, self.alphas[stripe_index], front=front)
        return rays * t[:, None]


@dataclass
class Decoded:
    """Stripe identities of a frame's detected points.

    Attributes
    ----------
    stripe : (P,) int32 — index into ``pattern.stripes`` of each detected point, -1 if not identified
    stripe_id : (P,) int32 — the stripe's ``id`` (-1 if not identified)
    confidence : (P,) float64 — posterior probability of the identity, times the code score
    reason : (P,) int8 — DECODE_REASONS code
    track_label : (T,) int32 — per track, the stripe index or -1
    track_score : (T,) float64 — code score of the chosen (or best) stripe
    """

    stripe: np.ndarray
    stripe_id: np.ndarray
    confidence: np.ndarray
    reason: np.ndarray
    track_label: np.ndarray
    track_score: np.ndarray
    track_posterior: np.ndarray
    track_reason: np.ndarray
    track_best: np.ndarray  # per track, the most probable stripe index (even if not accepted), -1 if none
    # per track, True if identified from a neighbour (its code alone could not tell; see DecodeOptions)
    track_via: np.ndarray | None = None

    @property
    def n_identified_tracks(self) -> int:
        return int((self.track_label >= 0).sum())


#: Neighbouring pairs of tracks within this distance (px, in row and in u) give the typical gap
#: between neighbours that a pair's gap is read against.
_NEAR_PX = 250.0
#: The parallel and planar tolerances of the cone intersection, as the kernels take them.
_CONE_TOLS = np.array([PARALLEL_TOL, ALPHA_PLANE_TOL])


@dataclass(frozen=True, eq=False)
class _PatternTables:
    """What the kernels need of a pattern, as arrays (one row per stripe, pattern order)."""

    prm: np.ndarray  # (n, 6): period, duty, phase, dashed (0/1), beta_min, beta_max
    alpha: np.ndarray  # (n,) direction cosines (before the model's alpha_scale)
    dashed: np.ndarray  # (n,) bool
    ids: np.ndarray  # (n,) int32 stripe ids
    longest_period: float  # the longest dash period (beta), 0 without dashed stripes


@lru_cache(maxsize=8)
def _pattern_tables(pattern: Pattern) -> _PatternTables:
    """The pattern's stripe tables (cached; patterns are immutable and hash by identity)."""
    st = pattern.stripes
    periods = [s.period for s in st if s.dashed]
    return _PatternTables(
        prm=np.array([[s.period, s.duty, s.phase, float(s.dashed), s.beta_min, s.beta_max] for s in st]),
        alpha=np.array([s.alpha for s in st]), dashed=np.array([s.dashed for s in st], bool),
        ids=np.array([s.id for s in st], np.int32), longest_period=max(periods) if periods else 0.0)


@lru_cache(maxsize=8)
def _cone_frame(projector: Projector) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Projector centre (mm), unit x and z axes and ``R_cam_from_proj``, in the camera frame, as
    :meth:`CodedModel.cone_points` hands them to the cone intersection (cached; projectors are
    immutable and hash by identity)."""
    R = np.ascontiguousarray(projector.R_cam_from_proj, dtype=np.float64)
    axis = R[:, 0] / float(np.linalg.norm(R[:, 0]))
    front = R[:, 2] / float(np.linalg.norm(R[:, 2]))
    return np.asarray(projector.centre_cam, dtype=np.float64), axis, front, R


def stripe_order(model: CodedModel) -> int:
    """+1 if the pattern's stripe index grows with the image column u, -1 if it falls.

    It falls when the projector's x axis points toward the camera's -x: a calibration names a
    centrosymmetric pattern's stripes from the camera toward the projector, so a projector on the
    camera's -x side has its index growing toward -u. Read from the model: the central stripe and
    its neighbour (beta = 0) at the middle of the depth range, projected into the camera.

    >>> from endo3d.patterns import builtin_pattern
    >>> from endo3d.sim.device import default_device, other_device
    >>> pat = builtin_pattern("direct")
    >>> [stripe_order(CodedModel(d.camera_model(), d.projector_model(pat), pat, 1.0, (15.0, 60.0)))
    ...  for d in (default_device(), other_device())]
    [1, 1]
    """
    return _stripe_order(model.camera, model.projector, tuple(model.alphas), tuple(model.depth_range_mm))


@lru_cache(maxsize=16)
def _stripe_order(camera: Camera, projector: Projector, alphas: tuple, depth_range_mm: tuple) -> int:
    al = np.sort(np.asarray(alphas))
    k = int(np.argmin(np.abs(al)))
    a0, a1 = (al[k], al[k + 1]) if k + 1 < al.size else (al[k - 1], al[k])
    z = 0.5 * (depth_range_mm[0] + depth_range_mm[1])
    R, c = projector.R_cam_from_proj, projector.centre_cam
    pts = []
    for a in (a0, a1):
        d = R @ np.array([a, 0.0, np.sqrt(1.0 - a * a)])
        pts.append(c + d * (z - c[2]) / d[2])
    u = camera.project(np.array(pts))[0][:, 0]
    return 1 if u[1] >= u[0] else -1


def decode_stripes(det: StripeDetection, model: CodedModel, options: DecodeOptions = DecodeOptions()) -> Decoded:
    """Identify every track of a stripe detection with a stripe of the pattern (or leave it out).

    Parameters
    ----------
    det : StripeDetection
    model : CodedModel
    options : DecodeOptions

    Returns
    -------
    Decoded
    """
    opt = options
    zlo, zhi = opt.hypothesis_depths_mm(model.depth_range_mm)
    T = det.n_tracks
    track_label = np.full(T, -1, np.int32)
    track_score = np.zeros(T)
    track_post = np.zeros(T)
    track_reason = np.full(T, K.SKIPPED, np.int8)
    track_best = np.full(T, -1, np.int32)
    tab = _pattern_tables(model.pattern)
    apex, axis, front, R = _cone_frame(model.projector)
    # the tracks' peaks, each track by row: track t is tidx[toff[t]:toff[t + 1]]
    tidx, toff = det.track_groups()
    uv = np.ascontiguousarray(det.uv, dtype=np.float64)

    # rows of each track long enough to read; the epipolar constraint at three points along it (a
    # long track can leave the range) leaves the candidate stripes, whose cones are intersected at
    # every 8th row (beta and depth vary smoothly along a track) for the code score
    sampled, roff, rows, u, lit, soff, sub_j, sub_f, query_uv = K.sample_tracks(
        uv, np.ascontiguousarray(det.amplitude), tidx, toff, opt.min_track_rows, opt.row_step, opt.rel_lit)
    rays = np.ascontiguousarray(model.camera.rays_at(query_uv, opt.ray_grid_px))
    alphas = tab.alpha * model.alpha_scale
    coff, cand = K.candidates(rays, sampled, alphas, apex, axis, front, _CONE_TOLS, zlo, zhi)
    c_sub, sub_beta, sub_z = K.sub_geometry(rays, coff, cand, soff, alphas, apex, axis, front, R, _CONE_TOLS)
    eoff, c_row, n_dashed, state, step, good = K.element_states(
        roff, soff, sub_j, sub_f, coff, cand, c_sub, sub_beta, sub_z, tab.prm, zlo, zhi,
        opt.min_periods * tab.longest_period, 0.5 * opt.edge_tol_beta)
    # the continuous stripes' predictions are sharp: their rows' log-likelihoods are one of two values
    gain = 1 - 2 * opt.error_rate
    log_disagree, log_agree = np.log(np.array([opt.error_rate + gain * 0.0, opt.error_rate + gain * 1.0]))
    score = K.code_scores(step, state, lit, roff, coff, eoff, c_row, n_dashed, good, opt.error_rate, log_disagree,
                          log_agree, opt.outside_likelihood, float(np.log(opt.outside_likelihood)))
    decoded, koff, kidx, logl = K.code_loglik(step, roff, coff, c_row, good, opt.row_step / opt.rows_per_observation)
    track_reason[sampled & ~decoded] = K.NO_STRIPE

    # neighbourhood: link tracks that are neighbours along image rows into patches of surface, with
    # the stripe step between them; a patch is then identified as a whole (one offset for all its
    # tracks), from the sum of its tracks' code evidence
    links = K.neighbour_links(decoded, roff, rows, u, sub_j, sub_f, opt.row_step, cand, c_sub, sub_z, koff, kidx,
                              logl, _NEAR_PX, opt.neighbour_depth_rel, stripe_order(model))
    pos, moff, members, lo_offset, ooff, shifted = K.patch_offsets(decoded, links, cand, koff, kidx, logl,
                                                                   opt.skip_penalty)
    K.identify_patches(np.exp(shifted), pos, moff, members, lo_offset, ooff, links, cand, koff, kidx, score,
                       tab.dashed, opt.min_posterior, opt.min_score, track_label, track_score, track_post,
                       track_reason, track_best)

    # tracks their code cannot identify (too short, ambiguous) next to an identified one: the stripe
    # under which they continue its surface, if their own dashes agree
    track_via = np.zeros(T, bool)
    for _ in range(opt.fill_rounds if opt.fill_from_neighbours else 0):
        new = K.neighbour_fill(sampled, roff, rows, u, lit, sub_j, sub_f, opt.row_step, coff, cand, c_sub, sub_z,
                               sub_beta, tab.prm, zlo, zhi, 0.5 * opt.edge_tol_beta, opt.neighbour_depth_rel,
                               opt.fill_min_shared, opt.fill_min_rows, opt.min_score, opt.fill_confidence,
                               opt.fill_nearer_guard, track_label, track_score, track_post, track_reason)
        if not new.any():
            break
        track_via |= new

    # per point: a piece of another stripe's light linked into a track across an occlusion agrees
    # badly with the code of its dash; it lowers the confidence of those points only
    seg_odds, on_dash = K.segment_steps(uv, tidx, toff, roff, rows, sub_j, sub_f, coff, cand, c_sub, sub_beta,
                                        tab.prm, track_label, 0.5 * opt.edge_tol_beta)
    exp_inplace(seg_odds)
    stripe, stripe_id, conf, reason = K.point_outputs(seg_odds, tidx, toff, np.ascontiguousarray(det.segment), on_dash,
                                                      track_label, track_score, track_post, track_reason, tab.ids)
    return Decoded(stripe, stripe_id, conf, reason, track_label, track_score, track_post, track_reason, track_best,
                   track_via)
