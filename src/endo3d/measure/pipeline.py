"""The ruler on a frame: pattern frame -> line -> 3D profile -> measurement / polyp proposal."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from endo3d.detect.line import LineDetectOptions, detect_line
from endo3d.io.errors import InputError
from endo3d.io.system import SystemFile, check_frame_size
from endo3d.measure.profile import LineProfile, RulerModel, line_profile
from endo3d.measure.ruler import MeasureOptions, Measurement, PolypProposal, find_polyp, measure


@dataclass(frozen=True)
class RulerOptions:
    detect: LineDetectOptions = field(default_factory=LineDetectOptions)
    measure: MeasureOptions = field(default_factory=MeasureOptions)


class Ruler:
    """A calibrated endoscopic ruler: everything needed to measure on pattern frames of one device."""

    def __init__(self, system: SystemFile, options: RulerOptions = RulerOptions(), source: str = "system.json"):
        if system.pattern.n_stripes != 1:
            raise InputError(f"{source}: pattern: this calibration is for a {system.pattern.n_stripes}-stripe pattern, "
                             "not for the ruler's single line")
        self.system = system
        self.model = RulerModel.from_system(system)
        self.weights = np.asarray(system.laser.channel_weights, dtype=np.float64)
        det = replace(options.detect, axis=system.laser.line_axis)
        self.options = replace(options, detect=det)
        self.source = source
        _ = self.model.camera.pixel_rays  # the per-pixel rays, once, at start-up (not on the first frame)

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.system.image_size)  # type: ignore[return-value]

    def check_frame(self, image: np.ndarray, name: str = "frame") -> None:
        check_frame_size(image, self.system, self.source, name)

    def profile(self, image: np.ndarray, name: str = "frame") -> LineProfile:
        """The 3D line profile of a pattern frame (checks the frame's size against the calibration)."""
        self.check_frame(image, name)
        det = detect_line(image, self.weights, self.options.detect)
        return line_profile(det.uv, det.sigma_px, det.confidence, det.reason, self.model,
                            self.options.measure.min_confidence, det.corr_rows)

    def measure(self, profile: LineProfile, from_uv, to_uv) -> Measurement:
        return measure(profile, from_uv, to_uv, self.model.calib_rms_mm, self.options.measure)

    def polyp(self, profile: LineProfile) -> PolypProposal:
        return find_polyp(profile, self.model.calib_rms_mm, self.options.measure, camera=self.model.camera)
