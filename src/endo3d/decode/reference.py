"""The stripe decoder in plain NumPy: what :func:`endo3d.decode.decode_stripes` computes, readably.

This is the reference the Numba kernels of :mod:`endo3d.decode._kernels` are tested against
(``tests/decode/test_decode_reference.py``, identities compared on rendered frames) and what
``tools/decode_harness.py`` compares them with on a larger set. It is the decoder as it was written
before the speed work, loop by loop and track by track, with the same settings
(:class:`~endo3d.decode.stripes.DecodeOptions`) and the same outputs
(:class:`~endo3d.decode.stripes.Decoded`). Read it to learn what a step does; change a step here
first, then in the kernels, and keep the two equal.

The steps (see :mod:`endo3d.decode.stripes` for why):

1. per track long enough to read, the sampled rows, their u and whether each row is lit
   (:func:`track_samples`);
2. the candidate stripes: those whose cones the track's rays meet within the depth range at three
   points along it (:func:`candidate_stripes`);
3. per candidate, the projector's beta and the depth at every 8th sampled row, the code score and
   log-likelihood of the dashes read there (:func:`score_track`);
4. links between neighbouring tracks with the stripe step between them (:func:`neighbour_links`),
   patches of linked tracks (:func:`patches`), one offset per patch (:func:`identify_patch`);
5. checks against the neighbours (:func:`check_links`);
6. the tracks their code cannot identify, from an identified neighbour whose surface they continue
   (:func:`neighbour_fill`), and, per point, the agreement of its dash with the identified stripe's
   code (:func:`segment_agreement`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import median_filter

from endo3d.decode.stripes import CodedModel, Decoded, DecodeOptions, stripe_order
from endo3d.detect.stripes import StripeDetection
from endo3d.patterns.pattern import Pattern

# the reasons of DECODE_REASONS, by name
_IDENTIFIED, _SKIPPED, _NO_STRIPE, _AMBIGUOUS, _CODE_MISMATCH, _CONTRADICTS, _NOT_ON_TRACK = range(7)
#: neighbouring pairs of tracks within this distance (px, in row and in u) give the typical gap
_NEAR_PX = 250.0
#: rows between the sub-sampled rows where rays are intersected (beta and depth vary smoothly)
_SUB_STEP = 8


@dataclass
class _Track:
    """What the decoder keeps of one read track."""

    idx: np.ndarray  # peak indices
    rows: np.ndarray  # sampled rows
    u: np.ndarray  # u at sampled rows (interpolated in gaps)
    lit: np.ndarray  # observed lit at sampled rows
    cand: np.ndarray  # candidate stripe indices
    logl: np.ndarray  # log-likelihood per candidate
    score: np.ndarray  # code score per candidate
    row_depth: np.ndarray  # (n_cand, n_rows) depth per sampled row
    row_beta: np.ndarray | None = None  # (n_cand, n_rows) projector beta per sampled row
    # all the candidates the depth range leaves (readable or not), their depth and beta per row
    cand_all: np.ndarray | None = None
    depth_all: np.ndarray | None = None
    beta_all: np.ndarray | None = None


def track_samples(det: StripeDetection, idx: np.ndarray, step: int, rel_lit: float):
    """Sampled rows of a track, its u there (interpolated across gaps) and whether each row is lit.

    A row is lit when the track has a peak there of at least ``rel_lit`` times the running median
    amplitude of the track: blur and defocus leave a faint remnant in a short dash gap, which the
    noise threshold alone would count as lit.
    """
    v = det.uv[idx, 1]
    u = det.uv[idx, 0]
    amp = det.amplitude[idx].astype(np.float64)
    ref = median_filter(amp, size=min(41, 2 * (amp.size // 2) + 1), mode="nearest")
    strong = amp >= rel_lit * ref
    r0, r1 = int(v[0]), int(v[-1])
    # rows on a grid shared by all tracks, so that neighbours are compared in the same rows
    rows = np.arange(-(-r0 // step) * step, r1 + 1, step, dtype=np.float64)
    uu = np.interp(rows, v, u)
    have = np.zeros(r1 - r0 + 1, bool)
    have[(v[strong] - r0).astype(int)] = True
    lit = have[(rows - r0).astype(int)]
    return rows, uu, lit


def candidate_stripes(det: StripeDetection, model: CodedModel, zlo: float, zhi: float,
                      grid_px: int = 1) -> list[np.ndarray]:
    """Per track, the stripes whose cone its rays meet within [zlo, zhi] at a quarter, half and three
    quarters of its length (one batched intersection for the whole frame)."""
    tri = det.track_indices()
    q = np.array([[idx[idx.size // 4], idx[idx.size // 2], idx[(3 * idx.size) // 4]] if idx.size else [0, 0, 0]
                  for idx in tri], dtype=np.int64).reshape(-1)
    n = len(model.pattern.stripes)
    if q.size == 0:
        return []
    rays = model.camera.rays_at(det.uv[q], grid_px)
    X = model.cone_points(np.repeat(rays, n, axis=0), np.tile(np.arange(n), q.size))
    z = X[:, 2].reshape(len(tri), 3, n)
    ok = (np.isfinite(z) & (z >= zlo) & (z <= zhi)).any(axis=1)
    return [np.nonzero(ok[t])[0] for t in range(len(tri))]


def _stripe_params(pattern: Pattern) -> np.ndarray:
    """(n_stripes, 6) period, duty, phase, dashed, beta_min, beta_max of a pattern's stripes."""
    return np.array([[st.period, st.duty, st.phase, float(st.dashed), st.beta_min, st.beta_max]
                     for st in pattern.stripes])


def score_track(model: CodedModel, rows, lit, cand, sub, bs, zs, opt: DecodeOptions, zlo: float = 0.0,
                 zhi: float = np.inf):
    """Code score and log-likelihood of each candidate stripe of one track.

    ``bs``, ``zs`` (n_cand, len(sub)): the projector's beta and the depth of the track's sampled rows
    ``rows[sub]`` under each candidate. Returns (score, logl) per candidate, and the depth and the
    beta (n_cand, len(rows)) per sampled row.
    """
    m = rows.size
    # linear interpolation on the common sub-grid (one set of weights for all candidates)
    rs = rows[sub]
    if sub.size >= 2:
        j = np.clip(np.searchsorted(rs, rows, side="right") - 1, 0, sub.size - 2)
        f = (rows - rs[j]) / (rs[j + 1] - rs[j])
        beta = bs[:, j] * (1 - f) + bs[:, j + 1] * f
        z = zs[:, j] * (1 - f) + zs[:, j + 1] * f
    else:
        beta = np.repeat(bs, m, axis=1)
        z = np.repeat(zs, m, axis=1)
    stripes = model.pattern.stripes
    e = opt.error_rate
    w_obs = opt.row_step / opt.rows_per_observation
    prm = _stripe_params(model.pattern)[cand]  # (k, 6): period, duty, phase, dashed, beta_min, beta_max
    per, duty, phase, dashed, bmin, bmax = (prm[:, i:i + 1] for i in range(6))
    periods = [p.period for p in stripes if p.dashed]
    need = opt.min_periods * (max(periods) if periods else 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        # rows this stripe would put out of range say nothing
        ok = np.isfinite(beta) & (z >= zlo) & (z <= zhi)
        bz = np.where(ok, beta, 0.0)
        # predicted probability of a lit row: 1 inside a dash, 0 in a gap, a soft step of width
        # edge_tol_beta at the dash ends (blur, and the calibration's error in beta)
        pp = np.where(dashed > 0, per, 1.0)
        off = (bz - phase + 0.5 * pp) % pp - 0.5 * pp
        dd = 0.5 * duty * pp - np.abs(off)
        inside = np.where(dashed > 0, 1.0 / (1.0 + np.exp(-dd / (0.5 * opt.edge_tol_beta))), 1.0)
        inside = np.where((bz >= bmin) & (bz <= bmax), inside, 0.0)
        agree = np.where(lit[None, :], inside, 1.0 - inside)
        n = ok.sum(axis=1)
        # the code needs about two of the longest periods to read: a shorter fragment fits several codes
        ext = np.where(ok, beta, -np.inf).max(axis=1) - np.where(ok, beta, np.inf).min(axis=1)
        good = (n >= 5) & (ext >= need)
        # relative to what a perfect observation would score (rows at a soft dash end count half)
        perfect = (np.maximum(inside, 1.0 - inside) * ok).sum(axis=1)
        score = np.where(good, (agree * ok).sum(axis=1) / np.maximum(perfect, 1e-12), 0.0)
        # a row out of range is a coin toss (outside_likelihood), not an agreement
        row_log = np.where(ok, np.log(e + (1 - 2 * e) * agree), np.log(opt.outside_likelihood))
        logl = np.where(good, w_obs * row_log.sum(axis=1), -np.inf)
    return score, logl, z, beta


def neighbour_links(tracks: dict[int, _Track], opt: DecodeOptions, order: int = 1) -> list[tuple[int, int, int, int]]:
    """(left, right, stripe step, shared rows) for tracks that are immediate neighbours along rows;
    the step in stripe labels (``order``: +1 if the index grows with u, -1 if it falls).

    The step comes from the image: the gap between the two tracks over the gap between neighbouring
    stripes around them (the 30th percentile of the neighbour gaps within 250 px: most neighbours are
    one stripe apart, and the spacing changes smoothly over a surface). A step that is not close to a
    whole number (1 to 3) is no link. The two tracks' depths must then agree under that step (a
    continuous surface): a depth edge between them is no link either.
    """
    # every other shared row is plenty for medians of gaps and depths (and halves the work)
    pairs = [(k, r[::2] if r.size > 40 else r) for k, r in neighbour_pairs_rows(tracks).items() if r.size >= 8]
    if not pairs:
        return []
    info = []
    for (a, b), rows in pairs:
        ta, tb = tracks[a], tracks[b]
        ia = np.clip(np.searchsorted(ta.rows, rows), 0, ta.rows.size - 1)
        ib = np.clip(np.searchsorted(tb.rows, rows), 0, tb.rows.size - 1)
        g = float(np.median(tb.u[ib] - ta.u[ia]))
        info.append((float(np.median(rows)), float(np.median(ta.u[ia])), g))
    I = np.array(info)
    out = []
    for ((a, b), rows), (r0, u0, g) in zip(pairs, I):
        near = (np.abs(I[:, 0] - r0) < _NEAR_PX) & (np.abs(I[:, 1] - u0) < _NEAR_PX)
        typ = float(np.percentile(I[near, 2], 30))
        if typ <= 0:
            continue
        q = g / typ
        d = round(q)
        if not (1 <= d <= 3) or abs(q - d) > 0.3:
            continue
        ta, tb = tracks[a], tracks[b]
        ia = int(np.argmax(ta.logl))
        ka = int(ta.cand[ia])
        d = order * d  # the step in stripe labels: toward +u the index grows or falls by one a stripe
        jb = np.nonzero(tb.cand == ka + d)[0]
        if jb.size == 0:
            continue
        za = _depth_at(ta, ia, rows)
        rel = _finite_median(np.abs(za - _depth_at(tb, int(jb[0]), rows)) / za)
        # the tolerance: a third of the depth step that one stripe more would make
        jn = np.nonzero(tb.cand == ka + d + order)[0]
        if jn.size:
            step = _finite_median(np.abs(_depth_at(tb, int(jn[0]), rows) - za) / za)
            tol = min(opt.neighbour_depth_rel, max(step / 3, 0.005))
        else:
            tol = opt.neighbour_depth_rel / 3
        if np.isfinite(rel) and rel <= tol:
            out.append((a, b, d, int(rows.size)))
    return out


def _finite_median(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _depth_at(tr: _Track, i: int, rows: np.ndarray) -> np.ndarray:
    j = np.searchsorted(tr.rows, rows)
    j = np.clip(j, 0, tr.rows.size - 1)
    return tr.row_depth[i, j]


def neighbour_pairs_rows(tracks: dict[int, _Track]) -> dict[tuple[int, int], np.ndarray]:
    """Shared rows of each pair (left, right) of tracks that are immediate neighbours in those rows."""
    if not tracks:
        return {}
    A = np.concatenate([np.c_[tr.rows, tr.u, np.full(tr.rows.size, t)] for t, tr in tracks.items()])
    A = A[np.lexsort((A[:, 1], A[:, 0]))]
    same = A[1:, 0] == A[:-1, 0]
    left = A[:-1, 2][same].astype(np.int64)
    right = A[1:, 2][same].astype(np.int64)
    rows = A[1:, 0][same]
    key = left * 1_000_000 + right
    order = np.argsort(key, kind="stable")
    key, rows = key[order], rows[order]
    uniq, start = np.unique(key, return_index=True)
    ends = np.r_[start[1:], key.size]
    return {(int(k // 1_000_000), int(k % 1_000_000)): rows[s:e] for k, s, e in zip(uniq, start, ends)}


def patches(track_ids: list[int], links: list[tuple[int, int, int, int]]):
    """Patch label and stripe position of each track: a union-find with offsets, strongest links first;
    a link that contradicts the positions already fixed is not used."""
    parent = {t: t for t in track_ids}
    off = {t: 0 for t in track_ids}  # position of t minus position of parent[t]

    def find(t: int) -> tuple[int, int]:
        """(root, position of t relative to the root), compressing the path."""
        path = []
        while parent[t] != t:
            path.append(t)
            t = parent[t]
        root, acc = t, 0
        for x in reversed(path):  # nearest to the root first
            acc += off[x]
            off[x] = acc
            parent[x] = root
        return root, (off[path[0]] if path else 0)

    for a, b, d, _n in sorted(links, key=lambda x: -x[3]):
        (ra, pa), (rb, pb) = find(a), find(b)
        if ra != rb:  # position(b) = position(a) + d; a link within a patch is already decided
            parent[rb] = ra
            off[rb] = pa + d - pb
    comp, pos = {}, {}
    for t in track_ids:
        comp[t], pos[t] = find(t)
    return comp, pos


def identify_patch(members, pos, tracks, n_stripes, opt, track_label, track_score, track_post, track_reason,
                    track_best):
    """One offset for the whole patch: label(t) = offset + pos(t), scored by the sum of code evidence."""
    p = np.array([pos[t] for t in members])
    lo = min(int(tracks[t].cand.min()) - pos[t] for t in members)
    hi = max(int(tracks[t].cand.max()) - pos[t] for t in members)
    offsets = np.arange(lo, hi + 1)
    total = np.zeros(offsets.size)
    for t, pt in zip(members, p):
        tr = tracks[t]
        lab = offsets + pt
        j = np.searchsorted(tr.cand, lab)
        jc = np.clip(j, 0, tr.cand.size - 1)
        hit = tr.cand[jc] == lab
        # a label outside the track's depth candidates counts as its worst candidate, no better
        total += np.where(hit, tr.logl[jc], tr.logl.min() - opt.skip_penalty)
    pr = np.exp(total - total.max())
    pr /= pr.sum()
    i = int(np.argmax(pr))
    for t, pt in zip(members, p):
        tr = tracks[t]
        lab = int(offsets[i] + pt)
        jj = np.nonzero(tr.cand == lab)[0]
        track_post[t] = float(pr[i])
        track_best[t] = lab if 0 <= lab < n_stripes else -1
        if jj.size == 0:
            track_reason[t] = _CONTRADICTS
            continue
        track_score[t] = float(tr.score[jj[0]])
        if pr[i] < opt.min_posterior:
            track_reason[t] = _AMBIGUOUS
        elif tr.score[jj[0]] < opt.min_score:
            track_reason[t] = _CODE_MISMATCH
        else:
            track_label[t] = lab
            track_reason[t] = _IDENTIFIED


def own_agreement(tr: _Track, j: int, stripe, opt: DecodeOptions, zlo: float, zhi: float) -> tuple[float, int]:
    """(score, rows used): the code score of the track's candidate ``j`` (of ``cand_all``), the
    pattern stripe ``stripe``, over all its sampled rows in range, however short the track."""
    b, z = tr.beta_all[j], tr.depth_all[j]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(b) & (z >= zlo) & (z <= zhi)
    b = b[ok]
    if b.size == 0:
        return 0.0, 0
    on = (b >= stripe.beta_min) & (b <= stripe.beta_max)
    if stripe.dashed:
        p = stripe.period
        dd = 0.5 * stripe.duty * p - np.abs((b - stripe.phase + 0.5 * p) % p - 0.5 * p)
        x = np.where(on, 1.0 / (1.0 + np.exp(-dd / (0.5 * opt.edge_tol_beta))), 0.0)
    else:
        x = np.where(on, 1.0, 0.0)
    agree = np.where(tr.lit[ok], x, 1.0 - x)
    return float(np.sum(agree) / max(np.sum(np.maximum(x, 1.0 - x)), 1e-12)), int(b.size)


def _median_in_range(z: np.ndarray, zlo: float, zhi: float) -> float:
    """Median of the depths within [zlo, zhi] (NaN if none)."""
    with np.errstate(invalid="ignore"):
        z = z[(z >= zlo) & (z <= zhi)]
    return float(np.median(z)) if z.size else np.nan


def neighbour_fill(sampled: dict[int, _Track], pattern: Pattern, opt: DecodeOptions, zlo: float, zhi: float,
                   track_label, track_score, track_post, track_reason, T: int) -> np.ndarray:
    """Identify the tracks their code cannot (too short to read, or ambiguous) from an identified
    neighbour along image rows: the candidate whose depths continue the neighbour's surface (median
    relative difference over the shared rows, within a third of the depth step one stripe more or
    less would make, 1 to 3 stripes from the neighbour's), if neighbours on both sides agree and the
    track's own dashes agree with that stripe's code (:func:`own_agreement`) and no candidate nearer
    by more than a third of ``neighbour_depth_rel`` agrees too (``fill_nearer_guard``); its
    posterior is the smallest of its neighbours' times ``fill_confidence``. In place; returns the (T,) mask of the
    tracks identified here."""
    via = np.zeros(T, bool)
    ident = {t for t in sampled if track_label[t] >= 0}
    open_ = {t for t, tr in sampled.items()
             if track_label[t] < 0 and tr.cand_all.size and track_reason[t] in (_NO_STRIPE, _AMBIGUOUS)}
    if not open_:
        return via
    both = {t: sampled[t] for t in sorted(ident | open_)}
    shared: dict[tuple[int, int], list[np.ndarray]] = {}
    for (a, b), rows in neighbour_pairs_rows(both).items():
        if a in open_ and b in ident:
            shared.setdefault((a, b), []).append(rows)
        elif b in open_ and a in ident:
            shared.setdefault((b, a), []).append(rows)
    prop: dict[int, int] = {}
    post: dict[int, float] = {}
    conflict: set[int] = set()
    for (w, nb), parts in sorted(shared.items()):
        rows = np.concatenate(parts)
        lab = int(track_label[nb])
        trw, trn = sampled[w], sampled[nb]
        jn = np.nonzero(trn.cand_all == lab)[0]
        if rows.size < opt.fill_min_shared or jn.size == 0:
            continue
        zn = trn.depth_all[jn[0], np.searchsorted(trn.rows, rows)]
        zw = trw.depth_all[:, np.searchsorted(trw.rows, rows)]  # (n_cand, n_shared)
        rel = np.array([_finite_median(np.abs(z - zn) / zn) for z in zw])
        if not np.isfinite(rel).any():
            continue
        best = int(np.nanargmin(rel))
        k = int(trw.cand_all[best])
        if not 1 <= abs(k - lab) <= 3:
            continue
        thirds = []
        for dk in (-1, 1):
            jo = np.nonzero(trw.cand_all == k + dk)[0]
            if jo.size:
                d3 = _finite_median(np.abs(zw[jo[0]] - zw[best]) / zw[best]) / 3
                if np.isfinite(d3):
                    thirds.append(d3)
        tol = min(max(min(thirds), 0.005), opt.neighbour_depth_rel) if thirds else opt.neighbour_depth_rel / 3
        if rel[best] <= tol:
            if w not in prop:
                prop[w], post[w] = k, float(track_post[nb])
            elif prop[w] != k:
                conflict.add(w)
            else:
                post[w] = min(post[w], float(track_post[nb]))
    for w in sorted(prop):
        if w in conflict:
            continue
        tr = sampled[w]
        j = int(np.nonzero(tr.cand_all == prop[w])[0][0])
        sc, n_used = own_agreement(tr, j, pattern.stripes[prop[w]], opt, zlo, zhi)
        if n_used >= opt.fill_min_rows and sc >= opt.min_score and opt.fill_nearer_guard:
            # a nearer stripe whose dashes fit too: the track may lie on an object in front
            zc = _median_in_range(tr.depth_all[j], zlo, zhi)
            for j2 in range(tr.cand_all.size):
                if j2 != j and _median_in_range(tr.depth_all[j2], zlo, zhi) < zc * (1 - opt.neighbour_depth_rel / 3):
                    sc2, n2 = own_agreement(tr, j2, pattern.stripes[int(tr.cand_all[j2])], opt, zlo, zhi)
                    if n2 >= opt.fill_min_rows and sc2 >= opt.min_score:
                        sc = -1.0
                        break
        if n_used >= opt.fill_min_rows and sc >= opt.min_score:
            track_label[w], track_score[w], track_reason[w] = prop[w], sc, _IDENTIFIED
            track_post[w] = post[w] * opt.fill_confidence
            via[w] = True
    return via


def segment_agreement(det: StripeDetection, tracks: dict, track_label: np.ndarray, pattern: Pattern,
                       opt: DecodeOptions) -> np.ndarray:
    """(P,) per peak, how well its segment (its dash) agrees with the identified stripe's code, in [0, 1].

    The mean predicted probability of being lit over the segment's peaks, relative to the best a
    dash can score under the soft dash ends; 1 for continuous stripes and unidentified tracks. A
    piece of another stripe's light linked into a track across an occlusion scores low: it lowers
    the confidence of those points only, not of the whole track.
    """
    out = np.ones(det.uv.shape[0])
    for t, tr in tracks.items():
        k = track_label[t]
        if k < 0 or tr.beta_all is None or not pattern.stripes[k].dashed:
            continue
        st = pattern.stripes[k]
        j = int(np.nonzero(tr.cand_all == k)[0][0])
        b = np.interp(det.uv[tr.idx, 1], tr.rows, tr.beta_all[j])
        d = 0.5 * st.duty * st.period - np.abs(st.dash_offset(b))
        p_lit = 1.0 / (1.0 + np.exp(-d / (0.5 * opt.edge_tol_beta)))
        seg = det.segment[tr.idx]
        _, inv = np.unique(seg, return_inverse=True)
        mean = np.bincount(inv, p_lit) / np.bincount(inv)
        out[tr.idx] = np.clip(mean[inv] / 0.9, 0.0, 1.0)  # a correct dash scores about 0.9 or more
    return out


def _checkneighbour_links(links, pattern: Pattern, track_label: np.ndarray, track_reason: np.ndarray) -> None:
    """Leave out tracks whose identity the neighbourhood does not support (in place).

    A link between two identified tracks whose labels differ by another step than the link's says
    that one of them is wrong, and nothing tells which: both are left out. A continuous stripe has no
    code of its own: it keeps its identity only next to an identified dashed stripe one step away.
    """
    bad = set()
    for a, b, d, _n in links:
        la, lb = track_label[a], track_label[b]
        if la >= 0 and lb >= 0 and lb - la != d:
            bad.update((a, b))
    for t in bad:
        track_label[t] = -1
        track_reason[t] = _CONTRADICTS
    dashed = np.array([s.dashed for s in pattern.stripes])
    if dashed.all():
        return
    supported = set()
    for a, b, d, _n in links:
        la, lb = track_label[a], track_label[b]
        if abs(d) == 1 and la >= 0 and lb == la + d:
            if dashed[la]:
                supported.add(b)
            if dashed[lb]:
                supported.add(a)
    for t in np.nonzero(track_label >= 0)[0]:
        if not dashed[track_label[t]] and t not in supported:
            track_label[t] = -1
            track_reason[t] = _CONTRADICTS


def decode_stripes(det: StripeDetection, model: CodedModel, options: DecodeOptions = DecodeOptions()) -> Decoded:
    """What :func:`endo3d.decode.decode_stripes` returns, computed track by track in plain NumPy
    (its arguments and result; ~10x slower: ~45 ms against ~4 ms on an HD frame)."""
    opt = options
    P = det.uv.shape[0]
    zlo, zhi = opt.hypothesis_depths_mm(model.depth_range_mm)
    T = det.n_tracks
    track_label = np.full(T, -1, np.int32)
    track_score = np.zeros(T)
    track_post = np.zeros(T)
    track_reason = np.full(T, _SKIPPED, np.int8)
    track_best = np.full(T, -1, np.int32)
    tracks: dict[int, _Track] = {}  # the tracks with a readable candidate
    sampled: dict[int, _Track] = {}  # and those without
    cands = candidate_stripes(det, model, zlo, zhi, opt.ray_grid_px)
    todo = []
    for t, idx in enumerate(det.track_indices()):
        if idx.size == 0:
            continue
        v = det.uv[idx, 1]
        if v[-1] - v[0] + 1 < opt.min_track_rows or idx.size < opt.min_track_rows // 2:
            continue
        # the epipolar constraint at three points along the track (a long track can leave the range)
        cand = cands[t]
        if cand.size == 0:
            track_reason[t] = _NO_STRIPE
            continue
        rows, u, lit = track_samples(det, idx, opt.row_step, opt.rel_lit)
        # beta and depth vary smoothly along a track: intersect every 8th sample, interpolate between
        sub = np.unique(np.r_[np.arange(0, rows.size, _SUB_STEP), rows.size - 1])
        todo.append((t, idx, rows, u, lit, cand, sub))
    # one batched ray-cone intersection for all tracks and all their candidates
    if todo:
        rays = model.camera.rays_at(np.concatenate([np.c_[u[sub], rows[sub]] for _, _, rows, u, _, _, sub in todo]),
                                     opt.ray_grid_px)
        starts = np.cumsum([0] + [sub.size for *_, sub in todo])
        ray_i = np.concatenate([np.tile(np.arange(a, b), c.size) for (*_, c, _), a, b
                                in zip(todo, starts[:-1], starts[1:])])
        str_i = np.concatenate([np.repeat(c, sub.size) for *_, c, sub in todo])
        X = model.cone_points(rays[ray_i], str_i)
        B = model.projector.dircos_from_cam(X)[:, 1]
        Z = X[:, 2]
        pos = 0
        for t, idx, rows, u, lit, cand, sub in todo:
            n = cand.size * sub.size
            bs = B[pos:pos + n].reshape(cand.size, sub.size)
            zs = Z[pos:pos + n].reshape(cand.size, sub.size)
            pos += n
            score, logl, zrow, brow = score_track(model, rows, lit, cand, sub, bs, zs, opt, zlo, zhi)
            keep = np.isfinite(logl)
            tr = _Track(idx, rows, u, lit, cand[keep], logl[keep], score[keep], zrow[keep], brow[keep],
                        cand, zrow, brow)
            sampled[t] = tr
            if not keep.any():
                track_reason[t] = _NO_STRIPE
                continue
            tracks[t] = tr

    # neighbourhood: link tracks that are neighbours along image rows into patches of surface, with
    # the stripe step between them; a patch is then identified as a whole (one offset for all its
    # tracks), from the sum of its tracks' code evidence
    links = neighbour_links(tracks, opt, stripe_order(model))
    comp, pos = patches(list(tracks), links)
    for c in np.unique(list(comp.values())) if comp else []:
        members = [t for t in tracks if comp[t] == c]
        identify_patch(members, pos, tracks, len(model.pattern.stripes), opt, track_label, track_score,
                        track_post, track_reason, track_best)

    _checkneighbour_links(links, model.pattern, track_label, track_reason)
    via = np.zeros(T, bool)
    for _ in range(opt.fill_rounds if opt.fill_from_neighbours else 0):
        new = neighbour_fill(sampled, model.pattern, opt, zlo, zhi, track_label, track_score, track_post, track_reason, T)
        if not new.any():
            break
        via |= new
    seg_agree = segment_agreement(det, sampled, track_label, model.pattern, opt)

    stripe = np.full(P, -1, np.int32)
    conf = np.zeros(P)
    reason = np.full(P, _NOT_ON_TRACK, np.int8)
    for t, idx in enumerate(det.track_indices()):
        reason[idx] = track_reason[t]
        if track_label[t] >= 0:
            stripe[idx] = track_label[t]
            conf[idx] = track_post[t] * track_score[t] * seg_agree[idx]
    ids = np.array([s.id for s in model.pattern.stripes], np.int32)
    stripe_id = np.where(stripe >= 0, ids[np.maximum(stripe, 0)], -1).astype(np.int32)
    return Decoded(stripe, stripe_id, conf, reason, track_label, track_score, track_post, track_reason, track_best,
                   via)
