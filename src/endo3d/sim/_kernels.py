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


# ====================================================================== ray-surface intersection (float64)
# Primitive kinds of :func:`cast_scene`; each primitive is one row of a float64 parameter table.
KIND_PLANE = 0
KIND_ELLIPSOID = 1
KIND_LUMEN = 2
KIND_STEP = 3
KIND_CAPSULE = 4
KIND_PRE = 5  # precomputed (t, normal) arrays, for primitives without a kernel
N_PARAMS = 16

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


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, j, cull):
    """Entry of a solid ellipsoid: P = centre(3), R row-major(9), 1/radii(3), bounding radius(1)."""
    cx, cy, cz = P[j, 0], P[j, 1], P[j, 2]
    if cull:
        qx, qy, qz = cx - ox, cy - oy, cz - oz
        dist = math.sqrt(qx * qx + qy * qy + qz * qz)
        rb = P[j, 15]
        if not dist <= rb * 1.001:
            cos_lim = math.sqrt(max(0.0, 1.0 - (rb / dist) ** 2)) - 1e-9
            if not (dx * (qx / dist) + dy * (qy / dist) + dz * (qz / dist) > cos_lim):
                return _INF, _NAN, _NAN, _NAN
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = P[j, 3], P[j, 4], P[j, 5], P[j, 6], P[j, 7], P[j, 8], P[j, 9], P[j, 10], P[j, 11]
    ix, iy, iz = P[j, 12], P[j, 13], P[j, 14]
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
    if nn > 0.0:
        return ts, nx / nn, ny / nn, nz / nn
    return ts, _NAN, _NAN, _NAN


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_lumen(ox, oy, oz, dx, dy, dz, P, j):
    """Entry into the tissue outside a cylinder: P = unit axis(3), axis point(3), radius."""
    ax, ay, az = P[j, 0], P[j, 1], P[j, 2]
    px, py, pz = P[j, 3], P[j, 4], P[j, 5]
    qx, qy, qz = ox - px, oy - py, oz - pz
    qa = qx * ax + qy * ay + qz * az
    qx, qy, qz = qx - qa * ax, qy - qa * ay, qz - qa * az
    da = dx * ax + dy * ay + dz * az
    ux, uy, uz = dx - da * ax, dy - da * ay, dz - da * az
    A = ux * ux + uy * uy + uz * uz
    B = ux * qx + uy * qy + uz * qz
    C = qx * qx + qy * qy + qz * qz - P[j, 6] * P[j, 6]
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
    if rn > 0.0:
        return t, -rx / rn, -ry / rn, -rz / rn
    return t, _NAN, _NAN, _NAN


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_step(ox, oy, oz, dx, dy, dz, P, j):
    """A wall with a raised step: P = unit normal(3), unit step direction(3), point(3), height, raised point(3)."""
    nx, ny, nz = P[j, 0], P[j, 1], P[j, 2]
    sx, sy, sz = P[j, 3], P[j, 4], P[j, 5]
    px, py, pz = P[j, 6], P[j, 7], P[j, 8]
    h = P[j, 9]
    t1 = _plane_t(ox, oy, oz, dx, dy, dz, nx, ny, nz, px, py, pz)
    t2 = _plane_t(ox, oy, oz, dx, dy, dz, nx, ny, nz, P[j, 10], P[j, 11], P[j, 12])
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
def _hit_capsule(ox, oy, oz, dx, dy, dz, P, j, cull):
    """A solid capsule: P[j] = p0(3), p1(3), unit axis(3), length, radius, middle(3), -, bounding radius;
    rows j + 1 and j + 2: ellipsoid parameters of its two end spheres."""
    if cull:
        qx, qy, qz = P[j, 11] - ox, P[j, 12] - oy, P[j, 13] - oz
        dist = math.sqrt(qx * qx + qy * qy + qz * qz)
        rb = P[j, 15]
        if not dist <= rb * 1.001:
            cos_lim = math.sqrt(max(0.0, 1.0 - (rb / dist) ** 2)) - 1e-9
            if not (dx * (qx / dist) + dy * (qy / dist) + dz * (qz / dist) > cos_lim):
                return _INF, _NAN, _NAN, _NAN
    p0x, p0y, p0z = P[j, 0], P[j, 1], P[j, 2]
    ax, ay, az = P[j, 6], P[j, 7], P[j, 8]
    L = P[j, 9]
    rad = P[j, 10]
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
    if en > 0.0:
        ncx, ncy, ncz = ex / en, ey / en, ez / en
    else:
        ncx, ncy, ncz = _NAN, _NAN, _NAN
    t0, n0x, n0y, n0z = _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, j + 1, cull)
    t1, n1x, n1y, n1z = _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, j + 2, cull)
    t, k = tc, 0
    if t0 < t:
        t, k = t0, 1
    if t1 < t:
        t, k = t1, 2
    if k == 1:
        return t, n0x, n0y, n0z
    if k == 2:
        return t, n1x, n1y, n1z
    return t, ncx, ncy, ncz


@numba.njit(cache=True, error_model="numpy")
def entry_prim(O, D, kind, P, cull, t_out, n_out):
    """Entry parameter and outward normal of every ray (O (1|N, 3), D (N, 3)) into the one primitive
    of ``kind`` whose parameters start at row 0 of P (a capsule's end spheres follow it)."""
    n = D.shape[0]
    per_ray = O.shape[0] > 1
    pre_t = np.empty((1, 1))
    pre_n = np.empty((1, 1, 3))
    for i in range(n):
        r = i if per_ray else 0
        ox, oy, oz = O[r, 0], O[r, 1], O[r, 2]
        dx, dy, dz = D[i, 0], D[i, 1], D[i, 2]
        jr = 0
        if kind == KIND_PLANE:
            t = _plane_t(ox, oy, oz, dx, dy, dz, P[jr, 0], P[jr, 1], P[jr, 2], P[jr, 3], P[jr, 4], P[jr, 5])
            nx, ny, nz = -P[jr, 0], -P[jr, 1], -P[jr, 2]
        elif kind == KIND_ELLIPSOID:
            t, nx, ny, nz = _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, jr, cull)
        elif kind == KIND_LUMEN:
            t, nx, ny, nz = _hit_lumen(ox, oy, oz, dx, dy, dz, P, jr)
        elif kind == KIND_STEP:
            t, nx, ny, nz = _hit_step(ox, oy, oz, dx, dy, dz, P, jr)
        elif kind == KIND_CAPSULE:
            t, nx, ny, nz = _hit_capsule(ox, oy, oz, dx, dy, dz, P, jr, cull)
        else:
            k = int(P[jr, 0])
            t, nx, ny, nz = pre_t[k, i], pre_n[k, i, 0], pre_n[k, i, 1], pre_n[k, i, 2]
        t_out[i] = t
        n_out[i, 0] = nx
        n_out[i, 1] = ny
        n_out[i, 2] = nz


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
                    t = _plane_t(ox, oy, oz, dx, dy, dz, P[jr, 0], P[jr, 1], P[jr, 2], P[jr, 3], P[jr, 4], P[jr, 5])
                    nx, ny, nz = -P[jr, 0], -P[jr, 1], -P[jr, 2]
                elif kind == KIND_ELLIPSOID:
                    t, nx, ny, nz = _hit_ellipsoid(ox, oy, oz, dx, dy, dz, P, jr, cull)
                elif kind == KIND_LUMEN:
                    t, nx, ny, nz = _hit_lumen(ox, oy, oz, dx, dy, dz, P, jr)
                elif kind == KIND_STEP:
                    t, nx, ny, nz = _hit_step(ox, oy, oz, dx, dy, dz, P, jr)
                elif kind == KIND_CAPSULE:
                    t, nx, ny, nz = _hit_capsule(ox, oy, oz, dx, dy, dz, P, jr, cull)
                else:
                    k = int(P[jr, 0])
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


@numba.njit(cache=True, error_model="numpy")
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
    """:func:`solid_noise` with the vectorised sine: X (N, 3) float32 -> (N,) float32."""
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


@numba.njit(cache=True, inline="always", error_model="numpy")
def _pattern_at(x, y, z, R, t, img, a0, da, b0, db):
    """Pattern intensity toward a camera-frame point, its distance to the projector and the unit
    vector from the point to the projector: (I, r, lx, ly, lz); I = 0 outside the pattern grid."""
    rows, cols = img.shape
    dx = x - t[0]
    dy = y - t[1]
    dz = z - t[2]
    r = math.sqrt(dx * dx + dy * dy + dz * dz)
    if r <= 0.0:
        return 0.0, r, 0.0, 0.0, 0.0
    lx, ly, lz = -dx / r, -dy / r, -dz / r
    px = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
    py = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
    pz = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
    if pz <= 0.0:
        return 0.0, r, lx, ly, lz
    col = (px / r - a0) / da
    row = (py / r - b0) / db
    if not (col >= 0.0 and col <= cols - 1 and row >= 0.0 and row <= rows - 1):
        return 0.0, r, lx, ly, lz
    c0 = min(int(col), cols - 2)
    r0 = min(int(row), rows - 2)
    fc = col - c0
    fr = row - r0
    v = ((img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc) * (1 - fr)
         + (img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc) * fr)
    return v, r, lx, ly, lz


# ====================================================================== render_pair passes
@numba.njit(cache=True, error_model="numpy")
def render_prepass(rays, t, nrm, w_on, kd_w, ph_w, am_w, pat_on, R, tp, img, a0, da, b0, db, ref_mm,
                   E, on_idx, w_film, depth):
    """First per-pixel pass: depth, the liquid-film noise field, the pattern irradiance (no shadows).

    rays (H, W, 3) float64 unit rays, t (H*W,) hit distances (inf: none), nrm (H*W, 3) normals.
    Writes depth (H*W,) float32 (NaN: none), w_film (H*W,) float32 noise (when ``w_on``), E (H*W,)
    float32 = I cos(inc) (ref/r)^2 where I > 1e-6 (else 0), and the indices of those pixels into
    on_idx. Returns (their count, the number of pixels that hit a surface).
    """
    H, W = rays.shape[0], rays.shape[1]
    xs = np.zeros(W, np.float32)
    ys = np.zeros(W, np.float32)
    zs = np.zeros(W, np.float32)
    buf = np.empty(W, np.float32)
    n_on = 0
    n_valid = 0
    for v in range(H):
        for u in range(W):
            i = v * W + u
            tt = t[i]
            if tt < _INF:
                n_valid += 1
                x = rays[v, u, 0] * tt
                y = rays[v, u, 1] * tt
                z = rays[v, u, 2] * tt
                depth[i] = z
                xs[u] = x
                ys[u] = y
                zs[u] = z
                E[i] = 0.0
                if pat_on:
                    I, r, lx, ly, lz = _pattern_at(x, y, z, R, tp, img, a0, da, b0, db)
                    if I > 1e-6:
                        cos_i = nrm[i, 0] * lx + nrm[i, 1] * ly + nrm[i, 2] * lz
                        if cos_i > 0.0:
                            E[i] = I * cos_i * (ref_mm / r) ** 2
                        on_idx[n_on] = i
                        n_on += 1
            else:
                depth[i] = np.nan
                E[i] = 0.0
                xs[u] = 0.0
                ys[u] = 0.0
                zs[u] = 0.0
        if w_on:
            _noise_block(xs, ys, zs, W, kd_w, ph_w, am_w, buf)
            for u in range(W):
                w_film[v * W + u] = buf[u]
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


@numba.njit(cache=True, error_model="numpy")
def render_shade(rays, t, nrm, prim, metal, E, tp, w_wet, thr_wet, wet_on, w_liq, thr_liq, liq_on,
                 tex_on, kd1, ph1, am1, kd2, ph2, am2, spec_on, spec_gain, lw, tissue, metal_rgb, vessel_rgb,
                 ref_mm, white_scale, snr, laser_scale, white_out, laser_out, bbox):
    """Second per-pixel pass: albedo (texture, vessels, metal), wet and liquid specular strengths,
    white-light radiance (3, H, W) and laser radiance (H, W), float32, zero where nothing is hit.

    White light comes from the tip: albedo cos / r^2 (relative to ``ref_mm``) plus a highlight
    cos^60 (the half vector is the eye direction); the laser: albedo at its wavelength (``lw``
    weighs the channels) times E plus a Blinn-Phong lobe ch^80 of the half vector to the projector.
    ``bbox`` gets (row0, row1, col0, col1) of the pixels with laser light (row0 > row1: none).
    """
    H, W = rays.shape[0], rays.shape[1]
    xs = np.zeros(W, np.float32)
    ys = np.zeros(W, np.float32)
    zs = np.zeros(W, np.float32)
    tn = np.zeros(W, np.float32)
    vn = np.zeros(W, np.float32)
    r0, r1, c0, c1 = H, -1, W, -1
    f01 = np.float32(0.10)
    f005 = np.float32(0.05)
    f008 = np.float32(0.08)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for v in range(H):
        if tex_on:
            for u in range(W):
                i = v * W + u
                tt = t[i]
                if tt < _INF:
                    xs[u] = rays[v, u, 0] * tt
                    ys[u] = rays[v, u, 1] * tt
                    zs[u] = rays[v, u, 2] * tt
                else:
                    xs[u] = 0.0
                    ys[u] = 0.0
                    zs[u] = 0.0
            _noise_block(xs, ys, zs, W, kd1, ph1, am1, tn)
            _noise_block(xs, ys, zs, W, kd2, ph2, am2, vn)
        for u in range(W):
            i = v * W + u
            tt = t[i]
            if not tt < _INF:
                white_out[0, v, u] = 0.0
                white_out[1, v, u] = 0.0
                white_out[2, v, u] = 0.0
                laser_out[v, u] = 0.0
                continue
            is_metal = metal[prim[i]]
            if is_metal:
                a_r, a_g, a_b = metal_rgb[0], metal_rgb[1], metal_rgb[2]
            else:
                a_r, a_g, a_b = tissue[0], tissue[1], tissue[2]
                if tex_on:
                    f = one + f01 * tn[u]
                    a_r, a_g, a_b = a_r * f, a_g * f, a_b * f
                    q = vn[u] / f005
                    ves = np.float32(math.exp(-(q * q)))
                    a_r = a_r * (one - ves * vessel_rgb[0])
                    a_g = a_g * (one - ves * vessel_rgb[1])
                    a_b = a_b * (one - ves * vessel_rgb[2])
            sw = zero
            sl = zero
            if spec_on:
                wet = zero
                if wet_on:
                    wet = min(max((w_wet[i] - thr_wet) / f008, zero), one)
                liq = zero
                if liq_on:
                    liq = min(max((w_liq[i] - thr_liq) / f008, zero), one)
                mf = one if is_metal else zero
                sw = np.float32(0.6) * wet + np.float32(0.35) * mf + np.float32(6.0) * liq
                sl = np.float32(2.5) * wet + np.float32(1.5) * mf + np.float32(25.0) * liq
            a_l = np.float32(a_r * lw[0] + a_g * lw[1] + a_b * lw[2])
            x = rays[v, u, 0] * tt
            y = rays[v, u, 1] * tt
            z = rays[v, u, 2] * tt
            r = math.sqrt(x * x + y * y + z * z)
            ex, ey, ez = -x / r, -y / r, -z / r
            nx, ny, nz = np.float64(nrm[i, 0]), np.float64(nrm[i, 1]), np.float64(nrm[i, 2])
            cos_w = nx * ex + ny * ey + nz * ez
            if cos_w < 0.0:
                cos_w = 0.0
            fall = (ref_mm / r) ** 2
            spec_w = 0.0
            if sw > 0.0 and cos_w > 0.0:
                c2 = cos_w * cos_w
                c4 = c2 * c2
                c8 = c4 * c4
                c16 = c8 * c8
                c32 = c16 * c16
                spec_w = spec_gain * sw * (c32 * c16 * c8 * c4)  # cos^60
            white_out[0, v, u] = np.float32(np.float32((a_r * cos_w + spec_w) * fall) * white_scale) * snr
            white_out[1, v, u] = np.float32(np.float32((a_g * cos_w + spec_w) * fall) * white_scale) * snr
            white_out[2, v, u] = np.float32(np.float32((a_b * cos_w + spec_w) * fall) * white_scale) * snr
            e_i = np.float64(E[i])
            lz = a_l * e_i
            if e_i > 0.0 and sl > 0.0:
                dx, dy, dz = tp[0] - x, tp[1] - y, tp[2] - z
                rp = math.sqrt(dx * dx + dy * dy + dz * dz)
                hx, hy, hz = dx / rp + ex, dy / rp + ey, dz / rp + ez
                hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                if hn > 1e-12:
                    ch = (nx * hx + ny * hy + nz * hz) / hn
                    if ch > 0.0:
                        c2 = ch * ch
                        c4 = c2 * c2
                        c8 = c4 * c4
                        c16 = c8 * c8
                        c32 = c16 * c16
                        c64 = c32 * c32
                        lz += spec_gain * sl * e_i * (c64 * c16)  # ch^80
            lv = np.float32(np.float32(lz) * laser_scale) * snr
            laser_out[v, u] = lv
            if lv > 0.0:
                if v < r0:
                    r0 = v
                if v > r1:
                    r1 = v
                if u < c0:
                    c0 = u
                if u > c1:
                    c1 = u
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
def blur_positions(sigma, levels, out, use):
    """np.interp(sigma, levels, arange(len(levels))) as float32 (levels increasing); use[k] is set
    when some pixel gives level k a positive weight (|pos - k| < 1)."""
    s = sigma.ravel()
    o = out.ravel()
    nl = levels.shape[0]
    for k in range(nl):
        use[k] = False
    for i in range(s.shape[0]):
        x = np.float64(s[i])
        if x <= levels[0]:
            p = 0.0
        elif x >= levels[nl - 1]:
            p = nl - 1.0
        else:
            k = 0
            while x >= levels[k + 1]:
                k += 1
            p = k + (x - levels[k]) / (levels[k + 1] - levels[k])
        p32 = np.float32(p)
        o[i] = p32
        k0 = min(int(math.floor(p32)), nl - 1)
        use[k0] = True
        if k0 + 1 < nl and p32 > k0:
            use[k0 + 1] = True


@numba.njit(cache=True, error_model="numpy")
def blend_levels(b0, b1, b2, b3, pos, out):
    """out = sum_k max(1 - |pos - k|, 0) * b_k (2D float32, k = 0..3, added in this order).

    A level that no pixel weighs may be passed as any other level's array (its terms are exact zeros).
    """
    H, W = out.shape
    zero = np.float32(0.0)
    one = np.float32(1.0)
    two = np.float32(2.0)
    three = np.float32(3.0)
    for v in range(H):
        for u in range(W):
            p = pos[v, u]
            acc = b0[v, u] * max(one - abs(p), zero)
            acc += b1[v, u] * max(one - abs(p - one), zero)
            acc += b2[v, u] * max(one - abs(p - two), zero)
            acc += b3[v, u] * max(one - abs(p - three), zero)
            out[v, u] = acc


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
def board_pass(rays, R, t, pat_on, PR, pt, img, a0, da, b0, db, ref_mm, xb, yb, depth, wl, E):
    """Board plane (X = R X_b + t, normal R[:, 2]) seen by every pixel ray (H, W, 3).

    Writes board coordinates xb, yb (H, W) float64 (NaN: not on the plane), depth (float32, NaN),
    the white-light factor wl = cos (ref/r)^2 (float32, 0 where not on the plane) and, when
    ``pat_on``, the pattern irradiance E (float32) of the projector (PR, pt) without shadows.
    """
    H, W = rays.shape[0], rays.shape[1]
    nx, ny, nz = R[0, 2], R[1, 2], R[2, 2]
    tn = t[0] * nx + t[1] * ny + t[2] * nz
    for v in range(H):
        for u in range(W):
            dx, dy, dz = rays[v, u, 0], rays[v, u, 1], rays[v, u, 2]
            nd = dx * nx + dy * ny + dz * nz
            tt = tn / nd if nd != 0.0 else np.nan
            if nd > 1e-9 and tt > 0:
                x, y, z = dx * tt, dy * tt, dz * tt
                qx, qy, qz = x - t[0], y - t[1], z - t[2]
                xb[v, u] = qx * R[0, 0] + qy * R[1, 0] + qz * R[2, 0]
                yb[v, u] = qx * R[0, 1] + qy * R[1, 1] + qz * R[2, 1]
                depth[v, u] = z
                r = math.sqrt(x * x + y * y + z * z)
                cos_w = min(nd, 1.0)
                wl[v, u] = cos_w * (ref_mm / r) ** 2
                if pat_on:
                    I, rp, lx, ly, lz = _pattern_at(x, y, z, PR, pt, img, a0, da, b0, db)
                    e = 0.0
                    cos_i = -(nx * lx + ny * ly + nz * lz)
                    if cos_i > 0.0 and rp > 0.0:
                        e = I * cos_i * (ref_mm / rp) ** 2
                    E[v, u] = e
            else:
                xb[v, u] = np.nan
                yb[v, u] = np.nan
                depth[v, u] = np.nan
                wl[v, u] = 0.0
                if pat_on:
                    E[v, u] = 0.0


@numba.njit(cache=True, inline="always", error_model="numpy")
def _grad(f, v, u, H, W):
    """np.gradient of a 2D array at (v, u) along rows and along columns (edge_order 1)."""
    if H < 2:
        gr = 0.0
    elif v == 0:
        gr = f[1, u] - f[0, u]
    elif v == H - 1:
        gr = f[H - 1, u] - f[H - 2, u]
    else:
        gr = (f[v + 1, u] - f[v - 1, u]) / 2.0
    if W < 2:
        gc = 0.0
    elif u == 0:
        gc = f[v, 1] - f[v, 0]
    elif u == W - 1:
        gc = f[v, W - 1] - f[v, W - 2]
    else:
        gc = (f[v, u + 1] - f[v, u - 1]) / 2.0
    return gr, gc


@numba.njit(cache=True, error_model="numpy")
def board_footprint(xb, yb, foot):
    """Pixel footprint on the board: max over xb, yb of the board-coordinate change across one pixel
    (np.hypot of the gradients); 1.0 where undefined. Returns the largest footprint where xb is finite."""
    H, W = xb.shape
    fmax = -np.inf
    for v in range(H):
        for u in range(W):
            a, b = _grad(xb, v, u, H, W)
            gx = math.hypot(a, b)
            a, b = _grad(yb, v, u, H, W)
            gy = math.hypot(a, b)
            if math.isnan(gx) or math.isnan(gy):
                f = 1.0
            else:
                f = max(gx, gy)
            foot[v, u] = f
            if math.isfinite(xb[v, u]) and f > fmax:
                fmax = f
    return fmax


@numba.njit(cache=True, inline="always", error_model="numpy")
def _bilinear_border(L, x, y, border):
    """Bilinear sample of a 2D float32 array at (x = column, y = row), texels outside = border."""
    h, w = L.shape
    x0f = math.floor(x)
    y0f = math.floor(y)
    fx = x - x0f
    fy = y - y0f
    if x0f < -1.0 or y0f < -1.0 or x0f > w or y0f > h:
        return border
    x0 = int(x0f)
    y0 = int(y0f)
    v00 = L[y0, x0] if (0 <= x0 < w and 0 <= y0 < h) else border
    v01 = L[y0, x0 + 1] if (0 <= x0 + 1 < w and 0 <= y0 < h) else border
    v10 = L[y0 + 1, x0] if (0 <= x0 < w and 0 <= y0 + 1 < h) else border
    v11 = L[y0 + 1, x0 + 1] if (0 <= x0 + 1 < w and 0 <= y0 + 1 < h) else border
    return (v00 * (1.0 - fx) + v01 * fx) * (1.0 - fy) + (v10 * (1.0 - fx) + v11 * fx) * fy


@numba.njit(cache=True, inline="always", error_model="numpy")
def _sample_mip(levels, x_mm, y_mm, foot_mm, margin_mm, tpm, border):
    """Trilinear mip-map sample of the board albedo at board coordinates (mm)."""
    nl = len(levels)
    lvl = math.log2(max(foot_mm * tpm, 1e-6))
    lvl = np.float32(min(max(lvl, 0.0), nl - 1.0))
    k0 = int(math.floor(lvl))
    acc = np.float32(0.0)
    bx = (x_mm + margin_mm) * tpm - 0.5
    by = (y_mm + margin_mm) * tpm - 0.5
    for k in range(max(k0, 0), min(k0 + 2, nl)):
        w = np.float32(1.0) - abs(lvl - np.float32(k))
        if w > 0.0:
            sc = 2.0 ** k
            mu = np.float32(bx / sc)
            mv = np.float32(by / sc)
            s = _bilinear_border(levels[k], np.float64(mu), np.float64(mv), np.float64(border))
            acc += min(w, np.float32(1.0)) * np.float32(s)
    return acc


@numba.njit(cache=True, error_model="numpy")
def sample_mip(levels, xb, yb, foot, margin_mm, tpm, border, out):
    """:func:`_sample_mip` on (N,) arrays."""
    for i in range(xb.shape[0]):
        out[i] = _sample_mip(levels, xb[i], yb[i], foot[i], margin_mm, tpm, border)


@numba.njit(cache=True, error_model="numpy")
def board_shade(levels, xb, yb, foot, margin_mm, tpm, lim, bw, bh, background, wl, E, pat_on, laser_scale,
                white_out, laser_out, mask, bbox):
    """Board albedo (mip-mapped texture on the card, ``background`` off it, 0 off the plane), white
    light wl * albedo and laser E * albedo * laser_scale (float32), and the squares-area mask.
    ``lim`` is the card's extent beyond [0, bw] x [0, bh] where the texture is sampled."""
    H, W = xb.shape
    r0, r1, c0, c1 = H, -1, W, -1
    for v in range(H):
        for u in range(W):
            x = xb[v, u]
            y = yb[v, u]
            if not math.isfinite(x):
                white_out[0, v, u] = 0.0
                if pat_on:
                    laser_out[v, u] = 0.0
                mask[v, u] = False
                continue
            if x > -lim and x < bw + lim and y > -lim and y < bh + lim:
                a = _sample_mip(levels, x, y, foot[v, u], margin_mm, tpm, background)
            else:
                a = np.float32(background)
            white_out[0, v, u] = wl[v, u] * a
            if pat_on:
                lv = E[v, u] * a * laser_scale
                laser_out[v, u] = lv
                if lv > 0.0:
                    if v < r0:
                        r0 = v
                    if v > r1:
                        r1 = v
                    if u < c0:
                        c0 = u
                    if u > c1:
                        c1 = u
            mask[v, u] = x >= 0.0 and x <= bw and y >= 0.0 and y <= bh
    bbox[0] = r0
    bbox[1] = r1
    bbox[2] = c0
    bbox[3] = c1
