"""Numba kernels for the per-pixel hot loops of the simulator (one fused pass instead of many numpy temporaries).

Single-threaded, compiled once and cached on disk. Ray-surface intersections run in float64 with
numpy's semantics for division by zero (``error_model="numpy"``); radiometry is float32 where that
is accurate enough. Loops over image rows are written branch-free where possible so that LLVM
vectorises them; helpers used inside per-pixel loops take scalars only (an array argument costs
reference counting on every call).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba
import numpy as np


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


# ====================================================================== ray-surface intersection (float64)
# Primitive kinds of :func:`cast_scene`; each primitive is one row of a float64 parameter table.
KIND_PLANE = 0
KIND_ELLIPSOID = 1
KIND_LUMEN = 2
KIND_STEP = 3
KIND_CAPSULE = 4
KIND_PRE = 5  # precomputed (t, normal) arrays, for primitives without a kernel
N_PARAMS = 16

# Columns of the parameter table, by kind: where each quantity starts in a primitive's row (vectors
# take 3 columns, the rotation 9, row-major). ``sim.scene``'s ``_kernel_table`` methods write the
# rows in this order; a capsule's row is followed by the rows of its two end spheres (ellipsoids).
PLANE_NORMAL, PLANE_POINT = 0, 3  # unit normal into the tissue; a point of the plane (mm)
ELL_CENTRE, ELL_ROT, ELL_INV_RADII, ELL_BOUND = 0, 3, 12, 15  # centre; R (columns: semi-axes); 1/radii; bounding radius
LUMEN_AXIS, LUMEN_POINT, LUMEN_RADIUS = 0, 3, 6  # unit axis; a point on it; radius (mm)
STEP_NORMAL, STEP_DIR, STEP_POINT, STEP_HEIGHT, STEP_RAISED = 0, 3, 6, 9, 10  # n, s, p, h, p - h n
CAP_P0, CAP_AXIS, CAP_LENGTH, CAP_RADIUS, CAP_MID, CAP_BOUND = 0, 6, 9, 10, 11, 15  # p0 (p1 at 3), axis, L, r, centre
PRE_INDEX = 0  # KIND_PRE: which of the precomputed (t, normal) arrays

_INF = np.inf
_NAN = np.nan


@numba.njit(cache=True, inline="always", error_model="numpy")
def _plane_t(ox, oy, oz, dx, dy, dz, nx, ny, nz, px, py, pz):
    nd = dx * nx + dy * ny + dz * nz
    if nd > 1e-12:
        t = ((px - ox) * nx + (py - oy) * ny + (pz - oz) * nz) / nd
        if t > 0.0:
            return t
    return _INF


# The helpers take scalars only: an array argument costs reference counting on every call.
@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_ellipsoid(ox, oy, oz, dx, dy, dz, cx, cy, cz, r00, r01, r02, r10, r11, r12, r20, r21, r22,
                   ix, iy, iz, rb, cull):
    """Entry of a solid ellipsoid: centre c, rotation R (columns: semi-axes), 1/radii, bounding radius."""
    if cull and not _cull_sphere(ox, oy, oz, dx, dy, dz, cx, cy, cz, rb):
        return _INF, _NAN, _NAN, _NAN
    ex, ey, ez = ox - cx, oy - cy, oz - cz
    o0 = (ex * r00 + ey * r10 + ez * r20) * ix
    o1 = (ex * r01 + ey * r11 + ez * r21) * iy
    o2 = (ex * r02 + ey * r12 + ez * r22) * iz
    d0 = (dx * r00 + dy * r10 + dz * r20) * ix
    d1 = (dx * r01 + dy * r11 + dz * r21) * iy
    d2 = (dx * r02 + dy * r12 + dz * r22) * iz
    a = d0 * d0 + d1 * d1 + d2 * d2
    b = d0 * o0 + d1 * o1 + d2 * o2
    c = o0 * o0 + o1 * o1 + o2 * o2 - 1.0
    disc = b * b - a * c
    ts = _INF
    if disc > 0.0:
        ts = (-b - math.sqrt(disc)) / a
        if not ts > 0.0:
            ts = _INF
    tx = ts if ts < _INF else 0.0
    ex, ey, ez = ox + tx * dx - cx, oy + tx * dy - cy, oz + tx * dz - cz
    g0 = (ex * r00 + ey * r10 + ez * r20) * ix * ix
    g1 = (ex * r01 + ey * r11 + ez * r21) * iy * iy
    g2 = (ex * r02 + ey * r12 + ez * r22) * iz * iz
    nx = r00 * g0 + r01 * g1 + r02 * g2
    ny = r10 * g0 + r11 * g1 + r12 * g2
    nz = r20 * g0 + r21 * g1 + r22 * g2
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    return ts, nx / nn, ny / nn, nz / nn


@numba.njit(cache=True, inline="always", error_model="numpy")
def _cull_sphere(ox, oy, oz, dx, dy, dz, cx, cy, cz, rb):
    """False when the unit ray from o along d certainly passes outside the ball (c, rb)."""
    qx, qy, qz = cx - ox, cy - oy, cz - oz
    dist = math.sqrt(qx * qx + qy * qy + qz * qz)
    if dist <= rb * 1.001:
        return True
    cos_lim = math.sqrt(max(0.0, 1.0 - (rb / dist) ** 2)) - 1e-9
    return dx * (qx / dist) + dy * (qy / dist) + dz * (qz / dist) > cos_lim


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_lumen(ox, oy, oz, dx, dy, dz, ax, ay, az, px, py, pz, radius):
    """Entry into the tissue outside a cylinder: unit axis a through p, radius."""
    qx, qy, qz = ox - px, oy - py, oz - pz
    qa = qx * ax + qy * ay + qz * az
    qx, qy, qz = qx - qa * ax, qy - qa * ay, qz - qa * az
    da = dx * ax + dy * ay + dz * az
    ux, uy, uz = dx - da * ax, dy - da * ay, dz - da * az
    A = ux * ux + uy * uy + uz * uz
    B = ux * qx + uy * qy + uz * qz
    C = qx * qx + qy * qy + qz * qz - radius * radius
    disc = B * B - A * C
    t = _INF
    if disc > 0.0 and A > 1e-15:
        t = (-B + math.sqrt(disc)) / A
        if not t > 0.0:
            t = _INF
    tx = t if t < _INF else 0.0
    rx, ry, rz = ox + tx * dx - px, oy + tx * dy - py, oz + tx * dz - pz
    ra = rx * ax + ry * ay + rz * az
    rx, ry, rz = rx - ra * ax, ry - ra * ay, rz - ra * az
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    return t, -rx / rn, -ry / rn, -rz / rn


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_step(ox, oy, oz, dx, dy, dz, nx, ny, nz, sx, sy, sz, px, py, pz, h, qx, qy, qz):
    """A wall with a raised step: unit normal n, unit step direction s, point p, height h, raised point q."""
    t1 = _plane_t(ox, oy, oz, dx, dy, dz, nx, ny, nz, px, py, pz)
    t2 = _plane_t(ox, oy, oz, dx, dy, dz, nx, ny, nz, qx, qy, qz)
    tr = _plane_t(ox, oy, oz, dx, dy, dz, sx, sy, sz, px, py, pz)
    tx = t1 if t1 < _INF else 0.0
    s1 = (ox + tx * dx - px) * sx + (oy + tx * dy - py) * sy + (oz + tx * dz - pz) * sz
    tx = t2 if t2 < _INF else 0.0
    s2 = (ox + tx * dx - px) * sx + (oy + tx * dy - py) * sy + (oz + tx * dz - pz) * sz
    tx = tr if tr < _INF else 0.0
    hr = (ox + tx * dx - px) * nx + (oy + tx * dy - py) * ny + (oz + tx * dz - pz) * nz
    if not s1 < 0.0:
        t1 = _INF
    if not s2 >= 0.0:
        t2 = _INF
    if not (hr > -h and hr < 0.0):
        tr = _INF
    t, k = t1, 0
    if t2 < t:
        t, k = t2, 1
    if tr < t:
        t, k = tr, 2
    if k == 2:
        return t, -sx, -sy, -sz
    return t, -nx, -ny, -nz


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_cylinder(ox, oy, oz, dx, dy, dz, p0x, p0y, p0z, ax, ay, az, L, rad):
    """The side of a capsule: entry into the cylinder of radius rad around p0 + s a, 0 <= s <= L."""
    qx, qy, qz = ox - p0x, oy - p0y, oz - p0z
    qa = qx * ax + qy * ay + qz * az
    qx, qy, qz = qx - qa * ax, qy - qa * ay, qz - qa * az
    da = dx * ax + dy * ay + dz * az
    ux, uy, uz = dx - da * ax, dy - da * ay, dz - da * az
    A = ux * ux + uy * uy + uz * uz
    B = ux * qx + uy * qy + uz * qz
    C = qx * qx + qy * qy + qz * qz - rad * rad
    disc = B * B - A * C
    ok = disc > 0.0 and A > 1e-15
    tc = _INF
    tx = 0.0
    if ok:
        tc = (-B - math.sqrt(disc)) / A
        tx = tc
    ex, ey, ez = ox + tx * dx - p0x, oy + tx * dy - p0y, oz + tx * dz - p0z
    s = ex * ax + ey * ay + ez * az
    if not (ok and tc > 0.0 and s >= 0.0 and s <= L):
        tc = _INF
    ex, ey, ez = ex - s * ax, ey - s * ay, ez - s * az
    en = math.sqrt(ex * ex + ey * ey + ez * ez)
    return tc, ex / en, ey / en, ez / en


@numba.njit(cache=True, error_model="numpy")
def cast_scene(O, D, kinds, rows, P, pre_t, pre_n, t_out, n_out, prim_out):
    """First surface along each ray: the smallest entry over the primitives (earlier ones win ties).

    O (1|N, 3) origins, D (N, 3) directions; primitive j has kind ``kinds[j]`` and its parameters from
    row ``rows[j]`` of P. Non-finite directions give no hit. Writes t (inf: none), the normal (NaN:
    none) and the primitive index (-1: none).
    """
    n = D.shape[0]
    npr = kinds.shape[0]
    per_ray = O.shape[0] > 1
    cull = not per_ray
    for i in range(n):
        dx, dy, dz = D[i, 0], D[i, 1], D[i, 2]
        best = _INF
        bx, by, bz = _NAN, _NAN, _NAN
        bp = -1
        if math.isfinite(dx) and math.isfinite(dy) and math.isfinite(dz):
            r = i if per_ray else 0
            ox, oy, oz = O[r, 0], O[r, 1], O[r, 2]
            for j in range(npr):
                kind = kinds[j]
                jr = rows[j]
                if kind == KIND_PLANE:
                    t = _plane_t(ox, oy, oz, dx, dy, dz, P[jr, PLANE_NORMAL], P[jr, PLANE_NORMAL + 1],
                                 P[jr, PLANE_NORMAL + 2], P[jr, PLANE_POINT], P[jr, PLANE_POINT + 1],
                                 P[jr, PLANE_POINT + 2])
                    nx, ny, nz = -P[jr, PLANE_NORMAL], -P[jr, PLANE_NORMAL + 1], -P[jr, PLANE_NORMAL + 2]
                elif kind == KIND_ELLIPSOID:
                    t, nx, ny, nz = _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P[jr, ELL_CENTRE], P[jr, ELL_CENTRE + 1],
                                                   P[jr, ELL_CENTRE + 2], P[jr, ELL_ROT], P[jr, ELL_ROT + 1],
                                                   P[jr, ELL_ROT + 2], P[jr, ELL_ROT + 3], P[jr, ELL_ROT + 4],
                                                   P[jr, ELL_ROT + 5], P[jr, ELL_ROT + 6], P[jr, ELL_ROT + 7],
                                                   P[jr, ELL_ROT + 8], P[jr, ELL_INV_RADII], P[jr, ELL_INV_RADII + 1],
                                                   P[jr, ELL_INV_RADII + 2], P[jr, ELL_BOUND], cull)
                elif kind == KIND_LUMEN:
                    t, nx, ny, nz = _hit_lumen(ox, oy, oz, dx, dy, dz, P[jr, LUMEN_AXIS], P[jr, LUMEN_AXIS + 1],
                                               P[jr, LUMEN_AXIS + 2], P[jr, LUMEN_POINT], P[jr, LUMEN_POINT + 1],
                                               P[jr, LUMEN_POINT + 2], P[jr, LUMEN_RADIUS])
                elif kind == KIND_STEP:
                    t, nx, ny, nz = _hit_step(ox, oy, oz, dx, dy, dz, P[jr, STEP_NORMAL], P[jr, STEP_NORMAL + 1],
                                              P[jr, STEP_NORMAL + 2], P[jr, STEP_DIR], P[jr, STEP_DIR + 1],
                                              P[jr, STEP_DIR + 2], P[jr, STEP_POINT], P[jr, STEP_POINT + 1],
                                              P[jr, STEP_POINT + 2], P[jr, STEP_HEIGHT], P[jr, STEP_RAISED],
                                              P[jr, STEP_RAISED + 1], P[jr, STEP_RAISED + 2])
                elif kind == KIND_CAPSULE:
                    if cull and not _cull_sphere(ox, oy, oz, dx, dy, dz, P[jr, CAP_MID], P[jr, CAP_MID + 1],
                                                 P[jr, CAP_MID + 2], P[jr, CAP_BOUND]):
                        t, nx, ny, nz = _INF, _NAN, _NAN, _NAN
                    else:
                        t, nx, ny, nz = _hit_cylinder(ox, oy, oz, dx, dy, dz, P[jr, CAP_P0], P[jr, CAP_P0 + 1],
                                                      P[jr, CAP_P0 + 2], P[jr, CAP_AXIS], P[jr, CAP_AXIS + 1],
                                                      P[jr, CAP_AXIS + 2], P[jr, CAP_LENGTH], P[jr, CAP_RADIUS])
                        for js in range(jr + 1, jr + 3):  # the end spheres
                            t1, n1x, n1y, n1z = _hit_ellipsoid(
                                ox, oy, oz, dx, dy, dz, P[js, ELL_CENTRE], P[js, ELL_CENTRE + 1],
                                P[js, ELL_CENTRE + 2], P[js, ELL_ROT], P[js, ELL_ROT + 1], P[js, ELL_ROT + 2],
                                P[js, ELL_ROT + 3], P[js, ELL_ROT + 4], P[js, ELL_ROT + 5], P[js, ELL_ROT + 6],
                                P[js, ELL_ROT + 7], P[js, ELL_ROT + 8], P[js, ELL_INV_RADII],
                                P[js, ELL_INV_RADII + 1], P[js, ELL_INV_RADII + 2], P[js, ELL_BOUND], cull)
                            if t1 < t:
                                t, nx, ny, nz = t1, n1x, n1y, n1z
                else:
                    k = int(P[jr, PRE_INDEX])
                    t, nx, ny, nz = pre_t[k, i], pre_n[k, i, 0], pre_n[k, i, 1], pre_n[k, i, 2]
                if t < best:
                    best = t
                    bx, by, bz = nx, ny, nz
                    bp = j
        t_out[i] = best
        n_out[i, 0] = bx
        n_out[i, 1] = by
        n_out[i, 2] = bz
        prim_out[i] = bp


# ====================================================================== float32 helpers
_F32 = np.float32
_INV_2PI = 1.0 / (2.0 * math.pi)
_TWO_PI_32 = np.float32(2.0 * math.pi)
_HALF_32 = np.float32(0.5)
_QUARTER_32 = np.float32(0.25)
_ONE_32 = np.float32(1.0)
_S3 = np.float32(-1.0 / 6.0)
_S5 = np.float32(1.0 / 120.0)
_S7 = np.float32(-1.0 / 5040.0)
_S9 = np.float32(1.0 / 362880.0)
_S11 = np.float32(-1.0 / 39916800.0)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _sin32(x):
    """sin of a float32, vectorisable: exact range reduction in float64, odd Taylor polynomial to x^11
    on [-pi/2, pi/2] in float32 (error < 4e-7)."""
    q64 = np.float64(x) * _INV_2PI
    q = np.float32(q64 - np.floor(q64 + 0.5))  # turns, in [-1/2, 1/2]
    aq = abs(q)
    if aq > _QUARTER_32:
        q = (_HALF_32 - aq) if q > 0 else (aq - _HALF_32)
    z = q * _TWO_PI_32
    z2 = z * z
    return z * (_ONE_32 + z2 * (_S3 + z2 * (_S5 + z2 * (_S7 + z2 * (_S9 + z2 * _S11)))))


_FM = {"nsz", "arcp", "contract", "afn"}  # fast-math without assuming finite values or reassociating sums


@numba.njit(cache=True, error_model="numpy", fastmath=_FM)
def _noise_block(xs, ys, zs, n, kdirs, phases, amps, out):
    """out[:n] = sum_k amps[k] sin(p . kdirs[k] + phases[k]) for float32 points (xs, ys, zs)[:n]."""
    for i in range(n):
        out[i] = 0.0
    for k in range(kdirs.shape[0]):
        k0, k1, k2, ph, a = kdirs[k, 0], kdirs[k, 1], kdirs[k, 2], phases[k], amps[k]
        for i in range(n):
            out[i] += a * _sin32(xs[i] * k0 + ys[i] * k1 + zs[i] * k2 + ph)


_BLOCK = 2048


@numba.njit(cache=True, error_model="numpy")
def solid_noise_fast(X, kdirs, phases, amps):
    """Sum of plane waves: out[i] = sum_k amps[k] * sin(X[i] . kdirs[k] + phases[k]); X (N, 3) and
    all else float32."""
    n = X.shape[0]
    out = np.empty(n, np.float32)
    xs = np.empty(_BLOCK, np.float32)
    ys = np.empty(_BLOCK, np.float32)
    zs = np.empty(_BLOCK, np.float32)
    buf = np.empty(_BLOCK, np.float32)
    for i0 in range(0, n, _BLOCK):
        m = min(_BLOCK, n - i0)
        for i in range(m):
            xs[i] = X[i0 + i, 0]
            ys[i] = X[i0 + i, 1]
            zs[i] = X[i0 + i, 2]
        _noise_block(xs, ys, zs, m, kdirs, phases, amps, buf)
        for i in range(m):
            out[i0 + i] = buf[i]
    return out


@numba.njit(cache=True, error_model="numpy")
def render_prepass(rays, t, nrm, w_on, kd_w, ph_w, am_w, pat_on, R, tp, img, colmask, a0, da, b0, db, ref_mm,
                   E, on_idx, w_film, depth, sig_on, blur_px, defocus_px_mm, focus_mm, sigma, srange):
    """First per-pixel pass: depth, the liquid-film noise field, the pattern irradiance (no shadows).

    rays (H, W, 3) float64 unit rays, t (H*W,) hit distances (inf: none), nrm (H*W, 3) normals.
    Writes depth (H*W,) float32 (NaN: none), w_film (H*W,) float32 noise (when ``w_on``), E (H*W,)
    float32 = I cos(inc) (ref/r)^2 where I > 1e-6 (else 0), and the indices of those pixels into
    on_idx. When ``sig_on``, also the defocus PSF sigma (as :func:`defocus_sigma`) into sigma, its
    range into srange. Returns (the count of on pixels, the number of pixels that hit a surface).

    Row by row: branch-free loops over the row (vectorised), then a scalar loop that samples the
    pattern only where the point lies on the pattern grid.
    """
    H, W = rays.shape[0], rays.shape[1]
    rows, cols = img.shape
    xs = np.zeros(W, np.float32)
    ys = np.zeros(W, np.float32)
    zs = np.zeros(W, np.float32)
    buf = np.empty(W, np.float32)
    cb = np.empty(W)
    rb = np.empty(W)
    rr = np.empty(W)
    inside = np.zeros(W, np.bool_)
    n_on = 0
    n_valid = 0
    s_lo = np.float32(np.inf)
    s_hi = np.float32(-np.inf)
    inv_f = 1.0 / focus_mm
    t0, t1, t2 = tp[0], tp[1], tp[2]
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    cmax = cols - 1.0
    rmax = rows - 1.0
    b2 = blur_px * blur_px
    nan32 = np.float32(np.nan)
    for v in range(H):
        base = v * W
        tr = t[base:base + W]
        ry = rays[v]
        # hit points (float32 for the noise), depth
        for u in range(W):
            tt = tr[u]
            tv = tt if tt < _INF else 0.0
            xs[u] = ry[u, 0] * tv
            ys[u] = ry[u, 1] * tv
            zs[u] = ry[u, 2] * tv
        dr = depth[base:base + W]
        for u in range(W):
            dr[u] = zs[u] if tr[u] < _INF else nan32
        for u in range(W):
            n_valid += 1 if tr[u] < _INF else 0
        if sig_on:
            sr = sigma[base:base + W]
            for u in range(W):
                z = np.float64(dr[u])
                zf = z if tr[u] < _INF else focus_mm
                df = defocus_px_mm * abs(1.0 / zf - inv_f)
                sr[u] = np.float32(math.sqrt(b2 + df * df))
            for u in range(W):
                s_lo = min(s_lo, sr[u])
                s_hi = max(s_hi, sr[u])
        Er = E[base:base + W]
        for u in range(W):
            Er[u] = 0.0
        if pat_on:
            # grid position of every point in the pattern (vectorised), then sampling where it is on the grid
            for u in range(W):
                tt = tr[u]
                tv = tt if tt < _INF else 0.0
                dx = ry[u, 0] * tv - t0
                dy = ry[u, 1] * tv - t1
                dz = ry[u, 2] * tv - t2
                r = math.sqrt(dx * dx + dy * dy + dz * dz)
                px = r00 * dx + r10 * dy + r20 * dz
                py = r01 * dx + r11 * dy + r21 * dz
                pz = r02 * dx + r12 * dy + r22 * dz
                col = (px / r - a0) / da
                row = (py / r - b0) / db
                cb[u] = col
                rb[u] = row
                rr[u] = r
                inside[u] = ((tt < _INF) & (r > 0.0) & (pz > 0.0) & (col >= 0.0) & (col <= cmax)
                             & (row >= 0.0) & (row <= rmax))
            for u in range(W):
                if not inside[u]:
                    continue
                col = cb[u]
                c0 = min(int(col), cols - 2)
                if not (colmask[c0] or colmask[c0 + 1]):
                    continue
                row = rb[u]
                r0 = min(int(row), rows - 2)
                fc = col - c0
                fr = row - r0
                I = ((img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc) * (1 - fr)
                     + (img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc) * fr)
                if I > 1e-6:
                    i = base + u
                    r = rr[u]
                    tt = tr[u]
                    lx = -(ry[u, 0] * tt - t0) / r
                    ly = -(ry[u, 1] * tt - t1) / r
                    lz = -(ry[u, 2] * tt - t2) / r
                    cos_i = nrm[i, 0] * lx + nrm[i, 1] * ly + nrm[i, 2] * lz
                    if cos_i > 0.0:
                        Er[u] = I * cos_i * (ref_mm / r) ** 2
                    on_idx[n_on] = i
                    n_on += 1
        if w_on:
            _noise_block(xs, ys, zs, W, kd_w, ph_w, am_w, buf)
            wr = w_film[base:base + W]
            for u in range(W):
                wr[u] = buf[u]
    srange[0] = s_lo
    srange[1] = s_hi
    return n_on, n_valid


@numba.njit(cache=True, error_model="numpy")
def shadow_rays(rays, t, idx, tp, dirs, r_out):
    """Unit directions from the projector centre tp to the hit points of pixels idx, and their distances."""
    W = rays.shape[1]
    for j in range(idx.shape[0]):
        i = idx[j]
        v = i // W
        u = i - v * W
        tt = t[i]
        dx = rays[v, u, 0] * tt - tp[0]
        dy = rays[v, u, 1] * tt - tp[1]
        dz = rays[v, u, 2] * tt - tp[2]
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        r_out[j] = r
        dirs[j, 0] = dx / r
        dirs[j, 1] = dy / r
        dirs[j, 2] = dz / r


@numba.njit(cache=True, error_model="numpy")
def apply_shadows(idx, t_shadow, r, E, lit):
    """The projector sees a point when nothing is hit before it; blocked points get no pattern light."""
    for j in range(idx.shape[0]):
        vis = t_shadow[j] >= r[j] * (1 - 1e-7) - 1e-3
        lit[idx[j]] = vis
        if not vis:
            E[idx[j]] = 0.0


@numba.njit(cache=True, error_model="numpy")
def quantile_valid(w, t, q):
    """np.quantile (linear) of w (N,) float32 over the pixels with finite t; NaN if there are none.

    Histogram selection: two passes over the data and a sort of the few values in the bins that
    hold the two order statistics.
    """
    n = 0
    lo_v = np.inf
    hi_v = -np.inf
    for i in range(w.shape[0]):
        if t[i] < _INF:
            n += 1
            x = w[i]
            if x < lo_v:
                lo_v = x
            if x > hi_v:
                hi_v = x
    if n == 0:
        return np.nan
    pos = q * (n - 1)
    k0 = int(math.floor(pos))
    k0 = min(max(k0, 0), n - 1)
    k1 = min(k0 + 1, n - 1)
    frac = pos - k0
    if hi_v == lo_v:
        return np.float64(lo_v)
    nb = 1 << 16
    scale = nb / (np.float64(hi_v) - np.float64(lo_v))
    hist = np.zeros(nb + 1, np.int64)
    for i in range(w.shape[0]):
        if t[i] < _INF:
            b = min(int((np.float64(w[i]) - lo_v) * scale), nb - 1)
            hist[b] += 1
    # bins holding ranks k0 and k1
    c = 0
    b0 = -1
    b1 = -1
    before0 = 0
    for b in range(nb):
        if b0 < 0 and c + hist[b] > k0:
            b0 = b
            before0 = c
        if c + hist[b] > k1:
            b1 = b
            break
        c += hist[b]
    m = 0
    for b in range(b0, b1 + 1):
        m += hist[b]
    vals = np.empty(m, np.float32)
    j = 0
    for i in range(w.shape[0]):
        if t[i] < _INF:
            b = min(int((np.float64(w[i]) - lo_v) * scale), nb - 1)
            if b >= b0 and b <= b1:
                vals[j] = w[i]
                j += 1
    vals.sort()
    x0 = np.float64(vals[k0 - before0])
    x1 = np.float64(vals[k1 - before0])
    return x0 + (x1 - x0) * frac


_LOG2E_32 = np.float32(1.4426950408889634)
_LN2_HI_32 = np.float32(0.693359375)
_LN2_LO_32 = np.float32(-2.12194440e-4)
_POW2_NEG_32 = np.ldexp(np.float32(1.0), -np.arange(128)).astype(np.float32)  # 2^-k, k = 0 .. 127


@numba.njit(cache=True, inline="always", error_model="numpy")
def _exp_neg32(y):
    """exp(-y) of a float32 y >= 0 (0 beyond 87), vectorisable: 2^-k from a table times a degree-7
    polynomial on the reduced argument (relative error ~1e-7)."""
    x = -min(y, np.float32(87.0))
    k = np.floor(x * _LOG2E_32 + _HALF_32)
    r = (x - k * _LN2_HI_32) - k * _LN2_LO_32
    p = _ONE_32 + r * (_ONE_32 + r * (np.float32(0.5) + r * (np.float32(1.0 / 6.0) + r * (
        np.float32(1.0 / 24.0) + r * (np.float32(1.0 / 120.0) + r * (np.float32(1.0 / 720.0)
                                                                      + r * np.float32(1.0 / 5040.0)))))))
    e = p * _POW2_NEG_32[int(-k)]
    return e if y < np.float32(87.0) else np.float32(0.0)


# The inputs of :func:`render_shade`, bundled by what they are (numba takes named tuples as they are).
#: The geometry pass's result: rays (H, W, 3), hit distance t (H W,), normals, primitive index per
#: pixel, which primitives are metal, the projector's irradiance E, and the projector's centre (3,).
ShadeHits = namedtuple("ShadeHits", "rays t nrm prim metal E tp")
#: The wet film and the liquid blobs: the noise field per pixel that both threshold, each one's
#: threshold and whether it is on.
ShadeFilms = namedtuple("ShadeFilms", "w_wet thr_wet wet_on w_liq thr_liq liq_on")
#: The tissue texture: on/off and the solid noise's two layers (5 octaves at 4 mm, 2 at 7 mm): each
#: layer's wave vectors, phases and amplitudes (``sim.render._noise_params``).
ShadeTexture = namedtuple("ShadeTexture", "tex_on kd1 ph1 am1 kd2 ph2 am2")
#: The laser's channel weights (3,) and the tissue, metal and vessel colours (3,) float32.
ShadeColours = namedtuple("ShadeColours", "lw tissue metal_rgb vessel_rgb")
#: Specular highlights on/off and their gain, the white light's reference distance (mm) and scale,
#: the SNR scale and the laser's gain.
ShadeScales = namedtuple("ShadeScales", "spec_on spec_gain ref_mm white_scale snr laser_scale")


@numba.njit(cache=True, inline="always")
def _grow_box(r0, r1, c0, c1, v, u):
    """The box (rows r0..r1, columns c0..c1) grown to hold pixel (u, v)."""
    return min(r0, v), max(r1, v), min(c0, u), max(c1, u)


@numba.njit(cache=True, error_model="numpy")
def render_shade(hits, films, texture, colours, scales, white_out, laser_out, bbox):
    """Second per-pixel pass: albedo (texture, vessels, metal), wet and liquid specular strengths,
    white-light radiance (3, H, W) and laser radiance (H, W), float32, zero where nothing is hit.

    The inputs, by what they are: ``hits`` (:class:`ShadeHits`), ``films`` (:class:`ShadeFilms`),
    ``texture`` (:class:`ShadeTexture`), ``colours`` (:class:`ShadeColours`), ``scales``
    (:class:`ShadeScales`).

    White light comes from the tip: albedo cos / r^2 (relative to ``ref_mm``) plus a highlight
    cos^60 (the half vector is the eye direction); the laser: albedo at its wavelength (``lw``
    weighs the channels) times E plus a Blinn-Phong lobe ch^80 of the half vector to the projector.
    ``bbox`` gets (row0, row1, col0, col1) of the pixels with laser light (row0 > row1: none).

    Row by row, in branch-free loops over the row (vectorised); the laser's highlight, only where
    the pattern lights a point, in a scalar loop.
    """
    rays, t, nrm, prim, metal, E, tp = hits
    w_wet, thr_wet, wet_on, w_liq, thr_liq, liq_on = films
    tex_on, kd1, ph1, am1, kd2, ph2, am2 = texture
    lw, tissue, metal_rgb, vessel_rgb = colours
    spec_on, spec_gain, ref_mm, white_scale, snr, laser_scale = scales
    H, W = rays.shape[0], rays.shape[1]
    xs = np.zeros(W, np.float32)
    ys = np.zeros(W, np.float32)
    zs = np.zeros(W, np.float32)
    tn = np.zeros(W, np.float32)
    vn = np.zeros(W, np.float32)
    cw = np.empty(W)
    fl = np.empty(W)
    ar = np.empty(W, np.float32)
    ag = np.empty(W, np.float32)
    ab = np.empty(W, np.float32)
    sw = np.zeros(W, np.float32)
    sl = np.zeros(W, np.float32)
    r0, r1, c0, c1 = H, -1, W, -1
    zero = np.float32(0.0)
    one = np.float32(1.0)
    f01 = np.float32(0.10)
    f005 = np.float32(0.05)
    f008 = np.float32(0.08)
    t_r, t_g, t_b = tissue[0], tissue[1], tissue[2]
    m_r, m_g, m_b = metal_rgb[0], metal_rgb[1], metal_rgb[2]
    v_r, v_g, v_b = vessel_rgb[0], vessel_rgb[1], vessel_rgb[2]
    l0, l1, l2 = lw[0], lw[1], lw[2]
    tp0, tp1, tp2 = tp[0], tp[1], tp[2]
    n_prim = metal.shape[0]
    for v in range(H):
        base = v * W
        tr = t[base:base + W]
        ry = rays[v]
        nr = nrm[base:base + W]
        pr = prim[base:base + W]
        # geometry of the white light
        for u in range(W):
            tt = tr[u]
            ok = tt < _INF
            tv = tt if ok else 0.0
            x = ry[u, 0] * tv
            y = ry[u, 1] * tv
            z = ry[u, 2] * tv
            r = math.sqrt(x * x + y * y + z * z)
            rs = r if ok else 1.0
            ex, ey, ez = -x / rs, -y / rs, -z / rs
            cos_w = np.float64(nr[u, 0]) * ex + np.float64(nr[u, 1]) * ey + np.float64(nr[u, 2]) * ez
            cw[u] = max(cos_w, 0.0)
            fl[u] = (ref_mm / rs) ** 2
            xs[u] = x
            ys[u] = y
            zs[u] = z
        # albedo: tissue with texture and vessels, or metal
        if tex_on:
            _noise_block(xs, ys, zs, W, kd1, ph1, am1, tn)
            _noise_block(xs, ys, zs, W, kd2, ph2, am2, vn)
            for u in range(W):
                f = one + f01 * tn[u]
                q = vn[u] / f005
                ves = _exp_neg32(q * q)
                ar[u] = t_r * f * (one - ves * v_r)
                ag[u] = t_g * f * (one - ves * v_g)
                ab[u] = t_b * f * (one - ves * v_b)
        else:
            for u in range(W):
                ar[u] = t_r
                ag[u] = t_g
                ab[u] = t_b
        for u in range(W):
            p = pr[u]
            if p >= 0 and p < n_prim and metal[p]:
                ar[u] = m_r
                ag[u] = m_g
                ab[u] = m_b
        # specular strengths: liquid film, metal, liquid blobs
        if spec_on:
            for u in range(W):
                p = pr[u]
                mf = one if (p >= 0 and p < n_prim and metal[p]) else zero
                wet = min(max((w_wet[base + u] - thr_wet) / f008, zero), one) if wet_on else zero
                liq = min(max((w_liq[base + u] - thr_liq) / f008, zero), one) if liq_on else zero
                sw[u] = np.float32(0.6) * wet + np.float32(0.35) * mf + np.float32(6.0) * liq
                sl[u] = np.float32(2.5) * wet + np.float32(1.5) * mf + np.float32(25.0) * liq
        # white light
        w0 = white_out[0, v]
        w1 = white_out[1, v]
        w2 = white_out[2, v]
        for u in range(W):
            c = cw[u]
            c2 = c * c
            c4 = c2 * c2
            c8 = c4 * c4
            c16 = c8 * c8
            c32 = c16 * c16
            spec = spec_gain * sw[u] * (c32 * c16 * c8 * c4)  # cos^60 (zero without a film)
            fall = fl[u]
            ok = tr[u] < _INF
            w0[u] = np.float32(np.float32((ar[u] * c + spec) * fall) * white_scale) * snr if ok else zero
            w1[u] = np.float32(np.float32((ag[u] * c + spec) * fall) * white_scale) * snr if ok else zero
            w2[u] = np.float32(np.float32((ab[u] * c + spec) * fall) * white_scale) * snr if ok else zero
        # laser: Lambertian part everywhere, the highlight where the pattern lights a specular point
        lo = laser_out[v]
        Er = E[base:base + W]
        for u in range(W):
            a_l = np.float32(ar[u] * l0 + ag[u] * l1 + ab[u] * l2)
            lz = a_l * np.float64(Er[u])
            lo[u] = np.float32(np.float32(lz) * laser_scale) * snr if tr[u] < _INF else zero
        for u in range(W):
            e_i = np.float64(Er[u])
            if not (e_i > 0.0 and tr[u] < _INF):
                continue
            if sl[u] > 0.0:
                tt = tr[u]
                x, y, z = ry[u, 0] * tt, ry[u, 1] * tt, ry[u, 2] * tt
                r = math.sqrt(x * x + y * y + z * z)
                ex, ey, ez = -x / r, -y / r, -z / r
                dx, dy, dz = tp0 - x, tp1 - y, tp2 - z
                rp = math.sqrt(dx * dx + dy * dy + dz * dz)
                hx, hy, hz = dx / rp + ex, dy / rp + ey, dz / rp + ez
                hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                if hn > 1e-12:
                    nx, ny, nz = np.float64(nr[u, 0]), np.float64(nr[u, 1]), np.float64(nr[u, 2])
                    ch = (nx * hx + ny * hy + nz * hz) / hn
                    if ch > 0.0:
                        a_l = np.float32(ar[u] * l0 + ag[u] * l1 + ab[u] * l2)
                        c2 = ch * ch
                        c4 = c2 * c2
                        c8 = c4 * c4
                        c16 = c8 * c8
                        c32 = c16 * c16
                        c64 = c32 * c32
                        lz = a_l * e_i + spec_gain * sl[u] * e_i * (c64 * c16)  # ch^80
                        lo[u] = np.float32(np.float32(lz) * laser_scale) * snr
            if lo[u] > 0.0:
                r0, r1, c0, c1 = _grow_box(r0, r1, c0, c1, v, u)
    bbox[0] = r0
    bbox[1] = r1
    bbox[2] = c0
    bbox[3] = c1


# ====================================================================== Gaussian random numbers
# A counter-based generator: SplitMix64's output function of (seed + counter * golden gamma) gives 64
# random bits per counter; Box-Muller turns them into two standard normals. Every value depends only
# on (seed, counter), so a frame's noise is generated row by row inside the kernels that use it, in
# vectorised loops (logarithm and sine by polynomials, no library calls).
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_SH27 = np.uint64(27)
_SH30 = np.uint64(30)
_SH31 = np.uint64(31)
_SH32 = np.uint64(32)
_LOW32 = np.uint64(0xFFFFFFFF)
_MANT = np.int64((1 << 52) - 1)
_EXP1 = np.int64(1023 << 52)
_LN2 = math.log(2.0)
_SQRT2 = math.sqrt(2.0)
_TWO_M32 = 2.0 ** -32


@numba.njit(cache=True, inline="always", error_model="numpy")
def _mix64(x):
    x = (x ^ (x >> _SH30)) * _MIX1
    x = (x ^ (x >> _SH27)) * _MIX2
    return x ^ (x >> _SH31)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _sin_turns32(q):
    """sin(2 pi q) of a float32 q (turns) near [0, 1.25], by the same polynomial as :func:`_sin32`."""
    q = q - np.floor(q + _HALF_32)
    aq = abs(q)
    if aq > _QUARTER_32:
        q = (_HALF_32 - aq) if q > 0 else (aq - _HALF_32)
    z = q * _TWO_PI_32
    z2 = z * z
    return z * (_ONE_32 + z2 * (_S3 + z2 * (_S5 + z2 * (_S7 + z2 * (_S9 + z2 * _S11)))))


@numba.njit(cache=True, error_model="numpy")
def gauss_pairs(seed, start, n, out, U, M, T):
    """Standard normals (float32) of counters start .. start + n - 1 into out[0 : 2n] (two per counter).

    U (float64), M (int64), T (float32): scratch arrays of at least n elements.
    """
    Ui = U.view(np.int64)
    Mf = M.view(np.float64)
    s0 = np.uint64(start + 1)
    for j in range(n):
        x = _mix64(seed + (s0 + np.uint64(j)) * _GOLDEN)
        U[j] = (np.float64(np.int64(x >> _SH32)) + 0.5) * _TWO_M32  # in (0, 1)
        T[j] = np.float32(np.float64(np.int64(x & _LOW32)) * _TWO_M32)  # in [0, 1]
    for j in range(n):
        M[j] = (Ui[j] & _MANT) | _EXP1  # the mantissa as a number in [1, 2)
    for j in range(n):
        e = np.float64((Ui[j] >> 52) - 1023)
        m = Mf[j]
        if m > _SQRT2:
            m = 0.5 * m
            e = e + 1.0
        a = (m - 1.0) / (m + 1.0)
        a2 = a * a
        ln_m = 2.0 * a * (1.0 + a2 * (1.0 / 3.0 + a2 * (0.2 + a2 * (1.0 / 7.0 + a2 * (1.0 / 9.0 + a2 / 11.0)))))
        r = np.float32(math.sqrt(-2.0 * (e * _LN2 + ln_m)))
        q = T[j]
        out[2 * j] = r * _sin_turns32(q + _QUARTER_32)
        out[2 * j + 1] = r * _sin_turns32(q)


@numba.njit(cache=True, error_model="numpy")
def gauss_fill(seed, out):
    """out (flat float32) = standard normals of counters 0, 1, ... (two per counter)."""
    n = out.shape[0]
    blk = 4096
    U = np.empty(blk)
    M = np.empty(blk, np.int64)
    T = np.empty(blk, np.float32)
    buf = np.empty(2 * blk, np.float32)
    c = 0
    for i0 in range(0, n, 2 * blk):
        m = min(2 * blk, n - i0)
        npairs = (m + 1) // 2
        gauss_pairs(seed, c, npairs, buf, U, M, T)
        c += npairs
        for i in range(m):
            out[i0 + i] = buf[i]


# ====================================================================== optics and sensor
@numba.njit(cache=True, error_model="numpy")
def defocus_sigma(depth, blur_px, defocus_px_mm, focus_mm, out):
    """PSF sigma (px, float32) per pixel from depth (NaN: at focus); returns (min, max)."""
    d = depth.ravel()
    o = out.ravel()
    lo = np.inf
    hi = -np.inf
    inv_f = 1.0 / focus_mm
    for i in range(d.shape[0]):
        z = np.float64(d[i])
        if not math.isfinite(z):
            z = focus_mm
        df = defocus_px_mm * abs(1.0 / z - inv_f)
        s = np.float32(math.sqrt(blur_px * blur_px + df * df))
        o[i] = s
        if s < lo:
            lo = s
        if s > hi:
            hi = s
    return lo, hi


@numba.njit(cache=True, error_model="numpy")
def blur_positions(sigma, levels, out, boxes):
    """np.interp(sigma, levels, [0, 1, 2, 3]) as float32 (sigma (H, W), 4 increasing levels), and
    per level the box (row0, row1, col0, col1, inclusive; row0 > row1: none) of the pixels that
    give it a positive weight (|pos - k| < 1)."""
    H, W = sigma.shape
    l0, l1, l2, l3 = levels[0], levels[1], levels[2], levels[3]
    for k in range(4):
        boxes[k, 0] = H
        boxes[k, 1] = -1
        boxes[k, 2] = W
        boxes[k, 3] = -1
    lo_c = np.empty(4, np.int64)
    hi_c = np.empty(4, np.int64)
    for v in range(H):
        for k in range(4):
            lo_c[k] = W
            hi_c[k] = -1
        for u in range(W):
            x = np.float64(sigma[v, u])
            if x <= l0:
                p = 0.0
            elif x >= l3:
                p = 3.0
            elif x < l1:
                p = (x - l0) / (l1 - l0)
            elif x < l2:
                p = 1.0 + (x - l1) / (l2 - l1)
            else:
                p = 2.0 + (x - l2) / (l3 - l2)
            p32 = np.float32(p)
            out[v, u] = p32
            k0 = min(int(p32), 3)
            if u < lo_c[k0]:
                lo_c[k0] = u
            if u > hi_c[k0]:
                hi_c[k0] = u
            if k0 < 3 and p32 > k0:
                if u < lo_c[k0 + 1]:
                    lo_c[k0 + 1] = u
                if u > hi_c[k0 + 1]:
                    hi_c[k0 + 1] = u
        for k in range(4):
            if hi_c[k] >= 0:
                if v < boxes[k, 0]:
                    boxes[k, 0] = v
                boxes[k, 1] = v
                if lo_c[k] < boxes[k, 2]:
                    boxes[k, 2] = lo_c[k]
                if hi_c[k] > boxes[k, 3]:
                    boxes[k, 3] = hi_c[k]


@numba.njit(cache=True, error_model="numpy")
def add_level(out, b, pos, k, first):
    """out (+)= max(1 - |pos - k|, 0) * b over 2D float32 views of one shape (``first``: out = ...)."""
    H, W = out.shape
    kf = np.float32(k)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for v in range(H):
        for u in range(W):
            w = max(one - abs(pos[v, u] - kf), zero)
            if first:
                out[v, u] = b[v, u] * w
            else:
                out[v, u] = out[v, u] + b[v, u] * w


@numba.njit(cache=True, inline="always", error_model="numpy")
def _readout(s, z, noise, fw, rn2, black, gain):
    """Linear signal (share of full well, float32) to DN (float32): shot and read noise (Gaussian)."""
    e = max(s, np.float32(0.0)) * fw
    if noise:
        e = e + np.float32(math.sqrt(e + rn2)) * z
    return black + e / fw * gain


@numba.njit(cache=True, error_model="numpy")
def readout_flat(sig, seed, noise, fw, rn2, black, gain, quantize, out_u8, out_f32):
    """Sensor readout of a flat float32 signal, with normals of (seed, counter) when ``noise``."""
    n = sig.shape[0]
    blk = 4096
    U = np.empty(blk)
    M = np.empty(blk, np.int64)
    T = np.empty(blk, np.float32)
    z = np.zeros(2 * blk, np.float32)
    c = 0
    for i0 in range(0, n, 2 * blk):
        m = min(2 * blk, n - i0)
        if noise:
            npairs = (m + 1) // 2
            gauss_pairs(seed, c, npairs, z, U, M, T)
            c += npairs
        for i in range(m):
            dn = _readout(sig[i0 + i], z[i], noise, fw, rn2, black, gain)
            if quantize:
                q = np.rint(dn)
                out_u8[i0 + i] = np.uint8(min(max(q, np.float32(0.0)), np.float32(255.0)))
            else:
                out_f32[i0 + i] = dn


@numba.njit(cache=True, error_model="numpy")
def compose_readout(white, wcoef, laser, lr0, lc0, lcoef, has_laser, vig, has_vig, seed, noise,
                    fw, rn2, black, gain, quantize, out_u8, out_f32):
    """Compose a frame and read it out, row by row.

    Signal of channel c at (v, u): (wcoef[c] * white[min(c, P-1), v, u] + lcoef[c] * laser[v-lr0, u-lc0])
    * vig[v, u]; ``white`` (P, H, W) with P = 1 or 3, ``laser`` a crop at (lr0, lc0) (zero outside).
    Noise: normals of (seed, counter) when ``noise``. out (H, W, 3): uint8 if ``quantize``, else
    float32 DN.
    """
    P, H, W = white.shape
    lh, lw_ = laser.shape
    zero = np.float32(0.0)
    top = np.float32(255.0)
    S = np.empty((3, W), np.float32)
    pairs = (3 * W + 1) // 2
    z = np.zeros(2 * pairs, np.float32)
    U = np.empty(pairs)
    M = np.empty(pairs, np.int64)
    T = np.empty(pairs, np.float32)
    for v in range(H):
        if noise:
            gauss_pairs(seed, v * pairs, pairs, z, U, M, T)
        for c in range(3):
            wc = wcoef[c]
            pc = min(c, P - 1)
            for u in range(W):
                S[c, u] = wc * white[pc, v, u]
        lv = v - lr0
        if has_laser and lv >= 0 and lv < lh:
            for c in range(3):
                lc = lcoef[c]
                for u in range(lw_):
                    S[c, lc0 + u] = S[c, lc0 + u] + lc * laser[lv, u]
        if has_vig:
            for c in range(3):
                for u in range(W):
                    S[c, u] = S[c, u] * vig[v, u]
        for c in range(3):
            for u in range(W):
                S[c, u] = _readout(S[c, u], z[c * W + u], noise, fw, rn2, black, gain)
        if quantize:
            for c in range(3):
                for u in range(W):
                    S[c, u] = min(max(np.rint(S[c, u]), zero), top)
            for u in range(W):
                for c in range(3):
                    out_u8[v, u, c] = np.uint8(S[c, u])
        else:
            for u in range(W):
                for c in range(3):
                    out_f32[v, u, c] = S[c, u]


@numba.njit(cache=True, error_model="numpy")
def fill_pupil(field, lim, z):
    """Write z[2j] + i z[2j+1] (j in row-major order) into the frequencies (fftfreq) with
    fx^2 + fy^2 <= lim, zero elsewhere."""
    Hp, Wp = field.shape
    ih = 1.0 / Hp
    iw = 1.0 / Wp
    nh = (Hp - 1) // 2 + 1
    nw = (Wp - 1) // 2 + 1
    j = 0
    for a in range(Hp):
        fy = (a if a < nh else a - Hp) * ih
        for b in range(Wp):
            fx = (b if b < nw else b - Wp) * iw
            if fx ** 2 + fy ** 2 <= lim:
                field[a, b] = complex(z[2 * j], z[2 * j + 1])
                j += 1
            else:
                field[a, b] = 0
    return j


@numba.njit(cache=True, error_model="numpy")
def pupil_count(Hp, Wp, lim):
    ih = 1.0 / Hp
    iw = 1.0 / Wp
    nh = (Hp - 1) // 2 + 1
    nw = (Wp - 1) // 2 + 1
    n = 0
    for a in range(Hp):
        fy = (a if a < nh else a - Hp) * ih
        for b in range(Wp):
            fx = (b if b < nw else b - Wp) * iw
            if fx ** 2 + fy ** 2 <= lim:
                n += 1
    return n


@numba.njit(cache=True, error_model="numpy")
def speckle_from_field(u, H, W, contrast, out):
    """out = 1 + contrast (S / mean(S) - 1), S = |u|^2 on the top-left H x W of the field u."""
    acc = 0.0
    for v in range(H):
        row = 0.0
        for x in range(W):
            c = u[v, x]
            s = np.float32(c.real * c.real + c.imag * c.imag)
            out[v, x] = s
            row += s
        acc += row
    mean = np.float32(acc / (H * W))
    cf = np.float32(contrast)
    one = np.float32(1.0)
    for v in range(H):
        for x in range(W):
            out[v, x] = one + cf * (out[v, x] / mean - one)


@numba.njit(cache=True, error_model="numpy")
def multiply_speckle(laser, S, r0, c0):
    """laser (crop at r0, c0 of the frame) *= S (frame)."""
    h, w = laser.shape
    for v in range(h):
        for u in range(w):
            laser[v, u] *= S[r0 + v, c0 + u]


# ====================================================================== calibration boards
@numba.njit(cache=True, error_model="numpy")
def board_pass(rays, R, t, pat_on, PR, pt, img, colmask, a0, da, b0, db, ref_mm, xb, yb, depth, wl, E):
    """Board plane (X = R X_b + t, normal R[:, 2]) seen by every pixel ray (H, W, 3).

    Writes board coordinates xb, yb (H, W) float64 (NaN: not on the plane), depth (float32, NaN),
    the white-light factor wl = cos (ref/r)^2 (float32, 0 where not on the plane) and, when
    ``pat_on``, the pattern irradiance E (float32) of the projector (PR, pt) without shadows.
    """
    H, W = rays.shape[0], rays.shape[1]
    rows, cols = img.shape
    nx, ny, nz = R[0, 2], R[1, 2], R[2, 2]
    r00, r01, r10, r11, r20, r21 = R[0, 0], R[0, 1], R[1, 0], R[1, 1], R[2, 0], R[2, 1]
    t0, t1, t2 = t[0], t[1], t[2]
    tn = t0 * nx + t1 * ny + t2 * nz
    p00, p01, p02, p10, p11, p12, p20, p21, p22 = (PR[0, 0], PR[0, 1], PR[0, 2], PR[1, 0], PR[1, 1], PR[1, 2],
                                                   PR[2, 0], PR[2, 1], PR[2, 2])
    q0, q1, q2 = pt[0], pt[1], pt[2]
    cmax = cols - 1.0
    rmax = rows - 1.0
    nan = np.nan
    for v in range(H):
        ry = rays[v]
        xr = xb[v]
        yr = yb[v]
        dr = depth[v]
        wr = wl[v]
        for u in range(W):
            dx, dy, dz = ry[u, 0], ry[u, 1], ry[u, 2]
            nd = dx * nx + dy * ny + dz * nz
            tt = tn / nd
            ok = (nd > 1e-9) & (tt > 0)
            x, y, z = dx * tt, dy * tt, dz * tt
            qx, qy, qz = x - t0, y - t1, z - t2
            r = math.sqrt(x * x + y * y + z * z)
            xr[u] = (qx * r00 + qy * r10 + qz * r20) if ok else nan
            yr[u] = (qx * r01 + qy * r11 + qz * r21) if ok else nan
            dr[u] = z if ok else nan
            wr[u] = (min(nd, 1.0) * (ref_mm / r) ** 2) if ok else 0.0
        if pat_on:
            er = E[v]
            for u in range(W):
                er[u] = 0.0
                if not math.isfinite(xr[u]):
                    continue
                dx, dy, dz = ry[u, 0], ry[u, 1], ry[u, 2]
                tt = tn / (dx * nx + dy * ny + dz * nz)
                ex, ey, ez = dx * tt - q0, dy * tt - q1, dz * tt - q2
                r = math.sqrt(ex * ex + ey * ey + ez * ez)
                if not r > 0.0:
                    continue
                pz = p02 * ex + p12 * ey + p22 * ez
                if pz <= 0.0:
                    continue
                col = ((p00 * ex + p10 * ey + p20 * ez) / r - a0) / da
                row = ((p01 * ex + p11 * ey + p21 * ez) / r - b0) / db
                if not (col >= 0.0 and col <= cmax and row >= 0.0 and row <= rmax):
                    continue
                c0 = min(int(col), cols - 2)
                if not (colmask[c0] or colmask[c0 + 1]):
                    continue
                r0 = min(int(row), rows - 2)
                fc = col - c0
                fr = row - r0
                I = ((img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc) * (1 - fr)
                     + (img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc) * fr)
                cos_i = (nx * ex + ny * ey + nz * ez) / r  # normal -n, direction to the projector -e / r
                if cos_i > 0.0:
                    er[u] = I * cos_i * (ref_mm / r) ** 2


@numba.njit(cache=True, error_model="numpy")
def board_footprint(xb, yb, foot):
    """Pixel footprint on the board: max over xb, yb of the length of np.gradient (the board-coordinate
    change across one pixel); 1.0 where undefined. Returns the largest footprint where xb is finite."""
    H, W = xb.shape
    fmax = -np.inf
    gxr = np.empty(W)
    gxc = np.empty(W)
    gyr = np.empty(W)
    gyc = np.empty(W)
    for v in range(H):
        # along the rows (np.gradient's axis 0)
        v0, v1, dv = (0, 1, 1.0) if v == 0 else ((H - 2, H - 1, 1.0) if v == H - 1 else (v - 1, v + 1, 2.0))
        if H < 2:
            for u in range(W):
                gxr[u] = 0.0
                gyr[u] = 0.0
        else:
            for u in range(W):
                gxr[u] = (xb[v1, u] - xb[v0, u]) / dv
                gyr[u] = (yb[v1, u] - yb[v0, u]) / dv
        # along the columns (axis 1)
        if W < 2:
            for u in range(W):
                gxc[u] = 0.0
                gyc[u] = 0.0
        else:
            xr = xb[v]
            yr = yb[v]
            gxc[0] = xr[1] - xr[0]
            gyc[0] = yr[1] - yr[0]
            for u in range(1, W - 1):
                gxc[u] = (xr[u + 1] - xr[u - 1]) / 2.0
                gyc[u] = (yr[u + 1] - yr[u - 1]) / 2.0
            gxc[W - 1] = xr[W - 1] - xr[W - 2]
            gyc[W - 1] = yr[W - 1] - yr[W - 2]
        fr = foot[v]
        xr = xb[v]
        for u in range(W):
            gx = math.sqrt(gxr[u] * gxr[u] + gxc[u] * gxc[u])
            gy = math.sqrt(gyr[u] * gyr[u] + gyc[u] * gyc[u])
            f = max(gx, gy)
            f = 1.0 if (math.isnan(gx) or math.isnan(gy)) else f
            fr[u] = f
            if math.isfinite(xr[u]):
                fmax = max(fmax, f)
    return fmax


@numba.njit(cache=True, error_model="numpy")
def _sample_points(tex, offs, hs, ws, xs, ys, fs, n, margin_mm, tpm, border, out):
    """Trilinear mip-map samples of the board albedo at board coordinates (xs, ys)[:n] (mm) with
    footprints fs (mm): bilinear within a level (texels outside the level = border), linear between
    the two levels nearest to log2 of the footprint in texels. Level k is the (hs[k], ws[k]) array
    at tex[offs[k]:]; its texel i sits at level-0 position 2^k i + 0.5."""
    nl = offs.shape[0]
    one = np.float32(1.0)
    for j in range(n):
        lvl = math.log2(max(fs[j] * tpm, 1e-6))
        lvl = np.float32(min(max(lvl, 0.0), nl - 1.0))
        k0 = int(math.floor(lvl))
        acc = np.float32(0.0)
        bx = (xs[j] + margin_mm) * tpm - 0.5
        by = (ys[j] + margin_mm) * tpm - 0.5
        for k in range(max(k0, 0), min(k0 + 2, nl)):
            w = one - abs(lvl - np.float32(k))
            if not w > 0.0:
                continue
            inv = 1.0 / np.float64(1 << k)  # exact: x / 2^k == x * 2^-k
            x = np.float64(np.float32(bx * inv))
            y = np.float64(np.float32(by * inv))
            h = hs[k]
            wd = ws[k]
            off = offs[k]
            x0f = math.floor(x)
            y0f = math.floor(y)
            if x0f < -1.0 or y0f < -1.0 or x0f > wd or y0f > h:
                s = border
            else:
                fx = x - x0f
                fy = y - y0f
                x0 = int(x0f)
                y0 = int(y0f)
                if x0 >= 0 and y0 >= 0 and x0 + 1 < wd and y0 + 1 < h:
                    b = off + y0 * wd + x0
                    v00, v01, v10, v11 = tex[b], tex[b + 1], tex[b + wd], tex[b + wd + 1]
                else:
                    v00 = tex[off + y0 * wd + x0] if (0 <= x0 < wd and 0 <= y0 < h) else border
                    v01 = tex[off + y0 * wd + x0 + 1] if (0 <= x0 + 1 < wd and 0 <= y0 < h) else border
                    v10 = tex[off + (y0 + 1) * wd + x0] if (0 <= x0 < wd and 0 <= y0 + 1 < h) else border
                    v11 = tex[off + (y0 + 1) * wd + x0 + 1] if (0 <= x0 + 1 < wd and 0 <= y0 + 1 < h) else border
                s = (v00 * (1.0 - fx) + v01 * fx) * (1.0 - fy) + (v10 * (1.0 - fx) + v11 * fx) * fy
            acc += min(w, one) * np.float32(s)
        out[j] = acc


@numba.njit(cache=True, error_model="numpy")
def sample_mip(tex, offs, hs, ws, xb, yb, foot, margin_mm, tpm, border, out):
    """:func:`_sample_points` on (N,) arrays."""
    _sample_points(tex, offs, hs, ws, xb, yb, foot, xb.shape[0], margin_mm, tpm, border, out)


@numba.njit(cache=True, error_model="numpy")
def board_shade(tex, offs, hs, ws, xb, yb, foot, margin_mm, tpm, lim, bw, bh, background, wl, E, pat_on,
                laser_scale, white_out, laser_out, mask, bbox):
    """Board albedo (mip-mapped texture on the card, ``background`` off it, 0 off the plane), white
    light wl * albedo and laser E * albedo * laser_scale (float32), and the squares-area mask.
    ``lim`` is the card's extent beyond [0, bw] x [0, bh] where the texture is sampled."""
    H, W = xb.shape
    r0, r1, c0, c1 = H, -1, W, -1
    bg = np.float32(background)
    xs = np.empty(W)
    ys = np.empty(W)
    fs = np.empty(W)
    idx = np.empty(W, np.int64)
    alb = np.empty(W, np.float32)
    smp = np.empty(W, np.float32)
    zero = np.float32(0.0)
    for v in range(H):
        xr = xb[v]
        yr = yb[v]
        m = 0
        for u in range(W):
            x = xr[u]
            y = yr[u]
            ok = math.isfinite(x)
            alb[u] = bg if ok else zero
            mask[v, u] = (x >= 0.0) & (x <= bw) & (y >= 0.0) & (y <= bh)
            if ok and x > -lim and x < bw + lim and y > -lim and y < bh + lim:
                xs[m] = x
                ys[m] = y
                fs[m] = foot[v, u]
                idx[m] = u
                m += 1
        _sample_points(tex, offs, hs, ws, xs, ys, fs, m, margin_mm, tpm, background, smp)
        for j in range(m):
            alb[idx[j]] = smp[j]
        wo = white_out[0, v]
        wr = wl[v]
        for u in range(W):
            wo[u] = wr[u] * alb[u]
        if pat_on:
            lo = laser_out[v]
            er = E[v]
            for u in range(W):
                lo[u] = er[u] * alb[u] * laser_scale
            for u in range(W):
                if lo[u] > 0.0:
                    r0, r1, c0, c1 = _grow_box(r0, r1, c0, c1, v, u)
    bbox[0] = r0
    bbox[1] = r1
    bbox[2] = c0
    bbox[3] = c1


# ====================================================================== Gaussian bumps on a wall
@numba.njit(cache=True, error_model="numpy")
def _bumpy_eval(px, py, pz, n, host_kind, HP, BP, out):
    """Implicit function of a bumpy wall (positive inside the tissue) at points (px, py, pz)[:n]: the
    host's signed distance plus h exp(-|q|^2 / 2 sigma^2) per bump, q the offset along the wall from
    the bump's centre. HP: host row (plane: unit normal, point; lumen: unit axis, axis point,
    radius); BP (B, 5): bump centre, height, sigma."""
    nb = BP.shape[0]
    if host_kind == KIND_PLANE:
        nx, ny, nz = HP[0, 0], HP[0, 1], HP[0, 2]
        hx, hy, hz = HP[0, 3], HP[0, 4], HP[0, 5]
        for j in range(n):
            x, y, z = px[j], py[j], pz[j]
            f = (x - hx) * nx + (y - hy) * ny + (z - hz) * nz
            for k in range(nb):
                qx, qy, qz = x - BP[k, 0], y - BP[k, 1], z - BP[k, 2]
                qn = qx * nx + qy * ny + qz * nz
                qx, qy, qz = qx - qn * nx, qy - qn * ny, qz - qn * nz
                s = BP[k, 4]
                f = f + BP[k, 3] * math.exp(-0.5 * (qx * qx + qy * qy + qz * qz) / (s * s))
            out[j] = f
        return
    ax, ay, az = HP[0, 0], HP[0, 1], HP[0, 2]
    hx, hy, hz = HP[0, 3], HP[0, 4], HP[0, 5]
    R = HP[0, 6]
    for j in range(n):
        x, y, z = px[j], py[j], pz[j]
        qx, qy, qz = x - hx, y - hy, z - hz
        qa = qx * ax + qy * ay + qz * az
        rx, ry, rz = qx - qa * ax, qy - qa * ay, qz - qa * az
        rn = math.sqrt(rx * rx + ry * ry + rz * rz)
        f = rn - R
        sc = R / max(rn, 1e-12)
        sx, sy, sz = x - rx + rx * sc, y - ry + ry * sc, z - rz + rz * sc
        for k in range(nb):
            qx, qy, qz = sx - BP[k, 0], sy - BP[k, 1], sz - BP[k, 2]
            s = BP[k, 4]
            f = f + BP[k, 3] * math.exp(-0.5 * (qx * qx + qy * qy + qz * qz) / (s * s))
        out[j] = f


@numba.njit(cache=True, error_model="numpy")
def _bumpy_host_eval(px, py, pz, n, host_kind, HP, out):
    """The host's signed distance alone (as in :func:`_bumpy_eval`)."""
    if host_kind == KIND_PLANE:
        for j in range(n):
            out[j] = (px[j] - HP[0, 3]) * HP[0, 0] + (py[j] - HP[0, 4]) * HP[0, 1] + (pz[j] - HP[0, 5]) * HP[0, 2]
        return
    ax, ay, az = HP[0, 0], HP[0, 1], HP[0, 2]
    for j in range(n):
        qx, qy, qz = px[j] - HP[0, 3], py[j] - HP[0, 4], pz[j] - HP[0, 5]
        qa = qx * ax + qy * ay + qz * az
        rx, ry, rz = qx - qa * ax, qy - qa * ay, qz - qa * az
        out[j] = math.sqrt(rx * rx + ry * ry + rz * rz) - HP[0, 6]


@numba.njit(cache=True, error_model="numpy")
def bumpy_entry(O, D, host_kind, HP, BP, SP, cull, t_out, n_out):
    """Entry into a bumpy wall: rays through a bump's bounding sphere (rows SP, radius SP[k, ELL_BOUND]) are
    sampled at 48 points from the sphere entry to just past the host, the first crossing is refined
    by 40 bisections, and the normal is the implicit function's central-difference gradient; other
    rays keep the host's hit.

    Each stage evaluates the implicit function over all the rays that need it at once.
    """
    n = D.shape[0]
    per_ray = O.shape[0] > 1
    ns = 48
    step = 1.0 / (ns - 1)
    eps = 1e-4
    h_bound = 0.0
    for k in range(BP.shape[0]):
        h_bound += max(BP[k, 3], 0.0)
    h_bound = h_bound * (1.0 + 1e-9) + 1e-9
    near_idx = np.empty(n, np.int64)
    t_lo = np.empty(n)
    t_hi = np.empty(n)
    n_near = 0
    # host hits and the bounding spheres of the bumps
    for i in range(n):
        r = i if per_ray else 0
        ox, oy, oz = O[r, 0], O[r, 1], O[r, 2]
        dx, dy, dz = D[i, 0], D[i, 1], D[i, 2]
        if host_kind == KIND_PLANE:
            th = _plane_t(ox, oy, oz, dx, dy, dz, HP[0, 0], HP[0, 1], HP[0, 2], HP[0, 3], HP[0, 4], HP[0, 5])
            nx, ny, nz = -HP[0, 0], -HP[0, 1], -HP[0, 2]
        else:
            th, nx, ny, nz = _hit_lumen(ox, oy, oz, dx, dy, dz, HP[0, 0], HP[0, 1], HP[0, 2], HP[0, 3], HP[0, 4],
                                        HP[0, 5], HP[0, 6])
        t_out[i] = th
        n_out[i, 0] = nx
        n_out[i, 1] = ny
        n_out[i, 2] = nz
        near = False
        lo = _INF
        for k in range(SP.shape[0]):
            tb, _a, _b, _c = _hit_ellipsoid(ox, oy, oz, dx, dy, dz, SP[k, ELL_CENTRE], SP[k, ELL_CENTRE + 1],
                                            SP[k, ELL_CENTRE + 2], SP[k, ELL_ROT], SP[k, ELL_ROT + 1],
                                            SP[k, ELL_ROT + 2], SP[k, ELL_ROT + 3], SP[k, ELL_ROT + 4],
                                            SP[k, ELL_ROT + 5], SP[k, ELL_ROT + 6], SP[k, ELL_ROT + 7],
                                            SP[k, ELL_ROT + 8], SP[k, ELL_INV_RADII],
                                            SP[k, ELL_INV_RADII + 1], SP[k, ELL_INV_RADII + 2], SP[k, ELL_BOUND], cull)
            ex, ey, ez = ox - SP[k, ELL_CENTRE], oy - SP[k, ELL_CENTRE + 1], oz - SP[k, ELL_CENTRE + 2]
            if math.sqrt(ex * ex + ey * ey + ez * ez) < SP[k, ELL_BOUND]:
                tb = 0.0  # the ray starts inside the bound: search from its start
            if tb < _INF:
                near = True
                lo = min(lo, tb)
        if near:
            hi = (th if th < _INF else lo + 1e3) + 1e-6
            near_idx[n_near] = i
            t_lo[n_near] = min(lo, hi)
            t_hi[n_near] = hi
            n_near += 1
    # the first of the 48 samples inside the tissue, for all near rays at once
    ox_ = np.empty(n_near)
    oy_ = np.empty(n_near)
    oz_ = np.empty(n_near)
    dx_ = np.empty(n_near)
    dy_ = np.empty(n_near)
    dz_ = np.empty(n_near)
    for j in range(n_near):
        i = near_idx[j]
        r = i if per_ray else 0
        ox_[j], oy_[j], oz_[j] = O[r, 0], O[r, 1], O[r, 2]
        dx_[j], dy_[j], dz_[j] = D[i, 0], D[i, 1], D[i, 2]
    first = np.full(n_near, -1, np.int64)
    act = np.empty(n_near, np.int64)  # rays still searching
    n_act = n_near
    for j in range(n_near):
        act[j] = j
    px = np.empty(n_near)
    py = np.empty(n_near)
    pz = np.empty(n_near)
    fv = np.empty(n_near)
    cand = np.empty(n_near, np.int64)
    for s in range(ns):
        if n_act == 0:
            break
        fr = s * step if s < ns - 1 else 1.0
        for a in range(n_act):
            j = act[a]
            ts = t_lo[j] + (t_hi[j] - t_lo[j]) * fr
            px[a] = ox_[j] + ts * dx_[j]
            py[a] = oy_[j] + ts * dy_[j]
            pz[a] = oz_[j] + ts * dz_[j]
        # the bumps add at most h_bound: farther out than that, a point is certainly outside
        _bumpy_host_eval(px, py, pz, n_act, host_kind, HP, fv)
        m = 0
        for a in range(n_act):
            if fv[a] >= -h_bound:
                cand[m] = a
                px[m] = px[a]
                py[m] = py[a]
                pz[m] = pz[a]
                m += 1
        _bumpy_eval(px, py, pz, m, host_kind, HP, BP, fv)
        for c in range(m):
            if fv[c] > 0:
                first[act[cand[c]]] = s
        keep = 0
        for a in range(n_act):
            j = act[a]
            if first[j] < 0:
                act[keep] = j
                keep += 1
        n_act = keep
    # bisection of the crossings
    bis = np.empty(n_near, np.int64)
    lo_ = np.empty(n_near)
    hi_ = np.empty(n_near)
    n_bis = 0
    for j in range(n_near):
        f0 = first[j]
        if f0 > 0:
            bis[n_bis] = j
            lo_[n_bis] = t_lo[j] + (t_hi[j] - t_lo[j]) * ((f0 - 1) * step)
            hi_[n_bis] = t_lo[j] + (t_hi[j] - t_lo[j]) * (f0 * step if f0 < ns - 1 else 1.0)
            n_bis += 1
    mid = np.empty(n_bis)
    for _ in range(40):
        for b in range(n_bis):
            j = bis[b]
            m_ = 0.5 * (lo_[b] + hi_[b])
            mid[b] = m_
            px[b] = ox_[j] + m_ * dx_[j]
            py[b] = oy_[j] + m_ * dy_[j]
            pz[b] = oz_[j] + m_ * dz_[j]
        _bumpy_eval(px, py, pz, n_bis, host_kind, HP, BP, fv)
        for b in range(n_bis):
            inside = fv[b] > 0
            hi_[b] = mid[b] if inside else hi_[b]
            lo_[b] = lo_[b] if inside else mid[b]
    for b in range(n_bis):
        t_out[near_idx[bis[b]]] = 0.5 * (lo_[b] + hi_[b])
    # normals of the near rays: central-difference gradient of the implicit function
    g = np.empty((3, n_near))
    fm = np.empty(n_near)
    for c in range(3):
        for sgn in range(2):
            e = eps if sgn == 0 else -eps
            for j in range(n_near):
                t = t_out[near_idx[j]]
                tx = t if t < _INF else 0.0
                px[j] = ox_[j] + tx * dx_[j] + (e if c == 0 else 0.0)
                py[j] = oy_[j] + tx * dy_[j] + (e if c == 1 else 0.0)
                pz[j] = oz_[j] + tx * dz_[j] + (e if c == 2 else 0.0)
            if sgn == 0:
                _bumpy_eval(px, py, pz, n_near, host_kind, HP, BP, fm)
            else:
                _bumpy_eval(px, py, pz, n_near, host_kind, HP, BP, fv)
                for j in range(n_near):
                    g[c, j] = (fm[j] - fv[j]) / (2 * eps)
    for j in range(n_near):
        i = near_idx[j]
        gn = math.sqrt(g[0, j] * g[0, j] + g[1, j] * g[1, j] + g[2, j] * g[2, j])
        n_out[i, 0] = -g[0, j] / gn
        n_out[i, 1] = -g[1, j] / gn
        n_out[i, 2] = -g[2, j] / gn
    for i in range(n):
        if not t_out[i] > 0:
            t_out[i] = _INF
