"""The decoder's Numba kernels against the numpy computations they stand for.

The kernels promise numpy's results bit for bit (see :mod:`endo3d.decode._kernels`): these checks
compare each helper with its plain numpy (or scipy) definition, with exact equality; exp and log,
which numpy itself rounds differently from one CPU to another, within a few ulp.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import median_filter

from endo3d.decode import CodedModel, DecodeOptions, decode_stripes
from endo3d.decode import _kernels as K
from endo3d.decode.stripes import _CONE_TOLS, _cone_frame
from endo3d.detect.stripes import StripeDetection
from endo3d.patterns import builtin_pattern


@pytest.mark.parametrize("k", [1, 2, 4, 5, 9])
def test_candidate_sums_are_numpys_sums_of_the_indexed_table(rng, k):
    # the decoder's tables come from indexing columns: numpy sums such a (k, m) table row by row
    # one column after the other (several rows) or pairwise (one row)
    m = 301
    src = rng.normal(size=(k, m + 40)) * 10.0 ** rng.integers(-6, 6, size=(k, m + 40))
    table = src[:, rng.permutation(m + 40)[:m]]
    out = np.empty(k)
    K._candidate_sums(np.ascontiguousarray(table).ravel(), np.arange(k) * m, m, out)
    np.testing.assert_array_equal(out, table.sum(axis=1))
    # the candidates' rows anywhere in a longer array
    vals = np.concatenate([rng.normal(size=7), table[::-1].ravel()])
    K._candidate_sums(vals, 7 + (k - 1 - np.arange(k)) * m, m, out)
    np.testing.assert_array_equal(out, table.sum(axis=1))


@pytest.mark.parametrize("n", [10, 11, 40, 41, 42, 300])
def test_lit_rows_are_those_above_the_running_median(rng, n):
    amp = rng.gamma(2.0, 50.0, size=n).astype(np.float32).astype(np.float64)
    amp[rng.random(n) < 0.3] *= 0.1  # faint remnants in the dash gaps
    amp[5] = amp[6]  # ties
    rel = 0.35
    want = amp >= rel * median_filter(amp, size=min(41, 2 * (n // 2) + 1), mode="nearest")
    out = np.empty(n, bool)
    K._above_running_median(amp, rel * amp, n, out, np.empty((4, n)))
    np.testing.assert_array_equal(out, want)


def test_sub_sampled_geometry_is_the_models(small_device):
    # beta and depth of the candidates at the sub-sampled rows: CodedModel.cone_points and the
    # projector's direction cosines, bit for bit
    pat = builtin_pattern("debruijn")
    proj = small_device.projector_model(pat)
    cam = small_device.camera_model()
    model = CodedModel(cam, proj, pat, 1.0, (15.0, 60.0))
    uv = np.c_[np.linspace(40.0, 440.0, 15), np.linspace(20.0, 250.0, 15)]
    rays = np.ascontiguousarray(cam.rays_at(uv))
    n_str = len(pat.stripes)
    cand = np.arange(n_str, dtype=np.int64)  # one track (no query rays), every stripe a candidate
    coff = np.array([0, n_str], np.int64)
    soff = np.array([0, uv.shape[0]], np.int64)
    apex, axis, front, R = _cone_frame(proj)
    rays3 = np.concatenate([np.full((3, 3), np.nan), rays])
    c_sub, sub_beta, sub_z = K.sub_geometry(rays3, coff, cand, soff, model.alphas, apex, axis, front, R, _CONE_TOLS)
    X = model.cone_points(np.repeat(rays, n_str, axis=0), np.tile(cand, uv.shape[0]))
    beta = proj.dircos_from_cam(X)[:, 1].reshape(uv.shape[0], n_str).T
    z = X[:, 2].reshape(uv.shape[0], n_str).T
    assert np.isfinite(z).any()
    np.testing.assert_array_equal(sub_z.reshape(n_str, -1), z)
    np.testing.assert_array_equal(sub_beta.reshape(n_str, -1), beta)
    assert (c_sub == np.arange(n_str) * uv.shape[0]).all()


def _empty_detection(n_peaks: int = 0, n_tracks: int = 0, track: np.ndarray | None = None) -> StripeDetection:
    uv = np.c_[np.full(n_peaks, 100.0), np.arange(n_peaks, dtype=float)]
    return StripeDetection(uv=uv, sigma_px=np.full(n_peaks, 0.1), amplitude=np.ones(n_peaks, np.float32),
                           width_px=np.ones(n_peaks, np.float32), segment=np.zeros(n_peaks, np.int32),
                           track=np.full(n_peaks, -1, np.int32) if track is None else track,
                           noise=1.0, n_tracks=n_tracks)


@pytest.mark.parametrize("case", ["no peaks", "no tracks", "tracks too short"])
def test_nothing_to_decode(small_device, case):
    pat = builtin_pattern("direct")
    model = CodedModel(small_device.camera_model(), small_device.projector_model(pat), pat, 1.0, (15.0, 60.0))
    if case == "no peaks":
        det = _empty_detection()
    elif case == "no tracks":
        det = _empty_detection(30)
    else:  # two tracks of 6 rows each
        det = _empty_detection(12, 2, np.repeat(np.arange(2, dtype=np.int32), 6))
    dec = decode_stripes(det, model, DecodeOptions())
    P, T = det.uv.shape[0], det.n_tracks
    assert dec.stripe.shape == dec.confidence.shape == dec.reason.shape == (P,)
    assert dec.track_label.shape == dec.track_reason.shape == (T,)
    assert (dec.stripe == -1).all() and (dec.track_label == -1).all()
    assert (dec.reason == (1 if T else 6)).all()


def test_one_track_with_many_candidates_stays_within_its_buffers(small_device, monkeypatch):
    """A frame of one track, whose depth range leaves it many candidate stripes: the per-candidate
    scratch of the code score and likelihood is sized by the candidates, not by the tracks (sized
    by the tracks it was written past its end, which corrupted the heap). Run as plain Python on
    numpy arrays, which raise where a compiled kernel would write out of bounds."""
    monkeypatch.setattr(K, "code_scores", K.code_scores.py_func)
    monkeypatch.setattr(K, "code_loglik", K.code_loglik.py_func)
    pat = builtin_pattern("direct")
    cam = small_device.camera_model()
    model = CodedModel(cam, small_device.projector_model(pat), pat, 1.0, (15.0, 60.0))
    v = np.arange(20.0, 140.0)
    det = StripeDetection(uv=np.c_[np.full(v.size, 0.5 * cam.width), v], sigma_px=np.full(v.size, 0.05),
                          amplitude=np.full(v.size, 50.0, np.float32), width_px=np.full(v.size, 1.5, np.float32),
                          segment=np.zeros(v.size, np.int32), track=np.zeros(v.size, np.int32), noise=1.0,
                          n_tracks=1)
    dec = decode_stripes(det, model, DecodeOptions(min_periods=0.0))
    assert dec.track_reason.shape == (1,) and dec.track_reason[0] != 1  # read, not skipped
