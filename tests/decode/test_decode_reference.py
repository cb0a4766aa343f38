"""The decoder's Numba kernels against the plain NumPy decoder (:mod:`endo3d.decode.reference`).

Small rendered frames of both coded patterns on a wall and a polyp, from two devices (the projector
on either side of the camera), at the default settings and the reference's former ones: the
identities and reasons must be the same, the scores equal to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.decode import CodedModel, DecodeOptions, decode_stripes
from endo3d.decode import reference
from endo3d.detect.line import laser_weights_from_wavelength
from endo3d.detect.stripes import detect_stripes
from endo3d.patterns import builtin_pattern
from endo3d.sim.device import default_device, other_device
from endo3d.sim.render import render_pair
from endo3d.sim.scene import Plane, Scene, Sphere

EXACT = ("stripe", "stripe_id", "reason", "track_label", "track_reason", "track_best")
CLOSE = ("confidence", "track_score", "track_posterior")

SCENES = {
    "wall": Scene(name="wall", primitives=(Plane(point=(0.0, 0.0, 30.0), normal=(0.0, 0.2, 1.0)),)),
    "polyp": Scene(name="polyp", primitives=(Plane(point=(0.0, 0.0, 28.0), normal=(0.1, 0.0, 1.0)),
                                             Sphere(centre=(1.0, 0.5, 29.5), radius_mm=4.0, name="polyp"))),
}


DEVICES = {"default": default_device().scaled(640, 360), "other": other_device().scaled(640, 360)}


@pytest.fixture(scope="module")
def frames():
    """(device, pattern, scene) -> (detection, model), rendered once."""
    out = {}
    for dname, dev in DEVICES.items():
        cam = dev.camera_model()
        w = laser_weights_from_wavelength(dev.laser.wavelength_nm)
        for pname in ("direct", "debruijn"):
            pat = builtin_pattern(pname)
            proj = dev.projector_model(pat)
            model = CodedModel(cam, proj, pat, 1.0, (15.0, 60.0))
            for sname, scene in SCENES.items():
                fr = render_pair(dev, proj, scene, np.random.default_rng(7))
                out[dname, pname, sname] = (detect_stripes(fr.pattern, w), model)
    return out


@pytest.mark.parametrize("options", [DecodeOptions(), DecodeOptions(row_step=2, ray_grid_px=1)],
                         ids=["defaults", "every-2nd-row-per-pixel-rays"])
@pytest.mark.parametrize("key", [(d, p, s) for d in DEVICES for p in ("direct", "debruijn") for s in SCENES],
                         ids="-".join)
def test_kernels_decode_as_the_reference(frames, key, options):
    det, model = frames[key]
    fast = decode_stripes(det, model, options)
    plain = reference.decode_stripes(det, model, options)
    assert plain.n_identified_tracks > 0.5 * det.n_tracks  # a frame with something to decide
    for f in EXACT:
        np.testing.assert_array_equal(getattr(fast, f), getattr(plain, f), err_msg=f)
    for f in CLOSE:
        np.testing.assert_allclose(getattr(fast, f), getattr(plain, f), rtol=1e-9, atol=1e-12, err_msg=f)


def test_the_reference_refuses_what_it_cannot_read(frames):
    """Tracks cut short are left out with the reason the kernels give."""
    det, model = frames["default", "debruijn", "wall"]
    opt = DecodeOptions(min_track_rows=10_000)
    plain = reference.decode_stripes(det, model, opt)
    assert (plain.track_label < 0).all()
    assert set(np.unique(plain.track_reason)) == {1}  # track too short to read its code
    np.testing.assert_array_equal(plain.reason, decode_stripes(det, model, opt).reason)
