"""Laser line detector of the endoscopic ruler: one sub-pixel centre per image row.

The pattern frame holds one laser line that crosses every image row once (``axis="rows"``; the
transposed case is ``axis="cols"``). The detector works in three steps, all in compiled kernels
(:mod:`endo3d.detect._kernels`, single-threaded), never on the whole frame at full resolution
(about 1.5 ms for an HD frame on one core; less with ``search_range``):

1. **Laser signal.** Per pixel, the laser amplitude is unmixed from the channels: the pixel is
   modelled as ``a * c + b * (1, 1, 1)`` (laser colour ``c``, from the calibration's ``weights``,
   plus grey light), and ``a`` is kept. White light (ambient leak, specular highlights, which are
   near-grey) drops out; a red, green or near-infrared laser is handled the same way (a laser whose
   colour is itself near grey gets no grey suppression, see :func:`signal_coefficients`).
2. **Coarse pass.** Every ``coarse_step``-th pair of rows, binned 2 x 2, is scanned for its
   strongest *ridge* (value minus the larger of the values 2 bins to each side), which a line
   scores and a wide blob does not. The threshold follows the frame: the pixel noise, and the
   clutter (the strongest ridges each row holds away from its best one: texture, edges, a JPEG's
   blocks), which the line's track must clear (``min_clutter_ratio``) over ``min_track_px``
   scan lines; so a frame without the laser (white light, a board photo, noise) gives "no laser
   line found". Each image row then searches a window of +-``window_px`` around the coarse
   peaks of the track in the coarse rows above and below it.
3. **Fine pass.** In that band only, row by row: smoothing along the line (a Gaussian of
   ``smooth_along_px`` along the scan axis, against speckle), a local linear baseline (against
   ambient light and shading), the peak and its SNR, then the tests that make a row's point
   trustworthy or say why not (:data:`REASONS`): width (blobs wider than ``max_width_factor``
   times the line are rejected, not averaged in), saturation (a clipped peak is located by a
   Gaussian fit to its unclipped flanks, or the middle of its plateau, whatever the method; a
   clipped blob beside the line spoils the baseline and rejects the row), colour (the light the
   peak adds must be of the laser's colour: not grey, not a colour contrast of the tissue such as a
   vessel), a competing peak, and the line being in the row itself (not only in the rows the
   smoothing reaches: the edge of an occluder). Then the sub-pixel centre by the chosen method.
4. **Along the line.** Peaks much weaker than the line around them are dropped (texture found
   where the line is hidden), points far from the median of their neighbours are flagged
   (reason 5), and the uncertainty of each centre is measured (see ``LineDetection.sigma_px``).

Methods (``LineDetectOptions.method``):

* ``"steger"``: Steger's curvilinear line detector: gradient and Hessian of the signal smoothed at
  ``steger_sigma_px`` across and ``smooth_along_px`` along the line, normal from the eigenvector of
  the most negative eigenvalue, sub-pixel point ``p + t n`` with ``t = -(n . grad) / (n^T H n)``
  where ``|t n| <= 0.5`` px, intersected with the row; then one Newton step on the continuous
  Gaussian interpolant of the row to remove the Taylor step's O(t^3) bias;
* ``"gaussian"``: 3-point Gaussian fit (parabola on the log of the peak and its two neighbours);
* ``"parabolic"``: 3-point parabola;
* ``"cog"`` (the default): centre of gravity over +-``cog_half_px`` around the centre (fractional
  edge pixels, iterated), after the baseline is removed.

Examples
--------
A synthetic red line at u = 40.3 on a dim reddish background:

>>> import numpy as np
>>> H, W = 64, 96
>>> u = np.arange(W)
>>> prof = 180.0 * np.exp(-0.5 * ((u - 40.3) / 1.5) ** 2)
>>> img = np.zeros((H, W, 3), np.float32) + np.array([12.0, 8.0, 7.0], np.float32)
>>> img[..., 0] += prof
>>> det = detect_line(np.round(img).astype(np.uint8), laser_weights_from_wavelength(650.0))
>>> bool(det.found), int(det.valid().sum()) > 50
(True, True)
>>> bool(abs(np.nanmedian(det.uv[:, 0]) - 40.3) < 0.05)
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from endo3d.detect import _kernels as _k

METHODS = ("steger", "gaussian", "parabolic", "cog")
AXES = ("rows", "cols")

#: Reason codes of :class:`LineDetection`.
REASONS = {
    0: "ok",
    1: "no peak (no line in this row: occluded, out of the pattern, too dark)",
    2: "saturated blob or too wide for the line (a liquid reflection: a blob, not a line)",
    3: "not laser-coloured (a white, near-grey specular highlight, or a colour contrast of the tissue)",
    4: "low SNR (a peak, but below min_peak_snr, or much weaker than the line around it)",
    5: "ambiguous (two peaks of similar strength, the line on an edge, or inconsistent with the "
       "neighbouring rows)",
}

_FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))

# Uncertainty model (see LineDetection.sigma_px and _kernels.finish): per method, the gain on the
# raw-row scatter term, calibrated on the simulator's HD frames with and without speckle (so that
# RMS(error / sigma_px) is ~1 there; benchmarks/bench_line.py reports it; on the 960 x 540 device
# and on white noise alone sigma_px comes out up to ~1.5 times too large, on the safe side), a
# floor for what no term sees (rendering, sampling), and the half-window (rows) over which the
# scatter is measured along the line.
_SIGMA_GAIN = {"steger": 1.25, "gaussian": 1.37, "parabolic": 1.35, "cog": 1.55}
_SIGMA_FLOOR_PX = 0.012
_SPECKLE_ROWS = 40
_SCATTER_HALF_ROWS = 40  # half-window of the smooth trace the realised scatter is measured against


def clutter_level(second: np.ndarray, quantile: float = 0.9) -> float:
    """The frame's clutter (signal units): a high quantile of each coarse row's strongest ridge
    away from its best one (``second``, (n,), -inf, -3e38 or NaN where a row has none).

    In a row the line crosses, the best ridge is the line and the others are what the frame holds
    besides it; in a row it does not cross, the best is clutter too and the second best is close to
    it. Either way the second-best ridges sample how strong the strongest ridge of a row without
    the laser is, so a row's best ridge is the line only when it stands well above them. On white
    noise of sigma s per pixel (2 x 2 bins, a 960 px row) the 0.9 quantile is about 1.7 s: below
    the detector's SNR threshold, which then decides; on a textured photograph or a JPEG's blocks
    it is what decides.

    Examples
    --------
    >>> clutter_level(np.array([1.0, 2.0, np.nan, 3.0, -np.inf, 4.0, 5.0]), 0.5)
    3.0
    >>> clutter_level(np.full(3, -np.inf))
    0.0
    """
    x = np.asarray(second, dtype=np.float64)
    x = x[np.isfinite(x) & (x > -1e30)]  # the kernels mark "none" by -3e38 (they run with fastmath)
    if x.size == 0:
        return 0.0
    k = int(round(quantile * (x.size - 1)))  # the nearest rank (a partition, not a sort: per frame)
    return float(max(np.partition(x, k)[k], 0.0))


def coarse_track(v: np.ndarray, u: np.ndarray, ok: np.ndarray, max_span: float, min_extent: float,
                 seed: np.ndarray | None = None, max_skip: int = 2) -> np.ndarray:
    """The coarse peaks (n,) that belong to a track of the line: ``ok`` without the stray ones.

    Consecutive accepted coarse rows (at most ``max_skip`` rejected rows between them) are linked
    when their peaks ``u`` are at most ``max_span`` px apart; a chain of links is a track. A track
    is kept when its ``seed`` peaks (default: all of them) span at least ``min_extent`` scan lines
    (rows ``v``). A laser line is a curve across many scan lines; a bump of texture, a speck or a
    JPEG block that passes the thresholds is not. With seeds (the peaks that stand clear of the
    frame's clutter) this is a hysteresis: the faint stretches of a line stay, linked to its clear
    ones, while a frame whose peaks are all faint keeps none. (The detector runs the same rule
    compiled, :func:`endo3d.detect._kernels.coarse_track`.)

    Examples
    --------
    >>> v = np.arange(8) * 8
    >>> u = np.array([100.0, 101, 103, 300, 104, 106, 500, 108])
    >>> coarse_track(v, u, np.ones(8, bool), 24.0, 16.0).astype(int).tolist()
    [1, 1, 1, 0, 1, 1, 0, 1]
    >>> coarse_track(v, u, np.array([1, 1, 0, 0, 0, 0, 1, 0], bool), 24.0, 16.0).any()
    np.False_
    >>> seed = np.array([0, 0, 0, 0, 1, 1, 0, 1], bool)  # a faint start, linked to clear peaks
    >>> coarse_track(v, u, np.ones(8, bool), 24.0, 16.0, seed).astype(int).tolist()
    [1, 1, 1, 0, 1, 1, 0, 1]
    """
    idx = np.nonzero(ok)[0]
    out = np.zeros(ok.shape, bool)
    if idx.size < 2:
        return out
    seed = ok if seed is None else (seed & ok)
    # each accepted peak links to the next accepted one that agrees with it, within reach: the
    # reach is 1 + max_skip rows, so a stray peak between two of the line's does not cut the track
    n = idx.size
    nxt = np.full(n, -1)
    for k in range(1, max_skip + 2):
        a, b = np.arange(n - k), np.arange(k, n)
        link = (idx[b] - idx[a] <= 1 + max_skip) & (np.abs(u[idx[b]] - u[idx[a]]) <= max_span) & (nxt[a] < 0)
        nxt[a[link]] = b[link]
    # tracks: follow the links (each peak has at most one successor; a peak with several
    # predecessors joins their tracks)
    track = np.arange(n)
    for k in range(n - 1, -1, -1):
        if nxt[k] >= 0:
            track[k] = track[nxt[k]]
    s = seed[idx]
    first = np.full(n, np.iinfo(np.int64).max)
    last = np.full(n, np.iinfo(np.int64).min)
    np.minimum.at(first, track[s], v[idx][s])
    np.maximum.at(last, track[s], v[idx][s])
    has_seed = first[track] <= last[track]
    keep = has_seed & (np.where(has_seed, last[track] - first[track], -1) >= min_extent)
    out[idx[keep]] = True
    return out


@lru_cache(maxsize=8)
def _savgol_taps(window: int) -> np.ndarray:
    """Savitzky-Golay smoothing taps (local quadratic) of an odd window, computed once."""
    from scipy.signal import savgol_coeffs

    return savgol_coeffs(window, 2)


def realised_scatter_px(u: np.ndarray, ok: np.ndarray, half: int = _SCATTER_HALF_ROWS,
                        rows: int = _SPECKLE_ROWS) -> np.ndarray:
    """Local RMS scatter (M,) px of the centres ``u`` (M,) about a smooth trace of the line.

    The detector's own sigma reads the speckle's correlation off the raw rows at short lags; where the
    error is correlated over longer stretches (motion blur smears the grain along the line, strong
    speckle at low signal), that model underestimates. The scatter of the centres about a local
    quadratic trace over +-``half`` rows (Savitzky-Golay) measures those errors directly, averaged
    over +-``rows`` and corrected for the trace's three degrees of freedom; it is a floor for sigma.
    A shape that bends faster than the window also shows up as scatter: there, the floor is
    conservative. Rows that are not ``ok`` get 0.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> u = 100 + 0.01 * np.arange(400.0) + rng.normal(0, 0.3, 400)
    >>> float(np.median(realised_scatter_px(u, np.ones(400, bool)))).__round__(1)
    0.3
    """
    from scipy.ndimage import convolve1d

    M = u.shape[0]
    out = np.zeros(M)
    ok = ok & np.isfinite(u)
    n = int(ok.sum())
    w = 2 * half + 1
    if n < w:
        return out
    idx = np.arange(M, dtype=np.float64)
    uf = np.interp(idx, idx[ok], u[ok])
    r = np.where(ok, u - convolve1d(uf, _savgol_taps(w), mode="nearest"), 0.0)
    # robust clip at 4 sigmas (a quantile is cheaper than the median of |r| and as robust here)
    r2 = np.minimum(r * r, (4.0 * 1.4826 * np.partition(np.abs(r[ok]), n // 2)[n // 2]) ** 2 + 1e-12)
    c2 = np.r_[0.0, np.cumsum(r2)]
    cn = np.r_[0.0, np.cumsum(ok.astype(np.float64))]
    a = np.clip(np.arange(M) - rows, 0, M)
    b = np.clip(np.arange(M) + rows + 1, 0, M)
    var = (c2[b] - c2[a]) / np.maximum(cn[b] - cn[a], 1.0)
    out[ok] = np.sqrt(var[ok] / (1.0 - 3.0 / w))
    return out


@dataclass(frozen=True)
class LineDetectOptions:
    """Settings of :func:`detect_line`; the defaults suit the HD endoscope (1920 x 1080).

    Parameters
    ----------
    method : {"steger", "gaussian", "parabolic", "cog"}
        Sub-pixel estimator (see the module docstring).
    axis : {"rows", "cols"}
        ``"rows"``: the line crosses each image row once (scan along u); ``"cols"``: each column.
    line_sigma_px : float
        Expected 1-sigma half-width of the line's profile across it, px. Sets the baseline
        distance, the width test, the COG window and (unless given) Steger's scale.
    smooth_along_px : float
        Sigma (px) of the Gaussian smoothing along the line before peak finding (0: none).
    min_peak_snr : float
        A peak must stand this many sigmas of the per-pixel noise of the signal above the local
        baseline (per pixel, not of the smoothed signal: the smoothing averages the noise, not the
        clutter of the tissue's texture and vessels).
    min_rel_peak : float
        A peak weaker than this share of the mean peak of the line within +-40 rows is not the line
        (reason 4): a texture bump found where the line itself is hidden (0: no such test).
    min_clutter_ratio : float
        The line's coarse track must stand this many times above the frame's clutter (see
        :attr:`LineDetection.clutter`) over ``min_track_px`` at least; its fainter stretches are
        kept where they continue such a track (a hysteresis, see :func:`coarse_track`). So the
        threshold follows what the frame holds besides the line (texture, edges, JPEG blocks), not
        only its pixel noise, and a frame without the laser yields no line (0: no such test).
    clutter_quantile : float
        The clutter is this quantile, over the coarse rows, of each row's strongest ridge away from
        its best one.
    min_track_px : float
        Coarse peaks count only as part of a track: accepted coarse rows (up to two missing
        between) whose peaks agree, holding a run of consecutive clear peaks that spans at least
        this many scan lines (0: one clear peak is enough). An isolated bump, or a chessboard's
        corners one above the other, is not a line.
    max_width_factor : float
        A peak wider (FWHM) than this many times the line's FWHM is a blob (reason 2).
    saturation_level : float or None
        Raw value at which a channel counts as clipped; None: 250 for uint8, 64250 for uint16,
        no clipping for float images.
    purity : float
        Strength of the grey suppression in [0, 1] (0: the plain weighted sum of the channels).
    min_purity : float
        A peak whose laser amplitude is below this share of its plain amplitude (the weighted sum
        of the channels) stands on grey light: a specular highlight (reason 3).
    ambiguity_ratio : float
        A second peak in the search window, well away from the first and at least this strong
        relative to it, makes the row ambiguous (reason 5).
    continuity : bool
        Flag points far from the median of their neighbours along the line (reason 5).
    outlier_px : float
        Distance to the neighbours' median (px) beyond which a point is an outlier (also at
        least 4 of its sigma_px).
    continuity_rows : int
        Neighbours on each side considered by the continuity check.
    window_px : int
        Half-width of each row's search window around the coarse track, px.
    coarse_step : int
        Row step of the coarse pass, px.
    search_range : (float, float) or None
        Columns (axis rows; rows for axis cols) to search, e.g. the epipolar band of the line for
        the calibrated depth range; None: the whole frame.
    steger_sigma_px : float or None
        Scale of Steger's Gaussian derivatives across the line; None: ``line_sigma_px``.
    cog_half_px : float or None
        Half-width of the COG window; None: 3 ``line_sigma_px``.
    """

    method: str = "cog"
    axis: str = "rows"
    line_sigma_px: float = 1.5
    smooth_along_px: float = 3.0
    min_peak_snr: float = 6.0
    min_rel_peak: float = 0.15
    min_clutter_ratio: float = 2.0
    clutter_quantile: float = 0.9
    min_track_px: float = 16.0
    max_width_factor: float = 2.5
    saturation_level: float | None = None
    purity: float = 1.0
    min_purity: float = 0.35
    ambiguity_ratio: float = 0.7
    continuity: bool = True
    outlier_px: float = 1.0
    continuity_rows: int = 6
    window_px: int = 8
    coarse_step: int = 8
    search_range: tuple[float, float] | None = None
    steger_sigma_px: float | None = None
    cog_half_px: float | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.axis not in AXES:
            raise ValueError(f"axis: must be one of {', '.join(AXES)}, got {self.axis!r}")
        checks = [
            ("line_sigma_px", self.line_sigma_px, 0.3, 20.0),
            ("smooth_along_px", self.smooth_along_px, 0.0, 30.0),
            ("min_peak_snr", self.min_peak_snr, 0.0, 1e6),
            ("min_rel_peak", self.min_rel_peak, 0.0, 1.0),
            ("min_clutter_ratio", self.min_clutter_ratio, 0.0, 100.0),
            ("clutter_quantile", self.clutter_quantile, 0.5, 1.0),
            ("min_track_px", self.min_track_px, 0.0, 1e4),
            ("max_width_factor", self.max_width_factor, 1.0, 100.0),
            ("purity", self.purity, 0.0, 1.0),
            ("min_purity", self.min_purity, 0.0, 1.0),
            ("ambiguity_ratio", self.ambiguity_ratio, 0.0, 10.0),
            ("outlier_px", self.outlier_px, 0.0, 1e6),
        ]
        for name, val, lo, hi in checks:
            if not (isinstance(val, (int, float)) and lo <= float(val) <= hi):
                raise ValueError(f"{name}: must be within {lo:g}-{hi:g}, got {val!r}")
        for name, val, lo in (("continuity_rows", self.continuity_rows, 1), ("window_px", self.window_px, 2),
                              ("coarse_step", self.coarse_step, 1)):
            if not (isinstance(val, int) and val >= lo):
                raise ValueError(f"{name}: must be an integer >= {lo}, got {val!r}")
        for name, val in (("steger_sigma_px", self.steger_sigma_px), ("cog_half_px", self.cog_half_px),
                          ("saturation_level", self.saturation_level)):
            if val is not None and not (isinstance(val, (int, float)) and float(val) > 0):
                raise ValueError(f"{name}: must be positive or None, got {val!r}")
        if self.search_range is not None:
            a, b = self.search_range
            if not b > a:
                raise ValueError(f"search_range: must be (low, high) with high > low, got {self.search_range!r}")


@dataclass
class LineDetection:
    """The line found in one frame, one entry per scan line (image row for axis ``rows``).

    Attributes
    ----------
    uv : (M, 2) float64
        Sub-pixel centre (u, v) per scan line; NaN where the row has no usable point (reasons
        1-4). Rows flagged 5 (ambiguous / inconsistent) keep their estimate.
    sigma_px : (M,) float64
        1-sigma uncertainty of the centre across the line, px (NaN where uv is NaN). Measured, not
        assumed: the same method run on each raw (unsmoothed) row scatters about the detector's
        centre by the speckle and the noise; that scatter (over +-40 rows), its correlation along
        the line (the speckle grain) and the along-line kernel give the error of the smoothed
        centre; one gain per method calibrates it on the simulator, plus a 0.012 px floor
        (see :func:`endo3d.detect._kernels.finish`).
    confidence : (M,) float64
        In [0, 1]: SNR, width and agreement with the neighbours; 0 for reasons 1-4.
    width_px : (M,) float64
        FWHM of the profile across the line, px.
    peak : (M,) float64
        Peak amplitude above the local baseline, in signal units (raw units of the laser's channel).
    snr : (M,) float64
        Peak over the per-pixel noise of the signal.
    reason : (M,) int8
        0 ok; see :data:`REASONS`.
    noise : float
        Estimated per-pixel noise sigma of the laser signal.
    clutter : float
        The frame's clutter in the signal (:func:`clutter_level`): how strong the strongest ridge of
        a scan line is where the laser is not; the coarse pass needs ``min_clutter_ratio`` times it.
    corr_rows : float
        The centres' errors are correlated along the line: the detector smooths each row's signal
        along it by a Gaussian of this sigma (scan lines, ``smooth_along_px``), so neighbouring
        errors share their noise (see :class:`endo3d.measure.profile.LineProfile`).
    axis, method : str
    clipped : (M,) bool
        The peak was clipped (saturated): its centre is that of a Gaussian fitted to the flanks,
        or the middle of the plateau.
    diag : dict
        Internal quantities for benchmarks and debugging: ``draw`` (offset of each raw row's centre
        from the smoothed one), ``u_all`` (the centres before the checks along the line), and per
        coarse row its scan line ``coarse_v``, best ridge ``coarse_score`` and strongest ridge away
        from it ``coarse_second`` (-3e38: none).
    """

    uv: np.ndarray
    sigma_px: np.ndarray
    confidence: np.ndarray
    width_px: np.ndarray
    peak: np.ndarray
    snr: np.ndarray
    reason: np.ndarray
    noise: float
    clutter: float = 0.0
    corr_rows: float = 0.0
    axis: str = "rows"
    method: str = "cog"
    clipped: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    diag: dict = field(default_factory=dict, repr=False)

    REASONS = REASONS

    def valid(self) -> np.ndarray:
        """(M,) bool: rows with a good point (reason 0)."""
        return (self.reason == 0) & np.isfinite(self.uv[:, 0])

    @property
    def n_valid(self) -> int:
        return int(self.valid().sum())

    @property
    def found(self) -> bool:
        """Whether any valid point was found."""
        return self.n_valid > 0

    @property
    def message(self) -> str:
        """One line for people: how many rows carry the line, or "no laser line found"."""
        if not self.found:
            return "no laser line found"
        return f"laser line found in {self.n_valid} of {len(self.reason)} {self.axis}"

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """(uv (K, 2), sigma_px (K,)) of the valid points."""
        ok = self.valid()
        return self.uv[ok], self.sigma_px[ok]

    def reason_counts(self) -> dict[int, int]:
        """How many scan lines have each reason code."""
        vals, counts = np.unique(self.reason, return_counts=True)
        return {int(a): int(b) for a, b in zip(vals, counts)}


# ---------------------------------------------------------------------- laser colour
_CH_CENTRE = np.array([602.0, 535.0, 462.0])
_CH_WIDTH = np.array([40.0, 37.0, 33.0])


def laser_weights_from_wavelength(wavelength_nm: float) -> np.ndarray:
    """(3,) laser colour in (R, G, B), max 1, from a generic model of an RGB sensor's filters.

    A prior for when no calibration frames are at hand; a calibration measures the device's own
    weights with :func:`laser_weights_from_frames`. Near infrared (no IR-cut filter) lands in all
    three channels almost equally.

    Examples
    --------
    >>> laser_weights_from_wavelength(650.0).round(2).tolist()
    [1.0, 0.01, 0.0]
    >>> int(np.argmax(laser_weights_from_wavelength(520.0)))
    1
    """
    lam = float(wavelength_nm)
    if not (300.0 <= lam <= 1200.0):
        raise ValueError(f"wavelength_nm: must be within 300-1200 nm, got {wavelength_nm!r}")
    resp = np.exp(-0.5 * ((lam - _CH_CENTRE) / _CH_WIDTH) ** 2)
    if lam > _CH_CENTRE[0]:
        resp[0] = max(resp[0], math.exp(-0.5 * ((lam - _CH_CENTRE[0]) / 120.0) ** 2))
    if lam > 740.0:
        resp = np.maximum(resp, 0.25 * math.exp(-(lam - 740.0) / 250.0))
    resp = resp / resp.max()
    resp[resp < 1e-3] = 0.0
    return resp


def _as_float_image(img: np.ndarray, what: str) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 3):
        raise ValueError(f"{what}: must be (H, W) or (H, W, 3), got shape {img.shape}")
    return img.astype(np.float32, copy=False)


def _default_saturation(dtype: np.dtype) -> float:
    if dtype == np.uint8:
        return 250.0
    if dtype == np.uint16:
        return 64250.0
    return float("inf")


def estimate_ambient_share(pattern: np.ndarray, white: np.ndarray, step: int = 4) -> np.ndarray:
    """(C,) share of the white frame present in the pattern frame, per channel.

    Per channel, the pattern frame is modelled as ``offset + share * white`` (the offset holds the
    black levels): a line fitted to the median pattern value in 16 quantile bins of the white value
    over a sparse grid of unsaturated pixels. The laser covers few pixels, so it moves no median.
    """
    return _ambient_fit(pattern, white, step)[0]


def _ambient_fit(pattern: np.ndarray, white: np.ndarray, step: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(share (C,), offset (C,)) of :func:`estimate_ambient_share`."""
    P = _as_float_image(pattern, "pattern")[::step, ::step]
    Wf = _as_float_image(white, "white")[::step, ::step]
    if P.shape != Wf.shape:
        raise ValueError(f"white: must have the pattern frame's shape {np.shape(pattern)}, got {np.shape(white)}")
    sat = min(_default_saturation(np.asarray(pattern).dtype), _default_saturation(np.asarray(white).dtype))
    share = np.zeros(P.shape[2])
    offset = np.zeros(P.shape[2])
    for c in range(P.shape[2]):
        w = Wf[..., c].ravel()
        pp = P[..., c].ravel()
        good = (w < sat) & (pp < sat)
        w, pp = w[good], pp[good]
        if w.size < 64:
            continue
        edges = np.quantile(w, np.linspace(0.0, 1.0, 17))
        bw, bp = [], []
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (w >= a) & (w <= b)
            if sel.sum() >= 4:
                bw.append(float(np.median(w[sel])))
                bp.append(float(np.median(pp[sel])))
        bw_, bp_ = np.asarray(bw), np.asarray(bp)
        if bw_.size < 2 or np.ptp(bw_) <= 0:
            share[c] = float(np.median(pp / np.maximum(w, 1e-12)))
            continue
        slope, icpt = np.polyfit(bw_, bp_, 1)
        share[c] = slope
        offset[c] = icpt
    share = np.clip(share, 0.0, 1.0)
    return share, offset


def laser_weights_from_frames(pattern_rgb: np.ndarray, white_rgb: np.ndarray) -> np.ndarray:
    """(3,) laser colour (max 1) measured from a pattern frame and the white frame next to it.

    The white frame, scaled by the ambient share of each channel (:func:`estimate_ambient_share`,
    with the black-level offset), is taken out of the pattern frame; the channel-wise difference at the brightest unsaturated
    line pixels (the top 0.05 % of the summed difference, at least 20 pixels), its median per
    channel, normalised, is the laser's colour. Works for red, green and near-infrared lasers (the
    latter comes out near grey, as the sensor sees it).
    """
    P = _as_float_image(pattern_rgb, "pattern_rgb")
    Wf = _as_float_image(white_rgb, "white_rgb")
    if P.shape != Wf.shape:
        raise ValueError(f"white_rgb: must have the pattern frame's shape {P.shape}, got {Wf.shape}")
    if P.shape[2] != 3:
        return np.ones(3)
    kappa, offset = _ambient_fit(pattern_rgb, white_rgb)
    D = P - (offset.astype(np.float32) + kappa.astype(np.float32) * Wf)
    sat = _default_saturation(np.asarray(pattern_rgb).dtype)
    unsat = (P.max(axis=2) < sat) & (Wf.max(axis=2) < _default_saturation(np.asarray(white_rgb).dtype))
    score = np.where(unsat, D.sum(axis=2), -np.inf).ravel()
    n = score.size
    k = max(20, int(round(5e-4 * n)))
    k = min(k, n)
    idx = np.argpartition(score, n - k)[n - k:]
    idx = idx[np.isfinite(score[idx])]
    if idx.size == 0:
        raise ValueError("pattern_rgb: no unsaturated laser pixels to measure the laser colour from")
    col = np.median(D.reshape(-1, 3)[idx], axis=0)
    col = np.clip(col, 0.0, None)
    if not col.max() > 0:
        raise ValueError("pattern_rgb: the pattern frame is not brighter than the ambient light anywhere")
    return col / col.max()


def laser_weights_from_frame(pattern_rgb: np.ndarray, line_sigma_px: float = 1.5, axis: str = "rows",
                             many_lines: bool = False) -> np.ndarray:
    """(3,) laser colour (max 1) from a pattern frame alone: the line against its own neighbourhood.

    For rigs that take no laser-off frame. Across the line (along each row for ``axis="rows"``, each
    column for ``"cols"``), a grey opening wider than the line removes it and keeps everything
    broader (paper, squares, the room's light); in the remainder (a white top-hat) the line is found
    with equal weights (:func:`detect_line`: one track, checked for continuity, so that the corners
    of a chessboard or a bright rim do not count) and the top-hat's median colour at its unsaturated
    centres, less the top-hat's level beside the line (that of the noise), normalised, is the
    laser's. A frame where no line is found (unsaturated centres on fewer than a tenth of the
    scan lines, or 20) is a ValueError: it has no colour to tell. Grey frames give equal weights.
    ``many_lines``: the pattern is many stripes (a coded pattern), found by
    :func:`endo3d.detect.stripes.detect_stripes` in the top-hat instead, and the noise's level taken
    over the whole frame (beside a stripe lies its neighbour).

    Examples
    --------
    >>> img = np.full((60, 80, 3), 90, np.uint8)
    >>> img[:, :40] = 30  # a dark square: edges are broad, they do not count
    >>> img[:, 52:55] = (200, 110, 95)  # a red line over the grey paper
    >>> [round(float(x), 2) for x in laser_weights_from_frame(img)]
    [1.0, 0.18, 0.05]
    """
    import cv2

    P = _as_float_image(pattern_rgb, "pattern_rgb")
    if P.shape[2] != 3:
        return np.ones(3)
    if axis not in AXES:
        raise ValueError(f"axis: must be one of {', '.join(AXES)}, got {axis!r}")
    k = 2 * int(np.ceil(4.0 * line_sigma_px)) + 1  # wider than the line's +-2.4 sigma core, with room
    se = np.ones((1, k) if axis == "rows" else (k, 1), np.uint8)
    D = np.empty_like(P)
    for c in range(3):
        D[..., c] = cv2.morphologyEx(np.ascontiguousarray(P[..., c]), cv2.MORPH_TOPHAT, se)
    sat = _default_saturation(np.asarray(pattern_rgb).dtype)
    unsat = P.max(axis=2) < sat
    if many_lines:
        from endo3d.detect.stripes import StripeDetectOptions, detect_stripes

        st = detect_stripes(D, np.full(3, 1 / 3), StripeDetectOptions(line_sigma_px=line_sigma_px))
        iu = np.clip(np.rint(st.uv[:, 0]).astype(np.int64), 0, P.shape[1] - 1)
        iv = np.clip(np.rint(st.uv[:, 1]).astype(np.int64), 0, P.shape[0] - 1)
        on = unsat[iv, iu]
        if on.sum() < max(20, P.shape[0] // 10):
            raise ValueError("pattern_rgb: no stripes stand out of the frame")
        floor = np.median(D[::4, ::4].reshape(-1, 3), axis=0)
        col = np.clip(np.median(D[iv[on], iu[on]], axis=0) - floor, 0.0, None)
        if not col.max() > 0:
            raise ValueError("pattern_rgb: no stripes stand out of the frame")
        return (col / col.max()).astype(np.float64)
    det = detect_line(D, np.full(3, 1 / 3), LineDetectOptions(axis=axis, line_sigma_px=line_sigma_px))
    uv = det.uv[det.valid()]
    iu = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, P.shape[1] - 1)
    iv = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, P.shape[0] - 1)
    on = unsat[iv, iu]
    floor = np.zeros(3, np.float32)
    # a laser line crosses much of the frame; a few rows of centres are the corners of a chessboard
    if on.sum() >= max(20, 0.1 * det.uv.shape[0]):
        idx = iv[on] * P.shape[1] + iu[on]
        # an opening sits below the noise, so the top-hat of noise alone is positive: its level beside
        # the line (two windows away, on the same scan lines) is taken off
        side = []
        for off in (-2 * k, 2 * k):
            if axis == "rows":
                side.append(D[iv[on], np.clip(iu[on] + off, 0, P.shape[1] - 1)])
            else:
                side.append(D[np.clip(iv[on] + off, 0, P.shape[0] - 1), iu[on]])
        floor = np.median(np.concatenate(side), axis=0)
    else:
        raise ValueError("pattern_rgb: no laser line stands out of the frame (its centres cover less than a tenth "
                         "of the scan lines)")
    col = np.clip(np.median(D.reshape(-1, 3)[idx], axis=0) - floor, 0.0, None)
    if not col.max() > 0:
        raise ValueError("pattern_rgb: no thin bright line stands out of the frame")
    return (col / col.max()).astype(np.float64)


def signal_coefficients(weights: np.ndarray, purity: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel coefficients (p, cw) of the laser signal for a laser colour ``weights`` (3,).

    ``cw = c / (c . c)`` gives the plain laser amplitude of a pixel ``A * c``; ``p`` is the laser
    row of the least-squares unmixing of a pixel into ``a * c + b * (1, 1, 1)``, so grey light
    (ambient white, specular highlights) adds nothing. The grey suppression fades out for a laser
    colour near grey (angle to grey below ~17 degrees, e.g. near infrared), where it would only
    amplify the noise; ``purity`` scales it.

    Examples
    --------
    >>> p, cw = signal_coefficients(np.array([1.0, 0.0, 0.0]))
    >>> p.round(3).tolist(), round(float(p @ np.ones(3)), 9)
    ([1.0, -0.5, -0.5], 0.0)
    """
    c = np.asarray(weights, float).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or np.any(c < 0) or not c.max() > 0:
        raise ValueError(f"weights: must be 3 finite non-negative numbers, not all zero, got {weights!r}")
    p, cw = _signal_coefficients(tuple(float(x) for x in c), float(purity))
    return p.copy(), cw.copy()


@lru_cache(maxsize=64)
def _signal_coefficients(weights: tuple[float, float, float], purity: float) -> tuple[np.ndarray, np.ndarray]:
    """Cached core of :func:`signal_coefficients`."""
    c = np.asarray(weights, float)
    c = c / c.max()
    cw = c / (c @ c)
    one = np.ones(3)
    cos2 = (c @ one) ** 2 / ((c @ c) * 3.0)
    s = math.sqrt(max(0.0, 1.0 - cos2))  # sine of the angle between the laser colour and grey
    strength = float(purity) * min(max((s - 0.1) / 0.2, 0.0), 1.0)
    if strength <= 0:
        return cw, cw
    M = np.stack([c, one], axis=1)
    unmix = np.linalg.pinv(M)[0]
    p = (1.0 - strength) * cw + strength * unmix
    return p, cw


def laser_signal(image: np.ndarray, weights: np.ndarray, white: np.ndarray | None = None,
                 purity: float = 1.0, ambient_share: np.ndarray | float | None = None) -> np.ndarray:
    """(H, W) float32 laser amplitude of a frame (the detector's signal, here over the whole frame).

    The weighted combination of the channels that unmixes the laser colour from grey light (see
    :func:`signal_coefficients`; white-ish pixels, such as specular highlights, come out near 0),
    minus the white frame scaled by the ambient share (estimated per channel when not given) when
    ``white`` is given.

    Examples
    --------
    >>> img = np.zeros((2, 2, 3), np.uint8); img[0, 0] = (200, 10, 5); img[1, 1] = (240, 240, 240)
    >>> laser_signal(img, np.array([1.0, 0.0, 0.0])).round(1).tolist()
    [[192.5, 0.0], [0.0, 0.0]]
    """
    img = _as_float_image(image, "image")
    if img.shape[2] == 1:
        out = img[..., 0].copy()
        if white is not None:
            share = float(np.mean(ambient_share)) if ambient_share is not None else \
                float(estimate_ambient_share(image, white)[0])
            out -= np.float32(share) * _as_float_image(white, "white")[..., 0]
        return out
    p, _ = signal_coefficients(weights, purity)
    out = img @ p.astype(np.float32)
    if white is not None:
        share = np.broadcast_to(np.asarray(ambient_share, float), (3,)) if ambient_share is not None else \
            estimate_ambient_share(image, white)
        out -= _as_float_image(white, "white") @ (p * share).astype(np.float32)
    return out.astype(np.float32, copy=False)


# ---------------------------------------------------------------------- kernels
def _gauss_taps(sigma: float, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smoothing, first- and second-derivative kernels (2 radius + 1,), exact on polynomials up
    to degree 2 (correlation: sum_m k[m] f(j + m) = f(j), f'(j), f''(j) for such f)."""
    m = np.arange(-radius, radius + 1, dtype=float)
    g = np.exp(-0.5 * (m / sigma) ** 2)
    g0 = g / g.sum()
    g1 = m * g
    g1 = g1 / (g1 * m).sum()
    g2 = (m * m - sigma * sigma) * g
    g2 = g2 - g2.sum() / g.sum() * g
    g2 = g2 / (0.5 * (g2 * m * m).sum())
    return g0.astype(np.float32), g1, g2


@lru_cache(maxsize=32)
def _kernel_set(line_sigma: float, along: float, steger_sigma: float):
    if along > 0.05:
        Ka = int(math.ceil(3.0 * along))
        ga, ga1, ga2 = _gauss_taps(along, Ka)
    else:
        ga = np.ones(1, np.float32)
        ga1 = np.zeros(1)
        ga2 = np.zeros(1)
    Rs = int(math.ceil(3.5 * steger_sigma))
    gs0, gs1, gs2 = _gauss_taps(steger_sigma, Rs)
    # G' and G'' of the unit-sum Gaussian at shifts in [-0.5, 0.5] (Newton step on the interpolant)
    nt = 65
    d = np.linspace(-0.5, 0.5, nt)[:, None]
    m = np.arange(-Rs, Rs + 1, dtype=float)[None, :]
    z = d - m
    G = np.exp(-0.5 * (z / steger_sigma) ** 2) / (math.sqrt(2 * math.pi) * steger_sigma)
    tab1 = -(z / steger_sigma ** 2) * G
    tab2 = (z * z / steger_sigma ** 4 - 1.0 / steger_sigma ** 2) * G
    out = (ga, ga1, ga2, gs0.astype(np.float64), gs1, gs2, tab1, tab2, ga.astype(np.float64))
    for a in out:
        a.setflags(write=False)
    return out


_METHOD_CODE = {"steger": _k.STEGER, "gaussian": _k.GAUSSIAN, "parabolic": _k.PARABOLIC, "cog": _k.COG}


# ---------------------------------------------------------------------- detector
def search_columns(options: LineDetectOptions, n_cols: int) -> tuple[int, int]:
    """The columns ``[c0, c1)`` the detector searches (across the line): the whole width, or
    ``options.search_range`` rounded outward and clipped to the image.

    >>> search_columns(LineDetectOptions(search_range=(10.5, 99.2)), 64)
    (10, 64)
    """
    if options.search_range is None:
        return 0, n_cols
    return (max(int(math.floor(options.search_range[0])), 0),
            min(int(math.ceil(options.search_range[1])) + 1, n_cols))


def detect_line(image: np.ndarray, weights: np.ndarray | None, options: LineDetectOptions = LineDetectOptions(),
                white: np.ndarray | None = None, ambient_share: np.ndarray | None = None) -> LineDetection:
    """Detect the laser line in a pattern frame: one sub-pixel centre per scan line.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8, uint16 or float
        The pattern frame, RGB.
    weights : (3,) or None
        The laser colour (from the calibration: :func:`laser_weights_from_frames`, or
        :func:`laser_weights_from_wavelength`); ignored (may be None) for a grey image.
    options : LineDetectOptions
    white : (H, W, 3) or None
        The white-light frame next to the pattern frame; when given, its ambient share is taken
        out of the signal (helps a near-infrared laser, whose colour is grey).
    ambient_share : (3,) or None
        Share of the white light in the pattern frame per channel; estimated when None.

    Returns
    -------
    LineDetection
        ``found`` is False (and ``message`` says "no laser line found") when no row has a valid point.
    """
    opt = options
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3):
        raise ValueError(f"image: must be (H, W) or (H, W, 3), got shape {np.asarray(image).shape}")
    if arr.dtype not in (np.uint8, np.uint16, np.float32):
        if arr.dtype == np.float64:
            arr = arr.astype(np.float32)
        else:
            raise ValueError(f"image: must be uint8, uint16 or float, got {arr.dtype}")
    nch = arr.shape[2]
    if nch == 3:
        if weights is None:
            raise ValueError("weights: the laser colour (3,) is needed for a colour image")
        p, cw = signal_coefficients(weights, opt.purity)
    else:
        p = cw = np.array([1.0, 0.0, 0.0])
    sat_level = float(opt.saturation_level) if opt.saturation_level is not None else _default_saturation(arr.dtype)
    lsb = 1.0 if arr.dtype in (np.uint8, np.uint16) else 1e-6

    has_white = white is not None
    if has_white:
        wa = np.asarray(white)
        if wa.ndim == 2:
            wa = wa[..., None]
        if wa.shape != arr.shape:
            raise ValueError(f"white: must have the image's shape {arr.shape}, got {wa.shape}")
        if wa.dtype != arr.dtype:
            wa = wa.astype(arr.dtype) if arr.dtype != np.float32 else wa.astype(np.float32)
        share = (np.broadcast_to(np.asarray(ambient_share, float), (nch,)) if ambient_share is not None
                 else estimate_ambient_share(arr, wa))
        share3 = np.zeros(3)
        share3[:nch] = share
        pw = p * share3
        qw = cw * share3
    else:
        wa = np.zeros((1, 1, nch), arr.dtype)
        pw = qw = np.zeros(3)

    if opt.axis == "cols":
        arr = arr.transpose(1, 0, 2)
        wa = wa.transpose(1, 0, 2) if has_white else wa
    M, L = arr.shape[0], arr.shape[1]

    sig = float(opt.line_sigma_px)
    along = float(opt.smooth_along_px)
    ssig = float(opt.steger_sigma_px) if opt.steger_sigma_px is not None else sig
    ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2, ga64 = _kernel_set(sig, along, ssig)
    Rs = (gs0.shape[0] - 1) // 2

    # coarse pass
    c0, c1 = search_columns(opt, L)
    if c1 - c0 < 8:
        raise ValueError(f"search_range: leaves fewer than 8 px to search in an image {L} px across")
    step = int(opt.coarse_step)
    n_c = max((M - step // 2 + step - 1) // step, 1)
    cv = np.empty(n_c, np.int64)
    cu = np.empty(n_c)
    cs = np.empty(n_c)
    second = np.empty(n_c)
    dbin = max(1, int(round(1.3 * sig)))
    # the clutter is read beyond the line's ridge and its search window on either side
    excl = 2 * dbin + (int(opt.window_px) + 1) // 2
    noise = _k.coarse_pass(arr, wa, has_white, p, pw, c0, c1, step, dbin, excl, cv, cu, cs, second)
    noise = max(float(noise), 0.3 * lsb * float(np.linalg.norm(p)))
    clutter = clutter_level(second, opt.clutter_quantile)
    # a 2 x 2 bin has noise / 2, its ridge score (a difference of bins) about noise / sqrt(2): the
    # coarse rows need half the SNR the fine pass does (they only place the search windows)
    coarse_thr = 0.5 * max(opt.min_peak_snr, 3.0) * noise / math.sqrt(2.0)
    ok_c = np.isfinite(cu) & (cs > coarse_thr)
    if ok_c.sum() > 2 and opt.min_rel_peak > 0:
        # and not much weaker than the line in the coarse rows around (+-40 rows): a bump of
        # texture found where the line itself is hidden
        loc = np.empty(n_c)
        _k.local_median(cs, ok_c, max(1, int(round(40 / step))), loc)
        ok_c &= cs > 0.5 * opt.min_rel_peak * loc
    max_span = 4.0 * opt.window_px + 2.0 * step  # farthest two coarse peaks of one line are apart
    # the line's track must stand clear of the frame's clutter in consecutive coarse rows over
    # min_track_px at least (a chessboard's corners or a speck stand clear in one coarse row, not in
    # a run of them); its fainter stretches stay where they continue it, across up to two missing
    # coarse rows (a hysteresis)
    clear = ok_c & (cs > opt.min_clutter_ratio * clutter)
    # from one coarse row to the next the line moves less than a window and a step (a slope of 2)
    clear = _k.coarse_track(cv, cu, clear, clear, float(opt.window_px + step), float(opt.min_track_px), 0)
    ok_c = _k.coarse_track(cv, cu, ok_c, clear, max_span, 0.0, 2)
    lo = np.empty(M, np.int64)
    hi = np.empty(M, np.int64)
    _k.row_windows(M, L, cv, cu, ok_c, cs, int(opt.window_px), max_span, lo, hi)

    # fine pass
    b1 = int(math.ceil(2.5 * sig)) + 4
    cog_half = float(opt.cog_half_px) if opt.cog_half_px is not None else 3.0 * sig
    margin = max(b1, Rs + 2, int(math.ceil(cog_half)) + 2) + 1
    u = np.empty(M)
    width = np.empty(M)
    peak = np.empty(M)
    snr = np.empty(M)
    draw = np.empty(M)
    reason = np.empty(M, np.int8)
    clipped = np.empty(M, np.uint8)
    settings = _k.FineSettings(_METHOD_CODE[opt.method], float(sig), float(opt.min_peak_snr), float(noise),
                               float(opt.max_width_factor) * _FWHM * sig, float(opt.min_purity),
                               float(opt.ambiguity_ratio), float(cog_half))
    _k.fine_pass(arr, wa, has_white, _k.FineColour(p, cw, pw, qw), sat_level, lo, hi, margin,
                 _k.FineKernels(ga, ga1, ga2, gs0, gs1, gs2, tab1, tab2), settings,
                 _k.RowOutputs(u, width, peak, snr, draw, reason, clipped))
    u_all = u.copy()
    sigma_px = np.empty(M)
    conf = np.empty(M)
    _k.finish(u, reason, peak, snr, width, draw, sig, ga64, _SIGMA_GAIN[opt.method],
              _SIGMA_FLOOR_PX, _SPECKLE_ROWS, bool(opt.continuity), int(opt.continuity_rows), float(opt.outlier_px),
              float(opt.min_peak_snr), float(opt.min_rel_peak), sigma_px, conf)

    sigma_px = np.maximum(sigma_px, realised_scatter_px(u, reason == 0))
    idx = np.arange(M, dtype=float)
    if opt.axis == "rows":
        uv = np.stack([u, idx], axis=1)
    else:
        uv = np.stack([idx, u], axis=1)
    uv[~np.isfinite(u)] = np.nan
    return LineDetection(uv=uv, sigma_px=sigma_px, confidence=conf, width_px=width, peak=peak, snr=snr,
                         reason=reason, noise=float(noise), clutter=clutter,
                         corr_rows=float(opt.smooth_along_px), axis=opt.axis, method=opt.method,
                         clipped=clipped.astype(bool),
                         diag={"draw": draw, "u_all": u_all, "coarse_v": cv, "coarse_score": cs, "coarse_second": second})
