"""Decoding coded stripes on simulated frames, checked against the simulator's ground truth.

The decoder is given the true device (camera, projector pose, pattern): these tests check detection
and identification alone; the calibration is tested end to end in tests/cli/test_cli_reconstruct.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.decode import CodedModel, DecodeOptions, decode_stripes
from endo3d.detect.stripes import detect_stripes, find_zero_order
from endo3d.patterns import builtin_pattern
from endo3d.sim.device import default_device
from endo3d.sim.render import render_pair
from endo3d.sim.scene import Plane, Scene, Sphere
from endo3d.sim.truth import stripe_index_at_pixels


def _frame(dev, pattern_name, scene, seed=0):
    pat = builtin_pattern(pattern_name)
    proj = dev.projector_model(pat)
    cam = dev.camera_model()
    fr = render_pair(dev, proj, scene, np.random.default_rng(seed))
    model = CodedModel(cam, proj, pat, 1.0, (15.0, 60.0))
    return fr, model


def _check(fr, model, dev):
    from endo3d.detect.line import laser_weights_from_wavelength

    det = detect_stripes(fr.pattern, laser_weights_from_wavelength(dev.laser.wavelength_nm))
    dec = decode_stripes(det, model)
    truth, _ = stripe_index_at_pixels(model.camera, model.projector, fr.depth_mm, det.uv)
    ident = dec.stripe >= 0
    known = truth >= 0
    wrong = int((ident & known & (dec.stripe != truth)).sum())
    coverage = float((ident & known).sum() / max(known.sum(), 1))
    return det, dec, wrong, coverage


@pytest.fixture(scope="module")
def half_hd():
    return default_device().scaled(960, 540)


WALL = Scene(name="wall", primitives=(Plane(point=(0.0, 0.0, 30.0), normal=(0.0, 0.2, 1.0)),))
POLYP = Scene(name="polyp", primitives=(Plane(point=(0.0, 0.0, 28.0), normal=(0.1, 0.0, 1.0)),
                                        Sphere(centre=(1.0, 0.5, 29.5), radius_mm=4.0, name="polyp")))


@pytest.mark.parametrize("pattern_name", ["direct", "debruijn"])
def test_every_identified_stripe_is_right_on_a_wall(half_hd, pattern_name):
    fr, model = _frame(half_hd, pattern_name, WALL)
    det, dec, wrong, coverage = _check(fr, model, half_hd)
    assert wrong == 0
    assert coverage > 0.8
    assert dec.confidence[dec.stripe >= 0].min() > 0


def test_direct_pattern_on_a_polyp(half_hd):
    fr, model = _frame(half_hd, "direct", POLYP)
    _, _, wrong, coverage = _check(fr, model, half_hd)
    assert wrong == 0 and coverage > 0.8


def test_the_sampling_settings_give_the_same_identities(half_hd):
    # the defaults (every 4th row, rays from the 4-px grid) against every 2nd row between the
    # per-pixel rays (the settings until 2026-12-18)
    from endo3d.detect.line import laser_weights_from_wavelength

    fr, model = _frame(half_hd, "direct", POLYP, seed=3)
    det = detect_stripes(fr.pattern, laser_weights_from_wavelength(half_hd.laser.wavelength_nm))
    fine = decode_stripes(det, model, DecodeOptions(row_step=2, ray_grid_px=1))
    coarse = decode_stripes(det, model)
    both = (fine.stripe >= 0) & (coarse.stripe >= 0)
    assert both.sum() > 0.9 * max((fine.stripe >= 0).sum(), 1)
    np.testing.assert_array_equal(fine.stripe[both], coarse.stripe[both])


def test_another_device_with_the_projector_on_the_other_side(other_device):
    # radtan lens, 3.2 mm baseline toward -x, green laser (sensor resampled to 1280 x 720)
    dev = other_device.scaled(1280, 720)
    fr, model = _frame(dev, "direct", WALL)
    _, _, wrong, coverage = _check(fr, model, dev)
    assert wrong == 0 and coverage > 0.7


def test_a_ruler_frame_decodes_to_nothing(half_hd):
    # the single line of the ruler seen by a calibration of the direct pattern: no dash code fits
    line = builtin_pattern("line")
    fr = render_pair(half_hd, half_hd.projector_model(line), WALL, np.random.default_rng(1))
    pat = builtin_pattern("direct")
    model = CodedModel(half_hd.camera_model(), half_hd.projector_model(pat), pat, 1.0, (15.0, 60.0))
    det = detect_stripes(fr.pattern, np.array([1.0, 0.01, 0.0]))
    dec = decode_stripes(det, model)
    assert (dec.stripe >= 0).sum() <= 0.05 * max(len(det.uv), 1)


def test_zero_order_is_found_where_the_projector_axis_meets_the_wall(half_hd):
    fr, model = _frame(half_hd, "direct", Scene(name="w", primitives=(Plane(point=(0.0, 0.0, 30.0),
                                                                            normal=(0.0, 0.0, 1.0)),)))
    zo = find_zero_order(fr.pattern, np.array([1.0, 0.01, 0.0]))
    assert zo.found, zo.reason
    P = model.projector
    z = P.R_cam_from_proj[:, 2]
    X = P.centre_cam + (30.0 - P.centre_cam[2]) / z[2] * z
    uv, _ = model.camera.project(X[None])
    assert np.linalg.norm(np.array(zo.uv) - uv[0]) < 1.5


@pytest.mark.parametrize("pattern_name", ["direct", "debruijn"])
def test_the_mirror_naming_of_a_centrosymmetric_pattern_decodes_alike(half_hd, pattern_name):
    """A calibration names the stripes from the camera toward the projector: for a projector on the
    camera's -x side, its x axis is the design's turned by 180 degrees about z, and the stripe index
    falls with u. The same light, named the other way, must decode to the same tracks, each with
    the mirror label (the links between neighbours run toward smaller labels then)."""
    from endo3d.decode.stripes import stripe_order
    from endo3d.detect.line import laser_weights_from_wavelength
    from endo3d.geometry.projector import Projector

    fr, model = _frame(half_hd, pattern_name, POLYP, seed=3)
    P = model.projector
    turned = Projector(P.R_cam_from_proj @ np.diag([-1.0, -1.0, 1.0]), P.centre_cam, P.pattern)
    mirror = CodedModel(model.camera, turned, model.pattern, 1.0, model.depth_range_mm)
    assert (stripe_order(model), stripe_order(mirror)) == (1, -1)
    det = detect_stripes(fr.pattern, laser_weights_from_wavelength(half_hd.laser.wavelength_nm))
    a, b = decode_stripes(det, model), decode_stripes(det, mirror)
    n = len(model.pattern.stripes)
    assert a.n_identified_tracks > 10
    np.testing.assert_array_equal(b.track_label >= 0, a.track_label >= 0)
    ok = a.track_label >= 0
    np.testing.assert_array_equal(b.track_label[ok], n - 1 - a.track_label[ok])
