"""The image circle of a circular fisheye, found from the views themselves (issue 17)."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.calib.circle import ImageCircleOptions, find_image_circle, max_image


def _views(w: int, h: int, u0: float, v0: float, r: float, n: int = 6, seed: int = 0, rim_px: float = 1.0,
           vignetting: float = 0.6, dark: int = 3, noise: float = 1.5, bits: int = 8) -> list[np.ndarray]:
    """Circular-fisheye views: a vignetted scene in the circle with dark board squares in changing places,
    a soft rim ``rim_px`` wide, black plus sensor noise outside."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.hypot(u - u0, v - v0)
    inside = np.clip((r - d) / rim_px + 0.5, 0.0, 1.0)
    top = 255.0 if bits == 8 else 65535.0
    out = []
    for _ in range(n):
        scene = 0.35 + 0.5 * rng.random() * (1 + np.sin(u / rng.uniform(20, 80)) * np.cos(v / rng.uniform(20, 80))) / 2
        cu, cv = rng.uniform(u0 - 0.6 * r, u0 + 0.6 * r), rng.uniform(v0 - 0.6 * r, v0 + 0.6 * r)
        checker = (np.floor((u - cu) / 12) + np.floor((v - cv) / 12)) % 2 == 0
        sq = (np.abs(u - cu) < 0.3 * r) & (np.abs(v - cv) < 0.2 * r) & checker
        scene = np.where(sq, 0.03, scene) * (1 - vignetting * (d / r) ** 2)
        img = dark / 255 + scene * inside + rng.normal(0, noise / 255, (h, w))
        out.append(np.clip(np.round(img * top), 0, top).astype(np.uint8 if bits == 8 else np.uint16))
    return out


def test_circle_inside_the_frame_is_found():
    views = _views(1032, 778, 516.3, 388.7, 370.0)
    u0, v0, r = find_image_circle(views)
    assert abs(u0 - 516.3) < 0.5 and abs(v0 - 388.7) < 0.5 and abs(r - 370.0) < 0.5, (u0, v0, r)


def test_circle_cut_by_the_frame_and_a_soft_rim():
    # like the Deltille photographs: the circle reaches beyond the bottom edge, its rim fades over 10 px
    views = _views(800, 600, 398.0, 310.0, 300.0, rim_px=10.0, vignetting=0.8)
    u0, v0, r = find_image_circle(views)
    assert abs(u0 - 398.0) < 1.5 and abs(v0 - 310.0) < 1.5 and abs(r - 300.0) < 3.0, (u0, v0, r)


def test_colour_and_16_bit_views():
    grey = _views(640, 480, 320.0, 240.0, 200.0, n=3, seed=4)
    rgb = [np.repeat(g[..., None], 3, axis=2) for g in grey]
    rgb[0][..., 1:] = 0  # a red view: nothing in green and blue, still light inside the circle
    c8 = find_image_circle(rgb)
    c16 = find_image_circle(_views(640, 480, 320.0, 240.0, 200.0, n=3, seed=4, bits=16))
    for c in (c8, c16):
        assert c is not None and np.allclose(c, (320.0, 240.0, 200.0), atol=0.6), c


def test_the_maximum_image_is_accepted_as_input():
    views = _views(640, 480, 320.0, 240.0, 200.0, n=3, seed=2)
    assert find_image_circle(max_image(views)) == find_image_circle(views)


def test_frame_filling_images_have_no_circle():
    rng = np.random.default_rng(1)
    v, u = np.mgrid[0:480, 0:640]
    # a lit room with a dark corner (a monitor's bezel, a doorway): no circle either
    room = (120 + 60 * np.sin(u / 30.0) * np.cos(v / 40.0)).astype(np.float64)
    room[:150, :200] = 5
    views = [np.clip(room + rng.normal(0, 2, room.shape), 0, 255).astype(np.uint8) for _ in range(3)]
    assert find_image_circle(views) is None
    # a circle larger than the frame (only the corners dark): the image fills the frame
    big = _views(640, 480, 320.0, 240.0, 395.0, n=3)
    assert find_image_circle(big) is None
    # black views: nothing to find
    assert find_image_circle([np.zeros((120, 160), np.uint8)]) is None


def test_a_lit_rectangle_is_no_circle():
    img = np.full((480, 640), 3, np.uint8)
    img[60:420, 100:540] = 180
    assert find_image_circle([img]) is None


def test_options_are_checked():
    with pytest.raises(ValueError, match="level"):
        ImageCircleOptions(level=1.5)
    with pytest.raises(ValueError, match="min_inlier_share"):
        ImageCircleOptions(min_inlier_share=2.0)
    with pytest.raises(ValueError, match="work_px"):
        ImageCircleOptions(work_px=10)
    with pytest.raises(ValueError, match="views of different sizes"):
        max_image([np.zeros((4, 4), np.uint8), np.zeros((5, 4), np.uint8)])
