"""The workbench: object localization in a robotic hand from fingertip touch, beside ArUco vision.

The pure core lives in :mod:`workbench.tactile` (numpy/scipy/trimesh only) and
:mod:`workbench.geometry`; vision, rendering and the viewer depend on it, never the reverse.
"""

from .errors import (
    DegenerateContacts,
    KinematicsError,
    RenderError,
    SceneError,
    SessionError,
    VisionError,
    WorkbenchError,
)

__version__ = "0.1.0"

__all__ = [
    "DegenerateContacts",
    "KinematicsError",
    "RenderError",
    "SceneError",
    "SessionError",
    "VisionError",
    "WorkbenchError",
    "__version__",
]
