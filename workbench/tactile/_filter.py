"""Shared machinery of the filtering estimators (ekf, slip): SE(3) perturbations, the
contact motion prediction and one iterated MAP update with point and plane measurements.

Perturbation convention (:data:`workbench.tactile.protocol.COVARIANCE_CONVENTION`): a pose
``T = (R, d)`` is perturbed on the left in the palm frame, ``R' = exp([w]) R``, ``d' = d + v``,
``x = (w, v)``. For a contact measured at ``q`` (palm frame):

- *point* measurement (an anchored object-frame point ``p``: the contact sticks):
  ``r = R p + d - q`` (3), ``dr/dx = [-[R p]_x, I]``;
- *plane* measurement (the contact lies on the surface, wherever it is: it slides):
  ``s = n . (R^T (q - d) - c)`` with ``c, n`` the closest surface point and outward normal of
  the contact mapped into the object frame, ``ds/dx = [-((q - d) x R n)^T, -(R n)^T]``.

The update minimizes ``e^T P^-1 e + sum r^T r / sigma^2`` over the perturbation ``e`` of the
predicted pose by Gauss-Newton (an iterated EKF), and returns the posterior
``(P^-1 + J^T W J)^-1``.
"""

from __future__ import annotations

import math

import numpy as np

from ..episode import TactileSample
from ..errors import DegenerateContacts
from .estimate import Array
from .surfaces import Surface


def exp_so3(w: Array) -> Array:
    a = math.sqrt(float(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    if a < 1e-12:
        return np.array([[1.0, -w[2], w[1]], [w[2], 1.0, -w[0]], [-w[1], w[0], 1.0]], dtype=float)
    x, y, z = w[0] / a, w[1] / a, w[2] / a
    s, c = math.sin(a), math.cos(a)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def log_so3(R: Array) -> Array:
    return np.array(log_so3_rows(R.tolist()))


def log_so3_rows(R: list[list[float]]) -> list[float]:
    """:func:`log_so3` of a rotation given as rows of Python floats (the hot paths)."""
    w0 = R[2][1] - R[1][2]
    w1 = R[0][2] - R[2][0]
    w2 = R[1][0] - R[0][1]
    s = 0.5 * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    c = 0.5 * (R[0][0] + R[1][1] + R[2][2] - 1.0)
    if s < 1e-12:
        return [0.5 * w0, 0.5 * w1, 0.5 * w2]
    k = math.atan2(s, c) / (2.0 * s)
    return [w0 * k, w1 * k, w2 * k]


def left_update(T: Array, x: Array) -> Array:
    """``(exp([w]) R, d + v)`` for ``x = (w, v)`` (Python floats inside: 4x4 and 6-vectors
    cost more in numpy calls than in arithmetic)."""
    w0, w1, w2, v0, v1, v2 = (x.tolist() if isinstance(x, np.ndarray) else list(x))[:6]
    a = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if a < 1e-12:
        E = ((1.0, -w2, w1), (w2, 1.0, -w0), (-w1, w0, 1.0))
    else:
        x0, y0, z0 = w0 / a, w1 / a, w2 / a
        sn, c = math.sin(a), math.cos(a)
        C = 1.0 - c
        E = (
            (c + x0 * x0 * C, x0 * y0 * C - z0 * sn, x0 * z0 * C + y0 * sn),
            (y0 * x0 * C + z0 * sn, c + y0 * y0 * C, y0 * z0 * C - x0 * sn),
            (z0 * x0 * C - y0 * sn, z0 * y0 * C + x0 * sn, c + z0 * z0 * C),
        )
    (a00, a01, a02, d0), (a10, a11, a12, d1), (a20, a21, a22, d2) = T[:3].tolist()
    out = []
    for e0, e1, e2 in E:
        out.append(e0 * a00 + e1 * a10 + e2 * a20)
        out.append(e0 * a01 + e1 * a11 + e2 * a21)
        out.append(e0 * a02 + e1 * a12 + e2 * a22)
    return np.array(
        [
            *out[0:3],
            d0 + v0,
            *out[3:6],
            d1 + v1,
            *out[6:9],
            d2 + v2,
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    ).reshape(4, 4)


def skew_rows(P: Array) -> Array:
    """(N, 3, 3) skew matrices [p]_x of rows of P."""
    n = len(P)
    S = np.zeros((n, 3, 3))
    S[:, 0, 1] = -P[:, 2]
    S[:, 0, 2] = P[:, 1]
    S[:, 1, 0] = P[:, 2]
    S[:, 1, 2] = -P[:, 0]
    S[:, 2, 0] = -P[:, 1]
    S[:, 2, 1] = P[:, 0]
    return S


def point_terms(T: Array, P_obj: Array, Q: Array) -> tuple[Array, Array]:
    """Residuals (A, 3) and Jacobians (A, 3, 6) of point measurements."""
    Rp = P_obj @ T[:3, :3].T
    r = Rp + T[:3, 3] - Q
    J = np.zeros((len(P_obj), 3, 6))
    J[:, :, :3] = -skew_rows(Rp)
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    return r, J


def plane_terms(surface: Surface, T: Array, Q: Array) -> tuple[Array, Array, Array, Array]:
    """Signed distances (B,), Jacobians (B, 6), closest points (B, 3) and normals (B, 3)
    (object frame) of plane measurements at pose ``T``."""
    R = T[:3, :3]
    rq = Q - T[:3, 3]
    p = rq @ R
    c, n = surface.closest_points(p)
    s = np.einsum("ij,ij->i", n, p - c)
    n_palm = n @ R.T
    J = np.empty((len(Q), 6))
    J[:, :3] = -np.cross(rq, n_palm)
    J[:, 3:] = -n_palm
    return s, J, c, n


def _cross(a: Array, b: Array) -> Array:
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def normal_equations(
    surface: Surface,
    T: Array,
    P_point: Array,
    Q_point: Array,
    w_point: Array,
    Q_plane: Array,
    w_plane: Array,
) -> tuple[Array, Array, Array, Array]:
    """``J^T W J`` (6, 6) and ``J^T W r`` (6,) of the point and plane measurements at ``T``,
    summed in closed form (for a point term with ``a = R p``: ``J^T J = [[|a|^2 I - a a^T,
    [a]_x], [-[a]_x, I]]``, ``J^T r = (a x r, r)``); also the residuals."""
    H = np.zeros((6, 6))
    g = np.zeros(6)
    R = T[:3, :3]
    r_pt = np.zeros((0, 3))
    s_pl = np.zeros(0)
    if len(Q_point):
        a = P_point @ R.T
        r_pt = a + T[:3, 3] - Q_point
        wa = a * w_point[:, None]
        sw = float(w_point.sum())
        H[:3, :3] = float(np.einsum("ij,ij->", wa, a)) * np.eye(3) - wa.T @ a
        m = wa.sum(0)
        S = np.array([[0.0, -m[2], m[1]], [m[2], 0.0, -m[0]], [-m[1], m[0], 0.0]])
        H[:3, 3:] = S
        H[3:, :3] = -S
        H[3, 3] = H[4, 4] = H[5, 5] = sw
        wr = r_pt * w_point[:, None]
        g[:3] = _cross(a, wr).sum(0)
        g[3:] = wr.sum(0)
    if len(Q_plane):
        rq = Q_plane - T[:3, 3]
        p = rq @ R
        c, n = surface.closest_points(p)
        d = p - c
        s_pl = n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2]
        n_palm = n @ R.T
        Jb = np.empty((len(Q_plane), 6))
        Jb[:, :3] = -_cross(rq, n_palm)
        Jb[:, 3:] = -n_palm
        Jbw = Jb * w_plane[:, None]
        H += Jbw.T @ Jb
        g += Jbw.T @ s_pl
    return H, g, r_pt, s_pl


def map_update(
    surface: Surface,
    T_pred: Array,
    P_pred: Array,
    *,
    P_point: Array,
    Q_point: Array,
    sigma_point: Array,
    Q_plane: Array,
    sigma_plane: Array,
    iterations: int = 3,
    tol: float = 1e-9,
    Pinv: Array | None = None,
    T_start: Array | None = None,
) -> tuple[Array, Array, Array, Array]:
    """Iterated MAP update of the pose from point and plane measurements.

    ``sigma_point`` (A,) and ``sigma_plane`` (B,) are per-contact standard deviations [m].
    Returns ``(T, P, r_point (A, 3), s_plane (B,))``, the residuals at the pose before the last
    step (converged: the returned pose, to ``tol``). ``T_start``: where the iterations start
    (default ``T_pred``).
    """
    if Pinv is None:
        Pinv = np.linalg.inv(P_pred)
    T = T_pred
    e = np.zeros(6)
    if T_start is not None:  # start the Gauss-Newton iterations there (e.g. a fit's pose)
        T = T_start
        e = np.concatenate(
            [log_so3(T_start[:3, :3] @ T_pred[:3, :3].T), T_start[:3, 3] - T_pred[:3, 3]]
        )
    wa = 1.0 / np.square(sigma_point) if len(sigma_point) else np.zeros(0)
    wb = 1.0 / np.square(sigma_plane) if len(sigma_plane) else np.zeros(0)
    r_pt = np.zeros((0, 3))
    s_pl = np.zeros(0)
    P = P_pred
    for _ in range(max(iterations, 1)):
        Hm, gm, r_pt, s_pl = normal_equations(surface, T, P_point, Q_point, wa, Q_plane, wb)
        P = np.linalg.inv(Pinv + Hm)
        dx = -(P @ (Pinv @ e + gm))
        T = left_update(T, dx)
        e = e + dx
        if float(dx @ dx) < tol * tol:
            break
    P = 0.5 * (P + P.T)
    return T, P, r_pt, s_pl


def contact_motion(Q_prev: Array, Q_now: Array) -> Array | None:
    """The rigid motion (4, 4, palm frame) that carries the held contacts from their previous
    to their current palm positions (the object follows sticking fingers: the kinematic
    prediction), or None with fewer than three contacts or a degenerate set."""
    if len(Q_now) < 3:
        return None
    from ..errors import DegenerateContacts
    from .rigid import solve_rigid

    try:
        return solve_rigid(Q_prev, Q_now).T_palm_object
    except DegenerateContacts:
        return None


def process_noise(
    dt: float,
    turn: float,
    move: float,
    *,
    q_rot: float,
    q_trans: float,
    motion_fraction: float,
) -> Array:
    """Diagonal (6, 6) process noise: a random walk (``q_rot`` [rad/sqrt(s)], ``q_trans``
    [m/sqrt(s)]) plus ``motion_fraction`` of the predicted motion (``turn`` [rad], ``move``
    [m]) as a standard deviation (a motion predicted from the fingers is wrong in proportion to
    its size, the odometry model)."""
    sr = q_rot * q_rot * dt + (motion_fraction * turn) ** 2
    st = q_trans * q_trans * dt + (motion_fraction * move) ** 2
    return np.diag([sr, sr, sr, st, st, st])


def rotation_angle(R: Array) -> float:
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return math.acos(max(-1.0, min(1.0, c)))


def begin_update(
    t_last: float | None,
    sample: TactileSample,
    anchors: dict[str, Array],
    sensor: dict[str, Array],
) -> tuple[Array, float]:
    """The checks and bookkeeping every filter starts an update with: times strictly
    increasing, finite palm contacts (the bad fingers named), and the anchors (and sensor
    readings) of fingers that lifted off forgotten. Returns the palm contacts (N, 3) [m] and
    the step ``dt`` [s] (0 for the first sample)."""
    if t_last is not None and not sample.t > t_last:
        raise ValueError(f"sample time must increase: got t={sample.t} after t={t_last}")
    Q = sample.ps_palm
    if not math.isfinite(sum(Q.ravel().tolist())):  # one pass on floats (inf - inf is NaN)
        bad = [f for f, p in zip(sample.fingers, Q, strict=True) if not np.isfinite(p).all()]
        raise DegenerateContacts(f"palm contacts must be finite at t={sample.t}: {bad}")
    for f in [f for f in anchors if f not in sample.fingers]:
        del anchors[f]
        sensor.pop(f, None)
    return Q, (0.0 if t_last is None else sample.t - t_last)


def tip_frames(sample: TactileSample) -> dict[str, tuple[Array, Array]]:
    """Each contact's fingertip (sensor) frame in the palm, ``finger -> (R, o)``, from the
    finger kinematics (Eq 17: ``q = R s + o``, so ``o = q - R s``), or ``{}`` when the sample
    does not carry the sensor-frame contact and orientation."""
    if sample.ps_sensor is None or sample.Rs_palm_sensor is None:
        return {}
    Rs = sample.Rs_palm_sensor
    os_ = sample.ps_palm - np.einsum("nij,nj->ni", Rs, sample.ps_sensor)
    return {f: (Rs[i], os_[i]) for i, f in enumerate(sample.fingers)}


def held_motion(
    q_prev: dict[str, Array],
    fingers: tuple[str, ...],
    Q: Array,
    tips_prev: dict[str, tuple[Array, Array]] | None = None,
    tips_now: dict[str, tuple[Array, Array]] | None = None,
) -> tuple[list[int], Array | None]:
    """The rigid motion (4, 4) of the contacts held since the last sample (indices into
    ``fingers``), or None with fewer than three or when they cannot fix one.

    With the fingertip frames of both samples (:func:`tip_frames`, every held finger), the
    object's points at the previous contacts are carried by their fingertips' own motion
    (``R1 R0^T (q0 - o0) + o1``): where a contact sticks or rolls, the object's material point
    there moves with the fingertip body, while the contact point itself moves over both
    surfaces as they roll and carries the sensing noise of Eq 18 into every step (odometry
    drift). Without them, the contacts' own palm positions are used."""
    held = [i for i, f in enumerate(fingers) if f in q_prev]
    if len(held) < 3:
        return held, None
    Qp = np.array([q_prev[fingers[i]] for i in held])
    if (
        tips_prev
        and tips_now
        and all(fingers[i] in tips_prev and fingers[i] in tips_now for i in held)
    ):
        targets = np.empty_like(Qp)
        for k, i in enumerate(held):
            R0, o0 = tips_prev[fingers[i]]
            R1, o1 = tips_now[fingers[i]]
            targets[k] = R1 @ (R0.T @ (Qp[k] - o0)) + o1
        return held, contact_motion(Qp, targets)
    return held, contact_motion(Qp, Q[held])
