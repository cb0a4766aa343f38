"""Built-in patterns: the endoscopic ruler's single line and a plain set of stripes.

Both are rendered from their stripe list by :func:`render_stripes`, so any pattern made of stripes
of constant alpha (coded ones included) is drawn the same way.
"""

from __future__ import annotations

import numpy as np

from endo3d.patterns.pattern import Pattern, Stripe

#: Grid of the built-in patterns: a stripe of the default width (sigma 1.2e-3) spans 3 columns per sigma.
DEFAULT_GRID = (1025, 4097)  # rows (beta), cols (alpha)


def render_stripes(stripes: tuple[Stripe, ...], alpha_range: tuple[float, float],
                   beta_range: tuple[float, float], shape: tuple[int, int] = DEFAULT_GRID,
                   end_softness: float = 0.01) -> np.ndarray:
    """Draw Gaussian-profile stripes on the direction-cosine grid.

    Parameters
    ----------
    stripes : tuple of Stripe
    alpha_range, beta_range : (float, float)
        Extents of the grid (pixel centres).
    shape : (rows, cols)
    end_softness : float
        Width in direction cosines of the smooth fall-off at the two ends of each stripe.

    Returns
    -------
    (rows, cols) float32 in [0, 1]
    """
    rows, cols = shape
    alpha = np.linspace(alpha_range[0], alpha_range[1], cols)
    beta = np.linspace(beta_range[0], beta_range[1], rows)
    img = np.zeros(shape, np.float64)
    for s in stripes:
        across = np.exp(-0.5 * ((alpha - s.alpha) / s.sigma_alpha) ** 2)
        along = 0.5 * (np.tanh((beta - s.beta_min) / end_softness) - np.tanh((beta - s.beta_max) / end_softness))
        img = np.maximum(img, along[:, None] * across[None, :])
    return (img / max(img.max(), 1e-12)).astype(np.float32)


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


BUILTIN = {"line": line_pattern, "stripes": stripes_pattern}


def builtin_pattern(name: str) -> Pattern:
    """A built-in pattern by name (``line`` or ``stripes``); ValueError naming the choices."""
    try:
        return BUILTIN[name]()
    except KeyError:
        raise ValueError(f"pattern: unknown built-in pattern {name!r}; choose one of {sorted(BUILTIN)}") from None
