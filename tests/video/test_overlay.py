"""Sparse overlays: compositing the pre-rendered pixels gives what drawing on the frame gives."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from endo3d.video import _kernels as _k
from endo3d.video import reference
from endo3d.video.overlay import SparseOverlay, contour_mask, depth_overlay, overlay_from_drawing


def _draw(canvas: np.ndarray) -> np.ndarray:
    cv2.line(canvas, (3, 5), (150, 70), (80, 255, 120), 2, cv2.LINE_AA)
    cv2.circle(canvas, (60, 40), 12, (255, 230, 60), 1, cv2.LINE_AA)
    cv2.putText(canvas, "12.0 mm", (90, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (90, 200, 255), 1, cv2.LINE_AA)
    return canvas


def test_composite_equals_drawing_on_the_frame(rng):
    frame = rng.integers(0, 256, (80, 160, 3), dtype=np.uint8)
    ov = overlay_from_drawing(_draw, frame.shape[:2])
    direct = _draw(frame.copy())
    got = ov.composite(frame.copy())
    assert 0 < ov.n_pixels < frame.shape[0] * frame.shape[1] // 4
    diff = np.abs(got.astype(int) - direct.astype(int)).reshape(-1, 3)[ov.index]
    # OpenCV rounds each primitive's blend to 8 bits: where primitives overlap, a few levels apart
    assert diff.max() <= 3 and (diff <= 1).mean() > 0.99
    # pixels the overlay does not touch stay as they were
    untouched = np.ones(frame.shape[:2], bool).reshape(-1)
    untouched[ov.index] = False
    assert np.array_equal(got.reshape(-1, 3)[untouched], frame.reshape(-1, 3)[untouched])


def test_the_cached_canvases_are_clean_after_each_drawing():
    from endo3d.video.overlay import _blank_canvases

    shape = (80, 160)
    first = overlay_from_drawing(_draw, shape)
    black0, white0 = _blank_canvases(*shape)
    # undone over the box of the touched pixels only: nothing of the drawing is left on either canvas
    assert not black0.any() and (white0 == 255).all()
    again = overlay_from_drawing(_draw, shape)
    for a in ("index", "keep", "colour"):
        assert np.array_equal(getattr(first, a), getattr(again, a))


def test_touched_pixels_as_numpy_computes_them():
    canvas = np.zeros((40, 70, 3), np.uint8)
    white = np.full((40, 70, 3), 255, np.uint8)
    _draw(canvas)
    _draw(white)
    nz = cv2.findNonZero(canvas.reshape(40, 70 * 3)).reshape(-1, 2)
    got = _k.touched_pixels(nz, canvas, white)
    want = reference.touched_pixels(nz, canvas, white)
    assert 0 < want[0].size < 40 * 70
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def test_empty_overlay_and_wrong_frames():
    ov = SparseOverlay.empty((10, 20))
    img = np.full((10, 20, 3), 7, np.uint8)
    assert ov.composite(img) is img and (img == 7).all()
    assert overlay_from_drawing(lambda c: c, (10, 20)).n_pixels == 0
    with pytest.raises(ValueError, match="image"):
        overlay_from_drawing(_draw, (80, 160)).composite(np.zeros((80, 161, 3), np.uint8))


def test_contours_of_a_depth_ramp():
    depth = np.tile(np.linspace(20.0, 30.0, 101), (5, 1))
    depth[:, :10] = np.nan
    mask, lev = contour_mask(depth, 2.0)
    cols = np.nonzero(mask[2])[0]
    assert lev[2, cols].tolist() == [22.0, 24.0, 26.0, 28.0, 30.0]
    assert np.allclose(depth[2, cols], lev[2, cols], atol=0.1)
    with pytest.raises(ValueError, match="step_mm"):
        contour_mask(depth, 0.0)


def test_depth_overlay_draws_contours_bar_and_label():
    depth = np.tile(np.linspace(20.0, 40.0, 320), (180, 1))
    ov = depth_overlay(depth, (15.0, 50.0), 5.0, "3D: test")
    frame = np.full((180, 320, 3), 100, np.uint8)
    out = ov.composite(frame.copy())
    changed = (out != 100).any(axis=2)
    assert changed[:, 200:].any() and changed[:30].any()  # contours to the right, the label at the top
    assert changed.mean() < 0.25


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_contour_kernel_matches_its_definition(rng, stride):
    # the map of every stride-th pixel of a frame whose size is no multiple of the stride
    h, w = 40 * stride - (stride - 1), 50 * stride - (stride - 1)
    depth = rng.uniform(20.0, 30.0, (40, 50)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = np.nan
    depth[rng.random(depth.shape) < 0.03] = np.inf  # not finite: unknown too
    depth[rng.random(depth.shape) < 0.03] = -np.inf
    index, level = _k.contour_pixels(depth, np.float32(1.5), stride, h, w)
    want_index, want_level = reference.contour_pixels(depth, np.float32(1.5), stride, h, w)
    assert want_index.size > 0
    np.testing.assert_array_equal(index, want_index)  # raster order, each pixel once
    np.testing.assert_array_equal(level, want_level)
    mask, lev = contour_mask(depth, 1.5)
    if stride == 1:
        assert np.array_equal(np.flatnonzero(mask), index) and np.allclose(lev.ravel()[index], level)


def test_depth_overlay_of_a_strided_map_equals_the_full_maps():
    depth = np.tile(np.linspace(20.0, 40.0, 1920, dtype=np.float32), (1080, 1))
    depth[300:420, 700:900] = np.nan
    full = depth_overlay(depth, (15.0, 50.0), 5.0, "3D: label")
    sub = depth_overlay(np.ascontiguousarray(depth[::2, ::2]), (15.0, 50.0), 5.0, "3D: label", (1080, 1920))
    for a in ("index", "keep", "colour"):
        assert np.array_equal(getattr(full, a), getattr(sub, a))
    with pytest.raises(ValueError, match="depth_mm"):
        depth_overlay(depth[::3, ::3], (15.0, 50.0), 5.0, None, (1080, 1920))


def test_label_regions_composite_like_drawing_on_the_frame():
    frame = np.full((90, 160, 3), 60, np.uint8)

    def draw(canvas, dx=0, dy=0):
        cv2.putText(canvas, "depth 12 mm", (10 - dx, 30 - dy), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        return canvas

    region = overlay_from_drawing(lambda c: draw(c, 5, 10), (30, 100), (90, 160), (5, 10))
    whole = overlay_from_drawing(draw, (90, 160))
    assert np.array_equal(region.composite(frame.copy()), whole.composite(frame.copy()))
    with pytest.raises(ValueError, match="origin"):
        overlay_from_drawing(draw, (30, 100), (90, 160), (80, 10))


def test_hd_depth_contours_are_two_pixels_wide_at_the_right_depths():
    depth = np.tile(np.linspace(20.0, 40.0, 1920, dtype=np.float32), (1080, 1))
    ov = depth_overlay(depth, (15.0, 50.0), 5.0)
    rows, cols = np.divmod(ov.index, 1920)
    mid = cols[(rows == 540)]  # a row away from the bar and the label
    groups = np.split(mid, np.nonzero(np.diff(mid) > 1)[0] + 1)
    assert [g.size for g in groups] == [2, 2, 2]  # 25, 30, 35 mm (40 mm is the last column: no crossing)
    for g, z in zip(groups, (25.0, 30.0, 35.0)):
        assert np.abs(depth[540, g] - z).max() < 0.05
    assert len(np.unique(ov.index)) == ov.index.size and (np.diff(ov.index) > 0).all()
