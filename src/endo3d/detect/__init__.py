"""Pattern detection in camera frames: the laser line of the endoscopic ruler (:mod:`endo3d.detect.line`)."""

from endo3d.detect.line import (METHODS, REASONS, LineDetection, LineDetectOptions, detect_line,
                                estimate_ambient_share, laser_signal, laser_weights_from_frames,
                                laser_weights_from_wavelength, signal_coefficients)

__all__ = ["METHODS", "REASONS", "LineDetection", "LineDetectOptions", "detect_line", "estimate_ambient_share",
           "laser_signal", "laser_weights_from_frames", "laser_weights_from_wavelength", "signal_coefficients"]
