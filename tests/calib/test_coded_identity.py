"""Stripe identities on the boards from the pattern's dashes (no zero order): endo3d.calib.coded_identity."""

from __future__ import annotations

import numpy as np
import pytest

from endo3d.calib.coded_identity import (CodeTrack, comb_residual, cone_alpha, dash_prediction, identify_by_code,
                                         projector_axes, search_cone_axis)
from endo3d.geometry.projector import rotation_from_rotvec
from endo3d.patterns.builtin import builtin_pattern
from endo3d.sim.device import default_device, random_device


def board_tracks(R, c, pattern, rng, n_boards=10, flip=0.04, noise_mm=0.01):
    """Tracks of every stripe on tilted board planes at 18-50 mm: points on the stripe's cone sampled
    every 0.004 in beta inside a 36 x 28 mm board, lit where the stripe has a dash (``flip`` of
    them read wrong), with ``noise_mm`` on the points."""
    tracks = []
    for b in range(n_boards):
        depth = rng.uniform(18.0, 50.0)
        n = rotation_from_rotvec(np.r_[rng.uniform(-0.5, 0.5, 2), 0.0]) @ np.array([0.0, 0.0, 1.0])
        o = np.array([rng.uniform(-4, 4), rng.uniform(-3, 3), depth])  # the board's centre
        e1 = np.cross([0.0, 1.0, 0.0], n)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        for s in pattern.stripes:
            beta = np.arange(s.beta_min, s.beta_max, 0.004)
            d = np.c_[np.full(beta.size, s.alpha), beta, np.sqrt(np.clip(1 - s.alpha ** 2 - beta ** 2, 0, None))]
            d = d @ R.T
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = ((o - c) @ n) / (d @ n)
            X = c + lam[:, None] * d
            local = (X - o) @ np.c_[e1, e2]
            keep = (lam > 0) & (np.abs(local[:, 0]) < 18) & (np.abs(local[:, 1]) < 14)
            if keep.sum() < 10:
                continue
            lit = s.lit(beta[keep]) ^ (rng.random(int(keep.sum())) < flip)
            tracks.append(CodeTrack(f"{b:02d}", X[keep] + rng.normal(0, noise_mm, (int(keep.sum()), 3)), lit))
    return tracks


def expected_axes(R_true, c_true):
    """The convention: the x axis points toward the projector's side, z toward the scene (a
    centrosymmetric pattern turned by 180 degrees about z looks the same)."""
    return R_true if R_true[:, 0] @ c_true >= 0 else R_true @ np.diag([-1.0, -1.0, 1.0])


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


@pytest.mark.parametrize("pattern_name", ["direct", "debruijn"])
@pytest.mark.parametrize("seed", [0, 3, 6])
def test_identify_by_code_recovers_the_projector_of_unseen_devices(pattern_name, seed):
    pattern = builtin_pattern(pattern_name)
    dev = default_device() if seed == 0 else random_device(np.random.default_rng(seed))
    P = dev.projector_model(pattern)
    R_true, c_true = np.asarray(P.R_cam_from_proj), np.asarray(P.centre_cam)
    ci = identify_by_code(board_tracks(R_true, c_true, pattern, np.random.default_rng(seed)), pattern)
    assert ci.ok, ci.reason
    R_exp = expected_axes(R_true, c_true)
    assert np.linalg.norm(ci.centre_cam - c_true) < 0.2  # a first pose, to label the stripes (refined later)
    assert angle_deg(ci.R_cam_from_proj[:, 0], R_exp[:, 0]) < 0.2  # the right stripe count: 1 stripe is 1.1-2.3 deg
    assert angle_deg(ci.R_cam_from_proj[:, 1], R_exp[:, 1]) < 0.15  # the roll, from the dashes
    assert ci.agreement > 0.85


def test_refuses_when_the_dashes_say_nothing():
    pattern = builtin_pattern("direct")
    P = default_device().projector_model(pattern)
    rng = np.random.default_rng(2)
    tracks = board_tracks(np.asarray(P.R_cam_from_proj), np.asarray(P.centre_cam), pattern, rng)
    for t in tracks:
        t.lit = rng.random(t.lit.size) < 0.5
    ci = identify_by_code(tracks, pattern)
    assert not ci.ok and "do not tell the stripes apart" in ci.reason


def test_refuses_points_that_are_not_stripes_and_too_few_tracks():
    pattern = builtin_pattern("direct")
    rng = np.random.default_rng(3)
    junk = [CodeTrack("00", np.c_[rng.uniform(-20, 20, (40, 2)), rng.uniform(20, 40, 40)], rng.random(40) < 0.5)
            for _ in range(12)]
    ci = identify_by_code(junk, pattern)
    assert not ci.ok and "do not fall on the pattern's stripe directions" in ci.reason
    ci = identify_by_code(junk[:3], pattern)
    assert not ci.ok and "only 3 stripe tracks" in ci.reason


def test_cone_search_matches_the_true_pose_on_clean_points():
    pattern = builtin_pattern("direct")
    P = random_device(np.random.default_rng(11)).projector_model(pattern)
    R, c = np.asarray(P.R_cam_from_proj), np.asarray(P.centre_cam)
    tracks = board_tracks(R, c, pattern, np.random.default_rng(11), noise_mm=0.0)
    comb = np.sort([s.alpha for s in pattern.stripes])
    centre, x, cost = search_cone_axis(np.concatenate([t.points for t in tracks]), comb)
    assert cost < 1e-3
    # up to a whole number of stripes: the comb's residuals vanish at the found pose
    r, _ = comb_residual(cone_alpha(np.concatenate([t.points for t in tracks]), centre, x), comb)
    assert np.percentile(np.abs(r), 90) < 2e-3


def test_projector_axes_conventions():
    for x in (np.array([1.0, 0.02, 0.15]), np.array([-1.0, 0.01, 0.1])):
        for roll in (0.0, 0.05):
            R = projector_axes(x, roll)
            assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) > 0
            assert np.allclose(R[:, 0], x / np.linalg.norm(x))
            assert R[2, 2] > 0  # z toward the scene
    a, b = projector_axes(np.array([1.0, 0, 0]), 0.0), projector_axes(np.array([1.0, 0, 0]), 0.1)
    assert np.isclose(angle_deg(a[:, 1], b[:, 1]), np.degrees(0.1))


def test_dash_prediction_matches_the_stripes_own_rule():
    pattern = builtin_pattern("direct")
    rng = np.random.default_rng(4)
    idx = rng.integers(0, len(pattern.stripes), 5000)
    beta = rng.uniform(-0.6, 0.6, 5000)
    table = np.array([[s.period, s.duty, s.phase, s.beta_min, s.beta_max] for s in pattern.stripes])[idx]
    pred = dash_prediction(table, beta, 0.002)
    truth = np.array([pattern.stripes[i].lit(np.array([b]))[0] for i, b in zip(idx, beta)])
    counted = pred != 0
    assert counted.mean() > 0.7
    assert np.array_equal(pred[counted] == 1, truth[counted])
