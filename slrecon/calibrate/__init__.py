"""Calibration of the SL system (paper Section 2.1): the camera from white-light checkerboard
images, then the projector's rays from the SL spots on the same board poses. One module per concept:

``camera``     Zhang's camera calibration (OpenCV): ``Checkerboard``, ``find_board_corners``,
               ``calibrate_camera`` -> ``CameraCalibration`` (K, distortion, board poses)
``projector``  the fibres' rays through one centre from the spots on the posed boards:
               ``calibrate_projector`` -> ``ProjectorCalibration``; ``calibration_from_results``
``frames``     pose directories on disk: ``calibrate_frames`` (``slrecon calibrate``),
               ``board_from_meta``, ``truth_calibration``

Everything public is importable from ``slrecon.calibrate``.
"""
from slrecon.calibrate.camera import (CAMERA_MIN_POSES, BoardPose, CalibrationInputError, CalibrationWarning,
                                      CameraCalibration, CameraCalibrationOptions, Checkerboard, calibrate_camera,
                                      calibrate_camera_from_corners, find_board_corners)
from slrecon.calibrate.frames import board_from_meta, calibrate_frames, truth_calibration
from slrecon.calibrate.projector import (PoseSpots, ProjectorCalibration, ProjectorCalibrationOptions,
                                         back_project_to_plane, calibrate_projector, calibration_from_results,
                                         fit_line_tls)

__all__ = ["CAMERA_MIN_POSES", "Checkerboard", "CameraCalibrationOptions", "BoardPose", "CameraCalibration",
           "ProjectorCalibrationOptions", "PoseSpots", "ProjectorCalibration", "CalibrationWarning",
           "CalibrationInputError", "find_board_corners", "calibrate_camera", "calibrate_camera_from_corners",
           "back_project_to_plane", "fit_line_tls", "calibrate_projector", "calibration_from_results",
           "truth_calibration", "board_from_meta", "calibrate_frames"]
