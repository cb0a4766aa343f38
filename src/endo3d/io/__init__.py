"""File formats: images, boards, patterns, device and calibration files (validated on load, versioned)."""

from endo3d.io.errors import InputError

__all__ = ["InputError"]
