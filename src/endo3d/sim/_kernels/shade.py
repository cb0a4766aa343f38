"""Shading: the pattern's light on the scene, the noise of the tissue's texture, shadows, and the fused
per-pixel pass that shades the white light and the laser (:func:`render_shade`).

Part of :mod:`endo3d.sim._kernels`; see it for the conventions.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba
import numpy as np

from endo3d.sim._kernels.cast import _INF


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
def _sin_reduced32(q):
    """sin(2 pi q) of float32 turns q in [-1/2, 1/2]: folded onto [-1/4, 1/4], then the odd
    Taylor polynomial to x^11 in float32 (shared by :func:`_sin32` and the Gaussian pairs'
    ``_sin_turns32``)."""
    aq = abs(q)
    if aq > _QUARTER_32:
        q = (_HALF_32 - aq) if q > 0 else (aq - _HALF_32)
    z = q * _TWO_PI_32
    z2 = z * z
    return z * (_ONE_32 + z2 * (_S3 + z2 * (_S5 + z2 * (_S7 + z2 * (_S9 + z2 * _S11)))))


@numba.njit(cache=True, inline="always", error_model="numpy")
def _sin32(x):
    """sin of a float32, vectorisable: exact range reduction in float64, odd Taylor polynomial to x^11
    on [-pi/2, pi/2] in float32 (error < 4e-7)."""
    q64 = np.float64(x) * _INV_2PI
    return _sin_reduced32(np.float32(q64 - np.floor(q64 + 0.5)))  # turns, in [-1/2, 1/2]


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


@numba.njit(cache=True, inline="always")
def _zero_rows3(W):
    """Three float32 rows of W zeros: a row's x, y, z (the shading passes' per-row scratch)."""
    return np.zeros(W, np.float32), np.zeros(W, np.float32), np.zeros(W, np.float32)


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
    xs, ys, zs = _zero_rows3(W)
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


@numba.njit(cache=True, inline="always")
def _store_box(bbox, r0, r1, c0, c1):
    """bbox[:] = (r0, r1, c0, c1): the lit box a shading pass hands to the optics."""
    bbox[0] = r0
    bbox[1] = r1
    bbox[2] = c0
    bbox[3] = c1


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
    xs, ys, zs = _zero_rows3(W)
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
    _store_box(bbox, r0, r1, c0, c1)
