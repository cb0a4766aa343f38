"""The laser line detector: exact sub-pixel recovery on synthetic lines, accuracy and honesty of
sigma_px on simulated frames, rejection of specular highlights and saturated blobs, occlusion,
frames without a line, other laser colours, and the API's contracts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from endo3d.detect import (METHODS, REASONS, LineDetection, LineDetectOptions, detect_line, laser_signal,
                           laser_weights_from_frames, laser_weights_from_wavelength, signal_coefficients)
from endo3d.patterns import line_pattern
from endo3d.sim.device import default_device, device_from_dict
from endo3d.sim.render import RenderOptions, render_pair
from endo3d.sim.scene import Plane, Scene
from endo3d.sim.truth import stripe_u_on_plane

RED = laser_weights_from_wavelength(650.0)


# ---------------------------------------------------------------------- synthetic lines
def synth_line(u0: float, slope: float = 0.0, H: int = 64, W: int = 96, sigma: float = 1.5, amp: float = 180.0,
               background=None, dtype=np.float32, colour=(1.0, 0.0, 0.0)):
    """A straight Gaussian line u = u0 + slope (v - H/2) on a dim reddish background, exact (float)."""
    v = np.arange(H, dtype=float)[:, None]
    u = np.arange(W, dtype=float)[None, :]
    c = u0 + slope * (v - H / 2)
    across = (u - c) * np.cos(np.arctan(slope))  # distance to the line, measured across it
    prof = amp * np.exp(-0.5 * (across / sigma) ** 2)
    img = np.zeros((H, W, 3)) + np.array([12.0, 8.0, 7.0])
    img += prof[..., None] * np.asarray(colour, float)
    if background is not None:
        img[..., 0] += np.broadcast_to(background, (H, W))
    if dtype != np.float32:
        img = np.clip(np.round(img), 0, np.iinfo(dtype).max)
    return img.astype(dtype), c[:, 0]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(u0=st.floats(30.0, 66.0), slope=st.floats(-0.1, 0.1), method=st.sampled_from(METHODS))
def test_synthetic_line_exact_subpixel(u0, slope, method):
    img, truth = synth_line(u0, slope)
    det = detect_line(img, RED, LineDetectOptions(method=method))
    ok = det.valid()
    assert ok.mean() > 0.95
    err = np.abs(det.uv[ok, 0] - truth[ok])
    assert err.max() < 0.02, (method, err.max())
    assert np.array_equal(det.uv[ok, 1], np.nonzero(ok)[0].astype(float))


def test_integer_grey_and_colour_inputs_agree():
    imgf, truth = synth_line(47.37, 0.03, amp=25000.0)
    base = detect_line(imgf, RED)
    u16 = detect_line(np.clip(np.round(imgf), 0, 65535).astype(np.uint16), RED)
    grey = detect_line(imgf[..., 0], None)
    for det in (base, u16, grey):
        ok = det.valid()
        assert ok.mean() > 0.95
        assert np.abs(det.uv[ok, 0] - truth[ok]).max() < 0.02


def test_axis_cols_is_the_transposed_case():
    img, truth = synth_line(41.6, -0.04, H=80, W=100)
    rows = detect_line(img, RED, LineDetectOptions(axis="rows"))
    cols = detect_line(np.ascontiguousarray(img.transpose(1, 0, 2)), RED, LineDetectOptions(axis="cols"))
    assert cols.axis == "cols" and cols.uv.shape == (80, 2)
    ok = rows.valid() & cols.valid()
    assert ok.sum() > 70
    assert np.allclose(cols.uv[ok, 0], np.nonzero(ok)[0])  # u is the scan line (column)
    assert np.allclose(cols.uv[ok, 1], rows.uv[ok, 0], atol=1e-9)
    assert np.abs(cols.uv[ok, 1] - truth[ok]).max() < 0.02


def test_steger_is_unbiased_where_cog_is_not_on_asymmetric_backgrounds():
    u = np.arange(128, dtype=float)[None, :]
    rng = np.random.default_rng(3)
    glow = lambda c: 0.75 * 20000.0 * np.exp(-0.5 * ((u - c - 6.0) / 6.0) ** 2)  # a broad glow beside the line
    ramp = lambda c: 8000.0 + 100.0 * (u - c)
    errs = {m: {"glow": [], "ramp": []} for m in ("steger", "cog")}
    for _ in range(6):
        c0 = 60.0 + rng.uniform(-0.5, 0.5)
        for name, bg in (("glow", glow), ("ramp", ramp)):
            img, truth = synth_line(c0, 0.0, H=48, W=128, amp=20000.0, background=bg(c0), dtype=np.uint16)
            for m in errs:
                det = detect_line(img, RED, LineDetectOptions(method=m))
                ok = det.valid()
                assert ok.mean() > 0.9
                errs[m][name].append(np.mean(det.uv[ok, 0] - truth[ok]))
    rms = {m: {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in d.items()} for m, d in errs.items()}
    assert rms["steger"]["ramp"] < 0.02 and rms["cog"]["ramp"] < 0.02  # the local baseline takes a ramp out
    assert rms["steger"]["glow"] < 0.6 * rms["cog"]["glow"], rms


def test_noise_only_sigma_is_honest():
    rng = np.random.default_rng(11)
    for method in ("cog", "steger"):
        z = []
        for _ in range(3):
            img, truth = synth_line(48.0 + rng.uniform(-0.5, 0.5), rng.uniform(-0.05, 0.05), H=300, amp=20.0)
            img = img + rng.normal(0.0, 2.0, img.shape).astype(np.float32)
            det = detect_line(img, RED, LineDetectOptions(method=method))
            ok = det.valid()
            assert ok.mean() > 0.95
            z.append((det.uv[ok, 0] - truth[ok]) / det.sigma_px[ok])
        zr = float(np.sqrt(np.mean(np.concatenate(z) ** 2)))
        assert 0.5 <= zr <= 2.0, (method, zr)


# ---------------------------------------------------------------------- simulated frames
@pytest.fixture(scope="module")
def sim():
    """960 x 540 default device, a frontal wall at 30 mm: frames and the true line per row."""
    dev = default_device().scaled(960, 540)
    cam = dev.camera_model()
    pat = line_pattern()
    proj = dev.projector_model(pat)
    plane = Plane(point=(0.0, 0.0, 30.0), normal=(0.0, 0.0, 1.0))
    scene = Scene(name="wall_30mm", primitives=(plane,), texture_seed=3)
    clean = render_pair(dev, proj, scene, np.random.default_rng(0),
                        RenderOptions(speckle=False, noise=False, quantize=False, specular=False), camera=cam)
    sig = clean.pattern[..., 0] - clean.pattern[..., 1:].mean(axis=2)
    truth = np.array([stripe_u_on_plane(cam, proj, plane, pat.stripes[0].alpha, float(v), float(np.argmax(sig[v])))
                      for v in range(cam.height)])
    frames = {
        "clean": render_pair(dev, proj, scene, np.random.default_rng(1), RenderOptions(speckle=False), camera=cam),
        "speckle": render_pair(dev, proj, scene, np.random.default_rng(2), RenderOptions(speckle_contrast=0.9),
                               camera=cam),
        "dark": render_pair(dev, dev.projector_model(None), scene, np.random.default_rng(3), RenderOptions(),
                            camera=cam),
    }
    weights = laser_weights_from_frames(frames["clean"].pattern, frames["clean"].white)
    return {"dev": dev, "truth": truth, "frames": frames, "weights": weights}


def _errors(det: LineDetection, truth: np.ndarray):
    ok = det.valid() & np.isfinite(truth)
    return det.uv[ok, 0] - truth[ok], ok


def test_weights_from_frames_red(sim):
    w = sim["weights"]
    assert w.shape == (3,) and int(np.argmax(w)) == 0 and w[0] == 1.0 and w[1:].max() < 0.05


@pytest.mark.parametrize("method", METHODS)
def test_simulated_accuracy_without_and_with_strong_speckle(sim, method):
    # the HD targets (0.1 px, 0.25 px RMS) at half the resolution: 0.05 px and 0.125 px
    for name, target in (("clean", 0.05), ("speckle", 0.125 if method in ("cog", "steger") else 0.2)):
        det = detect_line(sim["frames"][name].pattern, sim["weights"], LineDetectOptions(method=method))
        err, ok = _errors(det, sim["truth"])
        assert ok.sum() > 0.97 * np.isfinite(sim["truth"]).sum(), (method, name)
        rms = float(np.sqrt(np.mean(err ** 2)))
        assert rms < target, (method, name, rms)
        assert np.abs(err).max() < 1.0


@pytest.mark.parametrize("name", ["clean", "speckle"])
def test_sigma_px_is_honest(sim, name):
    det = detect_line(sim["frames"][name].pattern, sim["weights"])
    err, ok = _errors(det, sim["truth"])
    z = float(np.sqrt(np.mean((err / det.sigma_px[ok]) ** 2)))
    assert 0.5 <= z <= 2.0, z
    assert np.all(det.sigma_px[ok] > 0) and np.all(np.isnan(det.sigma_px[~np.isfinite(det.uv[:, 0])]))
    assert np.all((det.confidence >= 0) & (det.confidence <= 1)) and det.confidence[ok].mean() > 0.5


def _disc(shape, cv, cu, r, soft=2.0):
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]]
    return np.clip((r - np.hypot(vv - cv, uu - cu)) / soft + 0.5, 0.0, 1.0)[..., None]


def test_specular_highlight_and_saturated_liquid_blob_are_rejected(sim):
    fr = sim["frames"]["clean"]
    truth = sim["truth"]
    img = fr.pattern.astype(np.float64)
    u_line = float(np.nanmedian(truth))
    white = _disc(img.shape, 150, u_line + 3.0, 14.0)  # a white, saturated specular highlight on the line
    img = img * (1.0 - white) + 255.0 * white
    red = _disc(img.shape, 350, u_line + 6.0, 13.0)  # a saturated red liquid blob across the line
    img = img + red * np.array([255.0, 70.0, 60.0])
    img = np.clip(img, 0, 255).astype(np.uint8)
    for method in METHODS:
        det = detect_line(img, sim["weights"], LineDetectOptions(method=method))
        err = det.uv[:, 0] - truth
        ok = det.valid() & np.isfinite(truth)
        assert np.abs(err[ok]).max() < 1.0, method  # nothing averaged in
        hi, li = slice(136, 165), slice(337, 364)
        assert 3 in det.reason[hi] and np.all(det.reason[hi] != 0)  # not laser-coloured
        assert 2 in det.reason[li]  # saturated blob
        assert np.all(np.isnan(det.uv[hi, 0]))
        outside = np.ones(len(truth), bool)
        outside[120:180] = outside[320:380] = False
        assert ok[outside].mean() > 0.97


def test_occluded_rows_are_nan_with_a_reason(sim):
    img = sim["frames"]["clean"].pattern.copy()
    img[200:260] = sim["frames"]["dark"].pattern[200:260]  # something dark hides the line there
    det = detect_line(img, sim["weights"])
    hidden = slice(202, 258)
    assert np.all(np.isnan(det.uv[hidden])) and np.all(det.reason[hidden] != 0)
    # no peak, or only weak or not laser-coloured structure (texture, vessels) where the line is hidden
    assert set(np.unique(det.reason[hidden]).tolist()) <= {1, 3, 4}
    assert np.all(det.confidence[hidden] == 0) and np.all(np.isnan(det.sigma_px[hidden]))
    err, ok = _errors(det, sim["truth"])
    assert ok.sum() > 0.85 * len(sim["truth"]) and np.abs(err).max() < 1.0


def test_frame_without_line_has_no_valid_point(sim):
    for img in (sim["frames"]["dark"].pattern, np.zeros((120, 160, 3), np.uint8),
                np.random.default_rng(0).integers(0, 20, (120, 160, 3)).astype(np.uint8)):
        det = detect_line(img, sim["weights"])
        assert not det.found and det.n_valid == 0 and det.message == "no laser line found"
        assert np.all(np.isnan(det.uv)) and np.all(det.reason != 0) and np.all(det.confidence == 0)


def test_green_laser_with_weights_from_frames():
    dev = device_from_dict({"laser": {"wavelength_nm": 520.0}}).scaled(960, 540)
    cam = dev.camera_model()
    pat = line_pattern(wavelength_nm=520.0)
    proj = dev.projector_model(pat)
    plane = Plane(point=(0.0, 0.0, 25.0), normal=(0.0, 0.0, 1.0))
    scene = Scene(name="wall_25mm", primitives=(plane,), texture_seed=5)
    fp = render_pair(dev, proj, scene, np.random.default_rng(4), RenderOptions(), camera=cam)
    w = laser_weights_from_frames(fp.pattern, fp.white)
    assert int(np.argmax(w)) == 1 and w[0] > 0.05  # green, with some red as the sensor sees it
    det = detect_line(fp.pattern, w)
    ok = det.valid()
    assert ok.mean() > 0.95
    rows = np.nonzero(ok)[0][::9]
    truth = np.array([stripe_u_on_plane(cam, proj, plane, 0.0, float(v), float(det.uv[v, 0])) for v in rows])
    err = det.uv[rows, 0] - truth
    assert np.sqrt(np.mean(err ** 2)) < 0.1
    # the detector does not assume red: a red colour model sees no line here
    assert detect_line(fp.pattern, RED).n_valid < 0.05 * len(ok)


def test_near_infrared_grey_laser_uses_no_grey_suppression():
    w = laser_weights_from_wavelength(850.0)
    assert w.min() > 0.8  # the sensor sees near infrared almost grey
    p, cw = signal_coefficients(w)
    assert np.allclose(p, cw)
    img, truth = synth_line(40.2, 0.02, colour=(1.0, 1.0, 1.0), dtype=np.uint8)
    det = detect_line(img, w)
    ok = det.valid()
    assert ok.mean() > 0.95 and np.abs(det.uv[ok, 0] - truth[ok]).max() < 0.05


# ---------------------------------------------------------------------- the API
def test_weights_from_wavelength():
    r = laser_weights_from_wavelength(650.0)
    g = laser_weights_from_wavelength(520.0)
    assert int(np.argmax(r)) == 0 and r.max() == 1.0 and r[1:].max() < 0.05
    assert int(np.argmax(g)) == 1
    with pytest.raises(ValueError, match="wavelength_nm"):
        laser_weights_from_wavelength(100.0)


def test_laser_signal_suppresses_white_and_subtracts_the_white_frame():
    img = np.full((4, 4, 3), 10, np.uint8)
    img[0, 0] = (200, 12, 10)  # laser
    img[1, 1] = (240, 240, 240)  # white highlight
    s = laser_signal(img, RED)
    assert s.dtype == np.float32 and s.shape == (4, 4)
    assert s[0, 0] > 150 and abs(s[1, 1]) < 1.0 and abs(s[2, 2]) < 1.0
    white = np.full((4, 4, 3), 100, np.uint8)
    s2 = laser_signal(img, RED, white=white, ambient_share=0.1)
    assert np.allclose(s2, s, atol=1e-3)  # a grey white frame carries no laser-coloured signal
    sp = laser_signal(img, RED, purity=0.0)
    assert sp[1, 1] > 200  # without the grey suppression, white passes


def test_detection_with_a_white_frame():
    img, truth = synth_line(52.3, 0.05, dtype=np.uint8)
    white = np.full(img.shape, 120, np.uint8)
    det = detect_line(img, RED, white=white)
    ok = det.valid()
    assert ok.mean() > 0.95 and np.abs(det.uv[ok, 0] - truth[ok]).max() < 0.02


def test_options_are_validated():
    with pytest.raises(ValueError, match="method"):
        LineDetectOptions(method="best")
    with pytest.raises(ValueError, match="axis"):
        LineDetectOptions(axis="diagonal")
    with pytest.raises(ValueError, match="line_sigma_px"):
        LineDetectOptions(line_sigma_px=-1.0)
    with pytest.raises(ValueError, match="window_px"):
        LineDetectOptions(window_px=1)
    with pytest.raises(ValueError, match="weights"):
        detect_line(np.zeros((20, 20, 3), np.uint8), np.array([0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="image"):
        detect_line(np.zeros((20, 20, 4), np.uint8), RED)


def test_result_contract():
    img, _ = synth_line(30.0, 0.0)
    det = detect_line(img, RED)
    M = img.shape[0]
    assert det.uv.shape == (M, 2) and det.uv.dtype == np.float64
    for a in (det.sigma_px, det.confidence, det.width_px, det.peak, det.reason):
        assert a.shape == (M,)
    assert det.reason.dtype == np.int8 and set(REASONS) == {0, 1, 2, 3, 4, 5}
    assert det.REASONS is REASONS
    assert det.valid().dtype == bool and det.found and "found" in det.message
    uv, sig = det.points()
    assert uv.shape[0] == sig.shape[0] == det.n_valid
    assert sum(det.reason_counts().values()) == M
    assert LineDetectOptions().method in METHODS
