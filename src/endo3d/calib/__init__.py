"""Calibration: the camera (lens model from board views), then the projector (``endo3d calibrate``)."""

from endo3d.calib import camera as _camera
from endo3d.calib.camera import *  # noqa: F403 - the camera stage's public names are the package's

__all__ = list(_camera.__all__)
