"""Coded stripe patterns a binary-phase DOE can project: spatial-neighbourhood (De Bruijn) and direct.

A binary-phase DOE has a centrosymmetric far field, I(alpha, beta) = I(-alpha, -beta), with a bright
zero order on the axis. Both patterns are therefore built as mirror pairs: a stripe at ``alpha`` with
dashes centred at ``phase + n * period`` has its twin at ``-alpha`` with dashes at ``-phase - n * period``;
the stripe through the centre (if any) is its own twin and has a gap, not a dash, at beta = 0, where
the zero order falls.

Symbols are carried by the dashes: a period (three values) and a duty cycle (three values), nine
symbols in all. Read along the stripe in the projector's direction cosine ``beta`` (see
:mod:`endo3d.decode`), they do not change with depth or tilt.

**De Bruijn (spatial neighbourhood)**. Dashed lines alternate with continuous ones (which are easy
to segment and carry the density). The dashed lines' symbols follow a walk in the graph of symbols
that differ in *both* period and duty (a Hamming distance of 2 between successive dashed lines),
using every pair of symbols at most once (an Euler trail): so the ordered window of two successive
dashed lines, read left to right, is unique over the whole pattern, including on the mirrored half
(where it reads reversed). A line is identified from its own symbol and the next dashed line's; a
continuous line from the dashed lines on each side.

**Direct**. Every stripe is dashed, and its code (period, duty and phase of the dashes) differs from
the code of every other stripe that can appear at the same image position over the working depth
range: along an epipolar line, a stripe moves by at most ``baseline * (1/z_min - 1/z_max)`` in
alpha between the nearest and the farthest depth, so only the stripes within that band compete, and
the code is chosen (greedily, stripe by stripe from the centre out) to keep them far apart. The
hypotheses it relies on: the camera-projector baseline is at most ``max_baseline_mm``; the tissue lies
between ``depth_range_mm``; a fragment is long enough to show about two dash periods.
"""

from __future__ import annotations

from itertools import product

import numpy as np

from endo3d.patterns.builtin import render_stripes
from endo3d.patterns.pattern import Pattern, Stripe

#: Dash periods (direction cosines along the stripe) and duty cycles of the nine symbols.
PERIODS = (0.032, 0.046, 0.066)
DUTIES = (0.3, 0.5, 0.7)
SYMBOLS = tuple(product(range(len(PERIODS)), range(len(DUTIES))))  # (period index, duty index)

_A_RANGE = (-0.8, 0.8)
_B_RANGE = (-0.58, 0.58)


def symbol_name(sym: tuple[int, int]) -> str:
    """Readable name of a symbol, e.g. ``"P1D0"`` (period index 1, duty index 0)."""
    return f"P{sym[0]}D{sym[1]}"


def hamming(a: tuple[int, int], b: tuple[int, int]) -> int:
    """Number of attributes (period, duty) in which two symbols differ (0, 1 or 2)."""
    return int(a[0] != b[0]) + int(a[1] != b[1])


def euler_trail(start: tuple[int, int] = (0, 0)) -> list[tuple[int, int]]:
    """Symbols s_0..s_m: successive ones differ in both attributes, each unordered pair used once.

    The graph of symbols with an edge between symbols of Hamming distance 2 is 4-regular and
    connected, so an Euler circuit (Hierholzer's algorithm, deterministic) uses all its 18 edges.

    Examples
    --------
    >>> t = euler_trail()
    >>> len(t), all(hamming(a, b) == 2 for a, b in zip(t, t[1:]))
    (19, True)
    >>> len({frozenset(p) for p in zip(t, t[1:])})
    18
    """
    adj = {s: sorted(o for o in SYMBOLS if hamming(s, o) == 2) for s in SYMBOLS}
    used: set[frozenset] = set()
    stack = [start]
    out: list[tuple[int, int]] = []
    while stack:
        v = stack[-1]
        nxt = next((w for w in adj[v] if frozenset((v, w)) not in used), None)
        if nxt is None:
            out.append(stack.pop())
        else:
            used.add(frozenset((v, nxt)))
            stack.append(nxt)
    return out[::-1]


def _dashed(i: int, alpha: float, sym: tuple[int, int], phase_share: float, sigma_alpha: float,
            half_length: float) -> Stripe:
    period = PERIODS[sym[0]]
    duty = DUTIES[sym[1]]
    return Stripe(i, float(alpha), -half_length, half_length, sigma_alpha, symbol_name(sym), period=period,
                  duty=duty, phase=float(phase_share * period))


def debruijn_pattern(n_half: int = 36, spacing: float = 0.02, sigma_alpha: float = 1.2e-3,
                     half_length: float = 0.55, wavelength_nm: float = 650.0, zero_order: float = 2.5) -> Pattern:
    """Spatial-neighbourhood coding: continuous lines alternating with De Bruijn-coded dashed lines.

    Lines sit at ``alpha = j * spacing`` for j = -n_half..n_half; even j are dashed (symbol
    ``s_|j|/2`` of :func:`euler_trail`), odd j continuous. Every dashed line has a gap at beta = 0
    (its dashes are centred at +-period/2, +-3 period/2, ...), so it is its own mirror image and the
    central line does not cross the zero order.

    Examples
    --------
    >>> p = debruijn_pattern()
    >>> len(p.stripes), sum(s.dashed for s in p.stripes)
    (73, 37)
    >>> check_centrosymmetric(p)
    True
    """
    if n_half % 2:
        raise ValueError("n_half: must be even (the outermost lines are dashed)")
    trail = euler_trail()
    if n_half // 2 >= len(trail):
        raise ValueError(f"n_half: at most {2 * (len(trail) - 1)} (the symbol graph has {len(trail) - 1} pairs)")
    stripes = []
    for i, j in enumerate(range(-n_half, n_half + 1)):
        a = j * spacing
        if j % 2 == 0:
            stripes.append(_dashed(i, a, trail[abs(j) // 2], 0.5, sigma_alpha, half_length))
        else:
            stripes.append(Stripe(i, float(a), -half_length, half_length, sigma_alpha, "continuous"))
    img = render_stripes(tuple(stripes), _A_RANGE, _B_RANGE, zero_order=zero_order)
    return Pattern("debruijn", img, _A_RANGE, _B_RANGE, wavelength_nm, tuple(stripes))


def competing_band(max_baseline_mm: float, depth_range_mm: tuple[float, float], margin: float = 1.15) -> float:
    """Largest shift in alpha of a stripe along an epipolar line over the working depth range."""
    z0, z1 = depth_range_mm
    return float(margin * max_baseline_mm * (1.0 / z0 - 1.0 / z1))


def code_distance(a: Stripe, b: Stripe, window: float | None = None, step: float = 0.001) -> float:
    """Smallest share of a window along the stripes where ``a`` and ``b`` differ (lit vs dark).

    The window (direction cosines, default two of the longest dash periods) slides over the common
    extent; a decoder that reads at least one window of a fragment tells the two apart by this share.

    Examples
    --------
    >>> s = Stripe(0, 0.0, -0.5, 0.5, 1e-3, "d", period=0.05, duty=0.5, phase=0.0)
    >>> t = Stripe(1, 0.1, -0.5, 0.5, 1e-3, "d", period=0.05, duty=0.5, phase=0.025)
    >>> round(code_distance(s, t), 2)
    1.0
    """
    window = window if window is not None else 2 * max(PERIODS)
    lo, hi = max(a.beta_min, b.beta_min), min(a.beta_max, b.beta_max)
    beta = np.arange(lo, hi, step)
    diff = (a.lit(beta) != b.lit(beta)).astype(np.float64)
    n = max(int(round(window / step)), 1)
    if diff.size <= n:
        return float(diff.mean()) if diff.size else 0.0
    c = np.r_[0.0, np.cumsum(diff)]
    return float(((c[n:] - c[:-n]) / n)[:: max(n // 8, 1)].min())


def direct_pattern(n_half: int = 18, spacing: float = 0.04, sigma_alpha: float = 1.2e-3, half_length: float = 0.55,
                   max_baseline_mm: float = 6.0, depth_range_mm: tuple[float, float] = (15.0, 60.0),
                   wavelength_nm: float = 650.0, zero_order: float = 2.5) -> Pattern:
    """Direct coding: every stripe dashed, its code unique among the stripes that can compete with it.

    Stripes at ``alpha = k * spacing``, k = -n_half..n_half. From the centre out, each stripe k > 0
    takes the code (symbol and phase of a quarter period step) that maximises the smallest
    :func:`code_distance` to every stripe already placed within the competing band (its mirror twin
    at -k included); the central stripe has a gap at beta = 0 (the zero order).

    Examples
    --------
    >>> p = direct_pattern()
    >>> len(p.stripes), all(s.dashed for s in p.stripes), check_centrosymmetric(p)
    (37, True, True)
    >>> direct_code_margin(p, 6.0, (15.0, 60.0)) >= 0.25
    True
    """
    band = competing_band(max_baseline_mm, depth_range_mm)
    if band >= 2 * n_half * spacing:
        raise ValueError("depth_range_mm: the competing band covers the whole pattern; narrow the range")
    # stripes placed so far, both signs (a stripe at -k is the mirror image of the one at +k)
    placed = [_dashed(0, 0.0, SYMBOLS[0], 0.5, sigma_alpha, half_length)]
    chosen: dict[int, Stripe] = {0: placed[0]}
    choices = [(sym, ph) for sym in SYMBOLS for ph in (0.0, 0.25, 0.5, 0.75)]
    for k in range(1, n_half + 1):
        a = k * spacing
        rivals = [s for s in placed if abs(s.alpha - a) <= band + 1e-9]
        best, best_d = None, -1.0
        for sym, ph in choices:
            cand = _dashed(0, a, sym, ph, sigma_alpha, half_length)
            rv = rivals + ([_mirror(cand)] if 2 * a <= band + 1e-9 else [])
            d = min((code_distance(cand, r) for r in rv), default=1.0)
            if d > best_d + 1e-9:
                best, best_d = cand, d
        assert best is not None
        chosen[k] = best
        placed += [best, _mirror(best)]
    stripes = []
    for i, k in enumerate(range(-n_half, n_half + 1)):
        s = chosen[abs(k)] if k >= 0 else _mirror(chosen[-k])
        stripes.append(Stripe(i, s.alpha, s.beta_min, s.beta_max, s.sigma_alpha, s.code, s.period, s.duty, s.phase))
    img = render_stripes(tuple(stripes), _A_RANGE, _B_RANGE, zero_order=zero_order)
    return Pattern("direct", img, _A_RANGE, _B_RANGE, wavelength_nm, tuple(stripes))


def _mirror(s: Stripe) -> Stripe:
    return Stripe(s.id, -s.alpha, -s.beta_max, -s.beta_min, s.sigma_alpha, s.code, s.period, s.duty, -s.phase)


def direct_code_margin(pattern: Pattern, max_baseline_mm: float, depth_range_mm: tuple[float, float]) -> float:
    """Smallest code distance between two stripes of ``pattern`` that can compete (see direct_pattern)."""
    band = competing_band(max_baseline_mm, depth_range_mm)
    st = pattern.stripes
    d = 1.0
    for i, a in enumerate(st):
        for b in st[i + 1:]:
            if abs(a.alpha - b.alpha) <= band + 1e-9:
                d = min(d, code_distance(a, b))
    return d


def check_centrosymmetric(pattern: Pattern, tol: float = 1e-3) -> bool:
    """True when the pattern image equals itself turned by 180 degrees (a binary-phase DOE's far field)."""
    a0, a1 = pattern.alpha_range
    b0, b1 = pattern.beta_range
    if abs(a0 + a1) > 1e-9 or abs(b0 + b1) > 1e-9:
        return False
    img = pattern.image
    return bool(np.max(np.abs(img - img[::-1, ::-1])) <= tol)

#: The 3D endoscope's default pattern (see docs/patterns.md for the comparison behind the choice).
DEFAULT_3D_PATTERN = "direct"
