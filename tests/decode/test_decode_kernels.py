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


def test_py_mod_is_numpys_remainder(rng):
    x = np.concatenate([rng.normal(0.0, 0.3, 20000), rng.normal(0.0, 1e3, 2000),
                        np.arange(-40, 41) * 0.025, [0.0, -0.0, 1e-300, -1e-300, np.nan]])
    for p in (0.025, 0.0123, 1.0, 0.1):
        got = np.array([K.py_mod(v, p) for v in x])
        np.testing.assert_array_equal(got, x % p)


def test_exp_inplace_is_exp_within_2_ulp(rng):
    x = np.concatenate([rng.uniform(-5.0, 5.0, 50000), rng.uniform(-708.0, 708.0, 20000),
                        np.arange(-2000, 2001) * np.log(2.0) / 2, [0.0, -0.0, 1e-300, -1e-300, 708.0, -708.0]])
    got = x.copy()
    K.exp_inplace(got)
    # math.exp (libm) is itself within 1 ulp: 3 between the two
    np.testing.assert_array_max_ulp(got, np.array([np.exp(v) for v in x]), maxulp=3)
    assert K.exp_inplace(np.zeros(0)) is None


@pytest.mark.parametrize("special", [np.nan, np.inf, -np.inf, 709.5, -744.0, 1000.0])
def test_exp_inplace_outside_its_range_is_libms(rng, special):
    x = np.concatenate([rng.uniform(-5.0, 5.0, 100), [special]])
    got = x.copy()
    with np.errstate(over="ignore"):
        K.exp_inplace(got)
        ref = np.exp(x)
    np.testing.assert_array_max_ulp(got, ref, maxulp=1)
    assert np.isnan(got[-1]) == np.isnan(special)


def test_log_inplace_is_log_within_2_ulp(rng):
    y = np.concatenate([rng.uniform(0.08, 1.0, 50000), np.exp(rng.uniform(-700.0, 700.0, 20000)),
                        1.0 + rng.normal(0.0, 1e-9, 1000), [1.0, 0.5, 2.0, np.sqrt(2.0), np.sqrt(0.5),
                                                            2.2250738585072014e-308, 1.7976931348623157e308]])
    got = y.copy()
    K.log_inplace(got)
    np.testing.assert_array_max_ulp(got, np.log(y), maxulp=3)
    assert got[y == 1.0].tolist() == [0.0] * int((y == 1.0).sum())


@pytest.mark.parametrize("special", [0.0, -1.0, 1e-310, np.inf, np.nan])
def test_log_inplace_outside_its_range_is_libms(rng, special):
    y = np.concatenate([rng.uniform(0.08, 1.0, 100), [special]])
    got = y.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        K.log_inplace(got)
        ref = np.log(y)
    np.testing.assert_array_max_ulp(got[:-1], ref[:-1], maxulp=1)
    np.testing.assert_array_equal(got[-1], ref[-1])


@pytest.mark.parametrize("n", [1, 3, 7, 8, 9, 100, 128, 129, 130, 255, 256, 257, 1000, 4099])
def test_pairwise_sum_is_numpys_sum(rng, n):
    a = rng.normal(size=n) * 10.0 ** rng.integers(-8, 8, size=n)
    assert K.pairwise_sum(a, 0, n) == np.sum(a)
    b = np.concatenate([rng.normal(size=5), a])
    assert K.pairwise_sum(b, 5, n) == np.sum(a)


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


def test_medians_and_percentiles_are_numpys(rng):
    for n in (1, 2, 3, 8, 9, 40, 41, 333):
        for x in (rng.normal(size=n), rng.integers(0, 4, size=n).astype(float)):
            assert K._median(x.copy(), n) == np.median(x)
            assert K._percentile(x.copy(), n, 30.0) == np.percentile(x, 30)
            y = x.copy()
            y[::3] = np.nan
            fin = y[np.isfinite(y)]
            got = K._finite_median(y.copy(), n)
            assert (got == np.median(fin)) if fin.size else np.isnan(got)


def test_interpolation_is_numpys(rng):
    xp = np.cumsum(rng.integers(1, 4, size=50)).astype(float)
    fp = rng.normal(size=50)
    x = np.arange(xp[0] - 3.0, xp[-1] + 3.0, 0.5)
    out = np.empty(x.size)
    K._interp_increasing(x, x.size, xp, fp, xp.size, out)
    np.testing.assert_array_equal(out, np.interp(x, xp, fp))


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


@pytest.mark.parametrize("n, size", [(1, 1), (1, 5), (7, 1), (10, 5), (11, 5), (9, 5), (40, 41), (41, 41), (100, 41),
                                     (123, 7), (64, 8)])
def test_block_extrema_are_the_blocks_running_extrema(rng, n, size):
    x = rng.normal(size=n)
    hi, lo, thi, tlo = (np.full(n + 3, np.nan) for _ in range(4))
    K.block_extrema(x, n, size, hi, lo, thi, tlo)
    for i in range(n):
        b = i - i % size  # i's block: [b, min(b + size, n))
        e = min(b + size, n)
        assert (hi[i], lo[i]) == (x[b:i + 1].max(), x[b:i + 1].min())
        assert (thi[i], tlo[i]) == (x[i:e].max(), x[i:e].min())
    assert np.isnan(hi[n:]).all()  # nothing beyond n written
    # any window of `size` values: the max of the tail of its first block and the head of its last
    for s in range(max(n - size + 1, 0)):
        w = x[s:s + size]
        assert max(thi[s], hi[s + size - 1]) == w.max()
        assert min(tlo[s], lo[s + size - 1]) == w.min()
