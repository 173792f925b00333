"""Vision: ArUco marker pose (the paper's baseline) on rendered, recorded or live frames.

cv2 is imported when an estimator or a stream is made, not when this package is imported.
"""

from __future__ import annotations

from .aruco import ArucoEstimator, VisionEstimate, make_detector
from .streams import ImageFolderSource, LiveCamera, VideoFileSource, load_camera, track_stream

__all__ = [
    "ArucoEstimator",
    "ImageFolderSource",
    "LiveCamera",
    "VideoFileSource",
    "VisionEstimate",
    "load_camera",
    "make_detector",
    "track_stream",
]
