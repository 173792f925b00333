"""The pure tactile core: estimators, contact sensing, surfaces and the online tracker.

Imports numpy, scipy and trimesh only -- never cv2, pyrender or viser.

- :func:`solve_paper`: the paper's estimator, Eq 5-14, exactly as published.
- :func:`solve_rigid`: the least-squares optimal rigid fit (weighted Kabsch/Umeyama), the
  default everywhere; :func:`solve_rigid_batch` vectorized over (B, N, 3).
- :func:`solve_robust`: rigid fit that rejects one slipped or wrong contact.
- :class:`Tracker`: the online loop (Fig. 2, Fig. 4a) in ``"anchored"`` or ``"reproject"`` mode.
- Surfaces (:class:`Cylinder`, :class:`Box`, :class:`Sphere`, :class:`MeshSurface`) with
  closest-point queries, and fingertip contact sensing from F/T readings (Eq 18).
"""

from ..errors import DegenerateContacts
from .estimate import PoseEstimate, check_contacts
from .paper import polar_rotation, solve_paper, synthesize_fourth
from .rigid import solve_rigid, solve_rigid_batch
from .robust import solve_robust
from .sensing import (
    ContactReading,
    EllipsoidTip,
    SphereTip,
    sense_contact,
    synthesize_wrench,
)
from .surfaces import Box, Cylinder, MeshSurface, Sphere, Surface, surface_from_spec
from .tracker import ESTIMATORS, MODES, Tracker, TrackerUpdate

__all__ = [
    "ESTIMATORS",
    "MODES",
    "Box",
    "Cylinder",
    "DegenerateContacts",
    "MeshSurface",
    "PoseEstimate",
    "Sphere",
    "Surface",
    "Tracker",
    "TrackerUpdate",
    "ContactReading",
    "EllipsoidTip",
    "SphereTip",
    "check_contacts",
    "sense_contact",
    "synthesize_wrench",
    "polar_rotation",
    "solve_paper",
    "solve_rigid",
    "solve_rigid_batch",
    "solve_robust",
    "surface_from_spec",
    "synthesize_fourth",
]
