"""system.json: versioned, validated on load; other versions and other patterns are errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from endo3d.io.errors import InputError
from endo3d.io.system import (SYSTEM_FILE_VERSION, CameraEntry, LaserEntry, PatternEntry, StripeEntry, SurfaceEntry,
                              SystemFile, load_system, pattern_fingerprint, save_system)
from endo3d.geometry.camera import Camera
from endo3d.patterns import line_pattern, stripes_pattern


def _system() -> SystemFile:
    cam = Camera("fisheye", 640, 360, 370.0, 370.0, 320.0, 180.0, (-0.04, 0.01, 0.0, 0.0))
    pat = line_pattern()
    return SystemFile(
        version=SYSTEM_FILE_VERSION, image_size=(640, 360),
        camera=CameraEntry.from_camera(cam, 0.05, {"fisheye": 0.06}, 12),
        laser=LaserEntry(wavelength_nm=650.0, channel_weights=(0.9, 0.08, 0.02), line_sigma_px=1.5),
        pattern=PatternEntry(name="line", n_stripes=1, fingerprint=pattern_fingerprint(pat)),
        stripes=[StripeEntry(id=0, alpha=0.0, surface=SurfaceEntry(model="plane", normal=(0.98, 0.0, 0.16),
                                                                   offset_mm=4.9, rms_mm=0.004))],
        depth_range_mm=(18.0, 52.0))


def test_round_trip(tmp_path):
    p = save_system(_system(), tmp_path / "system.json")
    s = load_system(p, line_pattern())
    assert s == _system().model_copy(update={})
    assert not (tmp_path / "system.json.part").exists()


def test_other_pattern_is_an_error(tmp_path):
    p = save_system(_system(), tmp_path / "system.json")
    with pytest.raises(InputError, match="made for pattern 'line'"):
        load_system(p, stripes_pattern())
    with pytest.raises(InputError, match="made for pattern"):
        load_system(p, line_pattern(sigma_alpha=2e-3))  # same name, other geometry


@pytest.mark.parametrize("mutate,words", [
    (lambda d: d.update(version=2), "field 'version': calibration file version 2 is not supported"),
    (lambda d: d.update(kind="something"), "field 'kind': not an endo3d calibration file"),
    (lambda d: d["camera"].update(fx=-1.0), "field 'camera.fx': must be greater than 0"),
    (lambda d: d["camera"].update(model="pinhole"), "field 'camera.model'"),
    (lambda d: d["stripes"][0]["surface"].update(model="cone"), "field 'stripes[0].surface': a cone surface needs"),
    (lambda d: d["stripes"][0]["surface"].update(normal=[0, 0, 0]), "field 'stripes[0].surface.normal': must be a finite"),
    (lambda d: d.update(stripes=[]), "field 'stripes': must have at least 1 item, got 0"),
    (lambda d: d.update(unexpected=1), "field 'unexpected': not a known field"),
    (lambda d: d.update(image_size=[640]), "field 'image_size[1]': missing"),
    (lambda d: d["camera"].update(cx="nan"), "field 'camera.cx': must be a finite number, got NaN"),
])
def test_invalid_files_name_the_field(tmp_path, mutate, words):
    d = json.loads(_system().model_dump_json())
    mutate(d)
    p = tmp_path / "system.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        load_system(p)
    assert str(e.value).startswith(f"{p}: {words}"), str(e.value)


def test_missing_and_corrupt(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_system(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{]")
    with pytest.raises(InputError, match="not valid JSON"):
        load_system(tmp_path / "bad.json")


def test_fingerprint_depends_on_geometry_only():
    a, b = line_pattern(), line_pattern()
    assert pattern_fingerprint(a) == pattern_fingerprint(b)
    assert pattern_fingerprint(a) != pattern_fingerprint(stripes_pattern())
    assert len(pattern_fingerprint(a)) == 16 and np.all([c in "0123456789abcdef" for c in pattern_fingerprint(a)])


def _circle_system() -> SystemFile:
    """A circular fisheye whose lens model folds over beyond 180 degrees, at the frame's corners: valid
    only with its image circle."""
    cam = Camera("fisheye", 1032, 778, 192.7, 192.7, 515.5, 388.5, (0.0,) * 4, (515.5, 388.5, 370.0))
    return _system().model_copy(update=dict(image_size=(1032, 778),
                                            camera=CameraEntry.from_camera(cam, 0.05, {"fisheye": 0.06}, 12)))


def test_image_circle_round_trip_and_old_files(tmp_path):
    p = save_system(_circle_system(), tmp_path / "circle.json")
    data = json.loads(p.read_text())
    assert data["camera"]["image_circle"] == [515.5, 388.5, 370.0]
    cam = load_system(p).camera.to_camera()
    assert cam.circle == (515.5, 388.5, 370.0)
    # a frame-filling lens writes no image_circle, and files written before the field load as before
    q = save_system(_system(), tmp_path / "system.json")
    assert "image_circle" not in json.loads(q.read_text())["camera"]
    assert load_system(q).camera.image_circle is None
    # without its circle the same lens is refused, naming the field
    del data["camera"]["image_circle"]
    p.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"field 'camera.dist': the lens model folds over"):
        load_system(p)


@pytest.mark.parametrize("circle,words", [
    ([515.5, 388.5, -3.0], "field 'camera.image_circle': must be [u, v, radius] px"),
    ([515.5, 388.5], "field 'camera.image_circle"),
    ([100.0, 100.0, 50.0], "field 'camera.image_circle': the principal point"),
])
def test_invalid_image_circles_name_the_field(tmp_path, circle, words):
    d = json.loads(_circle_system().model_dump_json())
    d["camera"]["image_circle"] = circle
    p = tmp_path / "system.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        load_system(p)
    assert str(e.value).startswith(f"{p}: {words}"), str(e.value)
