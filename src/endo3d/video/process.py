"""A pattern frame to its result: the JSON record, the overlay for the white-light frames, the points.

Pure computation (no files): the pipeline's worker calls :meth:`process` on each pattern frame it
takes and writes what comes back. A ruler system (one stripe) measures the line and proposes the
polyp on it (:class:`RulerProcessor`); a coded system reconstructs the surface
(:class:`ReconstructProcessor`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from endo3d.io.system import SystemFile
from endo3d.video.overlay import SparseOverlay, contour_stride, depth_overlay, ruler_overlay


@dataclass
class PatternResult:
    """What one pattern frame gives.

    Attributes
    ----------
    record : dict
        JSON-ready fields of the frame's line in ``results.jsonl`` (see ``docs/formats.md``).
    overlay : SparseOverlay or None
        What to draw on the following white-light frames (None: nothing).
    points : (N, 3) float64 or None
        3D points, mm, camera frame (for the point clouds on request).
    point_fields : dict
        Per-point extras for the PLY (``stripe_id``, ``confidence``), each (N,).
    """

    record: dict
    overlay: SparseOverlay | None
    points: np.ndarray | None = None
    point_fields: dict = field(default_factory=dict)


def _range(z: np.ndarray) -> list[float] | None:
    z = z[np.isfinite(z)]
    return None if z.size == 0 else [float(z.min()), float(z.max())]


class RulerProcessor:
    """The endoscopic ruler on each pattern frame: the line's 3D profile and the polyp proposed on it.

    Parameters
    ----------
    ruler : endo3d.measure.pipeline.Ruler
    overlay : bool
        Pre-render the 3D-aware scale and the polyp's base for the white-light frames.
    """

    kind = "ruler"

    def __init__(self, ruler, overlay: bool = True):
        self.ruler = ruler
        self.system: SystemFile = ruler.system
        self.draw_overlay = overlay

    def check_frame(self, image: np.ndarray, name: str = "frame") -> None:
        self.ruler.check_frame(image, name)

    def process(self, image: np.ndarray) -> PatternResult:
        """Profile, polyp proposal (with its uncertainty, or the reason it was not found) and overlay."""
        prof = self.ruler.profile(image)
        valid = prof.valid
        prop = self.ruler.polyp(prof)
        m = prop.as_measurement()
        z = prof.points[valid, 2]
        refused = None
        if not valid.any():
            refused = "no laser line found" if not np.isfinite(prof.uv).any() else "no usable laser line in the frame"
        record = {
            "refused": refused,
            "ruler": {
                "n_scan_lines": len(prof), "n_points": int(valid.sum()), "depth_mm": _range(z),
                "median_depth_mm": float(np.median(z)) if z.size else None,
                "measurement": m.to_json(),
                "polyp": {"found": prop.found, "reason": prop.reason, "size_mm": prop.size_mm,
                          "uncertainty_mm": prop.uncertainty_mm, "height_mm": prop.height_mm,
                          "base_from_px": prop.base_from_px, "base_to_px": prop.base_to_px,
                          "base_from_mm": prop.base_from_mm, "base_to_mm": prop.base_to_mm},
            },
        }
        overlay = None
        if self.draw_overlay:
            overlay = ruler_overlay(image.shape[:2], prof, m if prop.found else None, prop)
        return PatternResult(record, overlay, prof.points[valid], {"confidence": prof.confidence[valid]})


class ReconstructProcessor:
    """The 3D endoscope on each pattern frame: the point cloud, the dense depth map and its contours.

    Parameters
    ----------
    reconstructor : endo3d.reconstruct.pipeline.Reconstructor
    overlay : bool
        Pre-render iso-depth contours of the dense depth map for the white-light frames.
    contour_step_mm : float
        Spacing of the contours.
    """

    kind = "3d"

    def __init__(self, reconstructor, overlay: bool = True, contour_step_mm: float = 2.0):
        self.rec = reconstructor
        self.system: SystemFile = reconstructor.system
        self.draw_overlay = overlay
        self.contour_step_mm = contour_step_mm

    def check_frame(self, image: np.ndarray, name: str = "frame") -> None:
        self.rec.check_frame(image, name)

    def process(self, image: np.ndarray) -> PatternResult:
        """Points (with stripe id and confidence), dense depth share and contours, or the refusal."""
        r = self.rec.reconstruct(image)
        s = r.summary()
        record = {"refused": r.refused,
                  "reconstruction": {k: s[k] for k in ("n_points", "n_detected", "identified_share", "n_stripes",
                                                       "depth_mm", "left_out")}}
        if r.refused is not None:
            return PatternResult(record, SparseOverlay.empty(image.shape[:2]) if self.draw_overlay else None)
        # the map at the contours' stride: all the overlay draws, and its share of the frame
        # estimated on every stride-th pixel
        stride = contour_stride(image.shape[:2])
        dd = self.rec.dense(r, stride)
        record["reconstruction"]["dense_share"] = float(np.isfinite(dd.depth_mm).mean())
        overlay = None
        if self.draw_overlay:
            lo, hi = s["depth_mm"]
            label = f"3D: {s['n_points']} points, depth {lo:.1f}-{hi:.1f} mm"
            overlay = depth_overlay(dd.depth_mm, tuple(self.system.depth_range_mm), self.contour_step_mm, label,
                                    image.shape[:2])
        return PatternResult(record, overlay, r.points, {"stripe_id": r.stripe_id, "confidence": r.confidence})


def make_processor(system: SystemFile, pattern=None, source: str = "system.json", overlay: bool = True):
    """The processor a calibration calls for: the ruler for a single line, the 3D endoscope otherwise.

    Parameters
    ----------
    system : SystemFile
    pattern : Pattern, optional
        The coded pattern (default: the calibration's, when it is a built-in one).
    source : str
        The calibration's file name, for messages.
    overlay : bool

    Raises
    ------
    InputError
        The calibration does not fit the pattern, or lacks what decoding needs.

    The processor's ``spec`` (:class:`endo3d.video.workers.ProcessorSpec`) builds the same one in a
    worker process.
    """
    from endo3d.video.workers import ProcessorSpec

    if system.pattern.n_stripes == 1:
        from endo3d.measure.pipeline import Ruler

        proc = RulerProcessor(Ruler(system, source=source), overlay)
    else:
        from endo3d.io.pattern_files import resolve_pattern
        from endo3d.reconstruct.pipeline import Reconstructor

        pattern = pattern if pattern is not None else resolve_pattern(system.pattern.name)
        proc = ReconstructProcessor(Reconstructor(system, pattern, source=source), overlay)
    proc.spec = ProcessorSpec(system, pattern, source, overlay)  # to build the same one in a worker process
    return proc
