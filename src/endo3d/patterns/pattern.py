"""The projected pattern: an intensity image on a direction-cosine grid (the far field of a DOE).

A ray of the projector leaves in direction (alpha, beta, sqrt(1 - alpha^2 - beta^2)) of the projector
frame. The pattern image has columns <-> alpha and rows <-> beta, uniformly spaced, with the extents
giving the direction cosines of the first and last pixel *centres*. A stripe of constant alpha is a
cone around the projector's x axis (a plane when alpha = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Stripe:
    """One stripe of a pattern: a band of constant direction cosine ``alpha``.

    Parameters
    ----------
    id : int
        Identity of the stripe, unique in its pattern (what decoding recovers).
    alpha : float
        Direction cosine of the stripe centre line.
    beta_min, beta_max : float
        Extent of the stripe along its length, direction cosines.
    sigma_alpha : float
        1-sigma half width of the stripe's Gaussian cross profile, direction-cosine units.
    code : str
        Free-form symbol carried by the stripe ("continuous", or a coded pattern's symbol).
    period : float
        Dash period along the stripe, direction cosines (0: a continuous stripe).
    duty : float
        Share of each period that is lit, in (0, 1] (1: continuous).
    phase : float
        Direction cosine ``beta`` of the centre of one dash (dashes at ``phase + n * period``).
    """

    id: int
    alpha: float
    beta_min: float
    beta_max: float
    sigma_alpha: float
    code: str = "continuous"
    period: float = 0.0
    duty: float = 1.0
    phase: float = 0.0

    def __post_init__(self) -> None:
        if self.period < 0 or not (0.0 < self.duty <= 1.0):
            raise ValueError(f"stripe {self.id}: period must be >= 0 and duty in (0, 1], got "
                             f"period={self.period}, duty={self.duty}")

    @property
    def dashed(self) -> bool:
        """True for a dashed stripe (a period and a duty below 1)."""
        return self.period > 0 and self.duty < 1.0

    def lit(self, beta: np.ndarray) -> np.ndarray:
        """Whether the stripe is lit (bool, same shape) at direction cosines ``beta`` along it.

        Examples
        --------
        >>> s = Stripe(0, 0.1, -0.5, 0.5, 1e-3, "d", period=0.1, duty=0.5, phase=0.0)
        >>> s.lit(np.array([0.0, 0.03, 0.05, 0.08, 0.1, 0.6])).tolist()
        [True, False, False, True, True, False]
        """
        beta = np.asarray(beta, dtype=np.float64)
        inside = (beta >= self.beta_min) & (beta <= self.beta_max)
        if not self.dashed:
            return inside
        return inside & (np.abs(self.dash_offset(beta)) < 0.5 * self.duty * self.period)

    def dash_offset(self, beta: np.ndarray) -> np.ndarray:
        """Signed distance (direction cosines) from ``beta`` to the nearest dash centre."""
        beta = np.asarray(beta, dtype=np.float64)
        if not self.dashed:
            return np.zeros_like(beta)
        return (beta - self.phase + 0.5 * self.period) % self.period - 0.5 * self.period


@dataclass(frozen=True, eq=False)
class Pattern:
    """A pattern on the direction-cosine grid of the projector frame.

    Parameters
    ----------
    name : str
    image : (rows, cols) float32 array in [0, 1]
        Relative radiant intensity I(alpha, beta); columns <-> alpha, rows <-> beta.
    alpha_range, beta_range : (float, float)
        Direction cosines of the first and the last column (row) centres.
    wavelength_nm : float
        Laser wavelength the pattern is designed for.
    stripes : tuple of Stripe
        The stripes, in increasing alpha.

    Examples
    --------
    >>> img = np.zeros((3, 5), np.float32); img[:, 2] = 1.0
    >>> p = Pattern("t", img, (-0.2, 0.2), (-0.1, 0.1), 650.0, ())
    >>> p.sample(np.array([0.0, 0.05]), np.array([0.0, 0.0])).round(3).tolist()
    [1.0, 0.5]
    """

    name: str
    image: np.ndarray
    alpha_range: tuple[float, float]
    beta_range: tuple[float, float]
    wavelength_nm: float
    stripes: tuple[Stripe, ...] = field(default=())

    def __post_init__(self) -> None:
        img = np.asarray(self.image, dtype=np.float32)
        if img.ndim != 2 or min(img.shape) < 2:
            raise ValueError(f"image: must be a 2D array of at least 2x2, got shape {img.shape}")
        if not np.all(np.isfinite(img)) or img.min() < 0:
            raise ValueError("image: intensities must be finite and non-negative")
        a0, a1 = map(float, self.alpha_range)
        b0, b1 = map(float, self.beta_range)
        if not (-1 < a0 < a1 < 1):
            raise ValueError(f"alpha_range: must satisfy -1 < min < max < 1, got {self.alpha_range}")
        if not (-1 < b0 < b1 < 1):
            raise ValueError(f"beta_range: must satisfy -1 < min < max < 1, got {self.beta_range}")
        if max(abs(a0), abs(a1)) ** 2 + max(abs(b0), abs(b1)) ** 2 >= 1.0:
            raise ValueError("alpha_range, beta_range: the grid corners must satisfy alpha^2 + beta^2 < 1")
        if not (200.0 <= float(self.wavelength_nm) <= 2000.0):
            raise ValueError(f"wavelength_nm: must be within 200-2000 nm, got {self.wavelength_nm}")
        ids = [s.id for s in self.stripes]
        if len(set(ids)) != len(ids):
            raise ValueError("stripes: stripe ids must be unique")
        img.setflags(write=False)
        object.__setattr__(self, "image", img)
        object.__setattr__(self, "alpha_range", (a0, a1))
        object.__setattr__(self, "beta_range", (b0, b1))
        object.__setattr__(self, "wavelength_nm", float(self.wavelength_nm))
        object.__setattr__(self, "stripes", tuple(self.stripes))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the pattern image."""
        return self.image.shape  # type: ignore[return-value]

    @property
    def dalpha(self) -> float:
        """Direction-cosine step between two columns."""
        return (self.alpha_range[1] - self.alpha_range[0]) / (self.shape[1] - 1)

    @property
    def dbeta(self) -> float:
        """Direction-cosine step between two rows."""
        return (self.beta_range[1] - self.beta_range[0]) / (self.shape[0] - 1)

    def colrow_from_dircos(self, alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (col, row) of direction cosines, pixel-centre convention."""
        col = (np.asarray(alpha, dtype=np.float64) - self.alpha_range[0]) / self.dalpha
        row = (np.asarray(beta, dtype=np.float64) - self.beta_range[0]) / self.dbeta
        return col, row

    def dircos_from_colrow(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Direction cosines (alpha, beta) of fractional pattern pixel positions."""
        return (self.alpha_range[0] + np.asarray(col, dtype=np.float64) * self.dalpha,
                self.beta_range[0] + np.asarray(row, dtype=np.float64) * self.dbeta)

    def sample(self, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Bilinear intensity at direction cosines (any matching shapes); 0 outside the grid or NaN."""
        alpha = np.asarray(alpha, dtype=np.float64)
        beta = np.asarray(beta, dtype=np.float64)
        col, row = self.colrow_from_dircos(alpha, beta)
        rows, cols = self.shape
        inside = (col >= 0) & (col <= cols - 1) & (row >= 0) & (row <= rows - 1)
        col = np.where(inside, col, 0.0)
        row = np.where(inside, row, 0.0)
        c0 = np.minimum(col.astype(np.int64), cols - 2)
        r0 = np.minimum(row.astype(np.int64), rows - 2)
        fc = (col - c0).astype(np.float32)
        fr = (row - r0).astype(np.float32)
        img = self.image
        top = img[r0, c0] * (1 - fc) + img[r0, c0 + 1] * fc
        bot = img[r0 + 1, c0] * (1 - fc) + img[r0 + 1, c0 + 1] * fc
        out = top * (1 - fr) + bot * fr
        return np.where(inside, out, np.float32(0.0))

    def stripe(self, stripe_id: int) -> Stripe:
        """The stripe with this id (KeyError when absent)."""
        for s in self.stripes:
            if s.id == stripe_id:
                return s
        raise KeyError(f"pattern {self.name!r} has no stripe {stripe_id}")
