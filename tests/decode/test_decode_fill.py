"""Identifying a track its code cannot tell from an identified neighbour (``DecodeOptions.fill_from_neighbours``).

A track of a rendered wall is cut down to a fragment too short to read its dash code on its own
(fewer rows than 1.5 of the longest dash periods in beta): the first pass leaves it out, the fill
identifies it as the stripe whose surface continues its neighbours'. The same fragment with its
dashes where its stripe has gaps is left out: the depths agree, the code does not.
"""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.decode import CodedModel, DecodeOptions, decode_stripes
from endo3d.decode import reference
from endo3d.detect.stripes import StripeDetection, detect_stripes

OFF = DecodeOptions(fill_from_neighbours=False)


@pytest.fixture(scope="module")
def wall(coded_frames):
    img, w, cam, proj, pat = coded_frames(640)["default", "direct", "wall"]
    det = detect_stripes(img, w)
    model = CodedModel(cam, proj, pat, 1.0, (15.0, 60.0))
    return det, model


def _subset(det: StripeDetection, keep: np.ndarray, extra: dict | None = None) -> StripeDetection:
    """The detection with only the peaks ``keep`` (and ``extra`` peaks added), in row order."""
    fields = ("sigma_px", "amplitude", "width_px", "segment", "track", "scatter_px")
    arr = {f: getattr(det, f)[keep] for f in fields}
    uv = det.uv[keep]
    if extra:
        uv = np.r_[uv, extra["uv"]]
        for f in fields:
            arr[f] = np.r_[arr[f], extra[f]].astype(getattr(det, f).dtype)
    order = np.lexsort((uv[:, 0], uv[:, 1]))
    return StripeDetection(uv=uv[order], noise=det.noise, n_tracks=det.n_tracks,
                           **{f: a[order] for f, a in arr.items()})


def _a_track_between_identified_neighbours(det, dec, pattern):
    """A long identified track whose neighbours one stripe away on both sides are identified, of a
    stripe whose dash gaps are long enough to see at this resolution (the blur fills a gap of 3 rows)."""
    tracks = det.track_indices()
    by_label = {int(dec.track_label[t]): t for t in range(det.n_tracks) if dec.track_label[t] >= 0}
    for lab, t in sorted(by_label.items(), key=lambda kv: -tracks[kv[1]].size):
        st = pattern.stripes[lab]
        if (lab - 1 in by_label and lab + 1 in by_label and tracks[t].size > 150
                and (1 - st.duty) * st.period >= 0.02):
            return t, lab
    raise AssertionError("no track with identified neighbours on the wall")


def _fragment(det, t, n_rows):
    """Peaks of track t within n_rows around its middle row, and the keep mask that cuts it there."""
    idx = det.track_indices()[t]
    v = det.uv[idx, 1]
    mid = v[v.size // 2]
    frag = idx[(v >= mid - n_rows // 2) & (v < mid + n_rows // 2)]
    keep = np.ones(det.uv.shape[0], bool)
    keep[idx] = False
    keep[frag] = True
    return frag, keep


def _label_of(det, dec, rows_lo, rows_hi, u_near):
    """The label of the track whose peaks lie in those rows near u (the cut track)."""
    sel = (det.uv[:, 1] >= rows_lo) & (det.uv[:, 1] < rows_hi) & (np.abs(det.uv[:, 0] - u_near) < 3)
    tr = np.unique(det.track[sel])
    assert tr.size == 1 and tr[0] >= 0
    return int(tr[0]), int(dec.track_label[tr[0]]), int(dec.track_reason[tr[0]])


def _cut_fragment(det, model):
    """A track with identified neighbours cut down to a 26-row fragment: (label, fragment peaks, the
    cut detection, its rows v0-v1 and u near the fragment)."""
    dec = decode_stripes(det, model)
    t, lab = _a_track_between_identified_neighbours(det, dec, model.pattern)
    frag, keep = _fragment(det, t, 26)
    cut = _subset(det, keep)
    return lab, frag, cut, det.uv[frag, 1].min(), det.uv[frag, 1].max() + 1, float(np.median(det.uv[frag, 0]))


def test_a_short_track_is_identified_from_its_neighbours(wall):
    det, model = wall
    lab, frag, cut, v0, v1, u0 = _cut_fragment(det, model)
    # alone, the fragment's code is unreadable
    tc, lab_off, why = _label_of(cut, decode_stripes(cut, model, OFF), v0, v1, u0)
    assert lab_off == -1 and why == 2
    got = decode_stripes(cut, model)
    tc, lab_on, why = _label_of(cut, got, v0, v1, u0)
    assert (lab_on, why) == (lab, 0) and got.track_via[tc]
    assert 0.9 <= got.track_score[tc] <= 1.0
    # its posterior: its neighbours' (>= min_posterior) times the prior that it continues their surface
    prior, floor = DecodeOptions().fill_confidence, DecodeOptions().min_posterior
    assert prior * floor <= got.track_posterior[tc] <= prior
    # the first pass's identities are kept as they were; the fill only adds
    first = decode_stripes(cut, model, OFF)
    was = first.track_label >= 0
    np.testing.assert_array_equal(got.track_label[was], first.track_label[was])
    assert not got.track_via[was].any() and np.all(got.track_label[got.track_via] >= 0)
    # and the plain reference fills the same track
    plain = reference.decode_stripes(cut, model)
    np.testing.assert_array_equal(plain.track_label, got.track_label)
    np.testing.assert_array_equal(plain.track_via, got.track_via)


def test_a_short_track_whose_dashes_disagree_is_left_out(wall):
    """The fragment's dashes moved into its stripe's gaps (peaks where it is dark, none where it is
    lit): its depth still continues the neighbours' surface, but its code contradicts the stripe."""
    det, model = wall
    dec = decode_stripes(det, model)
    t, lab = _a_track_between_identified_neighbours(det, dec, model.pattern)
    frag, keep = _fragment(det, t, 26)
    v = det.uv[frag, 1]
    rows = np.arange(v.min(), v.max() + 1)
    dark = rows[~np.isin(rows, v)]
    assert dark.size >= 5  # the fragment holds a dash gap
    # peaks in the dark rows (u along the fragment), none in the lit ones
    fit = np.polyfit(v, det.uv[frag, 0], 1)
    n = dark.size
    new_seg = det.segment.max() + 1 + np.cumsum(np.r_[0, np.diff(dark) > 1])
    extra = {"uv": np.c_[np.polyval(fit, dark), dark], "sigma_px": np.full(n, 0.05),
             "amplitude": np.full(n, float(np.median(det.amplitude[frag]))), "width_px": np.full(n, 1.5),
             "segment": new_seg, "track": np.full(n, t), "scatter_px": np.zeros(n)}
    keep[frag] = False
    flipped = _subset(det, keep, extra)
    got = decode_stripes(flipped, model)
    tc, lab_on, why = _label_of(flipped, got, dark.min(), dark.max() + 1, float(np.median(extra["uv"][:, 0])))
    assert tc == t and lab_on == -1 and not got.track_via[tc]
    plain = reference.decode_stripes(flipped, model)
    np.testing.assert_array_equal(plain.track_label, got.track_label)


def test_without_the_fill_nothing_is_identified_from_a_neighbour(wall):
    det, model = wall
    dec = decode_stripes(det, model, OFF)
    assert not dec.track_via.any()


def test_no_fill_where_a_nearer_stripe_reads_as_well(wall):
    """The same fragment, with a pattern in which the stripe that would put it nearer (as on an
    instrument in front of the wall) carries the very same dashes: continuity cannot tell the two
    apart, so the fill leaves it out (``fill_nearer_guard``); without the guard it fills."""
    import dataclasses

    from endo3d.patterns.pattern import Pattern

    det, model = wall
    lab, frag, cut, v0, v1, u0 = _cut_fragment(det, model)
    # the stripes' depths along the fragment's middle ray: the nearest one nearer than its own
    n = len(model.pattern.stripes)
    ray = model.camera.rays_at(det.uv[frag[frag.size // 2]][None, :])
    z = model.cone_points(np.repeat(ray, n, axis=0), np.arange(n))[:, 2]
    lo = DecodeOptions().hypothesis_depths_mm(model.depth_range_mm)[0]
    nearer = [k for k in range(n) if np.isfinite(z[k]) and lo <= z[k] < z[lab] * (1 - 0.15 / 3)]
    k = max(nearer, key=lambda j: z[j])
    own = model.pattern.stripes[lab]
    twin = dataclasses.replace(model.pattern.stripes[k], period=own.period, duty=own.duty, phase=own.phase,
                               code=own.code)
    p = model.pattern
    pat2 = Pattern(p.name, p.image, p.alpha_range, p.beta_range, p.wavelength_nm,
                   tuple(twin if s.id == twin.id else s for s in p.stripes))
    model2 = CodedModel(model.camera, model.projector, pat2, model.alpha_scale, model.depth_range_mm)
    _, lab_guard, _ = _label_of(cut, decode_stripes(cut, model2), v0, v1, u0)
    _, lab_free, _ = _label_of(cut, decode_stripes(cut, model2, DecodeOptions(fill_nearer_guard=False)), v0, v1, u0)
    assert lab_guard == -1 and lab_free == lab
    _, lab_plain, _ = _label_of(cut, reference.decode_stripes(cut, model2), v0, v1, u0)
    assert lab_plain == -1


def test_decode_options_are_checked():
    with pytest.raises(ValueError, match="outside_likelihood"):
        DecodeOptions(outside_likelihood=0.0)
