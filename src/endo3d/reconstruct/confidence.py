"""A point's confidence as a probability: that it lies within 0.5 mm of the surface.

The decoder's evidence for a point (its patch's posterior, its track's code score, its own dash's
agreement with the code) and the triangulation's uncertainty are not probabilities of being
right: on the bench, points whose product of them was 0.55 lay within 0.5 mm of the surface 98 % of
the time. A logistic model turns them into one (Platt scaling on features)::

    confidence = 1 / (1 + exp(-w . f)),
    f = (1, log(1 - posterior), code score, dash agreement, identified from a neighbour (0/1),
         log(0.5 mm / sqrt(sigma_z^2 + model_rms^2)))

where ``sigma_z`` is the point's depth uncertainty from its stripe centre and ``model_rms`` the
calibration's held-out triangulation RMS (the model's own error, which the centre's noise does
not include). :data:`CONFIDENCE_WEIGHTS` were fitted with :func:`fit_confidence_weights` on the
bench's default device and three devices drawn at random (``sim.device.random_device`` seeds 1-3;
clean and adverse scenes, each set weighted equally), and checked on three others (seeds 4-6): see
docs/3d.md for the figures. :func:`reliability` makes the reliability table the bench reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit

#: The logistic model's weights for :func:`confidence_features` (fitted 2026-12-20, see the module
#: docstring): intercept, log(1 - posterior), code score, dash agreement, from a neighbour, precision.
CONFIDENCE_WEIGHTS = np.array([-15.786, 0.196, 17.78, -1.447, -2.058, 5.672])

#: The surface tolerance the confidence refers to (mm).
POSITION_TOL_MM = 0.5


def confidence_features(posterior: np.ndarray, code_score: np.ndarray, dash_agreement: np.ndarray,
                        from_neighbour: np.ndarray, sigma_z_mm: np.ndarray, model_rms_mm) -> np.ndarray:
    """The features of the confidence model, one row per point.

    Parameters
    ----------
    posterior : (N,) — the identity's posterior (of its patch; for a track identified from a
        neighbour, the neighbour's times ``DecodeOptions.fill_confidence``)
    code_score : (N,) — its track's normalised code score, [0, 1]
    dash_agreement : (N,) — its own dash's agreement with the stripe's code, [0, 1]
    from_neighbour : (N,) bool
    sigma_z_mm : (N,) — the depth uncertainty from the stripe centre's noise, mm
    model_rms_mm : float or (N,) — the calibration's error there, mm: its held-out triangulation RMS
        (times :func:`~endo3d.geometry.error_model.extrapolation_factor` beyond the calibrated depths)

    Returns
    -------
    (N, 6) float64

    Examples
    --------
    >>> f = confidence_features(np.array([1.0]), np.array([1.0]), np.array([1.0]), np.array([False]),
    ...                         np.array([0.03]), 0.04)
    >>> np.round(f, 3).tolist()
    [[1.0, -13.816, 1.0, 1.0, 0.0, 2.303]]
    """
    post = np.asarray(posterior, np.float64)
    sig = np.sqrt(np.asarray(sigma_z_mm, np.float64) ** 2 + np.asarray(model_rms_mm, np.float64) ** 2)
    return np.c_[np.ones_like(post), np.log(np.clip(1.0 - post, 1e-6, 1.0)),
                 np.clip(np.asarray(code_score, np.float64), 0.0, 1.0),
                 np.clip(np.asarray(dash_agreement, np.float64), 0.0, 1.0),
                 np.asarray(from_neighbour, np.float64), np.log(POSITION_TOL_MM / np.maximum(sig, 1e-6))]


def calibrated_confidence(features: np.ndarray, weights: np.ndarray = CONFIDENCE_WEIGHTS) -> np.ndarray:
    """(N,) the probability of being within 0.5 mm of the surface: ``expit(features @ weights)``."""
    return expit(np.asarray(features, np.float64) @ np.asarray(weights, np.float64))


def point_confidence(posterior: np.ndarray, code_score: np.ndarray, dash_agreement: np.ndarray,
                     from_neighbour: np.ndarray, sigma_z_mm: np.ndarray, model_rms_mm,
                     weights: np.ndarray = CONFIDENCE_WEIGHTS) -> np.ndarray:
    """``calibrated_confidence(confidence_features(...))`` without the (N, 6) matrix: what the
    pipeline runs per frame (the same to rounding; about 3x faster on 20 000 points).

    Examples
    --------
    >>> args = (np.array([1.0, 0.9]), np.array([0.95, 1.0]), np.array([0.8, 0.6]), np.array([False, True]),
    ...         np.array([0.03, 0.2]), 0.05)
    >>> bool(np.allclose(point_confidence(*args), calibrated_confidence(confidence_features(*args))))
    True
    """
    w = np.asarray(weights, np.float64)
    sig2 = np.square(np.asarray(sigma_z_mm, np.float64)) + np.square(np.asarray(model_rms_mm, np.float64))
    t = w[0] + w[1] * np.log(np.clip(1.0 - np.asarray(posterior, np.float64), 1e-6, 1.0))
    t += w[2] * np.clip(code_score, 0.0, 1.0)
    t += w[3] * np.clip(dash_agreement, 0.0, 1.0)
    t += w[4] * np.asarray(from_neighbour, np.float64)
    t += w[5] * (np.log(POSITION_TOL_MM) - 0.5 * np.log(np.maximum(sig2, 1e-12)))
    return expit(t)


def fit_confidence_weights(features: np.ndarray, good: np.ndarray, sample_weight: np.ndarray | None = None) -> np.ndarray:
    """The weights of the logistic model, by maximum likelihood (weighted log loss, BFGS).

    Parameters
    ----------
    features : (N, F); good : (N,) bool — within 0.5 mm of the true surface
    sample_weight : (N,), optional — e.g. 1 / (points of the point's set), so that each set counts alike

    Returns
    -------
    (F,) float64

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> X = np.c_[np.ones(20000), rng.normal(size=20000)]
    >>> y = rng.random(20000) < expit(X @ np.array([1.0, 2.0]))
    >>> np.round(fit_confidence_weights(X, y), 1).tolist()
    [1.0, 2.0]
    """
    X = np.asarray(features, np.float64)
    y = np.asarray(good, bool)
    w = np.ones(y.size) if sample_weight is None else np.asarray(sample_weight, np.float64)
    w = w / w.sum()

    def loss_grad(b):
        p = expit(X @ b)
        ll = np.where(y, np.log(np.clip(p, 1e-300, 1.0)), np.log(np.clip(1.0 - p, 1e-300, 1.0)))
        return -float(np.sum(w * ll)), X.T @ (w * (p - y))

    return minimize(loss_grad, np.zeros(X.shape[1]), jac=True, method="BFGS").x


@dataclass
class Reliability:
    """A reliability table: per bin of confidence, its points' mean confidence and how often they
    were within the tolerance.

    Attributes
    ----------
    edges : (B + 1,) bin edges of the confidence
    mean_confidence, frequency : (B,) — NaN for bins with fewer than ``min_points`` points
    count : (B,) int
    ece : float — the gap |mean confidence - frequency| averaged over the points (each bin weighted by
        its count; the expected calibration error)
    mean_gap : float — the same gap averaged over the bins with at least ``min_points`` points
    """

    edges: np.ndarray
    mean_confidence: np.ndarray
    frequency: np.ndarray
    count: np.ndarray
    ece: float
    mean_gap: float


def reliability(confidence: np.ndarray, good: np.ndarray,
                edges: tuple = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 1.0), min_points: int = 100) -> Reliability:
    """The reliability of a confidence against what happened (``good``: within the tolerance).

    Examples
    --------
    >>> c = np.r_[np.full(1000, 0.65), np.full(1000, 0.95)]
    >>> g = np.r_[np.arange(1000) < 650, np.arange(1000) < 900]
    >>> r = reliability(c, g)
    >>> round(r.ece, 3), round(r.mean_gap, 3), r.count.tolist()
    (0.025, 0.025, [0, 1000, 0, 0, 0, 1000, 0])
    """
    c = np.asarray(confidence, np.float64)
    g = np.asarray(good, bool)
    e = np.asarray(edges, np.float64)
    k = np.clip(np.searchsorted(e, c, side="right") - 1, 0, e.size - 2)
    inside = (c >= e[0]) & (c <= e[-1])
    B = e.size - 1
    cnt = np.bincount(k[inside], minlength=B)
    sc = np.bincount(k[inside], weights=c[inside], minlength=B)
    sg = np.bincount(k[inside], weights=g[inside].astype(float), minlength=B)
    with np.errstate(invalid="ignore", divide="ignore"):
        mc, fr = sc / cnt, sg / cnt
    full = cnt >= min_points
    mc[~full], fr[~full] = np.nan, np.nan
    gap = np.abs(mc - fr)
    ece = float(np.sum(gap[full] * cnt[full]) / cnt[full].sum()) if full.any() else float("nan")
    return Reliability(e, mc, fr, cnt, ece, float(np.mean(gap[full])) if full.any() else float("nan"))
