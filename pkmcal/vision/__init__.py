"""Image processing for the x-y measurement: camera intrinsics, chessboard corners, laser spot, homography."""

from .intrinsics import Intrinsics, IntrinsicsError, calibrate_camera, find_chessboard, render_calibration_views
