"""Measurements on a line profile: distances, uncertainties, refusals, polyp proposals (exact synthetic profiles)."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.measure.overlay import draw_scale, flat_scale_distance_mm, tick_positions
from endo3d.measure.profile import RulerModel, line_profile
from ruler_rig import CAM, MODEL, PROJ, line_on
from endo3d.measure.ruler import find_polyp, measure

def _profile_on(surface_fn, n=400, sigma_px=0.1):
    """Line pixels of the light plane on a surface given as z(y) along the line, by exact projection."""
    uv, X = line_on(surface_fn, n)
    prof = line_profile(uv, np.full(n, sigma_px), np.ones(n), np.zeros(n, int), MODEL)
    return prof, X


def test_distances_on_a_frontal_plane():
    prof, X = _profile_on(lambda X: np.full(len(X), 30.0))
    assert prof.valid.all()
    np.testing.assert_allclose(prof.points, X, atol=1e-4)  # rays interpolated between pixel centres
    a, b = prof.uv[50], prof.uv[350]
    m = measure(prof, a + [3.0, 0.0], b - [2.0, 0.0])  # clicked a little off the line: snapped
    assert m.refused is None
    assert m.distance_mm == pytest.approx(np.linalg.norm(X[350] - X[50]), abs=2e-4)
    # a straight profile: the same length along the surface, within its uncertainty (the profile is
    # exact but states 0.1 px of noise, whose bias the answer takes off)
    assert abs(m.along_surface_mm - m.distance_mm) <= 2 * m.along_uncertainty_mm
    assert m.along_surface_mm == pytest.approx(m.distance_mm, abs=0.02)
    assert m.from_px == pytest.approx(tuple(a)) and m.to_px == pytest.approx(tuple(b))
    # uncertainty from 0.1 px detection noise, compared with the seed's error model at 30 mm
    from endo3d.geometry.error_model import depth_error_mm
    dz = depth_error_mm(30.0, 5.0, 500.0, 0.1)
    assert 0.1 * dz < m.uncertainty_mm < 3 * dz


def test_along_surface_exceeds_straight_on_a_curved_wall():
    prof, X = _profile_on(lambda X: 30.0 + 0.02 * X[:, 1] ** 2)
    m = measure(prof, prof.uv[20], prof.uv[380])
    true_along = np.sum(np.linalg.norm(np.diff(X[20:381], axis=0), axis=1))
    assert abs(m.along_surface_mm - true_along) <= 2 * m.along_uncertainty_mm
    assert m.along_surface_mm == pytest.approx(true_along, rel=1e-3)
    assert m.along_surface_mm > m.distance_mm * 1.01


def test_refusals():
    prof, _ = _profile_on(lambda X: np.full(len(X), 30.0))
    far = measure(prof, prof.uv[100] + [40.0, 0.0], prof.uv[300])
    assert far.distance_mm is None and "px from the laser line" in far.refused and far.refused.startswith("from:")
    # far beyond the calibrated depth range: the plane's extrapolated error would be > 3x its own
    model = RulerModel(CAM, PROJ.stripe_surface(0.0), None, "surface", (80.0, 100.0), 0.0)
    p2 = line_profile(prof.uv, prof.sigma_px, prof.confidence, np.zeros(len(prof), int), model)
    r = measure(p2, prof.uv[100], prof.uv[300])
    assert r.distance_mm is None and "too far beyond the calibrated depth range" in r.refused
    # low confidence
    p3 = line_profile(prof.uv, prof.sigma_px, np.full(len(prof), 0.05), np.zeros(len(prof), int), MODEL)
    assert "not usable" in measure(p3, prof.uv[100], prof.uv[300]).refused
    # no line at all
    none = line_profile(np.full((10, 2), np.nan), np.ones(10), np.zeros(10), np.ones(10, int), MODEL)
    assert "no laser line found" in measure(none, (10, 10), (20, 20)).refused
    # a too-uncertain short distance
    p4 = line_profile(prof.uv, np.full(len(prof), 20.0), prof.confidence, np.zeros(len(prof), int), MODEL)
    assert "too large" in measure(p4, prof.uv[100], prof.uv[104]).refused
    # the same point twice
    assert "same place" in measure(prof, prof.uv[100], prof.uv[100]).refused


def test_polyp_proposal_on_a_cap():
    a, h = 4.0, 2.4  # base radius, height
    rho = (a * a + h * h) / (2 * h)
    centre_y = 0.0

    def surf(X):
        r2 = (X[:, 0] - 0.0) ** 2 + (X[:, 1] - centre_y) ** 2
        cap = 30.0 - (np.sqrt(np.clip(rho ** 2 - r2, 0, None)) - (rho - h))
        return np.minimum(30.0, np.where(r2 < a * a, cap, 30.0))

    prof, X = _profile_on(surf, n=800)
    p = find_polyp(prof)
    assert p.found, p.reason
    assert p.size_mm == pytest.approx(2 * a, rel=0.06)
    assert p.height_mm == pytest.approx(h, rel=0.05)
    flat, _ = _profile_on(lambda X: np.full(len(X), 30.0))
    q = find_polyp(flat)
    assert not q.found and "no polyp" in q.reason


def test_a_step_in_the_wall_is_not_a_polyp():
    # a 3 mm step across the line: one level on each side, no bump that returns to the wall
    prof, _ = _profile_on(lambda X: np.where(X[:, 1] > 0.0, 27.0, 30.0), n=800)
    p = find_polyp(prof)
    assert not p.found, p.size_mm


def test_polyp_on_one_branch_of_a_line_that_crosses_a_lumen():
    # two walls (as when the line crosses a lumen seen along its axis), the far middle unseen;
    # a Gaussian lesion (4 sigma = 4.8 mm, 1.5 mm high) on the upper wall
    def surf(X):
        wall = 40.0 - np.abs(X[:, 1])
        bump = 1.5 * np.sqrt(2.0) * np.exp(-0.5 * ((X[:, 1] + 9.0) / 1.2) ** 2)  # along z: height / cos 45 deg
        return wall - bump

    prof, X = _profile_on(surf, n=900)
    keep = np.abs(X[:, 1]) > 4.0  # the middle is out of range: the line falls apart in two branches
    p2 = line_profile(prof.uv, prof.sigma_px, prof.confidence, np.where(keep, 0, 1), MODEL)
    p = find_polyp(p2)
    assert p.found, p.reason
    assert p.size_mm == pytest.approx(4.8 * np.sqrt(2.0), rel=0.15)  # 4 sigma in y, along a 45 degree wall
    assert p.base_from_mm[1] < -4.0 and p.base_to_mm[1] < -4.0, (p.base_from_mm, p.base_to_mm)  # on the upper (y < 0) branch


def test_scale_ticks_are_one_mm_apart_in_3d():
    prof, X = _profile_on(lambda X: 30.0 + 0.3 * X[:, 1])  # a tilted wall
    ticks = tick_positions(prof)
    assert len(ticks) > 10
    pts = [MODEL.triangulate(uv[None])[0] for _, uv, _ in ticks]
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(steps, 1.0, atol=0.01)
    img = draw_scale(np.zeros((480, 640, 3), np.uint8), prof, measure(prof, prof.uv[50], prof.uv[300]), None)
    assert img.shape == (480, 640, 3) and img.any()


def test_flat_scale_is_wrong_on_a_tilted_wall():
    prof, X = _profile_on(lambda X: 30.0 + 0.8 * X[:, 1])  # ~39 degrees
    i, j = 80, 320
    true = np.linalg.norm(X[j] - X[i])
    m = measure(prof, prof.uv[i], prof.uv[j])
    mid = X[(i + j) // 2, 2]
    flat = flat_scale_distance_mm(CAM, prof.uv[i], prof.uv[j], mid)
    assert abs(m.distance_mm - true) < 1e-4
    assert abs(flat - true) > 0.1 * true


@pytest.mark.parametrize("code", [1, 2, 3, 4, 5, 11, 12, 13])
def test_a_refusal_near_an_unusable_line_says_why_in_words(code):
    from endo3d.measure.profile import REASON_MESSAGES, reason_message

    prof, _ = _profile_on(lambda X: np.full(len(X), 30.0))
    reasons = np.zeros(len(prof), int)
    reasons[80:120] = code
    p2 = line_profile(prof.uv, prof.sigma_px, prof.confidence, reasons, MODEL)
    r = measure(p2, prof.uv[100], prof.uv[300]).refused
    u, v = prof.uv[100]
    assert r == f"from: the line near ({u:.0f}, {v:.0f}) is not usable: {reason_message(code)}"
    assert "code" not in r and code in REASON_MESSAGES


def test_no_line_at_all_is_said_so():
    none = line_profile(np.full((10, 2), np.nan), np.ones(10), np.zeros(10), np.ones(10, int), MODEL)
    assert measure(none, (10, 10), (20, 20)).refused == "from: no laser line found"
    assert find_polyp(none).reason == "no laser line found"


def test_beyond_the_boards_depths_the_plane_is_used_with_a_growing_error():
    """A wall at 30 mm, the boards at 40-60 mm: the light sheet holds there, the measurement is made,
    its calibration term grown by the extrapolation factor (1.80 at 30 mm); a spline is not extrapolated."""
    from endo3d.geometry.error_model import extrapolation_factor

    prof, X = _profile_on(lambda X: np.full(len(X), 30.0))
    rms = 0.05
    inside = RulerModel(CAM, PROJ.stripe_surface(0.0), None, "surface", (20.0, 40.0), rms)
    beyond = RulerModel(CAM, PROJ.stripe_surface(0.0), None, "surface", (40.0, 60.0), rms)
    got = {}
    for name, model in (("inside", inside), ("beyond", beyond)):
        p = line_profile(prof.uv, prof.sigma_px, prof.confidence, np.zeros(len(prof), int), model)
        got[name] = measure(p, prof.uv[100], prof.uv[300], model.calib_rms_mm)
        assert got[name].refused is None
    g = float(extrapolation_factor(30.0, (40.0, 60.0)))
    assert g == pytest.approx(np.sqrt(13 / 4))
    assert got["beyond"].distance_mm == pytest.approx(got["inside"].distance_mm)
    s_in, s_out = got["inside"].uncertainty_mm, got["beyond"].uncertainty_mm
    det2 = s_in ** 2 - 2 * rms ** 2  # the detection's share, the same in both
    assert s_out ** 2 == pytest.approx(det2 + 2 * (g * rms) ** 2, rel=1e-6)
    true = float(np.linalg.norm(X[300] - X[100]))
    assert abs(got["beyond"].distance_mm - true) < 3 * s_out
    # a depth spline's model is not extrapolated: beyond its range and margin the point is refused
    spl = RulerModel(CAM, PROJ.stripe_surface(0.0), object(), "spline", (40.0, 60.0), rms)
    assert not spl.in_range(np.array([[0.0, 0.0, 30.0]]))[0] and spl.in_range(np.array([[0.0, 0.0, 50.0]]))[0]
