"""Built-in patterns: the endoscopic ruler's single line and a plain set of stripes.

Both are rendered from their stripe list by :func:`render_stripes`, so any pattern made of stripes
of constant alpha (coded ones included) is drawn the same way.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from endo3d.patterns.pattern import Pattern, Stripe

#: Grid of the built-in patterns: a stripe of the default width (sigma 1.2e-3) spans 3 columns per sigma.
DEFAULT_GRID = (1025, 4097)  # rows (beta), cols (alpha)


def render_stripes(stripes: tuple[Stripe, ...], alpha_range: tuple[float, float],
                   beta_range: tuple[float, float], shape: tuple[int, int] = DEFAULT_GRID,
                   end_softness: float = 0.01, dash_softness: float = 0.0015, zero_order: float = 0.0,
                   zero_order_sigma: float = 0.004) -> np.ndarray:
    """Draw Gaussian-profile stripes on the direction-cosine grid.

    Parameters
    ----------
    stripes : tuple of Stripe
    alpha_range, beta_range : (float, float)
        Extents of the grid (pixel centres).
    shape : (rows, cols)
    end_softness : float
        Width in direction cosines of the smooth fall-off at the two ends of each stripe.
    dash_softness : float
        Width in direction cosines of the fall-off at the ends of each dash (dashed stripes).
    zero_order, zero_order_sigma : float
        Peak (relative to the stripes) and 1-sigma radius of the zero-order spot at alpha = beta = 0
        (0: none).

    Returns
    -------
    (rows, cols) float32 in [0, 1]
    """
    rows, cols = shape
    alpha = np.linspace(alpha_range[0], alpha_range[1], cols)
    beta = np.linspace(beta_range[0], beta_range[1], rows)
    img = np.zeros(shape, np.float64)
    for s in stripes:
        # only the columns within 7 sigma of the stripe (the rest of its profile is below 1e-10)
        c0 = int(np.searchsorted(alpha, s.alpha - 7 * s.sigma_alpha))
        c1 = int(np.searchsorted(alpha, s.alpha + 7 * s.sigma_alpha))
        if c1 <= c0:
            continue
        across = np.exp(-0.5 * ((alpha[c0:c1] - s.alpha) / s.sigma_alpha) ** 2)
        along = 0.5 * (np.tanh((beta - s.beta_min) / end_softness) - np.tanh((beta - s.beta_max) / end_softness))
        if s.dashed:
            # dashes with soft edges (a DOE's far field has no hard steps): half-lit at the nominal edge
            edge = 0.5 * s.duty * s.period - np.abs(s.dash_offset(beta))
            along = along * 0.5 * (1.0 + np.tanh(edge / dash_softness))
        img[:, c0:c1] = np.maximum(img[:, c0:c1], along[:, None] * across[None, :])
    img = img / max(img.max(), 1e-12)
    if zero_order > 0:
        # the undiffracted light of a binary-phase DOE: a spot on the optical axis
        r2 = (alpha[None, :] ** 2 + beta[:, None] ** 2) / zero_order_sigma ** 2
        img = np.maximum(img, zero_order * np.exp(-0.5 * r2))
    return img.astype(np.float32)


def line_pattern(alpha: float = 0.0, sigma_alpha: float = 1.2e-3, half_length: float = 0.55,
                 wavelength_nm: float = 650.0) -> Pattern:
    """The endoscopic ruler: one line of constant ``alpha`` (a plane for alpha = 0).

    Examples
    --------
    >>> p = line_pattern()
    >>> len(p.stripes), p.stripes[0].alpha
    (1, 0.0)
    """
    stripe = Stripe(0, float(alpha), -half_length, half_length, sigma_alpha, "continuous")
    a_range = (-0.8, 0.8)
    b_range = (-0.58, 0.58)
    img = render_stripes((stripe,), a_range, b_range)
    return Pattern("line", img, a_range, b_range, wavelength_nm, (stripe,))


def stripes_pattern(n: int = 11, spacing: float = 0.06, sigma_alpha: float = 1.2e-3,
                    half_length: float = 0.55, wavelength_nm: float = 650.0) -> Pattern:
    """A plain set of ``n`` equal stripes, symmetric about the centre (no code).

    Examples
    --------
    >>> p = stripes_pattern(5)
    >>> [round(s.alpha, 2) for s in p.stripes]
    [-0.12, -0.06, 0.0, 0.06, 0.12]
    """
    alphas = (np.arange(n) - (n - 1) / 2) * spacing
    stripes = tuple(Stripe(i, float(a), -half_length, half_length, sigma_alpha, "continuous")
                    for i, a in enumerate(alphas))
    a_range = (-0.8, 0.8)
    b_range = (-0.58, 0.58)
    img = render_stripes(stripes, a_range, b_range)
    return Pattern("stripes", img, a_range, b_range, wavelength_nm, stripes)


def _coded(name: str):
    def make() -> Pattern:
        from endo3d.patterns import coded

        return coded.debruijn_pattern() if name == "debruijn" else coded.direct_pattern()
    make.__name__ = f"{name}_pattern"
    return make


BUILTIN = {"line": line_pattern, "stripes": stripes_pattern, "debruijn": _coded("debruijn"),
           "direct": _coded("direct")}


@lru_cache(maxsize=None)
def builtin_pattern(name: str) -> Pattern:
    """A built-in pattern by name (``line``, ``stripes``, ``debruijn``, ``direct``); ValueError naming the choices.

    Patterns are immutable, so each is built once per process.
    """
    try:
        make = BUILTIN[name]
    except KeyError:
        raise ValueError(f"pattern: unknown built-in pattern {name!r}; choose one of {sorted(BUILTIN)}") from None
    return make()
