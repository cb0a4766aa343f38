"""Ray casting: the scene's primitives as rows of one parameter table (their kinds and named columns), the
entry of a ray into each kind, the first surface along every ray (:func:`cast_scene`) and bumpy walls.

Part of :mod:`endo3d.sim._kernels`; see it for the conventions.
"""

from __future__ import annotations

import math

import numba
import numpy as np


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
def _radial_quadratic(ox, oy, oz, dx, dy, dz, ax, ay, az, px, py, pz, radius):
    """``A t^2 + 2 B t + C = 0`` where the ray o + t d is ``radius`` from the axis through p along
    the unit a: (A, B, B^2 - A C)."""
    qx, qy, qz = ox - px, oy - py, oz - pz
    qa = qx * ax + qy * ay + qz * az
    qx, qy, qz = qx - qa * ax, qy - qa * ay, qz - qa * az
    da = dx * ax + dy * ay + dz * az
    ux, uy, uz = dx - da * ax, dy - da * ay, dz - da * az
    A = ux * ux + uy * uy + uz * uz
    B = ux * qx + uy * qy + uz * qz
    C = qx * qx + qy * qy + qz * qz - radius * radius
    return A, B, B * B - A * C


@numba.njit(cache=True, inline="always", error_model="numpy")
def _hit_lumen(ox, oy, oz, dx, dy, dz, ax, ay, az, px, py, pz, radius):
    """Entry into the tissue outside a cylinder: unit axis a through p, radius."""
    A, B, disc = _radial_quadratic(ox, oy, oz, dx, dy, dz, ax, ay, az, px, py, pz, radius)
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
    A, B, disc = _radial_quadratic(ox, oy, oz, dx, dy, dz, ax, ay, az, p0x, p0y, p0z, rad)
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
