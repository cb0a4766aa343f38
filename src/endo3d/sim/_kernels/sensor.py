"""The sensor: hash-based random numbers, defocus and blur positions, readout (gain, noise, levels) and
the laser's speckle.

Part of :mod:`endo3d.sim._kernels`; see it for the conventions.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from endo3d.sim._kernels.shade import _HALF_32, _QUARTER_32, _sin_reduced32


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
    return _sin_reduced32(q - np.floor(q + _HALF_32))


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


#: Pairs of normals drawn per block by the kernels that draw many (the scratch arrays' length).
_GAUSS_BLOCK = 4096


@numba.njit(cache=True, inline="always")
def _gauss_scratch(blk):
    """The scratch arrays of :func:`gauss_pairs` for ``blk`` pairs: U (float64), M (int64), T (float32)."""
    return np.empty(blk), np.empty(blk, np.int64), np.empty(blk, np.float32)


@numba.njit(cache=True, error_model="numpy")
def gauss_fill(seed, out):
    """out (flat float32) = standard normals of counters 0, 1, ... (two per counter)."""
    n = out.shape[0]
    blk = _GAUSS_BLOCK
    U, M, T = _gauss_scratch(blk)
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
    blk = _GAUSS_BLOCK
    U, M, T = _gauss_scratch(blk)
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
