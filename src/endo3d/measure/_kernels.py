"""Numba kernels of the ruler's along-surface length (the smoothing of a profile run, tried at many
scales for every measurement and every frame's scale; NumPy would take a dozen sweeps each).

Each is the compiled form of a NumPy definition in :mod:`endo3d.measure.reference` (the smoothing
also in :func:`endo3d.measure.profile.smooth_run`), and is tested against it.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def smooth_run(P, h, a, b, edge, out):
    """:func:`endo3d.measure.profile.smooth_run` into ``out`` (n, 3): the local quadratic over +-h
    points (centre taps ``a - b m^2``; the first and last h points by the ``edge`` taps (h, 2h+1)
    of the window at the run's end), from running sums of x, k x and k^2 x."""
    n = P.shape[0]
    N = 2 * h + 1
    if h == 0 or n < N:
        out[:] = P
        return
    for c in range(3):
        # centred values and indices: the running sums lose less to rounding
        mean = 0.0
        for k in range(n):
            mean += P[k, c]
        mean /= n
        kc = 0.5 * (n - 1)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for k in range(N):
            q = P[k, c] - mean
            x = k - kc
            s0 += q
            s1 += x * q
            s2 += x * x * q
        for i in range(h, n - h):
            if i > h:
                q_in = P[i + h, c] - mean
                q_out = P[i - h - 1, c] - mean
                x_in = i + h - kc
                x_out = i - h - 1 - kc
                s0 += q_in - q_out
                s1 += x_in * q_in - x_out * q_out
                s2 += x_in * x_in * q_in - x_out * x_out * q_out
            ki = i - kc
            m2 = s2 - 2.0 * ki * s1 + ki * ki * s0
            out[i, c] = a * s0 - b * m2 + mean
        for p in range(h):
            v0 = 0.0
            v1 = 0.0
            for m in range(N):
                v0 += edge[p, m] * P[m, c]
                v1 += edge[p, m] * P[n - 1 - m, c]
            out[p, c] = v0
            out[n - 1 - p, c] = v1


@numba.njit(cache=True, nogil=True)
def segment_terms(S, S2, g, G1, G2, c1, c2, bias, rough):
    """:func:`endo3d.measure.reference.segment_terms` into ``c1``, ``c2``, ``bias``, ``rough`` (each
    (n - 1,)): per segment of the smoothed run S (n, 3) (S2 smoothed twice; g (n, 3) the points'
    1-sigma errors) the length less its noise bias along S and along S2, the bias along S and the
    noise across the curve over the length squared."""
    n = S.shape[0]
    for k in range(n - 1):
        d0 = S[k + 1, 0] - S[k, 0]
        d1 = S[k + 1, 1] - S[k, 1]
        d2 = S[k + 1, 2] - S[k, 2]
        l1 = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        e0 = S2[k + 1, 0] - S2[k, 0]
        e1 = S2[k + 1, 1] - S2[k, 1]
        e2 = S2[k + 1, 2] - S2[k, 2]
        l2 = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        li = 1.0 / max(l1, 1e-12)
        t0, t1, t2 = d0 * li, d1 * li, d2 * li
        ga = g[k, 0] * t0 + g[k, 1] * t1 + g[k, 2] * t2
        gb = g[k + 1, 0] * t0 + g[k + 1, 1] * t1 + g[k + 1, 2] * t2
        perp = 0.5 * (g[k, 0] ** 2 + g[k, 1] ** 2 + g[k, 2] ** 2 - ga * ga
                      + g[k + 1, 0] ** 2 + g[k + 1, 1] ** 2 + g[k + 1, 2] ** 2 - gb * gb)
        b1 = G1 * perp / (2.0 * max(l1, 1e-12))
        c1[k] = l1 - b1
        c2[k] = l2 - G2 * perp / (2.0 * max(l2, 1e-12))
        bias[k] = b1
        rough[k] = G1 * perp / max(l1 * l1, 1e-24)


@numba.njit(cache=True, nogil=True, inline="always")
def _on_segment(S, X, s):
    """(tau in [0, 1], squared distance) of X's nearest point on segment s of S."""
    d0 = S[s + 1, 0] - S[s, 0]
    d1 = S[s + 1, 1] - S[s, 1]
    d2 = S[s + 1, 2] - S[s, 2]
    dd = max(d0 * d0 + d1 * d1 + d2 * d2, 1e-24)
    tau = ((X[0] - S[s, 0]) * d0 + (X[1] - S[s, 1]) * d1 + (X[2] - S[s, 2]) * d2) / dd
    tau = min(max(tau, 0.0), 1.0)
    e0 = S[s, 0] + tau * d0 - X[0]
    e1 = S[s, 1] + tau * d1 - X[1]
    e2 = S[s, 2] + tau * d2 - X[2]
    return tau, e0 * e0 + e1 * e1 + e2 * e2


@numba.njit(cache=True, nogil=True)
def foot(S, X, k, reach):
    """:func:`endo3d.measure.reference.foot`: fractional index along the polyline S (n, 3) of its
    point nearest to X (3,), within ``reach`` segments of point k."""
    n = S.shape[0]
    k0 = max(0, k - reach)
    k1 = min(n - 1, k + reach)
    best = np.inf
    f = float(k0)
    for s in range(k0, k1):
        tau, dist = _on_segment(S, X, s)
        if dist < best:
            best = dist
            f = s + tau
    return f


@numba.njit(cache=True, nogil=True)
def feet(S, X, hint, reach, edge, out):
    """:func:`foot` of each point X[m] (m, 3) near run point hint[m], into ``out`` (m,): within
    ``reach`` segments of the hint for hints within ``edge`` points of the run's ends (where a
    one-sided fit moves points along the curve), within 3 elsewhere."""
    n = S.shape[0]
    for m in range(X.shape[0]):
        k = hint[m]
        r = reach if (k < edge or k > n - 1 - edge) else min(reach, 3)
        out[m] = foot(S, X[m], k, r)
