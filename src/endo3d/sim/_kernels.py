"""Numba kernels for the per-pixel hot loops of the renderer (one fused pass instead of many numpy temporaries)."""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, fastmath=True)
def solid_noise(X, kdirs, phases, amps):
    """Sum of plane waves: out[i] = sum_k amps[k] * sin(X[i] . kdirs[k] + phases[k]); all float32."""
    n = X.shape[0]
    out = np.empty(n, np.float32)
    for i in range(n):
        s = np.float32(0.0)
        x, y, z = X[i, 0], X[i, 1], X[i, 2]
        for k in range(kdirs.shape[0]):
            s += amps[k] * math.sin(x * kdirs[k, 0] + y * kdirs[k, 1] + z * kdirs[k, 2] + phases[k])
        out[i] = s
    return out


@numba.njit(cache=True)
def pattern_light(X, normals, R, t, img, a0, da, b0, db, ref_mm):
    """Pattern irradiance (no shadows) at surface points.

    For each point X[i] (camera frame, mm): its direction cosines in the projector frame, the
    bilinear pattern intensity there, and I * cos(incidence) * (ref_mm / r)^2. Returns
    (E (N,) float32, I (N,) float32, r (N,) float64, ldir (N, 3) float64 unit vector to the projector).
    """
    n = X.shape[0]
    rows, cols = img.shape
    E = np.zeros(n, np.float32)
    I = np.zeros(n, np.float32)
    r_out = np.zeros(n)
    ldir = np.zeros((n, 3))
    for i in range(n):
        dx = X[i, 0] - t[0]
        dy = X[i, 1] - t[1]
        dz = X[i, 2] - t[2]
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        r_out[i] = r
        if r <= 0.0:
            continue
        ldir[i, 0] = -dx / r
        ldir[i, 1] = -dy / r
        ldir[i, 2] = -dz / r
        px = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
        py = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
        pz = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        if pz <= 0.0:
            continue
        col = (px / r - a0) / da
        row = (py / r - b0) / db
        if not (col >= 0.0 and col <= cols - 1 and row >= 0.0 and row <= rows - 1):
            continue
        c0 = min(int(col), cols - 2)
        r0 = min(int(row), rows - 2)
        fc = col - c0
        fr = row - r0
        v = ((img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc) * (1 - fr)
             + (img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc) * fr)
        I[i] = v
        cos_i = normals[i, 0] * ldir[i, 0] + normals[i, 1] * ldir[i, 1] + normals[i, 2] * ldir[i, 2]
        if cos_i > 0.0:
            E[i] = v * cos_i * (ref_mm / r) ** 2
    return E, I, r_out, ldir


@numba.njit(cache=True)
def shade(X, normals, alb, alb_laser, E, ldir, wet_spec, wet_spec_laser, ref_mm, spec_gain):
    """White-light radiance (N, 3) and laser radiance (N,) of surface points, float32.

    White light comes from the tip (at the camera centre): albedo * cos / r^2 plus a Blinn-Phong
    highlight; the laser adds Lambertian albedo * E plus its own highlight. ``wet_spec`` and
    ``wet_spec_laser`` (N,) are the specular strengths (liquid film, metal).
    """
    n = X.shape[0]
    white = np.zeros((n, 3), np.float32)
    laser = np.zeros(n, np.float32)
    for i in range(n):
        r = math.sqrt(X[i, 0] ** 2 + X[i, 1] ** 2 + X[i, 2] ** 2)
        ex, ey, ez = -X[i, 0] / r, -X[i, 1] / r, -X[i, 2] / r
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        cos_w = nx * ex + ny * ey + nz * ez
        if cos_w < 0.0:
            cos_w = 0.0
        fall = (ref_mm / r) ** 2
        spec_w = 0.0
        if wet_spec[i] > 0.0 and cos_w > 0.0:
            spec_w = spec_gain * wet_spec[i] * cos_w ** 60.0  # half vector == eye direction
        for c in range(3):
            white[i, c] = (alb[i, c] * cos_w + spec_w) * fall
        lz = alb_laser[i] * E[i]
        if E[i] > 0.0 and wet_spec_laser[i] > 0.0:
            hx, hy, hz = ldir[i, 0] + ex, ldir[i, 1] + ey, ldir[i, 2] + ez
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            if hn > 1e-12:
                ch = (nx * hx + ny * hy + nz * hz) / hn
                if ch > 0.0:
                    lz += spec_gain * wet_spec_laser[i] * E[i] * ch ** 80.0
        laser[i] = lz
    return white, laser
