"""No laser, no line (issue 17): the detector's threshold follows the frame's noise and clutter, so
frames without the laser (white-light frames, board views with the laser off, noise, real laser-off
photographs) give no point and "no laser line found", while frames with the laser keep their line
(simulated and real laser-on photographs).

The real photographs are in ``shared/data/real`` (from $ENDO3D_SHARED, or ../shared beside the
clone); their tests skip when the folder is not there (CI has none).
"""

from __future__ import annotations


import numpy as np
import pytest

from endo3d.detect import _kernels as _k
from endo3d.detect.line import (LineDetectOptions, clutter_level, coarse_track, detect_line,
                                laser_weights_from_frames, laser_weights_from_wavelength)
from endo3d.io.images import read_image
from endo3d.patterns import line_pattern
from endo3d.sim.boards import board_texture, camera_views, projector_views, render_board
from endo3d.sim.dataset import DEFAULT_BOARD
from endo3d.sim.device import default_device
from endo3d.sim.presets import standard_scenes
from endo3d.sim.render import render_pair

RED = laser_weights_from_wavelength(650.0)


def _assert_no_line(det, what: str) -> None:
    assert det.n_valid == 0, f"{what}: {det.n_valid} false line points"
    assert not det.found and det.message == "no laser line found"
    assert np.all(np.isnan(det.uv)) and np.all(det.confidence == 0)


# ------------------------------------------------------------------------------------ simulated
@pytest.fixture(scope="module")
def dev():
    return default_device().scaled(960, 540)


@pytest.fixture(scope="module")
def scene_frames(dev):
    """Pattern and white frames of five of the simulator's scenes (textured tissue, polyps, a lumen)."""
    cam = dev.camera_model()
    proj = dev.projector_model(line_pattern())
    names = ("plane_30mm", "tilted_30deg", "lumen_across", "polyp_cap_8mm", "polyp_cap_22mm")
    scenes = [s for s in standard_scenes(proj) if s.name in names]
    rng = np.random.default_rng(5)
    frames = {s.name: render_pair(dev, proj, s, rng, camera=cam) for s in scenes}
    first = next(iter(frames.values()))
    return frames, laser_weights_from_frames(first.pattern, first.white)


def test_white_light_frames_of_the_scenes_have_no_line(scene_frames):
    frames, weights = scene_frames
    for name, fr in frames.items():
        _assert_no_line(detect_line(fr.white, weights), f"{name} white")
        # and the laser's line is found in the pattern frame next to it, on most rows
        det = detect_line(fr.pattern, weights)
        assert det.n_valid > 0.6 * det.uv.shape[0], (name, det.n_valid)


@pytest.mark.parametrize("sigma", [0.5, 2.0, 8.0, 30.0])
def test_noise_has_no_line(dev, sigma):
    rng = np.random.default_rng(int(sigma * 10))
    H, W = dev.camera.height, dev.camera.width
    # independent in each channel (a colour contrast the laser's unmixing keeps), around mid grey and dark
    for level in (20.0, 120.0):
        img = np.clip(np.round(rng.normal(level, sigma, (H, W, 3))), 0, 255).astype(np.uint8)
        _assert_no_line(detect_line(img, RED), f"noise {sigma} at {level}")
    # float and 16-bit frames, and a grey one
    _assert_no_line(detect_line(rng.normal(100.0, sigma, (H, W, 3)).astype(np.float32), RED), "float noise")
    img16 = np.clip(np.round(rng.normal(20000.0, 256 * sigma, (H, W, 3))), 0, 65535).astype(np.uint16)
    _assert_no_line(detect_line(img16, RED), "16-bit noise")
    _assert_no_line(detect_line(np.clip(rng.normal(100, sigma, (H, W)), 0, 255).astype(np.uint8), None), "grey")


def test_board_views_with_the_laser_off_have_no_line(dev):
    cam = dev.camera_model()
    proj = dev.projector_model(line_pattern())
    tex = board_texture(DEFAULT_BOARD)
    rng = np.random.default_rng(11)
    poses = camera_views(cam, DEFAULT_BOARD, 3, rng) + projector_views(cam, proj, DEFAULT_BOARD, 3, rng)
    for k, pose in enumerate(poses):
        for white in (1.0, dev.sensor.ambient_leak):  # the white view, and the pattern frame's light, laser off
            img = render_board(dev, cam, DEFAULT_BOARD, tex, pose, rng, None, white).image
            _assert_no_line(detect_line(img, RED), f"board view {k} at white level {white}")
            _assert_no_line(detect_line(img[..., 1], None), f"board view {k}, grey")
    # the same poses with the laser on: the line
    on = render_board(dev, cam, DEFAULT_BOARD, tex, poses[3], rng, proj, dev.sensor.ambient_leak).image
    assert detect_line(on, RED).n_valid > 100


def _faint_line(clear_amp: float, rng) -> np.ndarray:
    """A red line, 7 DN in rows 150-250 and ``clear_amp`` elsewhere, among red specks of 14 DN (on 1 %
    of the pixels)."""
    H, W = 400, 320
    v = np.arange(H, dtype=float)[:, None]
    u = np.arange(W, dtype=float)[None, :]
    amp = np.where((v > 150) & (v < 250), 7.0, clear_amp)
    img = 20.0 + amp * np.exp(-0.5 * ((u - 160.3 - 0.05 * v) / 1.5) ** 2)
    rgb = np.stack([img, np.full_like(img, 15.0), np.full_like(img, 12.0)], -1)
    rgb[..., 0] += 14.0 * (rng.random((H, W)) < 0.01)
    return np.clip(np.round(rgb + rng.normal(0, 0.7, rgb.shape)), 0, 255).astype(np.uint8)


def test_a_faint_stretch_stays_where_it_continues_the_line(rng):
    """Hysteresis: a stretch of the line that does not clear the clutter is kept where it continues
    the line's clear stretches, and is not a line on its own."""
    off = LineDetectOptions(min_clutter_ratio=0.0)
    faint = slice(160, 240)
    img = _faint_line(60.0, rng)
    det = detect_line(img, RED)
    assert det.valid()[faint].mean() > 0.5
    assert np.array_equal(det.valid(), detect_line(img, RED, off).valid())  # as without the clutter test
    alone = _faint_line(0.0, rng)
    assert detect_line(alone, RED).n_valid == 0
    assert detect_line(alone, RED, off).n_valid > 0


def test_clutter_options_are_validated_and_switch_off():
    with pytest.raises(ValueError, match="min_clutter_ratio"):
        LineDetectOptions(min_clutter_ratio=-1.0)
    with pytest.raises(ValueError, match="clutter_quantile"):
        LineDetectOptions(clutter_quantile=0.2)
    with pytest.raises(ValueError, match="min_track_px"):
        LineDetectOptions(min_track_px=-3.0)
    assert clutter_level(np.array([])) == 0.0


def test_the_clutter_is_the_second_ridge_of_each_coarse_row(scene_frames):
    """The kernels' best and second-best ridges (block maxima) are those of the signal binned 2 x 2."""
    from endo3d.detect.line import laser_signal

    frames, weights = scene_frames
    for img in (frames["polyp_cap_8mm"].pattern, frames["tilted_30deg"].white):
        det = detect_line(img, weights)
        s = laser_signal(img, weights).astype(np.float64)
        v = det.diag["coarse_v"]
        W = s.shape[1] // 2 * 2
        b = 0.25 * (s[v, 0:W:2] + s[v, 1:W:2] + s[v + 1, 0:W:2] + s[v + 1, 1:W:2])
        d = 2  # round(1.3 line_sigma_px)
        sc = b[:, d:-d] - np.maximum(b[:, :-2 * d], b[:, 2 * d:])
        best = sc.argmax(axis=1)
        excl = 2 * d + (LineDetectOptions().window_px + 1) // 2
        away = sc.copy()
        for r, i in enumerate(best):
            away[r, max(0, i - excl):i + excl + 1] = -np.inf
        np.testing.assert_allclose(det.diag["coarse_score"], sc.max(axis=1), rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(det.diag["coarse_second"], away.max(axis=1), rtol=1e-4, atol=1e-3)
        assert det.clutter == pytest.approx(clutter_level(away.max(axis=1)), rel=1e-3, abs=1e-3)


def test_coarse_track_kernel_is_the_numpy_rule(rng):
    for _ in range(2000):
        n = int(rng.integers(0, 40))
        v = np.arange(n, dtype=np.int64) * 8 + 4
        u = rng.choice([100.0, 130.0, 400.0], n) + rng.normal(0, 10, n)
        ok = rng.random(n) < 0.7
        seed = rng.random(n) < 0.5
        span, ext = float(rng.choice([24.0, 48.0])), float(rng.choice([0.0, 8.0, 16.0, 40.0]))
        skip = int(rng.integers(0, 3))
        want = coarse_track(v, u, ok, span, ext, seed, skip)
        assert np.array_equal(_k.coarse_track(v, u, ok, seed, span, ext, skip), want)
        assert not (want & ~ok).any()


# ------------------------------------------------------------------------------------ real photographs
def test_real_grey_chessboard_photos_have_no_line(real_data):
    files = sorted(real_data("opencv-left", "calib", "camera").glob("*.jpg"))
    assert len(files) == 13
    for f in files:
        _assert_no_line(detect_line(read_image(f), None), f.name)


def test_real_colour_photos_with_the_laser_off_have_no_line(real_data):
    files = sorted(real_data("b33boy-red-laser", "res", "cal_in").glob("*.jpg"))
    assert len(files) == 15
    for f in files:
        _assert_no_line(detect_line(read_image(f), RED), f.name)


def test_real_photos_with_the_laser_on_keep_their_line(real_data):
    root = real_data("b33boy-red-laser", "res")
    planes = sorted((root / "cal_theta_in").glob("*.png"))
    samples = sorted((root / "laser_samples").glob("*.png"))
    assert len(planes) == 10 and len(samples) == 8
    for f in planes:
        det = detect_line(read_image(f), RED)
        ok = det.valid()
        assert det.n_valid >= 150, (f.name, det.n_valid)
        # a flat plane: most points lie on one smooth trace (a quadratic, fitted robustly: the beam
        # also lights the rig above the plane)
        v, u = det.uv[ok, 1], det.uv[ok, 0]
        inl = np.ones(v.size, bool)
        for _ in range(5):
            inl = np.abs(u - np.polyval(np.polyfit(v[inl], u[inl], 2), v)) < 3.0
        assert inl.sum() >= 150 and inl.mean() > 0.75, (f.name, inl.sum(), inl.mean())
    for f in samples:
        assert detect_line(read_image(f), RED).n_valid >= 150, f.name
