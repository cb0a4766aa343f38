"""The shared numerics of the kernels (:mod:`endo3d.numerics`) against the NumPy they stand for.

Exact equality where the kernels promise NumPy's result bit for bit; exp and log, which NumPy
itself rounds differently from one CPU to another, within a few ulp.
"""

from __future__ import annotations

import numpy as np
import pytest

from endo3d import numerics as K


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


def test_medians_and_percentiles_are_numpys(rng):
    for n in (1, 2, 3, 8, 9, 40, 41, 333):
        for x in (rng.normal(size=n), rng.integers(0, 4, size=n).astype(float)):
            assert K.median(x.copy(), n) == np.median(x)
            assert K.percentile(x.copy(), n, 30.0) == np.percentile(x, 30)
            y = x.copy()
            y[::3] = np.nan
            fin = y[np.isfinite(y)]
            got = K.finite_median(y.copy(), n)
            assert (got == np.median(fin)) if fin.size else np.isnan(got)


def test_interpolation_is_numpys(rng):
    xp = np.cumsum(rng.integers(1, 4, size=50)).astype(float)
    fp = rng.normal(size=50)
    x = np.arange(xp[0] - 3.0, xp[-1] + 3.0, 0.5)
    out = np.empty(x.size)
    K.interp_increasing(x, x.size, xp, fp, xp.size, out)
    np.testing.assert_array_equal(out, np.interp(x, xp, fp))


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


@pytest.mark.parametrize("n", [1, 2, 3, 10, 101])
def test_select_partitions_as_numpy(rng, n):
    x = rng.integers(0, 7, n).astype(np.float64)  # ties included
    for k in {0, n // 2, n - 1}:
        y = x.copy()
        assert K.select(y, n, k) == np.partition(x, k)[k]
        assert (y[:k] <= y[k]).all() and (y[k + 1:] >= y[k]).all()
        np.testing.assert_array_equal(np.sort(y), np.sort(x))  # a reordering


def test_uidx_is_the_same_index_unsigned():
    assert K.uidx(5) == 5 and K.uidx(0) == 0
