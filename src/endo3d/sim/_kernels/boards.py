"""Calibration boards: the board's pixels and their footprints on its texture (mip levels), and their
shading under the white light and the pattern.

Part of :mod:`endo3d.sim._kernels`; see it for the conventions.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from endo3d.sim._kernels.shade import _grow_box, _store_box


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
    _store_box(bbox, r0, r1, c0, c1)
