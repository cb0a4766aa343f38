"""Numerics shared by the Numba kernels of several stages, each tested against NumPy (``tests/test_numerics.py``).

Plain definitions and what each one is equal to:

* :func:`exp_inplace`, :func:`log_inplace`: ``np.exp``, ``np.log`` within 2 ulp, in loops that
  vectorise (numba without SVML calls the scalar libm functions);
* :func:`py_mod`: numpy's ``%`` (the floored remainder), bit for bit;
* :func:`pairwise_sum`: ``np.sum`` of a slice, bit for bit (numpy's pairwise order);
* :func:`select`, :func:`median`, :func:`finite_median`, :func:`percentile`: ``np.partition``,
  ``np.median``, ``np.median`` of the finite values, ``np.percentile`` (linear), bit for bit;
* :func:`interp_increasing`: ``np.interp`` on increasing ``x``, bit for bit;
* :func:`block_extrema`: the running maximum and minimum over blocks of ``size`` (van Herk),
  equal to ``max``/``min`` over each window;
* :func:`uidx`: an index as unsigned, so that numba drops its negative-index wraparound.

Bit-for-bit equality with NumPy is what lets a kernel that uses them reproduce a NumPy reference
exactly (:mod:`endo3d.decode.reference`).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@numba.njit(cache=True, inline="always")
def uidx(i):
    """``i`` (>= 0) as an unsigned index: no negative-index wraparound where it indexes."""
    return np.uint64(i)


@intrinsic
def _fma(typingctx, x, y, z):
    """x * y + z with a single rounding (LLVM's fma intrinsic: one instruction where the CPU has it)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType()] * 3)
        fn = builder.module.declare_intrinsic("llvm.fma.f64", fnty=fnty)
        return builder.call(fn, [context.cast(builder, a, t, types.float64)
                                 for a, t in zip(args, signature.args)])

    return sig, codegen


@intrinsic
def _bits(typingctx, x):
    """The IEEE bits of a float64, as an int64 (a bit cast, no conversion)."""
    sig = types.int64(types.float64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return sig, codegen


@intrinsic
def _from_bits(typingctx, b):
    """The float64 whose IEEE bits are the int64 ``b`` (a bit cast, no conversion)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


# exp and log in loops that vectorise (see exp_inplace, log_inplace)
_LN2_HI = 6.93147180369123816490e-01  # ln 2 in its 32 leading bits (k * _LN2_HI is exact)
_LN2_LO = 1.90821492927058770002e-10  # ln 2 - _LN2_HI
_INV_LN2 = 1.4426950408889634
_ROUND = 6755399441055744.0  # 1.5 * 2**52: x + _ROUND rounds x to an integer held in the low bits
_ROUND_BITS = 0x4338000000000000  # the bits of _ROUND
_MANTISSA = 0x000FFFFFFFFFFFFF
_ONE_BITS = 0x3FF0000000000000  # exponent bits of [1, 2)
_HALF_BITS = 0x3FE0000000000000  # exponent bits of [1/2, 1)
_SQRT2_MANTISSA = 0x6A09E667F3BCD  # mantissa bits of sqrt(2)
_E = tuple(1.0 / math.factorial(k) for k in range(14))  # exp's Taylor coefficients


@numba.njit(cache=True, error_model="numpy", nogil=True)
def exp_inplace(a):
    """a[:] = exp(a), within 2 ulp of the correctly rounded value, in a loop that vectorises.

    Numba without SVML calls the scalar libm exp, and numpy's SIMD exp needs AVX-512 (elsewhere it
    is libm's too): on the decoder's ~1e5 soft-step arguments either costs ~1 ms on an AVX2 CPU,
    this ~0.6 ms. exp(x) = 2^k exp(r), k = round(x / ln 2), |r| <= ln(2) / 2 (Cody-Waite: ln 2 in
    two parts), exp(r) by its Taylor polynomial of degree 13 (truncation < 1e-17) evaluated by
    Estrin's scheme with fused multiply-adds, 2^k from its bits. Arrays with a value outside
    [-708, 709] (or NaN) go through math.exp throughout, which handles overflow, underflow to the
    subnormals and NaN.
    """
    n = a.shape[0]
    ok = True
    for i in range(n):
        ok &= abs(a[i]) <= 708.0  # False for NaN
    if not ok:
        for i in range(n):
            a[i] = math.exp(a[i])
        return
    c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11, c12, c13 = _E
    for i in range(n):
        x = a[i]
        kf = _fma(x, _INV_LN2, _ROUND)
        k = kf - _ROUND
        r = _fma(-k, _LN2_LO, _fma(-k, _LN2_HI, x))
        r2 = r * r
        r4 = r2 * r2
        q0 = _fma(r2, _fma(r, c3, c2), _fma(r, c1, c0))
        q1 = _fma(r2, _fma(r, c7, c6), _fma(r, c5, c4))
        q2 = _fma(r2, _fma(r, c11, c10), _fma(r, c9, c8))
        p = _fma(r4 * r4, _fma(r4, _fma(r, c13, c12), q2), _fma(r4, q1, q0))
        a[i] = p * _from_bits((_bits(kf) - _ROUND_BITS + 1023) << 52)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def log_inplace(a):
    """a[:] = log(a), within 2 ulp of the correctly rounded value, in a loop that vectorises (see
    :func:`exp_inplace` for why).

    log(y) = e ln 2 + log(m), y = m 2^e with m in [sqrt(1/2), sqrt(2)) from the bits;
    log(m) = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, by its series to s^21 (truncation
    < 1e-17). Arrays with a value that is not a positive normal number (0, negative, subnormal,
    inf, NaN) go through math.log throughout.
    """
    n = a.shape[0]
    ok = True
    for i in range(n):
        y = a[i]
        ok &= (y >= 2.2250738585072014e-308) & (y <= 1.7976931348623157e308)
    if not ok:
        for i in range(n):
            a[i] = math.log(a[i])
        return
    for i in range(n):
        b = _bits(a[i])
        mant = b & _MANTISSA
        big = mant > _SQRT2_MANTISSA
        m = _from_bits(mant | (_HALF_BITS if big else _ONE_BITS))
        # the exponent as a float through the bits of _ROUND (AVX2 has no int64 -> float64)
        e = _from_bits(_ROUND_BITS + (b >> 52) - 1023 + (1 if big else 0)) - _ROUND
        s = (m - 1.0) / (m + 1.0)
        z = s * s
        z2 = z * z
        z4 = z2 * z2
        # sum_k 2 z^k / (2k + 3) for k = 0..9, by Estrin's scheme
        b0 = _fma(z2, _fma(z, 2.0 / 9.0, 2.0 / 7.0), _fma(z, 2.0 / 5.0, 2.0 / 3.0))
        b1 = _fma(z2, _fma(z, 2.0 / 17.0, 2.0 / 15.0), _fma(z, 2.0 / 13.0, 2.0 / 11.0))
        p = _fma(z4 * z4, _fma(z, 2.0 / 21.0, 2.0 / 19.0), _fma(z4, b1, b0))
        a[i] = _fma(e, _LN2_HI, _fma(s * z, p, _fma(e, _LN2_LO, 2.0 * s)))


@numba.njit(cache=True, error_model="numpy", nogil=True)
def py_mod(x, p):
    """``x % p`` with numpy's (Python's) rounding, for ``p > 0``: the floored remainder, exact as
    fmod plus one rounding for negative ``x``, at a fraction of fmod's cost (and vectorisable).

    ``x - n p`` for the floored quotient ``n`` is either exact (``x >= 0``) or the single rounding
    of ``fmod(x, p) + p``; a fused multiply-add gives it. The rounded quotient ``floor(x / p)`` is
    off by at most one, which the sign and size of the remainder tell (a remainder that rounds up
    to ``p`` is right when one quotient more would make it negative).
    """
    n = np.floor(x / p)
    r = _fma(-n, p, x)
    r_less = _fma(-(n - 1.0), p, x)
    r_more = _fma(-(n + 1.0), p, x)
    if r < 0.0:
        return r_less
    return r_more if (r >= p) & (r_more >= 0.0) else r


@numba.njit(cache=True, nogil=True)
def _block_sum(a, lo, n):
    """Sum of ``a[lo:lo + n]``, n <= 128, as numpy adds a block: 8 accumulators (below 8 values,
    one after the other)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = lo + 8
    end8 = lo + n - n % 8
    while i < end8:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < lo + n:
        res += a[i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def pairwise_sum(a, lo, n):
    """Sum of ``a[lo:lo + n]`` as numpy adds a contiguous row: blocks of up to 128 values
    (:func:`_block_sum`), a longer run split in two (the first half a multiple of 8) and the
    halves' sums added. numpy's recursion is unrolled here into a stack (numba cannot cache
    recursive functions)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    # post-order walk: phase 0 = split, 1 = left half summed, 2 = both halves summed
    st_lo = np.empty(64, np.int64)
    st_n = np.empty(64, np.int64)
    st_phase = np.zeros(64, np.int64)
    st_left = np.empty(64)
    st_lo[0], st_n[0], st_phase[0] = lo, n, 0
    top = 1
    total = 0.0
    while top > 0:
        k = top - 1
        lo_k, n_k = st_lo[k], st_n[k]
        n2 = n_k // 2
        n2 -= n2 % 8
        if n_k > 128 and st_phase[k] < 2:
            st_lo[top] = lo_k if st_phase[k] == 0 else lo_k + n2
            st_n[top] = n2 if st_phase[k] == 0 else n_k - n2
            st_phase[top] = 0
            top += 1
            continue
        val = _block_sum(a, lo_k, n_k) if n_k <= 128 else st_left[k] + total
        top -= 1
        if top == 0:
            return val
        p = top - 1
        if st_phase[p] == 0:
            st_left[p] = val
        else:
            total = val  # the right half of the parent, consumed at once
        st_phase[p] += 1
    return total


@numba.njit(cache=True, error_model="numpy", nogil=True)
def interp_increasing(x, nx, xp, fp, n, out):
    """``out[:nx] = np.interp(x[:nx], xp[:n], fp[:n])`` for increasing ``xp`` and ``x``, with
    numpy's formula and its handling of exact nodes and of NaN (one merge pass instead of a binary
    search per value)."""
    if n == 1:
        for q in range(nx):
            out[q] = fp[0]
        return
    a = 0
    for q in range(nx):
        xv = x[q]
        if xv != xv:
            out[q] = xv
        elif xv < xp[0]:
            out[q] = fp[0]
        elif xv >= xp[n - 1]:
            out[q] = fp[n - 1]  # x > xp[-1] gives the right value, x == xp[-1] the last one: both
        else:
            if xp[a] > xv:  # x not increasing after all: search from the start
                a = 0
            while xp[a + 1] <= xv:  # the interval xp[a] <= x < xp[a + 1]
                a += 1
            if xp[a] == xv:
                out[q] = fp[a]
            else:
                slope = (fp[a + 1] - fp[a]) / (xp[a + 1] - xp[a])
                y = slope * (xv - xp[a]) + fp[a]
                if y != y:  # NaN one way: numpy tries the other
                    y = slope * (xv - xp[a + 1]) + fp[a + 1]
                    if y != y and fp[a] == fp[a + 1]:
                        y = fp[a]
                out[q] = y


@numba.njit(cache=True, nogil=True)
def select(x, n, k):
    """Reorder ``x[:n]`` (no NaN) so that ``x[k]`` is its k-th smallest value, with none larger
    before it and none smaller after it; returns it (quickselect, median-of-three pivots)."""
    lo, hi = 0, n - 1
    while hi > lo:
        mid = (lo + hi) >> 1
        if x[mid] < x[lo]:
            x[mid], x[lo] = x[lo], x[mid]
        if x[hi] < x[lo]:
            x[hi], x[lo] = x[lo], x[hi]
        if x[hi] < x[mid]:
            x[hi], x[mid] = x[mid], x[hi]
        pivot = x[mid]
        i, j = lo, hi
        while i <= j:
            while x[i] < pivot:
                i += 1
            while x[j] > pivot:
                j -= 1
            if i <= j:
                x[i], x[j] = x[j], x[i]
                i += 1
                j -= 1
        # x[lo..j] <= pivot <= x[i..hi], and x[j + 1..i - 1] == pivot
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return x[k]


@numba.njit(cache=True, nogil=True)
def median(buf, n):
    """``np.median(buf[:n])`` (no NaN; ``buf`` reordered): the middle value, or the mean of the two
    middle ones for even n."""
    h = n // 2
    upper = select(buf, n, h)
    if n % 2:
        return upper
    lower = buf[0]
    for i in range(1, h):
        lower = max(lower, buf[i])
    return (lower + upper) / 2.0


@numba.njit(cache=True, nogil=True)
def finite_median(buf, n):
    """Median of the finite values of ``buf[:n]`` (reordered in place), NaN if there are none."""
    k = 0
    for i in range(n):
        if np.isfinite(buf[i]):
            buf[k] = buf[i]
            k += 1
    if k == 0:
        return np.nan
    return median(buf, k)


@numba.njit(cache=True, error_model="numpy", nogil=True)
def percentile(buf, n, q):
    """``np.percentile(buf[:n], q)`` (linear method; no NaN; ``buf`` reordered), ``q`` in [0, 100]."""
    if n == 1:
        return buf[0]
    virtual = (n - 1) * (q / 100.0)
    i = int(np.floor(virtual))
    if i >= n - 1:
        return select(buf, n, n - 1)
    a = select(buf, n, i)
    b = buf[i + 1]
    for k in range(i + 2, n):
        b = min(b, buf[k])
    gamma = virtual - i
    diff = b - a
    if gamma >= 0.5:
        return b - diff * (1.0 - gamma)
    return a + diff * gamma


# ------------------------------------------------------------------------------------------------
# geometry
# ------------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True, inline="always")
def block_extrema(x, n, size, hi, lo, tail_hi, tail_lo):
    """Van Herk's running extrema of ``x[:n]`` over blocks of ``size`` values, written into the
    (>= n) buffers: ``hi[i]``, ``lo[i]`` the max and min from the start of i's block to i;
    ``tail_hi[i]``, ``tail_lo[i]`` from i to the end of its block (or of ``x``). A window of
    ``size`` values starting at s spans at most two blocks, so its max is
    ``max(tail_hi[s], hi[s + size - 1])`` (its min likewise): O(1) per window, whatever its size.
    The block boundaries are counted, not found by a remainder per value (an integer division by
    a size known only at run time is tens of cycles)."""
    k = 0  # i's place in its block
    for i in range(n):
        if k == 0:
            hi[i] = x[i]
            lo[i] = x[i]
        else:
            hi[i] = max(hi[i - 1], x[i])
            lo[i] = min(lo[i - 1], x[i])
        k += 1
        if k == size:
            k = 0
    t_hi = -np.inf
    t_lo = np.inf
    end = (n - 1) // size * size - 1  # the last value of the block before i's (-1: none)
    for i in range(n - 1, -1, -1):
        if i == n - 1 or i == end:
            t_hi = x[i]
            t_lo = x[i]
            if i == end:
                end -= size
        else:
            t_hi = max(t_hi, x[i])
            t_lo = min(t_lo, x[i])
        tail_hi[i] = t_hi
        tail_lo[i] = t_lo
