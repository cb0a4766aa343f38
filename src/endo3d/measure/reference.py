"""The ruler's along-surface kernels in plain NumPy: the smoothing of a profile run, its segments'
terms and the feet of points on it, readably.

This is the reference the Numba kernels of :mod:`endo3d.measure._kernels` are tested against
(``tests/measure/test_measure_reference.py`` and ``test_along_surface.py``). Each function is one
kernel, with its arguments less its output buffers, which it returns instead. It does not import
the kernels. :func:`endo3d.measure.profile.smooth_run` is another NumPy form of the smoothing (by
cumulative sums, as the kernel slides its sums); the one here sums each window directly.

The steps of :func:`endo3d.measure.profile.surface_length`:

1. the run of points (n, 3) smoothed by a local quadratic over +-h points, the first and last h
   points by the taps of the window at the run's end (:func:`smooth_run`, mirrors ``smooth_run``),
   once and twice;
2. per segment of the smoothed runs, the length less its noise bias, the bias and the noise across
   the curve (:func:`segment_terms`, mirrors ``segment_terms``);
3. the anchors' feet on the smoothed curve: the fractional index of the nearest point within a few
   segments of a hint (:func:`foot`, mirrors ``foot`` and its ``_on_segment``; :func:`feet`,
   mirrors ``feet``).

Units: mm for points, lengths and errors; indices along the run are fractional point numbers.
"""

from __future__ import annotations

import numpy as np


def smooth_run(P, h: int, a: float, b: float, edge) -> np.ndarray:
    """A run's points smoothed by a local quadratic (Savitzky-Golay) over +-h points.

    Parameters
    ----------
    P : (n, 3) float
        The run's points, mm.
    h : int
        Half window, points; 0: no smoothing.
    a, b : float
        The centre taps are ``a - b m^2`` for m = -h .. h.
    edge : (h, 2h + 1) float
        Taps of the window at the run's start for its first h points (mirrored for the last h).

    Returns
    -------
    S : (n, 3) float
        The smoothed run; ``P`` itself when ``h == 0`` or the run is shorter than a window.

    Examples
    --------
    >>> P = np.c_[np.arange(7.0), np.zeros(7), np.zeros(7)]
    >>> # the taps of the 5-point quadratic's centre: (-3, 12, 17, 12, -3) / 35
    >>> smooth_run(P, 2, 17 / 35, 5 / 35, np.zeros((2, 5)))[2:5, 0].round(12).tolist()
    [2.0, 3.0, 4.0]
    """
    P = np.asarray(P, np.float64)
    n, N = P.shape[0], 2 * h + 1
    if h == 0 or n < N:
        return P.copy()
    m = np.arange(-h, h + 1, dtype=np.float64)
    taps = a - b * m * m
    S = np.empty_like(P)
    # interior: each window's weighted sum (the kernel slides running sums instead)
    for i in range(h, n - h):
        S[i] = taps @ P[i - h:i + h + 1]
    # the ends: the taps of the window at each end (mirrored at the run's last points)
    edge = np.asarray(edge, np.float64)
    S[:h] = edge @ P[:N]
    S[n - h:] = (edge @ P[::-1][:N])[::-1]
    return S


def segment_terms(S, S2, g, G1: float, G2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per segment of a smoothed run: its length less the noise bias, the bias and the roughness.

    The noise across the curve (its components perpendicular to the segment, the mean over the
    segment's two points) lengthens a segment by ``G perp / (2 l)`` on average.

    Parameters
    ----------
    S, S2 : (n, 3) float
        The run smoothed once and twice, mm.
    g : (n, 3) float
        The points' 1-sigma errors, mm.
    G1, G2 : float
        The noise gains of a segment's difference once and twice smoothed.

    Returns
    -------
    c1, c2 : (n - 1,) float
        The lengths less their noise bias along S and along S2, mm.
    bias : (n - 1,) float
        The bias along S, mm.
    rough : (n - 1,) float
        The noise across the curve over the length squared along S.

    Examples
    --------
    >>> S = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    >>> [x.tolist() for x in segment_terms(S, S, np.zeros((2, 3)), 1.0, 1.0)]
    [[1.0], [1.0], [0.0], [0.0]]
    """
    S, S2, g = (np.asarray(x, np.float64).reshape(-1, 3) for x in (S, S2, g))
    d1 = np.diff(S, axis=0)
    l1 = np.linalg.norm(d1, axis=1)
    l2 = np.linalg.norm(np.diff(S2, axis=0), axis=1)
    t = d1 / np.maximum(l1, 1e-12)[:, None]
    # the noise across the curve, mean of a segment's two points
    perp = 0.5 * (np.einsum("ij,ij->i", g[:-1], g[:-1]) - np.einsum("ij,ij->i", g[:-1], t) ** 2
                  + np.einsum("ij,ij->i", g[1:], g[1:]) - np.einsum("ij,ij->i", g[1:], t) ** 2)
    b1 = G1 * perp / (2.0 * np.maximum(l1, 1e-12))
    b2 = G2 * perp / (2.0 * np.maximum(l2, 1e-12))
    return l1 - b1, l2 - b2, b1, G1 * perp / np.maximum(l1 * l1, 1e-24)


def foot(S, X, k: int, reach: int) -> float:
    """Fractional index along the polyline S of its point nearest to X, within ``reach`` segments
    of point k.

    Parameters
    ----------
    S : (n, 3) float
        The polyline, mm.
    X : (3,) float
        The point, mm.
    k : int
        The point of S to look near.
    reach : int
        Segments on either side of k that are tried.

    Returns
    -------
    f : float
        ``s + tau`` of the nearest point ``S[s] + tau (S[s + 1] - S[s])`` (the first of equally
        near ones); ``max(0, k - reach)`` when no segment is tried or none has a distance that
        is a number (X not finite).

    Examples
    --------
    >>> S = np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)]
    >>> foot(S, np.array([2.25, 1.0, 0.0]), 2, 1)
    2.25
    """
    S, X = np.asarray(S, np.float64), np.asarray(X, np.float64)
    n = S.shape[0]
    k0, k1 = max(0, k - reach), min(n - 1, k + reach)
    if k1 <= k0:
        return float(k0)
    a = S[k0:k1]
    d = S[k0 + 1:k1 + 1] - a
    # the sums written out in the kernel's order: near ties (a point about as near to two
    # segments) then go the same way
    dd = np.maximum(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2], 1e-24)  # (no length: its start)
    p = X - a
    tau = np.clip((p[:, 0] * d[:, 0] + p[:, 1] * d[:, 1] + p[:, 2] * d[:, 2]) / dd, 0.0, 1.0)
    e = a + tau[:, None] * d - X
    dist2 = e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2]
    # a NaN distance is never the nearest
    dist2 = np.where(np.isnan(dist2), np.inf, dist2)
    m = int(np.argmin(dist2))
    if not dist2[m] < np.inf:
        return float(k0)
    return float(k0 + m + tau[m])


def feet(S, X, hint, reach: int, edge: int) -> np.ndarray:
    """:func:`foot` of each point X[m] near run point hint[m]: (m,) fractional indices.

    Within ``reach`` segments of the hint for hints within ``edge`` points of the run's ends
    (where a one-sided fit moves points along the curve), within ``min(reach, 3)`` elsewhere.
    """
    S = np.asarray(S, np.float64)
    n = S.shape[0]
    out = np.empty(len(X))
    for m, (x, k) in enumerate(zip(np.asarray(X, np.float64), hint)):
        near_end = k < edge or k > n - 1 - edge
        out[m] = foot(S, x, int(k), reach if near_end else min(reach, 3))
    return out
