"""Theoretical depth and lateral error of a parallax (camera + projector) system.

This is the error model of the seed thesis, section 2.2.3 ("Theoretical Calculation of the
Error", equations 2.7 to 2.13). In an epipolar plane a point is at ``(x, z)``; the camera sees it
at angle ``alpha`` and the projector, at baseline ``d``, at angle ``beta``::

    x = z tan(alpha)            x = d - z tan(beta)                      (2.7)

so that ``z = d / (tan(alpha) + tan(beta))`` and, to first order (``delta`` is an error),

* ``|delta z / z| = |(delta tan(alpha) + delta tan(beta)) z / d|``      (2.8)
* ``|delta z / z| = |z delta tan(alpha) / d|`` if ``tan(beta)`` is exact (2.9)
* ``|delta z / z| = |delta tan(alpha) / (tan(alpha) + tan(beta))|``     (2.10)
* ``delta x = delta z tan(alpha) + z delta tan(alpha)``                  (2.11)

With a pixel error ``sigma_px`` and a focal length ``f`` in pixels,
``delta tan(alpha) = sigma / f``:

* ``|f d delta z / z^2| = sigma``, i.e. ``delta z = z^2 sigma / (f d)``  (2.12)
* ``delta x = delta z x_px / f + z sigma / f``                           (2.13)

Units: depths and baselines in mm, focal lengths and pixel quantities in pixels. All functions
broadcast numpy arrays and return a float for scalar inputs.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "depth_error_mm",
    "disparity_px",
    "extrapolation_factor",
    "lateral_error_mm",
    "relative_depth_error",
    "relative_depth_error_angles",
    "relative_depth_error_two_views",
]

FloatOrArray = float | NDArray[np.float64]


def _shown(a: NDArray[np.float64], bad: NDArray[np.bool_]) -> str:
    if a.ndim == 0:
        return repr(float(a))
    return f"{int(bad.sum())} bad value(s), e.g. {float(a[bad].flat[0])!r}"


def _positive(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    bad = ~(a > 0)
    if np.any(bad):
        raise ValueError(f"{name}: must be > 0, got {_shown(a, bad)}")
    return a


def _non_negative(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    bad = ~(a >= 0)
    if np.any(bad):
        raise ValueError(f"{name}: must be >= 0, got {_shown(a, bad)}")
    return a


def _finite(x: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(a)
    if np.any(bad):
        raise ValueError(f"{name}: must be finite, got {_shown(a, bad)}")
    return a


def _depth_inputs(depth_mm: ArrayLike, baseline_mm: ArrayLike, focal_px: ArrayLike,
                  sigma_px: ArrayLike) -> tuple[NDArray[np.float64], ...]:
    """The inputs of the depth errors, checked: depth, baseline and focal > 0, sigma >= 0."""
    return (_positive(depth_mm, "depth_mm"), _positive(baseline_mm, "baseline_mm"), _positive(focal_px, "focal_px"),
            _non_negative(sigma_px, "sigma_px"))


def _out(a: NDArray[np.float64]) -> FloatOrArray:
    return float(a) if a.ndim == 0 else a


def depth_error_mm(
    depth_mm: ArrayLike, baseline_mm: ArrayLike, focal_px: ArrayLike, sigma_px: ArrayLike
) -> FloatOrArray:
    """Absolute depth error, eq. 2.12 solved for ``delta z``: ``z^2 sigma / (f d)``.

    Parameters
    ----------
    depth_mm : float or array_like
        Working depth ``z``, mm, > 0.
    baseline_mm : float or array_like
        Camera-projector baseline ``d``, mm, > 0.
    focal_px : float or array_like
        Camera focal length ``f``, pixels, > 0.
    sigma_px : float or array_like
        Pixel localisation error ``sigma``, pixels, >= 0.

    Returns
    -------
    float or ndarray
        Depth error ``delta z``, mm, broadcast shape of the inputs.

    Raises
    ------
    ValueError
        If depth, baseline or focal is not > 0, or sigma is not >= 0.

    Examples
    --------
    >>> round(depth_error_mm(30.0, 5.0, 1000.0, 0.1), 12)
    0.018
    """
    z, d, f, s = _depth_inputs(depth_mm, baseline_mm, focal_px, sigma_px)
    return _out(z * z * s / (f * d))


def relative_depth_error(
    depth_mm: ArrayLike, baseline_mm: ArrayLike, focal_px: ArrayLike, sigma_px: ArrayLike
) -> FloatOrArray:
    """Relative depth error, eq. 2.9 with ``delta tan(alpha) = sigma / f``: ``z sigma / (f d)``.

    Parameters
    ----------
    depth_mm, baseline_mm, focal_px, sigma_px : float or array_like
        ``z`` (mm), ``d`` (mm), ``f`` (pixels) and ``sigma`` (pixels), as for
        :func:`depth_error_mm`.

    Returns
    -------
    float or ndarray
        ``|delta z / z|``, dimensionless.

    Raises
    ------
    ValueError
        If depth, baseline or focal is not > 0, or sigma is not >= 0.

    Examples
    --------
    >>> round(relative_depth_error(30.0, 5.0, 1000.0, 0.1), 12)
    0.0006
    """
    z, d, f, s = _depth_inputs(depth_mm, baseline_mm, focal_px, sigma_px)
    return _out(z * s / (f * d))


def relative_depth_error_angles(
    tan_alpha: ArrayLike, tan_beta: ArrayLike, focal_px: ArrayLike, sigma_px: ArrayLike
) -> FloatOrArray:
    """Relative depth error from the viewing angles, eq. 2.10.

    ``|delta z / z| = (sigma / f) / (tan(alpha) + tan(beta))``, where
    ``tan(alpha) + tan(beta) = d / z``.

    Parameters
    ----------
    tan_alpha : float or array_like
        Tangent of the camera viewing angle (from its optical axis, towards the projector).
    tan_beta : float or array_like
        Tangent of the projector angle (from its axis, towards the camera).
    focal_px : float or array_like
        Focal length ``f``, pixels, > 0.
    sigma_px : float or array_like
        Pixel error ``sigma``, pixels, >= 0.

    Returns
    -------
    float or ndarray
        ``|delta z / z|``, dimensionless.

    Raises
    ------
    ValueError
        If ``tan_alpha + tan_beta`` (which equals ``d / z``) is not > 0, focal is not > 0 or
        sigma is not >= 0.

    Examples
    --------
    >>> round(relative_depth_error_angles(0.1, 5.0 / 30.0 - 0.1, 1000.0, 0.1), 12)
    0.0006
    """
    ta = _finite(tan_alpha, "tan_alpha")
    tb = _finite(tan_beta, "tan_beta")
    total = _positive(ta + tb, "tan_alpha + tan_beta")
    f = _positive(focal_px, "focal_px")
    s = _non_negative(sigma_px, "sigma_px")
    return _out((s / f) / total)


def relative_depth_error_two_views(
    depth_mm: ArrayLike, baseline_mm: ArrayLike, dtan_alpha: ArrayLike, dtan_beta: ArrayLike
) -> FloatOrArray:
    """Relative depth error when both angles are uncertain, eq. 2.8.

    ``|delta z / z| = |(dtan_alpha + dtan_beta) z / d|``.

    Parameters
    ----------
    depth_mm : float or array_like
        Working depth ``z``, mm, > 0.
    baseline_mm : float or array_like
        Baseline ``d``, mm, > 0.
    dtan_alpha : float or array_like
        Error on ``tan(alpha)`` (camera), dimensionless (``sigma / f`` for a pixel error).
    dtan_beta : float or array_like
        Error on ``tan(beta)`` (projector or second camera), dimensionless.

    Returns
    -------
    float or ndarray
        ``|delta z / z|``, dimensionless.

    Raises
    ------
    ValueError
        If depth or baseline is not > 0, or an angle error is not finite.

    Examples
    --------
    >>> round(relative_depth_error_two_views(30.0, 5.0, 1e-4, 1e-4), 12)
    0.0012
    """
    z = _positive(depth_mm, "depth_mm")
    d = _positive(baseline_mm, "baseline_mm")
    da = _finite(dtan_alpha, "dtan_alpha")
    db = _finite(dtan_beta, "dtan_beta")
    return _out(np.abs((da + db) * z / d))


def lateral_error_mm(
    depth_mm: ArrayLike,
    baseline_mm: ArrayLike,
    focal_px: ArrayLike,
    sigma_px: ArrayLike,
    x_px: ArrayLike,
) -> FloatOrArray:
    """Lateral error, eq. 2.13: ``delta z |x_px| / f + z sigma / f``, ``delta z`` from eq. 2.12.

    Parameters
    ----------
    depth_mm, baseline_mm, focal_px, sigma_px : float or array_like
        ``z`` (mm), ``d`` (mm), ``f`` (pixels) and ``sigma`` (pixels), as for
        :func:`depth_error_mm`.
    x_px : float or array_like
        Pixel offset of the point from the principal point (along the baseline), pixels.

    Returns
    -------
    float or ndarray
        Lateral error ``delta x``, mm. Smallest at the image centre.

    Raises
    ------
    ValueError
        If depth, baseline or focal is not > 0, sigma is not >= 0 or x_px is not finite.

    Examples
    --------
    >>> round(lateral_error_mm(30.0, 5.0, 1000.0, 0.1, 0.0), 12)
    0.003
    >>> round(lateral_error_mm(30.0, 5.0, 1000.0, 0.1, -500.0), 12)
    0.012
    """
    dz = np.asarray(depth_error_mm(depth_mm, baseline_mm, focal_px, sigma_px))
    z = np.asarray(depth_mm, dtype=np.float64)
    f = np.asarray(focal_px, dtype=np.float64)
    s = np.asarray(sigma_px, dtype=np.float64)
    x = _finite(x_px, "x_px")
    return _out(dz * np.abs(x) / f + z * s / f)


def disparity_px(depth_mm: ArrayLike, baseline_mm: ArrayLike, focal_px: ArrayLike) -> FloatOrArray:
    """Parallax disparity of a point at depth ``z``: ``f d / z`` pixels.

    Parameters
    ----------
    depth_mm : float or array_like
        Depth ``z``, mm, > 0.
    baseline_mm : float or array_like
        Baseline ``d``, mm, > 0.
    focal_px : float or array_like
        Focal length ``f``, pixels, > 0.

    Returns
    -------
    float or ndarray
        Disparity, pixels.

    Raises
    ------
    ValueError
        If an argument is not > 0.

    Examples
    --------
    >>> round(disparity_px(30.0, 5.0, 1000.0), 9)
    166.666666667
    """
    z = _positive(depth_mm, "depth_mm")
    d = _positive(baseline_mm, "baseline_mm")
    f = _positive(focal_px, "focal_px")
    return _out(f * d / z)


def extrapolation_factor(depth_mm: ArrayLike, depth_range_mm: tuple[float, float]) -> FloatOrArray:
    """How much a calibrated light-surface model's error grows beyond the depths it was fitted on.

    A light surface (plane or cone) fitted to board points spread over ``[z0, z1]`` is a regression
    of its position on depth: its prediction error at depth ``z`` grows as
    ``sqrt(1 + (z - zm)^2 / var_z)`` with ``zm`` the mean and ``var_z = (z1 - z0)^2 / 12`` the variance
    of depths spread evenly over the range. The calibration's held-out RMS is measured within the
    range; the factor is 1 there and, beyond it, that growth relative to its value at the range's
    ends: ``sqrt((1 + 12 (z - zm)^2 / (z1 - z0)^2) / 4)``, continuous at ``z0`` and ``z1`` and
    about ``sqrt(3) |z - zm| / (z1 - z0)`` far out. NaN for non-finite depths.

    Parameters
    ----------
    depth_mm : float or array_like, mm
    depth_range_mm : (z0, z1), the calibrated depth range, z0 < z1

    Returns
    -------
    float or ndarray, >= 1

    Examples
    --------
    >>> [round(float(extrapolation_factor(z, (20.0, 40.0))), 3) for z in (15.0, 20.0, 30.0, 40.0, 60.0)]
    [1.392, 1.0, 1.0, 1.0, 2.646]
    """
    z0, z1 = float(depth_range_mm[0]), float(depth_range_mm[1])
    if not z1 > z0:
        raise ValueError(f"depth_range_mm: must be (z0, z1) with z0 < z1, got {depth_range_mm}")
    z = np.asarray(depth_mm, dtype=np.float64)
    d = (z - 0.5 * (z0 + z1)) / (z1 - z0)
    with np.errstate(invalid="ignore"):
        g = np.where((z >= z0) & (z <= z1), 1.0, np.sqrt((1.0 + 12.0 * d * d) / 4.0))
    g = np.where(np.isfinite(z), g, np.nan)
    return _out(g)
