"""Calibration: the camera (lens model from board views), then the projector (``endo3d calibrate``)."""

from endo3d.calib.camera import (BoardDetection, CameraCalibError, CameraCalibOptions, CameraCalibResult, board_pose,
                                 calibrate_camera, calibrate_camera_folder, calibrate_detections, detect_board,
                                 load_camera_views, reprojection_difference)

__all__ = [
    "BoardDetection",
    "CameraCalibError",
    "CameraCalibOptions",
    "CameraCalibResult",
    "board_pose",
    "calibrate_camera",
    "calibrate_camera_folder",
    "calibrate_detections",
    "detect_board",
    "load_camera_views",
    "reprojection_difference",
]
