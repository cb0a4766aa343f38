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
from endo3d.detect.stripes import detect_stripes

EXACT = ("stripe", "stripe_id", "reason", "track_label", "track_reason", "track_best", "track_via")
CLOSE = ("confidence", "track_score", "track_posterior")

#: the keys of ``coded_frames`` (tests/conftest.py)
KEYS = [(d, p, sc) for d in ("default", "other") for p in ("direct", "debruijn") for sc in ("wall", "polyp")]


@pytest.fixture(scope="module")
def frames(coded_frames):
    """(device, pattern, scene) -> (detection, model) of the 640x360 frames."""
    return {key: (detect_stripes(img, w), CodedModel(cam, proj, pat, 1.0, (15.0, 60.0)))
            for key, (img, w, cam, proj, pat) in coded_frames(640).items()}


@pytest.mark.parametrize("options", [DecodeOptions(), DecodeOptions(row_step=2, ray_grid_px=1)],
                         ids=["defaults", "every-2nd-row-per-pixel-rays"])
@pytest.mark.parametrize("key", KEYS,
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
