"""Assertions for tests and user scripts that compare poses."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def assert_poses_close(
    T_a: ArrayLike, T_b: ArrayLike, *, atol_m: float = 1e-9, atol_rad: float = 1e-9
) -> None:
    """Assert two 4x4 poses agree: translation distance [m] and geodesic rotation angle [rad].

    Comparing angles, not matrix or quaternion entries, sidesteps the quaternion sign
    ambiguity and weights every direction alike.
    """
    from .geometry import rotation_angle

    T_a = np.asarray(T_a, dtype=float)
    T_b = np.asarray(T_b, dtype=float)
    dt = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    dr = float(rotation_angle(T_a[:3, :3].T @ T_b[:3, :3]))
    assert dt <= atol_m, f"translations differ by {dt:.3e} m (> {atol_m:.1e})"
    assert dr <= atol_rad, f"rotations differ by {dr:.3e} rad (> {atol_rad:.1e})"
