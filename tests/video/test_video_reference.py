"""The live pipeline's kernels (endo3d.video._kernels) against their plain NumPy reference
(endo3d.video.reference): depth contours at several strides (unknown and infinite depths, maps
larger and smaller than the frame, an empty map), compositing (saturation, rounding), merging
overlays (disjoint, shared and empty), the laser line's contrast and the touched pixels of a
drawing (none, one)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.video import _kernels as K
from endo3d.video import reference as R


def _same(got, want):
    # integers, flags and float32 values computed by the same float32 operations: exactly equal
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
        assert np.asarray(g).dtype == np.asarray(w).dtype


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), H=st.integers(0, 12), W=st.integers(0, 15), stride=st.integers(1, 4),
       dh=st.integers(-5, 3), dw=st.integers(-5, 3), step=st.sampled_from([0.5, 1.5, 2.0, 7.0]))
def test_contour_pixels_are_the_reference(seed, H, W, stride, dh, dw, step):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(20.0, 30.0, (H, W)).astype(np.float32)
    u = rng.uniform(size=(H, W))
    depth[u < 0.15] = np.nan
    depth[(u >= 0.15) & (u < 0.18)] = np.inf
    depth[(u >= 0.18) & (u < 0.2)] = -np.inf
    # the frame a little larger or smaller than the map's blocks
    h, w = max(H * stride + dh, 0), max(W * stride + dw, 0)
    _same(K.contour_pixels(depth, np.float32(step), stride, h, w),
          R.contour_pixels(depth, np.float32(step), stride, h, w))


def test_contours_of_a_ramp_and_of_a_single_pixel():
    depth = np.tile(np.linspace(20.0, 30.0, 41, dtype=np.float32), (3, 1))
    want = R.contour_pixels(depth, np.float32(2.0), 1, 3, 41)
    assert sorted(set(want[1].tolist())) == [22.0, 24.0, 26.0, 28.0, 30.0]
    _same(K.contour_pixels(depth, np.float32(2.0), 1, 3, 41), want)
    one = np.array([[25.0]], np.float32)  # no neighbour: no contour
    for got in (K.contour_pixels(one, np.float32(1.0), 2, 2, 2), R.contour_pixels(one, np.float32(1.0), 2, 2, 2)):
        assert got[0].size == 0 and got[1].size == 0


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 200), K_=st.integers(0, 60))
def test_composite_is_the_reference(seed, n, K_):
    rng = np.random.default_rng(seed)
    flat = rng.integers(0, 256, (max(n, 1), 3), dtype=np.uint8)
    index = np.sort(rng.choice(flat.shape[0], size=min(K_, flat.shape[0]), replace=False)).astype(np.intp)
    keep = rng.choice([0.0, 0.25, 0.5, 1.0 / 3.0, 1.0], (index.size, 1)).astype(np.float32)
    colour = rng.uniform(0.0, 300.0, (index.size, 3)).astype(np.float32)  # some saturate at 255
    colour[rng.uniform(size=colour.shape) < 0.2] = np.float32(0.5)  # x keep + 0.5 + 0.5: at the rounding
    want = R.composite(flat, index, keep, colour)
    got = flat.copy()
    K.composite(got, index, keep, colour)
    np.testing.assert_array_equal(got, want)


def test_composite_blends_in_float32():
    # pixels whose x keep + colour lands within a float32 rounding of a half level: float32 (the
    # kernel's uint8 x float32) and float64 arithmetic round them to neighbouring levels
    x = np.array([131, 5, 219], np.uint8)
    keep = np.array([[0.5562431], [0.639789], [0.1368576]], np.float32)
    colour = np.repeat(np.array([[28.632149], [22.301054], [4.5281854]], np.float32), 3, axis=1)
    flat = np.repeat(x[:, None], 3, axis=1)
    want = R.composite(flat, np.arange(3), keep, colour)
    assert want[:, 0].tolist() == [102, 26, 35]
    in_float64 = np.floor(x * keep[:, 0].astype(np.float64) + colour[:, 0].astype(np.float64) + 0.5)
    assert in_float64.tolist() == [101, 25, 34]
    got = flat.copy()
    K.composite(got, np.arange(3), keep, colour)
    np.testing.assert_array_equal(got, want)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 40), m=st.integers(0, 40))
def test_merge_overlays_is_the_reference(seed, n, m):
    rng = np.random.default_rng(seed)
    ia = np.sort(rng.choice(60, n, replace=False)).astype(np.intp)
    ib = np.sort(rng.choice(60, m, replace=False)).astype(np.intp)
    ka, kb = (rng.uniform(0, 1, (k, 1)).astype(np.float32) for k in (n, m))
    ca, cb = (rng.uniform(0, 255, (k, 3)).astype(np.float32) for k in (n, m))
    _same(K.merge_overlays(ia, ka, ca, ib, kb, cb), R.merge_overlays(ia, ka, ca, ib, kb, cb))


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), L=st.integers(0, 6), N=st.integers(1, 80))
def test_line_contrast_is_the_reference(seed, L, N):
    rng = np.random.default_rng(seed)
    lines = rng.integers(0, 256, (L, N, 3), dtype=np.uint8)
    p = rng.normal(0.0, 1.0, 3)  # negative weights too: the signal is clipped at 0
    got = K.line_contrast(lines, *p)
    want = R.line_contrast(lines, *p)
    # the kernel adds the samples one by one, NumPy pairwise: a few ulp of sums of <= 80 values
    assert got == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_line_contrast_of_no_lines_and_of_dark_lines():
    assert K.line_contrast(np.zeros((0, 5, 3), np.uint8), 1.0, 0.0, 0.0) == R.line_contrast(
        np.zeros((0, 5, 3), np.uint8), 1.0, 0.0, 0.0) == (0.0, 0.0)
    dark = np.full((2, 4, 3), 50, np.uint8)
    assert K.line_contrast(dark, -1.0, 0.0, 0.0) == R.line_contrast(dark, -1.0, 0.0, 0.0) == (0.0, 0.0)
    for f in (K.line_contrast, R.line_contrast):  # lines of no pixels have no mean
        with pytest.raises(ZeroDivisionError):
            f(np.zeros((2, 0, 3), np.uint8), 1.0, 0.0, 0.0)


def _nonzero(black):
    """(x, y) of the nonzero values of black (h, w, 3) as (h, 3 w), in raster order (cv2.findNonZero's)."""
    h, w = black.shape[:2]
    y, x = np.nonzero(black.reshape(h, 3 * w))
    return np.ascontiguousarray(np.c_[x, y], np.int32)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 20), w=st.integers(1, 20), share=st.floats(0.0, 1.0))
def test_touched_pixels_are_the_reference(seed, h, w, share):
    rng = np.random.default_rng(seed)
    touched = rng.uniform(size=(h, w)) < share
    black = np.where(touched[..., None], rng.integers(0, 256, (h, w, 3)), 0).astype(np.uint8)
    # white shows what is kept of the frame: at least the premultiplied colour
    white = np.where(touched[..., None], np.maximum(black, rng.integers(0, 256, (h, w, 3))), 255).astype(np.uint8)
    nz = _nonzero(black)
    _same(K.touched_pixels(nz, black, white), R.touched_pixels(nz, black, white))


def test_touched_pixels_of_no_drawing_and_of_one_pixel():
    black, white = np.zeros((3, 4, 3), np.uint8), np.full((3, 4, 3), 255, np.uint8)
    want = R.touched_pixels(np.zeros((0, 2), np.int32), black, white)
    assert want[0].size == 0 and (want[3], want[4]) == (4, -1)
    _same(K.touched_pixels(np.zeros((0, 2), np.int32), black, white), want)
    black[2, 1] = (0, 7, 0)
    white[2, 1] = (100, 107, 101)
    want = R.touched_pixels(_nonzero(black), black, white)
    assert want[0].tolist() == [9] and want[2][0, 0] == np.float32(301.0 / 3.0)
    _same(K.touched_pixels(_nonzero(black), black, white), want)


def test_a_map_without_columns_writes_nothing():
    """A 0-column map: the kernel wrote its first column's scratch past an empty buffer (run here as
    plain Python on numpy arrays, which raise where the compiled kernel would write out of bounds)."""
    empty = np.zeros((1, 0), np.float32)
    for got in (K.contour_pixels.py_func(empty, np.float32(1.0), 1, 1, 0), K.contour_pixels(empty, np.float32(1.0), 1, 1, 0)):
        assert got[0].size == 0 and got[1].size == 0
