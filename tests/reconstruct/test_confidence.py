"""The points' confidence as a probability (endo3d.reconstruct.confidence) and its use in the pipeline."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from endo3d.reconstruct.confidence import (CONFIDENCE_WEIGHTS, calibrated_confidence, confidence_features,
                                           fit_confidence_weights, reliability)


def _features(n, rng, **fixed):
    f = dict(posterior=np.ones(n), code_score=rng.uniform(0.9, 1.0, n), dash_agreement=rng.uniform(0.5, 1.0, n),
             from_neighbour=np.zeros(n, bool), sigma_z_mm=rng.uniform(0.01, 0.3, n), model_rms_mm=0.05)
    f.update(fixed)
    return confidence_features(**f)


@settings(max_examples=50, deadline=None)
@given(score=st.floats(0.9, 0.99), sig=st.floats(0.005, 0.5), rms=st.floats(0.01, 0.3))
def test_confidence_grows_with_the_code_and_the_precision(score, sig, rms):
    def c(s, z, via=False):
        return float(calibrated_confidence(confidence_features(np.array([0.999]), np.array([s]), np.array([0.8]),
                                                               np.array([via]), np.array([z]), rms))[0])
    base = c(score, sig)
    assert 0.0 <= base <= 1.0
    assert c(min(score + 0.01, 1.0), sig) >= base
    assert c(score, sig * 2) <= base
    assert c(score, sig, via=True) <= base  # identified from a neighbour: less sure


def test_fit_recovers_a_logistic_model():
    rng = np.random.default_rng(3)
    X = _features(60000, rng)
    truth = np.array([-14.0, 0.0, 16.0, -1.0, -2.0, 5.0])
    good = rng.random(X.shape[0]) < calibrated_confidence(X, truth)
    w = fit_confidence_weights(X, good)
    c_fit, c_true = calibrated_confidence(X, w), calibrated_confidence(X, truth)
    assert np.max(np.abs(c_fit - c_true)) < 0.03
    # and what it fits is calibrated on the data it fits
    assert reliability(c_fit, good, min_points=200).ece < 0.01


def test_reliability_of_calibrated_and_overconfident_figures():
    rng = np.random.default_rng(4)
    c = rng.uniform(0.5, 1.0, 50000)
    calibrated = reliability(c, rng.random(c.size) < c)
    assert calibrated.ece < 0.01 and calibrated.mean_gap < 0.02
    assert calibrated.count.sum() == c.size
    under = reliability(np.full(c.size, 0.6), rng.random(c.size) < 0.99)  # the old, deflated confidence
    assert abs(under.ece - 0.39) < 0.01
    empty = reliability(np.zeros(0), np.zeros(0, bool))
    assert np.isnan(empty.ece) and empty.count.sum() == 0


def test_the_weights_are_the_documented_model():
    assert CONFIDENCE_WEIGHTS.shape == (6,)
    f = _features(1, np.random.default_rng(0), code_score=np.array([1.0]), dash_agreement=np.array([1.0]),
                  sigma_z_mm=np.array([0.03]), model_rms_mm=0.04)
    assert calibrated_confidence(f)[0] > 0.99  # a clean, precise point on a good calibration


def test_pipeline_confidence_is_calibrated_and_filtered(small_coded_calibration):
    import endo3d
    from endo3d.bench.threed import evaluate_frame
    from endo3d.io.system import load_system
    from endo3d.reconstruct.pipeline import ReconstructOptions, Reconstructor
    from endo3d.sim.device import load_device

    root, s, sysj, _ = small_coded_calibration
    pat = endo3d.builtin_pattern("direct")
    sysf = load_system(sysj, pat)
    dev = load_device(s / "device.json")
    scene = s / "scenes" / "plane_30mm"
    f = evaluate_frame(Reconstructor(sysf, pat), dev, pat, scene)
    rel = reliability(f["confidence"], f["good"], min_points=50)
    assert rel.ece <= 0.05, (rel.mean_confidence, rel.frequency, rel.count)
    assert f["confidence"].min() >= 0.5
    strict = evaluate_frame(Reconstructor(sysf, pat, ReconstructOptions(min_confidence=0.99)), dev, pat, scene)
    if strict["n_points"]:
        assert strict["confidence"].min() >= 0.99
    assert strict["n_points"] <= f["n_points"]
    with pytest.raises(ValueError, match="min_confidence"):
        ReconstructOptions(min_confidence=1.5)


def test_the_pipelines_fast_form_is_the_model():
    from endo3d.reconstruct.confidence import point_confidence

    rng = np.random.default_rng(7)
    n = 5000
    args = (np.where(rng.random(n) < 0.2, rng.uniform(0.5, 1.0, n), 1.0), rng.uniform(0.0, 1.2, n),
            rng.uniform(-0.1, 1.1, n), rng.random(n) < 0.3, rng.uniform(0.0, 1.0, n), rng.uniform(0.01, 0.5, n))
    np.testing.assert_allclose(point_confidence(*args), calibrated_confidence(confidence_features(*args)),
                               rtol=1e-12, atol=1e-14)
