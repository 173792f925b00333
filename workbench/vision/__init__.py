"""Vision: ArUco marker pose (the paper's baseline) on rendered, recorded or live frames.

cv2 is imported when an estimator or a stream is made, not when this package is imported.
"""

from __future__ import annotations

from .aruco import ArucoEstimator, VisionEstimate, make_detector
from .streams import (
    Calibration,
    ImageFolderSource,
    LiveCamera,
    VideoFileSource,
    frame_size,
    load_camera,
    read_calibration,
    track_stream,
)

__all__ = [
    "ArucoEstimator",
    "Calibration",
    "frame_size",
    "read_calibration",
    "ImageFolderSource",
    "LiveCamera",
    "VideoFileSource",
    "VisionEstimate",
    "load_camera",
    "make_detector",
    "track_stream",
]
