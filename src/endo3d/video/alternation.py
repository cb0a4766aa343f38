"""Which frames of an alternating stream carry the pattern: from the laser energy, a declared phase, or both.

The device alternates white-light frames and pattern frames. Each frame gets a *laser score*, the log
contrast of laser-coloured light along sampled scan lines (:func:`laser_score`): a projected line or
stripes stand far above the tissue around them, while white light lights the tissue evenly. The
recent scores fall into two clusters (:func:`two_clusters`); their midpoint is the threshold, so no
per-device constant is needed. The *phase* (the parity of the pattern frames' slots) is learned from
the decided frames, or declared (``even`` / ``odd``); it classifies the frames whose score is
ambiguous. Slots count the frames lost in between (jumps of the index or the timestamp); a drop the
source could not see shows as a phase flip, which the energy detects: after a few consecutive frames
against the phase, it is re-locked and the flip counted.

A pattern frame must never reach the screen: a frame that cannot be classified is held back
(``"unknown"``), neither shown nor processed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from endo3d.detect.line import signal_coefficients
from endo3d.video._kernels import line_contrast

FrameKind = Literal["pattern", "white", "unknown"]


@dataclass(frozen=True)
class AlternationOptions:
    """How frames are told apart (shared by the API and ``endo3d run --phase``).

    Attributes
    ----------
    phase : ``"auto"``, ``"even"`` or ``"odd"``
        ``auto``: learn the phase from the laser energy; ``even`` / ``odd``: the pattern frames are at
        even / odd slots (the energy still re-locks a flipped phase).
    window : int
        Recent frames the two clusters of scores are taken from.
    min_separation : float
        The clusters' centres must differ by this much for the energy to decide (log contrast: a
        factor e^2; white-light and pattern frames typically differ by 3 or more, while the spread
        of one kind stays well below 2).
    min_frames : int
        Scores needed before the energy decides: at the start of a stream, drops can make the
        first few frames all of one kind, whose two "clusters" would mean nothing.
    ambiguity : float
        Scores within this share of the gap between the centres around the threshold are undecided.
    relock_after : int
        Consecutive frames whose energy contradicts the phase that flip it.
    no_laser_score : float
        When the recent scores form one cluster (the laser is off, or too few frames yet), frames
        below this log contrast may be white-light frames (``auto``: they are); a frame above it is
        never shown on the phase alone.
    n_lines : int
        Scan lines sampled for the score (evenly spaced).
    """

    phase: Literal["auto", "even", "odd"] = "auto"
    window: int = 48
    min_separation: float = 2.0
    min_frames: int = 4
    ambiguity: float = 0.15
    relock_after: int = 2
    no_laser_score: float = 1.0
    n_lines: int = 64

    def __post_init__(self) -> None:
        if self.phase not in ("auto", "even", "odd"):
            raise ValueError(f"phase: must be auto, even or odd, got {self.phase!r}")
        if self.window < 4 or self.relock_after < 1 or self.n_lines < 1 or not 2 <= self.min_frames <= self.window:
            raise ValueError("window must be >= 4, min_frames within 2-window, relock_after and n_lines >= 1")
        if not (self.min_separation > 0 and 0 <= self.ambiguity < 0.5):
            raise ValueError("min_separation must be > 0 and ambiguity within [0, 0.5)")


def laser_score(image: np.ndarray, weights, axis: str = "rows", n_lines: int = 64) -> float:
    """Log contrast of the laser light in a frame.

    On ``n_lines`` evenly spaced scan lines (rows when the line crosses every row, ``axis="rows"``;
    else columns), the laser signal (the unmixed laser colour of
    :func:`endo3d.detect.line.signal_coefficients`, clipped at 0) gives the score
    ``log((sum(max - mean) + 1) / (sum(mean) + 1))`` over the lines, in 8-bit units.

    Parameters
    ----------
    image : (H, W, 3) uint8
        RGB frame.
    weights : (3,)
        The laser's colour (``system.laser.channel_weights``).
    axis : ``"rows"`` or ``"cols"``
    n_lines : int

    Returns
    -------
    float
        About 0 for a white-light frame of textured tissue (below for an even one), 3 or more with a
        laser line on a dark background.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> tissue = np.clip(rng.normal((120, 70, 60), 25, (64, 100, 3)), 0, 255).astype(np.uint8)
    >>> bool(abs(laser_score(tissue, (1.0, 0.05, 0.0))) < 0.5)
    True
    >>> line = (0.06 * tissue).astype(np.uint8)   # white light off, a little ambient left
    >>> line[:, 50] = (250, 60, 50)
    >>> bool(laser_score(line, (1.0, 0.05, 0.0)) > 3)
    True
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected (H, W, 3), got shape {img.shape}")
    if axis == "rows":
        step = max(1, img.shape[0] // n_lines)
        sub = img[step // 2::step]
    else:
        step = max(1, img.shape[1] // n_lines)
        sub = img[:, step // 2::step].transpose(1, 0, 2)
    p, _ = signal_coefficients(np.asarray(weights, float))
    # one pass over the sampled lines in a kernel (a fraction of a millisecond at 1920x1080, and no
    # BLAS product, whose spinning threads would take the cores the worker processes need)
    peak, mean = line_contrast(np.ascontiguousarray(sub), float(p[0]), float(p[1]), float(p[2]))
    return math.log((peak + 1.0) / (mean + 1.0))


def two_clusters(values: np.ndarray) -> tuple[float, float, int]:
    """Two-means split of 1-D values (Otsu's criterion): (low centre, high centre, size of the low cluster).

    Examples
    --------
    >>> two_clusters(np.array([0.1, 3.0, 0.0, 3.2, -0.1]))
    (0.0, 3.1, 3)
    """
    v = np.sort(np.asarray(values, dtype=np.float64))
    n = v.size
    if n < 2:
        raise ValueError("two_clusters: need at least 2 values")
    k = np.arange(1, n)
    c = np.cumsum(v)[:-1]
    m_lo = c / k
    m_hi = (v.sum() - c) / (n - k)
    between = k * (n - k) * (m_hi - m_lo) ** 2
    j = int(np.argmax(between))
    return float(round(m_lo[j], 12)), float(round(m_hi[j], 12)), int(k[j])


@dataclass(frozen=True)
class Decision:
    """The class of one frame.

    Attributes
    ----------
    kind : ``"pattern"``, ``"white"`` or ``"unknown"`` (held back: neither shown nor processed)
    slot : int
        The frame's position in the device's alternation (frames lost in between counted).
    score : float
        Its laser score.
    by : str
        What decided: ``"energy"``, ``"phase"``, ``"no laser"``, or ``"start"`` / ``"ambiguous"`` for
        held-back frames.
    """

    kind: FrameKind
    slot: int
    score: float
    by: str


class AlternationTracker:
    """Classifies the frames of one stream in order (keeps the recent scores and the phase).

    Parameters
    ----------
    options : AlternationOptions
    weights : (3,), optional
        The laser's colour, for :meth:`update` (not needed by :meth:`decide`).
    axis : ``"rows"`` or ``"cols"``
        The scan lines the laser crosses (``system.laser.line_axis``).
    fps : float, optional
        The stream's nominal rate: a timestamp jump of two frame periods counts a lost frame.

    Attributes
    ----------
    phase : 0, 1 or None
        Parity of the pattern frames' slots (None until learned).
    flips : int
        Times the phase was re-locked.
    """

    def __init__(self, options: AlternationOptions = AlternationOptions(), weights=None, axis: str = "rows",
                 fps: float | None = None):
        self.options = options
        self.weights = None if weights is None else np.asarray(weights, float)
        self.axis = axis
        self.fps = fps
        self.phase: int | None = {"even": 0, "odd": 1}.get(options.phase)
        self.flips = 0
        self._scores: deque[float] = deque(maxlen=options.window)
        self._last: tuple[int, float, int] | None = None
        self._against = 0

    def update(self, index: int, timestamp_s: float, image: np.ndarray) -> Decision:
        """Classify the next frame from its pixels."""
        if self.weights is None:
            raise ValueError("weights: the laser colour is needed to score frames")
        return self.decide(index, timestamp_s, laser_score(image, self.weights, self.axis, self.options.n_lines))

    def _slot(self, index: int, timestamp_s: float) -> int:
        if self._last is None:
            slot = int(index)
        else:
            li, lt, ls = self._last
            step = max(1, int(index) - li)
            if self.fps and math.isfinite(timestamp_s) and math.isfinite(lt) and timestamp_s > lt:
                step = max(step, int(round((timestamp_s - lt) * self.fps)))
            slot = ls + step
        self._last = (int(index), float(timestamp_s), slot)
        return slot

    def decide(self, index: int, timestamp_s: float, score: float) -> Decision:
        """Classify the next frame from its laser score (see the module's description)."""
        opt = self.options
        slot = self._slot(index, timestamp_s)
        self._scores.append(float(score))
        thr = None
        energy: FrameKind | None = None
        if len(self._scores) >= opt.min_frames:
            lo, hi, _ = two_clusters(np.fromiter(self._scores, float))
            if hi - lo >= opt.min_separation:
                thr = 0.5 * (lo + hi)
                margin = (score - thr) / (hi - lo)
                if abs(margin) >= opt.ambiguity:
                    energy = "pattern" if margin > 0 else "white"
        predicted: FrameKind | None = None
        if self.phase is not None:
            predicted = "pattern" if slot % 2 == self.phase else "white"
        if energy is not None:
            if predicted is None:
                self.phase = slot % 2 if energy == "pattern" else 1 - slot % 2
            elif energy != predicted:
                # a lone contradiction may be noise; consecutive ones are a flipped phase
                self._against += 1
                if self._against >= opt.relock_after:
                    self.phase = 1 - self.phase
                    self.flips += 1
                    self._against = 0
            else:
                self._against = 0
            return Decision(energy, slot, float(score), "energy")
        if (opt.phase == "auto" and thr is None and len(self._scores) >= min(8, opt.window)
                and score < opt.no_laser_score):
            # one cluster of low scores: the laser is off, every frame is a white-light frame
            return Decision("white", slot, float(score), "no laser")
        if predicted is not None:
            # a frame the phase calls white is shown only if its energy does not lean to the pattern:
            # above the threshold, or without one (too few frames yet) above the no-laser level, the
            # phase may be wrong (declared wrongly, or flipped by a drop not seen yet)
            leaning = score >= thr if thr is not None else score >= opt.no_laser_score
            if predicted == "white" and leaning:
                return Decision("unknown", slot, float(score), "ambiguous")
            return Decision(predicted, slot, float(score), "phase")
        return Decision("unknown", slot, float(score), "start")
