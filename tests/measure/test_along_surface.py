"""The distance along the surface is honest under noise (issue 17): on flat boards it agrees with the
truth within 2 stated sigmas in at least 95 % of answers at several distances and noise levels, and
on curved profiles of known arc length (a cylinder, a bump) it follows the relief within its sigma.

Profiles are exact (one point per image row on an analytic surface, lifted through the light sheet)
plus detection noise, white or correlated along the line as the detector's smoothing makes it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from endo3d.geometry.camera import Camera
from endo3d.geometry.projector import Projector
from endo3d.measure import _kernels as _k
from endo3d.measure import reference
from endo3d.measure.profile import (RulerModel, _quadratic_taps, along_coordinates, line_profile, smooth_run,
                                    surface_length)
from endo3d.measure.ruler import MeasureOptions, measure

CAM = Camera("radtan", 640, 480, 500.0, 500.0, 319.5, 239.5, (-0.1, 0.01, 0.0, 0.0, 0.0))
PROJ = Projector.from_rotvec(np.array([0.0, -0.1651, 0.0]), np.array([5.0, 0.0, 0.0]))
MODEL = RulerModel(CAM, PROJ.stripe_surface(0.0), None, "surface", (5.0, 200.0), 0.0)


def _march(surface_fn, betas, t0):
    """Points of the light sheet's rays (at ``betas``) on the surface z = surface_fn(X) (Newton)."""
    d = PROJ.rays_cam(np.zeros(len(betas)), betas)
    c = PROJ.centre_cam
    t = np.full(len(betas), t0)
    for _ in range(80):
        X = c + t[:, None] * d
        t -= (X[:, 2] - surface_fn(X)) / d[:, 2]
    return c + t[:, None] * d


class Line:
    """The true line on a surface: per image row its pixel and 3D point, and the exact arc length."""

    def __init__(self, surface_fn, z0: float):
        betas = np.linspace(-0.6, 0.6, 40001)
        X = _march(surface_fn, betas, z0)
        uv, ok = CAM.project(X)
        ok &= np.isfinite(uv).all(1) & (uv[:, 1] > 0) & (uv[:, 1] < CAM.height - 1)
        ok &= (uv[:, 0] > 0) & (uv[:, 0] < CAM.width - 1)
        self.betas, self.X, v = betas[ok], X[ok], uv[ok, 1]
        rows = np.arange(int(np.ceil(v.min())), int(np.floor(v.max())) + 1)
        self.row_beta = np.interp(rows, v, self.betas)  # rows increase with beta on these surfaces
        self.points = _march(surface_fn, self.row_beta, z0)
        self.uv, _ = CAM.project(self.points)
        self.surface_fn = surface_fn

    def __len__(self) -> int:
        return self.uv.shape[0]

    def arc(self, i: int, j: int) -> float:
        """The exact arc length between rows i and j (a dense polyline of the surface's curve)."""
        b0, b1 = sorted((self.row_beta[i], self.row_beta[j]))
        m = (self.betas > b0) & (self.betas < b1)
        ends = _march(self.surface_fn, np.array([b0, b1]), float(self.points[i, 2]))
        pts = np.vstack([ends[:1], self.X[m], ends[1:]])
        return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))

    def noisy(self, sigma_px: float, corr_rows: float, rng) -> object:
        """A profile of the line with detection noise of sigma_px (correlated: white noise smoothed
        along the line by a Gaussian of corr_rows, as the detector's smoothing makes it)."""
        n = len(self)
        if corr_rows > 0:
            e = gaussian_filter1d(rng.normal(size=n + 80), corr_rows)[40:-40]
            e /= np.sqrt(np.sum(_gauss(corr_rows) ** 2))
        else:
            e = rng.normal(size=n)
        uv = self.uv.copy()
        uv[:, 0] += sigma_px * e
        return line_profile(uv, np.full(n, sigma_px), np.ones(n), np.zeros(n, int), MODEL, corr_rows=corr_rows)


def _gauss(s: float) -> np.ndarray:
    r = int(np.ceil(4 * s))
    g = np.exp(-0.5 * (np.arange(-r, r + 1) / s) ** 2)
    return g / g.sum()


def _flat(z0: float):
    return lambda X: np.full(len(X), z0)


def _answers(line: Line, sigma_px: float, corr_rows: float, trials: int, seed: int):
    """(error, stated sigma) of along-surface answers: a long pair and a short one per noisy profile,
    and the number refused."""
    rng = np.random.default_rng(seed)
    n = len(line)
    out, refused = [], 0
    for _ in range(trials):
        prof = line.noisy(sigma_px, corr_rows, rng)
        i0 = int(rng.integers(n // 4, n // 2))
        long = (int(rng.integers(5, 40)), int(rng.integers(n - 40, n - 5)))
        for i, j in (long, (i0, i0 + int(rng.integers(30, 90)))):
            m = measure(prof, line.uv[i], line.uv[j])
            assert m.refused is None, m.refused
            if m.along_surface_mm is None:
                refused += 1
                continue
            out.append((m.along_surface_mm - line.arc(i, j), m.along_uncertainty_mm))
    return np.array(out), refused


# ------------------------------------------------------------------------------------ honesty
def test_flat_boards_are_within_two_sigma_at_several_distances_and_noise_levels():
    errs, sigmas = [], []
    refused = 0
    for z0 in (20.0, 30.0, 45.0, 60.0):
        line = Line(_flat(z0), z0)
        for sigma_px in (0.05, 0.15, 0.5):
            for corr in (0.0, 3.0):
                a, r = _answers(line, sigma_px, corr, 8, int(10 * z0 + 100 * sigma_px + corr))
                errs.append(a[:, 0])
                sigmas.append(a[:, 1])
                refused += r
    e, s = np.concatenate(errs), np.concatenate(sigmas)
    share = float(np.mean(np.abs(e) <= 2 * s))
    assert share >= 0.95, share
    assert refused <= 0.05 * (e.size + refused)
    # no bias left: the mean error is a small fraction of the typical sigma
    assert abs(np.mean(e / s)) < 0.25, np.mean(e / s)


def test_the_raw_arc_length_was_biased_and_is_no_more():
    """The arc length of the noisy points themselves grows with the noise; the answer does not."""
    line = Line(_flat(45.0), 45.0)
    rng = np.random.default_rng(7)
    prof = line.noisy(0.15, 3.0, rng)
    i, j = 10, len(line) - 10
    raw = float(np.sum(np.linalg.norm(np.diff(prof.points[i:j + 1], axis=0), axis=1)))
    true = line.arc(i, j)
    m = measure(prof, line.uv[i], line.uv[j])
    assert raw - true > 10 * m.along_uncertainty_mm  # the old answer: far too long
    assert abs(m.along_surface_mm - true) <= 2 * m.along_uncertainty_mm
    # on a flat board the two distances agree within their uncertainties
    assert abs(m.along_surface_mm - m.distance_mm) <= 2 * np.hypot(m.uncertainty_mm, m.along_uncertainty_mm)


def _cap(a: float, h: float, z0: float = 30.0):
    rho = (a * a + h * h) / (2 * h)

    def fn(X):
        r2 = X[:, 0] ** 2 + X[:, 1] ** 2
        c = z0 - (np.sqrt(np.clip(rho ** 2 - r2, 0, None)) - (rho - h))
        return np.minimum(z0, np.where(r2 < a * a, c, z0))
    return fn


@pytest.mark.parametrize("name, fn, z0", [
    ("cylinder", lambda X: 30.0 + 0.02 * np.clip(X[:, 1], -60, 60) ** 2, 30.0),
    ("gaussian bump", lambda X: 30.0 - 1.5 * np.exp(-0.5 * (X[:, 1] / 1.2) ** 2), 30.0),
    ("far bump", lambda X: 50.0 - 2.0 * np.exp(-0.5 * (X[:, 1] / 2.0) ** 2), 50.0),
    ("polyp cap 8 mm", _cap(4.0, 2.4), 30.0),
])
def test_curved_profiles_follow_the_relief_within_their_sigma(name, fn, z0):
    line = Line(fn, z0)
    a = np.concatenate([_answers(line, s, c, 6, int(100 * s + c))[0] for s in (0.05, 0.15) for c in (0.0, 3.0)])
    assert np.mean(np.abs(a[:, 0]) <= 2 * a[:, 1]) >= 0.9, name


def test_the_along_length_follows_a_bump():
    """Over a polyp the surface is clearly longer than the chord, and the answer says so."""
    line = Line(lambda X: 30.0 - 1.5 * np.exp(-0.5 * (X[:, 1] / 1.2) ** 2), 30.0)
    prof = line.noisy(0.1, 3.0, np.random.default_rng(3))
    k = int(np.argmin(line.points[:, 2]))  # the top of the bump
    i, j = k - 70, k + 70
    m = measure(prof, line.uv[i], line.uv[j])
    true = line.arc(i, j)
    assert true > 1.05 * np.linalg.norm(line.points[j] - line.points[i])
    assert abs(m.along_surface_mm - true) <= 2 * m.along_uncertainty_mm
    assert m.along_surface_mm > m.distance_mm + 5 * m.along_uncertainty_mm


# ------------------------------------------------------------------------------------ refusals
def test_refused_across_a_depth_jump_and_across_a_gap():
    line = Line(lambda X: np.where(X[:, 1] > 0.0, 27.0, 30.0), 30.0)  # a 3 mm step across the line
    prof = line.noisy(0.05, 3.0, np.random.default_rng(1))
    k = int(np.argmax(np.abs(np.diff(line.points[:, 2]))))
    sl = surface_length(prof, k - 40, k + 40)
    assert sl.length_mm is None and "jumps in depth" in sl.refused
    m = measure(prof, line.uv[k - 40], line.uv[k + 40])
    assert m.refused is None and m.along_surface_mm is None and "jumps in depth" in m.along_refused
    assert m.to_json()["along_surface_refused"] == m.along_refused
    flat = Line(_flat(30.0), 30.0)
    p = flat.noisy(0.05, 3.0, np.random.default_rng(2))
    keep = np.ones(len(flat), bool)
    keep[200:240] = False  # 40 rows without the line
    gap = line_profile(np.where(keep[:, None], p.uv, np.nan), p.sigma_px, p.confidence, np.where(keep, 0, 1), MODEL,
                       corr_rows=3.0)
    assert "interrupted" in surface_length(gap, 150, 300).refused


def test_refused_when_the_relief_cannot_be_told_from_the_noise():
    line = Line(_flat(60.0), 60.0)
    prof = line.noisy(4.0, 0.0, np.random.default_rng(4))  # 4 px of noise: the shape is lost
    m = measure(prof, line.uv[200], line.uv[230], options=MeasureOptions(max_relative_uncertainty=10.0))
    assert m.along_surface_mm is None and "cannot be told from the noise" in m.along_refused


def test_options_are_checked():
    with pytest.raises(ValueError, match="along_doubt"):
        MeasureOptions(along_doubt=-1.0)
    with pytest.raises(ValueError, match="along_max_half_window"):
        MeasureOptions(along_max_half_window=-2)
    with pytest.raises(ValueError, match="max_snap_px"):
        MeasureOptions(max_snap_px=-1.0)


# ------------------------------------------------------------------------------------ kernels
def test_kernels_are_their_numpy_definitions(rng):
    for n, h in ((50, 0), (50, 3), (9, 4), (8, 4), (300, 23), (1000, 128)):
        P = np.cumsum(rng.normal(size=(n, 3)), axis=0) + 40.0
        ref = smooth_run(P, h)
        out = np.empty_like(P)
        if h and n >= 2 * h + 1:
            c, edge = _quadratic_taps(h)
            a, b = float(c[h]), float(c[h] - c[h + 1])
        else:
            a, b, edge = 1.0, 0.0, np.zeros((0, 1))
        _k.smooth_run(P, h, a, b, edge, out)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
        if h and n >= 2 * h + 1:  # the fit itself: a least-squares quadratic over each full window
            i = n // 2
            win = np.arange(i - h, i + h + 1)
            coef = np.polyfit(win - i, P[win], 2)
            np.testing.assert_allclose(ref[i], coef[-1], atol=1e-8)
        S2 = smooth_run(ref, h)
        g = rng.normal(scale=0.01, size=(n, 3))
        want = reference.segment_terms(ref, S2, g, 0.7, 0.4)
        got = [np.empty(n - 1) for _ in range(4)]
        _k.segment_terms(ref, S2, g, 0.7, 0.4, *got)
        for w_, g_ in zip(want, got):
            np.testing.assert_allclose(g_, w_, rtol=1e-9, atol=1e-12)
        for _ in range(5):
            X = ref[int(rng.integers(0, n))] + rng.normal(scale=0.5, size=3)
            k = int(rng.integers(0, n))
            assert _k.foot(ref, X, k, 3) == pytest.approx(reference.foot(ref, X, k, 3), abs=1e-12)
        Xs = ref + rng.normal(scale=0.3, size=ref.shape)
        out = np.empty(n)
        _k.feet(ref, Xs, np.arange(n), 8, h + 1, out)
        want = [reference.foot(ref, Xs[k], k, 8 if (k < h + 1 or k > n - 2 - h) else 3) for k in range(n)]
        assert out == pytest.approx(want, abs=1e-12)


def test_along_coordinates_are_the_distance_along_the_surface():
    line = Line(lambda X: 30.0 + 0.3 * X[:, 1], 30.0)  # a tilted wall
    prof = line.noisy(0.1, 3.0, np.random.default_rng(5))
    run = np.arange(len(line))
    s = along_coordinates(prof, run)
    assert np.all(np.diff(s) >= 0) and s[0] == 0.0
    true = line.arc(0, len(line) - 1)
    assert abs(s[-1] - true) < 0.01 * true
    raw = float(np.sum(np.linalg.norm(np.diff(prof.points, axis=0), axis=1)))
    assert raw - true > 3 * abs(s[-1] - true)
