"""The simulator's ground truth agrees with its own images."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.patterns import line_pattern, stripes_pattern
from endo3d.sim.device import circular_fisheye_device
from endo3d.sim.presets import standard_scenes
from endo3d.sim.render import RenderOptions, channel_response, render_pair, speckle_field
from endo3d.sim.scene import Plane, Scene
from endo3d.sim.truth import row_centroids, stripe_u_on_plane

CLEAN = RenderOptions(speckle=False, noise=False, quantize=False, blur=False, vignetting=False,
                      texture=False, specular=False, ambient=False)


def _geometric_line_u(camera, projector, plane, v, alpha, u_guess):
    return stripe_u_on_plane(camera, projector, plane, alpha, v, u_guess)


_row_centroids = row_centroids


@pytest.mark.parametrize("depth,tilt", [(20.0, 0.0), (30.0, 0.0), (50.0, 0.0), (30.0, 40.0)])
def test_line_centre_matches_device_geometry(hd_device, depth, tilt):
    """Noise-free plane: the rendered line centre lies where the geometry says, to 0.05 px."""
    dev = hd_device.scaled(960, 540)
    cam = dev.camera_model()
    proj = dev.projector_model(line_pattern())
    t = np.radians(tilt)
    plane = Plane(point=(0.0, 0.0, depth), normal=(0.0, np.sin(t), np.cos(t)))
    fr = render_pair(dev, proj, Scene(name="p", primitives=(plane,)), np.random.default_rng(0), CLEAN, camera=cam)
    red = fr.pattern[..., 0] - dev.sensor.black_level_dn
    rows, cols = _row_centroids(red)
    assert rows.size > 200
    sel = rows[(rows > 20) & (rows < cam.height - 20)][::7]
    err = []
    for v in sel:
        u_img = cols[rows == v][0]
        u_geo = _geometric_line_u(cam, proj, plane, float(v), 0.0, u_img)
        err.append(u_img - u_geo)
    err = np.array(err)
    assert np.sqrt(np.mean(err ** 2)) < 0.05
    assert np.max(np.abs(err)) < 0.1


def test_line_centre_with_optics_blur(hd_device):
    """Defocus and the in-focus PSF are symmetric: they do not move the line centre."""
    dev = hd_device.scaled(960, 540)
    cam = dev.camera_model()
    proj = dev.projector_model(line_pattern())
    plane = Plane(point=(0.0, 0.0, 22.0), normal=(0.0, 0.0, 1.0))
    opts = RenderOptions(speckle=False, noise=False, quantize=False, vignetting=False, texture=False,
                         specular=False, ambient=False)
    fr = render_pair(dev, proj, Scene(name="p", primitives=(plane,)), np.random.default_rng(0), opts, camera=cam)
    rows, cols = _row_centroids(fr.pattern[..., 0] - dev.sensor.black_level_dn, half=8)
    sel = rows[(rows > 30) & (rows < cam.height - 30)][::11]
    err = [cols[rows == v][0] - _geometric_line_u(cam, proj, plane, float(v), 0.0, cols[rows == v][0]) for v in sel]
    assert np.sqrt(np.mean(np.square(err))) < 0.05


def test_depth_map_agrees_with_analytic_surfaces(small_device):
    cam = small_device.camera_model()
    proj = small_device.projector_model(line_pattern())
    scenes = {s.name: s for s in standard_scenes(proj)}
    rays = cam.pixel_rays.reshape(-1, 3)
    # a tilted plane: z from the plane equation
    s = scenes["tilted_30deg"]
    fr = render_pair(small_device, proj, s, np.random.default_rng(0), CLEAN, camera=cam)
    plane = s.primitives[0]
    n = np.asarray(plane.normal) / np.linalg.norm(plane.normal)
    t = (np.asarray(plane.point) @ n) / (rays @ n)
    z = (rays[:, 2] * t).reshape(cam.shape)
    ok = np.isfinite(fr.depth_mm)
    assert ok.mean() > 0.99
    np.testing.assert_allclose(fr.depth_mm[ok], z[ok], rtol=2e-6)
    # the lumen: every depth pixel lies on the cylinder wall
    s = scenes["lumen_along"]
    fr = render_pair(small_device, proj, s, np.random.default_rng(0), CLEAN, camera=cam)
    lum = s.primitives[0]
    d = fr.depth_mm.reshape(-1)
    good = np.isfinite(d)
    X = rays[good] * (d[good] / rays[good, 2])[:, None]
    np.testing.assert_allclose(lum.signed(X), 0.0, atol=2e-4)


def test_polyp_shadows_the_wall_behind_it(small_device):
    """Projector shadows: a polyp standing off the wall leaves the line's continuation on the wall dark."""
    from endo3d.sim.presets import line_point
    from endo3d.sim.scene import Sphere
    cam = small_device.camera_model()
    proj = small_device.projector_model(line_pattern(sigma_alpha=4e-3))
    wall = Plane(point=(0.0, 0.0, 32.0), normal=(0.0, 0.0, 1.0))
    near = Plane(point=(0.0, 0.0, 24.0), normal=(0.0, 0.0, 1.0))
    c, _ = line_point(proj, near, 0.0)
    s = Scene(name="s", primitives=(wall, Sphere(centre=tuple(c), radius_mm=2.0)))
    fr = render_pair(small_device, proj, s, np.random.default_rng(0), CLEAN, camera=cam)
    fr_wall = render_pair(small_device, proj, Scene(name="w", primitives=(wall,)), np.random.default_rng(0), CLEAN,
                          camera=cam)
    same_surface = np.abs(fr.depth_mm - fr_wall.depth_mm) < 1e-6
    shadowed = same_surface & fr_wall.lit & ~fr.lit
    assert shadowed.sum() >= 10
    # and the shadowed pixels get no pattern light at all
    assert np.all(fr.pattern[shadowed, 0] <= small_device.sensor.black_level_dn + 1e-3)


def test_same_seed_same_frames(small_device):
    proj = small_device.projector_model(line_pattern())
    s = standard_scenes(proj)[1]
    a = render_pair(small_device, proj, s, np.random.default_rng(7))
    b = render_pair(small_device, proj, s, np.random.default_rng(7))
    c = render_pair(small_device, proj, s, np.random.default_rng(8))
    assert np.array_equal(a.pattern, b.pattern) and np.array_equal(a.white, b.white)
    assert not np.array_equal(a.pattern, c.pattern)
    assert a.pattern.dtype == np.uint8 and a.pattern.shape == (270, 480, 3)


def test_speckle_statistics():
    rng = np.random.default_rng(3)
    for contrast in (0.2, 0.6, 1.0):
        S = speckle_field((256, 320), 2.0, contrast, rng)
        assert abs(S.mean() - 1.0) < 0.02
        assert abs(S.std() - contrast) < 0.08 * contrast + 0.01
        assert S.min() >= 0.0
    # fully developed speckle has exponential intensity statistics: P(I > 2<I>) = exp(-2)
    S = speckle_field((512, 512), 2.0, 1.0, rng)
    assert abs((S > 2.0).mean() - np.exp(-2.0)) < 0.02
    # grain: the autocorrelation width grows with the grain size
    def corr_len(g):
        F = speckle_field((256, 256), g, 1.0, np.random.default_rng(0)) - 1.0
        ac = [np.mean(F[:, :-k] * F[:, k:]) / np.mean(F * F) for k in range(1, 12)]
        return 1 + int(np.argmax(np.array(ac) < 0.5))
    assert corr_len(4.0) > corr_len(1.5)


def test_laser_colour_lands_in_its_channel(other_device):
    """A green (520 nm) laser device puts the line in the green channel, a red one in the red channel."""
    assert int(np.argmax(channel_response(520.0))) == 1
    assert int(np.argmax(channel_response(650.0))) == 0
    r = channel_response(850.0)
    assert np.all(r > 0.1)  # near infrared leaks into all channels
    cam = other_device.camera_model()
    pat = line_pattern(wavelength_nm=520.0)
    proj = other_device.projector_model(pat)
    plane = Scene(name="p", primitives=(Plane(point=(0, 0, 30.0), normal=(0, 0, 1.0)),))
    opts = RenderOptions(speckle=False, noise=False, quantize=False, texture=False, specular=False, ambient=False)
    fr = render_pair(other_device, proj, plane, np.random.default_rng(0), opts, camera=cam)
    peak = fr.pattern.reshape(-1, 3).max(axis=0)
    assert peak[1] > peak[0] and peak[1] > peak[2]


def test_sensor_noise_and_saturation(small_device):
    from endo3d.sim.render import sensor_readout
    rng = np.random.default_rng(0)
    s = small_device.sensor
    for level in (0.05, 0.3):
        img = np.full((200, 200, 3), level, np.float32)
        dn = sensor_readout(img, small_device, rng, quantize=False)
        e = level * s.full_well_e
        expected_sd = np.sqrt(e + s.read_noise_e ** 2) / s.full_well_e * (255 - s.black_level_dn)
        assert abs(dn.std() / expected_sd - 1) < 0.05
    sat = sensor_readout(np.full((10, 10, 3), 3.0, np.float32), small_device, rng)
    assert sat.dtype == np.uint8 and np.all(sat == 255)


def test_stripes_pattern_renders_every_stripe(small_device):
    cam = small_device.camera_model()
    pat = stripes_pattern(7, spacing=0.08)
    proj = small_device.projector_model(pat)
    plane = Scene(name="p", primitives=(Plane(point=(0, 0, 40.0), normal=(0, 0, 1.0)),))
    fr = render_pair(small_device, proj, plane, np.random.default_rng(0), CLEAN, camera=cam)
    row = fr.pattern[cam.height // 2, :, 0]
    peaks = [u for u in range(1, row.size - 1) if row[u] > row[u - 1] and row[u] >= row[u + 1] and row[u] > 0.2 * row.max()]
    assert len(peaks) == 7


def test_circular_fisheye_frames_are_black_outside_the_circle():
    """Outside the image circle the sensor reads its black level and noise only, in both frames."""
    dev = circular_fisheye_device().scaled(516, 389)
    cam = dev.camera_model()
    proj = dev.projector_model(line_pattern())
    scene = Scene(name="wall", primitives=(Plane(point=(0.0, 0.0, 12.0), normal=(0.0, 0.0, 1.0)),))
    fr = render_pair(dev, proj, scene, np.random.default_rng(3), RenderOptions(), camera=cam)
    u0, v0, r = cam.circle
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    d = np.hypot(u - u0, v - v0)
    for frame in (fr.white, fr.pattern):
        out = frame[d > r + 1].astype(np.float64)
        # read noise 4 e- of a 9000 e- well is 0.11 DN: quantised, the black level itself
        assert abs(out.mean() - dev.sensor.black_level_dn) < 0.05 and out.std() < 0.5
    assert fr.white[d < 0.5 * r].mean() > 30  # the wall at 12 mm is lit
