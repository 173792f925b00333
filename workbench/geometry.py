"""Rigid-body geometry helpers (numpy only).

Conventions, stated once for the whole package:

- ``T_a_b`` is a 4x4 float64 homogeneous transform that maps points expressed in
  frame ``b`` into frame ``a``: ``p_a = T_a_b @ [p_b, 1]``. So
  ``T_a_b @ T_b_c == T_a_c``. Batches take a plural: ``Ts_a_b`` with shape (K, 4, 4).
- Points are rows: ``ps_frame`` has shape (N, 3), metres.
- Quaternions are scalar-first ``(w, x, y, z)`` (viser's order); scipy's ``Rotation``
  uses ``(x, y, z, w)`` so conversion happens only here.
- Angles are radians unless a name ends in ``_deg``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def make_T(R: ArrayLike, p: ArrayLike) -> Array:
    """Build a 4x4 transform from a 3x3 rotation ``R`` and a translation ``p`` (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(p, dtype=float)
    return T


def inv_T(T: ArrayLike) -> Array:
    """Inverse of a rigid transform (or a batch (..., 4, 4)), using R^T."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, p)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: ArrayLike, ps_b: ArrayLike) -> Array:
    """Map points ``ps_b`` (N, 3) in frame b into frame a with ``T_a_b`` (4, 4)."""
    T = np.asarray(T_a_b, dtype=float)
    ps = np.asarray(ps_b, dtype=float)
    return ps @ T[:3, :3].T + T[:3, 3]


def rotate_vectors(T_a_b: ArrayLike, vs_b: ArrayLike) -> Array:
    """Rotate direction vectors (N, 3) from frame b into frame a (no translation)."""
    T = np.asarray(T_a_b, dtype=float)
    return np.asarray(vs_b, dtype=float) @ T[:3, :3].T


def rot_x(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(angle: float) -> Array:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def axis_angle_to_R(axis: ArrayLike, angle: float) -> Array:
    """Rodrigues' formula; ``axis`` need not be unit length (must be non-zero)."""
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"axis must be a non-zero finite 3-vector, got {describe(a)}")
    k = a / n
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def R_to_quat_wxyz(R: ArrayLike) -> Array:
    """Rotation matrix (3,3) or batch (K,3,3) -> unit quaternion(s) (w, x, y, z), w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()  # xyzw
    q = np.roll(q, 1, axis=-1)
    sign = np.where(q[..., :1] < 0, -1.0, 1.0)
    return q * sign


def quat_wxyz_to_R(q: ArrayLike) -> Array:
    """Quaternion(s) (w, x, y, z) -> rotation matrix (3,3) or batch. Normalizes; rejects one
    whose norm is not finite (a nan or inf component, or components so large their squares
    overflow: corrupt data, not a rotation) or below 1e-12."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float)
    with np.errstate(over="ignore"):
        n = np.linalg.norm(q, axis=-1)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError(f"quaternion must have a finite non-zero norm, got {describe(q)}")
    return Rotation.from_quat(np.roll(q, -1, axis=-1)).as_matrix()


def describe(a: ArrayLike) -> str:
    """An array for an error message, on one line (numpy's repr wraps long rows and puts
    each row of a 2-D array on its own line), at most about 30 values shown."""
    text = np.array2string(
        np.asarray(a), precision=6, separator=", ", threshold=30, max_line_width=1 << 30
    )
    return " ".join(text.split())


def T_to_pos_quat(T: ArrayLike) -> tuple[Array, Array]:
    """4x4 (or batch) -> (position (...,3), quaternion wxyz (...,4))."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, 3].copy(), R_to_quat_wxyz(T[..., :3, :3])


def pos_quat_to_T(p: ArrayLike, q_wxyz: ArrayLike) -> Array:
    """(position, quaternion wxyz) -> 4x4 (or batch)."""
    p = np.asarray(p, dtype=float)
    R = quat_wxyz_to_R(q_wxyz)
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def rotation_angle(R: ArrayLike) -> Array | float:
    """Geodesic angle [rad] of rotation(s) R (3,3) or (K,3,3), robust near 0 and pi."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    # atan2 form is accurate at small angles where arccos is not.
    skew = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), 0.5 * (tr - 1.0))


def rotation_error_deg(R_est: ArrayLike, R_true: ArrayLike) -> Array | float:
    """Geodesic angle between estimated and true rotations, in degrees."""
    R_est = np.asarray(R_est, dtype=float)
    R_true = np.asarray(R_true, dtype=float)
    return np.degrees(rotation_angle(np.swapaxes(R_true, -1, -2) @ R_est))


def angle_about_axis(R: ArrayLike, axis: ArrayLike) -> Array | float:
    """Signed rotation angle [rad] of R about a unit ``axis`` (swing-twist decomposition).

    This is the "rotation about the manipulation axis" the paper plots in Fig. 5.
    Works on one R (3,3) or a batch (K,3,3).
    """
    q = R_to_quat_wxyz(R)
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    proj = q[..., 1:] @ a
    return 2.0 * np.arctan2(proj, q[..., 0])


def is_rotation(R: ArrayLike, *, tol: float = 1e-9) -> bool:
    """True if R is orthonormal with det +1 within ``tol``."""
    R = np.asarray(R, dtype=float)
    return bool(
        R.shape == (3, 3)
        and np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
    )


def check_transform(T: ArrayLike, *, name: str = "T", tol: float = 1e-6) -> Array:
    """Return T as float64 (4,4) after checking it is a finite rigid transform; raise ValueError."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be finite, got {T.tolist()}")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not is_rotation(T[:3, :3], tol=tol):
        raise ValueError(f"{name} rotation part is not in SO(3): {T[:3, :3].tolist()}")
    return T
