"""device.json: validated on load, errors name the field and the allowed range."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endo3d.sim.device import (DeviceError, circular_fisheye_device, default_device, device_from_dict, device_to_json,
                               load_device)


def test_default_device_looks_like_a_real_endoscope():
    dev = default_device()
    cam = dev.camera_model()
    assert (cam.width, cam.height) == (1920, 1080)
    assert cam.model == "fisheye"
    assert 115 < np.degrees(cam.diagonal_fov_rad()) < 125
    assert 4.0 <= dev.projector_model().baseline_mm <= 6.0
    assert dev.laser.wavelength_nm == 650.0


def test_round_trip_through_json(tmp_path):
    dev = default_device()
    p = tmp_path / "device.json"
    p.write_text(device_to_json(dev))
    assert load_device(p) == dev


@pytest.mark.parametrize("patch,field,words", [
    ({"projector": {"t_mm": [0.0, 0.0, 0.0]}}, "projector.t_mm", "baseline"),
    ({"projector": {"t_mm": [5.0, 0.0]}}, "projector.t_mm[2]", "missing"),
    ({"camera": {"width": 0}}, "camera.width", "greater than 0"),
    ({"camera": {"fx": -5.0}}, "camera.fx", "greater than 0"),
    ({"camera": {"model": "radtan", "dist": [-0.45, 0.0, 0.0, 0.0, 0.0], "fx": 600.0, "fy": 600.0}},
     "camera.dist", "folds over"),
    ({"camera": {"dist": [0.1, 0.2]}}, "camera.dist", "4 coefficients"),
    ({"camera": {"cx": 5000.0}}, "camera.cx", "inside the image"),
    ({"laser": {"wavelength_nm": 2000.0}}, "laser.wavelength_nm", "less than or equal"),
    ({"laser": {"speckle_contrast": 1.5}}, "laser.speckle_contrast", "1"),
    ({"optics": {"vignetting": -0.1}}, "optics.vignetting", "greater than or equal"),
    ({"version": 7}, "version", "unsupported"),
    ({"colour": "red"}, "colour", "not a known field"),
])
def test_invalid_device_names_the_field(patch, field, words):
    base = json.loads(device_to_json(default_device()))
    for k, v in patch.items():
        if isinstance(v, dict):
            base[k].update(v)
        else:
            base[k] = v
    with pytest.raises(DeviceError) as e:
        device_from_dict(base, "device.json")
    msg = str(e.value)
    assert msg.startswith(f"device.json: field '{field}': "), msg
    assert words in msg, msg
    assert "\n" not in msg


def test_radtan_lens_over_180_degrees_is_refused():
    """A pinhole-based model cannot see 180 degrees: the error says so and points to the fisheye model."""
    with pytest.raises(DeviceError, match="^d: field 'camera.fov_deg': .*180 degrees.*fisheye"):
        device_from_dict({"camera": {"model": "radtan", "fov_deg": 185.0, "dist": [0.0, 0.0, 0.0, 0.0, 0.0]}}, "d")
    # the same field of view is fine for a fisheye lens, and fx follows from it
    dev = device_from_dict({"camera": {"model": "fisheye", "fov_deg": 185.0}})
    assert abs(np.degrees(dev.camera_model().diagonal_fov_rad()) - 185.0) < 1.0
    dev = device_from_dict({"camera": {"model": "radtan", "fov_deg": 110.0, "dist": [-0.1, 0.01, 0.0, 0.0, 0.0]}})
    assert abs(np.degrees(dev.camera_model().diagonal_fov_rad()) - 110.0) < 1.0


def test_load_device_errors(tmp_path):
    with pytest.raises(DeviceError, match="no such file"):
        load_device(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(DeviceError, match="not valid JSON"):
        load_device(bad)
    arr = tmp_path / "arr.json"
    arr.write_text("[1, 2]")
    with pytest.raises(DeviceError, match="JSON object"):
        load_device(arr)


def test_scaled_device_keeps_the_lens():
    dev = default_device()
    small = dev.scaled(480, 270)
    a = dev.camera_model()
    b = small.camera_model()
    ray = np.array([[0.3, -0.2, 1.0]])
    ua, _ = a.project(ray)
    ub, _ = b.project(ray)
    np.testing.assert_allclose((ua + 0.5) / 4 - 0.5, ub, atol=1e-9)
    assert small.projector == dev.projector


def test_circular_fisheye_device():
    dev = circular_fisheye_device()
    cam = dev.camera_model()
    assert (cam.width, cam.height) == (1032, 778) and cam.circle == (515.8, 389.1, 370.0)
    # fov_deg is the field across the image circle; the frame's corners image nothing
    assert abs(np.degrees(cam.diagonal_fov_rad()) - 190.0) < 1e-6
    assert not cam.in_image(np.array([[5.0, 5.0]]))[0]
    text = device_to_json(dev)
    assert json.loads(text)["camera"]["image_circle_px"] == 370.0
    assert device_from_dict(json.loads(text)) == dev
    # devices without a circle write device.json as before: no circle fields at all
    assert "image_circle" not in device_to_json(default_device())
    # scaled: the circle follows the sensor
    half = dev.scaled(516, 389).camera_model()
    assert half.circle == pytest.approx(cam.with_size(516, 389).circle)
    # the circle's own centre, when it is not the principal point
    off = device_from_dict({"camera": {**json.loads(text)["camera"], "image_circle_centre_px": [520.0, 392.0]}})
    assert off.camera_model().circle == (520.0, 392.0, 370.0)
    assert off.scaled(516, 389).camera_model().circle == pytest.approx((259.75, 195.75, 185.0))


@pytest.mark.parametrize("patch,field,words", [
    ({"image_circle_px": -5.0}, "camera.image_circle_px", "greater than 0"),
    ({"image_circle_centre_px": [100.0, 100.0]}, "camera.image_circle_centre_px", "principal point"),
    ({"image_circle_px": None, "image_circle_centre_px": [500.0, 380.0]}, "camera.image_circle_centre_px",
     "give image_circle_px"),
    ({"image_circle_px": 5000.0, "fov_deg": None, "fx": 100.0, "fy": 100.0}, "camera.dist", "folds over"),
])
def test_invalid_image_circle_names_the_field(patch, field, words):
    base = json.loads(device_to_json(circular_fisheye_device()))
    base["camera"].update(patch)
    with pytest.raises(DeviceError) as e:
        device_from_dict(base, "device.json")
    msg = str(e.value)
    assert msg.startswith(f"device.json: field '{field}': "), msg
    assert words in msg, msg


def test_random_devices_are_valid_reproducible_and_varied():
    from endo3d.sim.device import RANDOM_DEVICE_RANGES as R
    from endo3d.sim.device import device_from_dict, device_to_json, random_device

    devs = [random_device(np.random.default_rng(seed)) for seed in range(40)]
    assert random_device(np.random.default_rng(3)) == devs[3]
    models, sides, sizes = set(), set(), set()
    for d in devs:
        assert device_from_dict(json.loads(device_to_json(d))) == d  # a device.json like any other
        P = d.projector_model()
        assert R["baseline_mm"][0] <= abs(d.projector.t_mm[0]) <= R["baseline_mm"][1]
        assert 2.4 <= P.baseline_mm <= 6.2
        # the projector looks forward, toward the camera's axis from its side
        assert P.R_cam_from_proj[2, 2] > 0.97 and np.sign(d.projector.rotvec_rad[1]) != np.sign(d.projector.t_mm[0])
        cam = d.camera_model()
        lo, hi = R["fov_deg"][d.camera.model]
        assert lo - 1.0 <= np.degrees(cam.diagonal_fov_rad()) <= hi + 1.0
        assert R["wavelength_nm"][0] <= d.laser.wavelength_nm <= R["wavelength_nm"][1]
        models.add(d.camera.model)
        sides.add(np.sign(d.projector.t_mm[0]))
        sizes.add((d.camera.width, d.camera.height))
    assert models == {"fisheye", "radtan"} and sides == {-1.0, 1.0} and len(sizes) >= 4


def test_a_random_device_at_a_given_size():
    from endo3d.sim.device import random_device

    d = random_device(np.random.default_rng(0), (640, 360))
    assert (d.camera.width, d.camera.height) == (640, 360)


def test_a_lens_that_folds_over_within_its_field_of_view_is_refused():
    # k1 = -0.23: the image radius of this radial-tangential lens turns back at 100 degrees
    with pytest.raises(ValueError, match="fov_deg.: the distortion folds over at 100 of the 124 degrees"):
        device_from_dict({"camera": {"model": "radtan", "width": 1280, "height": 720, "fov_deg": 124.0,
                                     "dist": [-0.227, 0.004, 0.0, -0.001, -0.004]}})
    cam = device_from_dict({"camera": {"model": "radtan", "width": 1280, "height": 720, "fov_deg": 124.0,
                                       "dist": [-0.1, 0.02, 0.0, 0.0, 0.0]}}).camera_model()  # a milder lens: fine
    assert np.degrees(cam.diagonal_fov_rad()) == pytest.approx(124.0, abs=1.0)
