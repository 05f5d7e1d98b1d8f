"""Image processing for the x-y measurement: camera intrinsics, chessboard corners, laser spot,
the local measurement at one grid point (homography), and the datum frame."""

from pkmcal.vision.corners import Corners, DetectionFailure, detect_corners_opencv, detect_corners_paper
from pkmcal.vision.datum import RigidTransform, fit_rigid, unwrap_squares
from pkmcal.vision.intrinsics import Intrinsics, IntrinsicsError, calibrate_camera, find_chessboard
from pkmcal.vision.measure import LocalMeasurement, measure_point
from pkmcal.vision.spot import Spot, locate_spot_threshold, locate_spot_weighted

__all__ = ["Corners", "DetectionFailure", "detect_corners_opencv", "detect_corners_paper", "RigidTransform",
           "fit_rigid", "unwrap_squares", "Intrinsics", "IntrinsicsError", "calibrate_camera", "find_chessboard",
           "LocalMeasurement", "measure_point", "Spot", "locate_spot_threshold",
           "locate_spot_weighted"]
