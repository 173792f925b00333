"""The marker set's joint pose fit, compiled (numba).

:meth:`~workbench.vision.markerset.MarkerSetEstimator._solve` is Levenberg-Marquardt on the
reprojection error of a few dozen corners: each of its up to 20 iterations was a dozen numpy
calls on (2N, 7) arrays, whose fixed cost per call, not the arithmetic, was the time. Here the
whole loop (residuals, Jacobian, normal equations with the edge offset's prior, the Rodrigues
update, the accept/reject and stop rules) is one compiled call, with the same arithmetic in
the same order as the numpy code it replaces (``tests/_ref_joint.py`` keeps that code; the
tests compare the two; sums of a few products may round differently from numpy's BLAS, by
~1e-16 relative). The damped normal equations are solved by
:func:`~workbench.vision._jit.solve_small` (partial pivoting, as the OpenCV LU the numpy loop
called). Also compiled: the joint fit's seed loop (:func:`joint_fit`: the skips of seeds near
one already run or whose raw reprojection error is far off, one solve per seed run), the
covariance ``s^2 (J^T J)^-1``, the extent of the labels facing the camera (the detection
window) and the largest eigenvalue of the position covariance.

One-time cost: the first call of a fresh checkout compiles these kernels (measured 12 s on
the 2-core machine at load 2.2, about a minute at load 5.4; most of it :func:`joint_fit`);
numba caches them on disk and later processes load them in about 0.4 s.

Conventions as in :mod:`workbench.vision.markerset`: ``T_camera_object = (R, t)``, corners
``X`` (N, 3) in the object frame moved ``b`` [m] along ``D`` (N, 3) (the edge offset), image
corners ``x`` (N, 2) in undistorted pixels, pinhole ``fx, fy, cx, cy``; residuals ``(2N,)``
interleaved (u0, v0, u1, ...), the Jacobian (2N, n_par) with respect to (rotation vector in
camera axes about the object origin [rad], translation [m], and with ``n_par`` 7 ``b``).
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import njit, solve_small


@njit
def _absmax(v: np.ndarray, n: int) -> float:
    """``np.abs(v[:n]).max()`` (nan when any entry is nan, as numpy's)."""
    m = abs(v[0])
    for i in range(1, n):
        a = abs(v[i])
        if a != a:
            return a
        if a > m:
            m = a
    return m


@njit
def rodrigues(v0: float, v1: float, v2: float) -> np.ndarray:
    """The rotation matrix (3, 3) of the rotation vector ``(v0, v1, v2)`` [rad]
    (:func:`workbench.vision.markerset._rodrigues`'s arithmetic)."""
    th = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    R = np.zeros((3, 3))
    if th < 1e-12:
        R[0, 0] = R[1, 1] = R[2, 2] = 1.0
        return R
    x, y, z = v0 / th, v1 / th, v2 / th
    s, c1 = math.sin(th), 1.0 - math.cos(th)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    R[0, 0] = 1.0 + c1 * (-zz - yy)
    R[0, 1] = -s * z + c1 * xy
    R[0, 2] = s * y + c1 * xz
    R[1, 0] = s * z + c1 * xy
    R[1, 1] = 1.0 + c1 * (-zz - xx)
    R[1, 2] = -s * x + c1 * yz
    R[2, 0] = -s * y + c1 * xz
    R[2, 1] = s * x + c1 * yz
    R[2, 2] = 1.0 + c1 * (-yy - xx)
    return R


@njit
def residuals_into(
    R: np.ndarray,
    t: np.ndarray,
    b: float,
    X: np.ndarray,
    D: np.ndarray,
    x: np.ndarray,
    n_par: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    r: np.ndarray,
    J: np.ndarray,
) -> bool:
    """Residuals into ``r`` (2N,) and the Jacobian into ``J`` (2N, n_par); False (``r``,
    ``J`` then not to be used) when a corner is within 1e-6 m of the camera plane or behind
    it (the smallest depth compared as numpy's ``min``: a nan depth makes it nan, no
    failure)."""
    N = X.shape[0]
    zmin = math.inf
    for i in range(N):
        if n_par == 7:
            p0 = X[i, 0] + b * D[i, 0]
            p1 = X[i, 1] + b * D[i, 1]
            p2 = X[i, 2] + b * D[i, 2]
        else:
            p0, p1, p2 = X[i, 0], X[i, 1], X[i, 2]
        qx = p0 * R[0, 0] + p1 * R[0, 1] + p2 * R[0, 2]  # camera axes, about the object origin
        qy = p0 * R[1, 0] + p1 * R[1, 1] + p2 * R[1, 2]
        qz = p0 * R[2, 0] + p1 * R[2, 1] + p2 * R[2, 2]
        z = qz + t[2]
        if z != z:
            zmin = z
        elif z < zmin:
            zmin = z
        iz = 1.0 / z
        xn = (qx + t[0]) * iz
        yn = (qy + t[1]) * iz
        ru, rv = 2 * i, 2 * i + 1
        r[ru] = xn * fx + cx - x[i, 0]
        r[rv] = yn * fy + cy - x[i, 1]
        fz, gz = fx * iz, fy * iz
        J[ru, 0] = -fz * qy * xn
        J[ru, 1] = fz * (qz + qx * xn)
        J[ru, 2] = -fz * qy
        J[ru, 3] = fz
        J[ru, 4] = 0.0
        J[ru, 5] = -fz * xn
        J[rv, 0] = -gz * (qz + qy * yn)
        J[rv, 1] = gz * qx * yn
        J[rv, 2] = gz * qx
        J[rv, 3] = 0.0
        J[rv, 4] = gz
        J[rv, 5] = -gz * yn
        if n_par == 7:
            d0, d1, d2 = D[i, 0], D[i, 1], D[i, 2]
            rd0 = d0 * R[0, 0] + d1 * R[0, 1] + d2 * R[0, 2]
            rd1 = d0 * R[1, 0] + d1 * R[1, 1] + d2 * R[1, 2]
            rd2 = d0 * R[2, 0] + d1 * R[2, 1] + d2 * R[2, 2]
            J[ru, 6] = fz * (rd0 - xn * rd2)
            J[rv, 6] = gz * (rd1 - yn * rd2)
    return not (zmin <= 1e-6)


@njit
def residuals(
    R: np.ndarray,
    t: np.ndarray,
    b: float,
    X: np.ndarray,
    D: np.ndarray,
    x: np.ndarray,
    n_par: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> tuple[bool, np.ndarray, np.ndarray]:
    """:func:`residuals_into` into new arrays: ``(ok, r (2N,), J (2N, n_par))``."""
    N = X.shape[0]
    r = np.empty(2 * N)
    J = np.empty((2 * N, n_par))
    ok = residuals_into(R, t, b, X, D, x, n_par, fx, fy, cx, cy, r, J)
    return ok, r, J


@njit
def _dot(a: np.ndarray) -> float:
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i]
    return s


@njit
def _normal_equations(J: np.ndarray, r: np.ndarray, H: np.ndarray, g: np.ndarray) -> None:
    """``H = J^T J`` (symmetric, both halves) and ``g = J^T r``."""
    m, n = J.shape
    for a in range(n):
        for c in range(a, n):
            s = 0.0
            for i in range(m):
                s += J[i, a] * J[i, c]
            H[a, c] = s
            H[c, a] = s
        s = 0.0
        for i in range(m):
            s += J[i, a] * r[i]
        g[a] = s


@njit
def lm_solve(
    T_camera_palm: np.ndarray,
    T_palm_camera: np.ndarray,
    T0: np.ndarray,
    X: np.ndarray,
    D: np.ndarray,
    x: np.ndarray,
    counts: np.ndarray,
    n_par: int,
    w2: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> tuple[bool, np.ndarray, float, np.ndarray, float, np.ndarray]:
    """Levenberg-Marquardt from ``T0`` (T_palm_object) with
    :meth:`~workbench.vision.markerset.MarkerSetEstimator._solve`'s rules: ``(ok,
    T_palm_object (4, 4), SSR [px^2], per-marker RMS [px] (len(counts),), b [m], J (2N,
    n_par) at the result)``; ok False when the start has a corner behind the camera or the
    damped normal equations are singular (an exactly zero pivot). ``counts``: corners per
    marker, in order; ``w2`` the edge offset prior's weight squared (0 with ``n_par`` 6)."""
    N = X.shape[0]
    M2 = 2 * N
    R = np.empty((3, 3))
    p = np.empty(3)
    for i in range(3):  # T_camera_object = T_camera_palm @ T0
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += T_camera_palm[i, k] * T0[k, j]
            if j < 3:
                R[i, j] = s
            else:
                p[i] = s
    b = 0.0
    r = np.empty(M2)
    J = np.empty((M2, n_par))
    r2 = np.empty(M2)
    J2 = np.empty((M2, n_par))
    fail = (False, np.zeros((4, 4)), 0.0, np.zeros(counts.shape[0]), 0.0, J)
    if not residuals_into(R, p, b, X, D, x, n_par, fx, fy, cx, cy, r, J):
        return fail
    cost = _dot(r) + w2 * b * b
    lam = 1e-6
    H = np.empty((n_par, n_par))
    g = np.empty(n_par)
    R2 = np.empty((3, 3))
    p2 = np.empty(3)
    for _ in range(20):
        _normal_equations(J, r, H, g)
        if n_par == 7:
            H[6, 6] += w2
            g[6] += w2 * b
        for a in range(n_par):  # the diagonal
            H[a, a] *= 1.0 + lam
        ok, sol = solve_small(H, g)
        if not ok:
            return fail
        step = -sol
        amax = _absmax(step, 6)  # [rad, m]
        if amax < 1e-7 and lam < 1e-3:
            break  # converged (the next step would change the pose by less)
        dR = rodrigues(step[0], step[1], step[2])
        for i in range(3):
            for j in range(3):
                R2[i, j] = dR[i, 0] * R[0, j] + dR[i, 1] * R[1, j] + dR[i, 2] * R[2, j]
            p2[i] = p[i] + step[3 + i]
        b2 = b + step[6] if n_par == 7 else 0.0
        if residuals_into(R2, p2, b2, X, D, x, n_par, fx, fy, cx, cy, r2, J2):
            c2 = _dot(r2) + w2 * b2 * b2
        else:
            c2 = math.inf
        if c2 <= cost:
            # Gauss-Newton converges quadratically here: after a step of 1e-6 [rad, m] the
            # next would move the pose by about its square
            done = (lam < 1e-3 and amax < 1e-6) or (cost - c2 <= 1e-10 * cost)
            R, R2 = R2, R
            p, p2 = p2, p
            r, r2 = r2, r
            J, J2 = J2, J
            b, cost = b2, c2
            lam = max(lam * 0.1, 1e-9)
            if done:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    T = np.zeros((4, 4))  # T_palm_object = T_palm_camera @ (R, p)
    for i in range(3):
        for j in range(3):
            T[i, j] = (
                T_palm_camera[i, 0] * R[0, j]
                + T_palm_camera[i, 1] * R[1, j]
                + T_palm_camera[i, 2] * R[2, j]
            )
        T[i, 3] = (
            T_palm_camera[i, 0] * p[0]
            + T_palm_camera[i, 1] * p[1]
            + T_palm_camera[i, 2] * p[2]
            + T_palm_camera[i, 3]
        )
    T[3, 3] = 1.0
    ssr = _dot(r)
    pm = np.empty(counts.shape[0])
    s0 = 0
    for k in range(counts.shape[0]):
        c = counts[k]
        s = 0.0
        for i in range(s0, s0 + c):
            s += r[2 * i] * r[2 * i] + r[2 * i + 1] * r[2 * i + 1]
        pm[k] = math.sqrt(s / c)
        s0 += c
    return True, T, ssr, pm, b, J


@njit
def raw_sq_error(
    T_camera_palm: np.ndarray,
    T_palm_object: np.ndarray,
    X: np.ndarray,
    x: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> float:
    """The squared reprojection error [px^2] summed over the corners ``X`` (N, 3) (no edge
    offset) at ``T_palm_object`` against ``x`` (N, 2); inf when a corner is within 1e-6 m of
    the camera plane or behind it (the joint fit's seed pre-check)."""
    R = np.empty((3, 3))
    p = np.empty(3)
    for i in range(3):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += T_camera_palm[i, k] * T_palm_object[k, j]
            if j < 3:
                R[i, j] = s
            else:
                p[i] = s
    zmin = math.inf
    raw = 0.0
    for i in range(X.shape[0]):
        p0, p1, p2 = X[i, 0], X[i, 1], X[i, 2]
        z = p0 * R[2, 0] + p1 * R[2, 1] + p2 * R[2, 2] + p[2]
        if z != z:
            zmin = z
        elif z < zmin:
            zmin = z
        u = (p0 * R[0, 0] + p1 * R[0, 1] + p2 * R[0, 2] + p[0]) / z * fx + cx - x[i, 0]
        v = (p0 * R[1, 0] + p1 * R[1, 1] + p2 * R[1, 2] + p[1]) / z * fy + cy - x[i, 1]
        raw += u * u + v * v
    if zmin <= 1e-6:
        return math.inf
    return raw


@njit
def covariance(
    J: np.ndarray, n_par: int, w2: float, ssr: float, min_s2: float, B: np.ndarray
) -> np.ndarray:
    """``B (s^2 (J^T J + prior)^-1)[:6, :6] B^T`` (6, 6): ``s^2 = max(ssr / max(2N - n_par,
    1), min_s2)``, the edge offset's prior ``w2`` on the 7th parameter (then marginalised),
    ``B`` (6, 6) camera axes to palm axes; all inf when ``J^T J`` is singular (an exactly
    zero pivot, where ``numpy.linalg.inv`` raises)."""
    m = J.shape[0]
    dof = max(m - n_par, 1)
    s2 = max(ssr / dof, min_s2)
    H = np.empty((n_par, n_par))
    for a in range(n_par):
        for c in range(a, n_par):
            s = 0.0
            for i in range(m):
                s += J[i, a] * J[i, c]
            H[a, c] = s
            H[c, a] = s
    if n_par == 7:
        H[6, 6] += w2
    C = np.empty((6, 6))
    e = np.zeros(n_par)
    for j in range(6):  # the pose's columns of the inverse
        e[:] = 0.0
        e[j] = 1.0
        ok, col = solve_small(H, e)
        if not ok:
            return np.full((6, 6), np.inf)
        for i in range(6):
            C[i, j] = s2 * col[i]
    BC = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += B[i, k] * C[k, j]
            BC[i, j] = s
    out = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            s = 0.0
            for k in range(6):
                s += BC[i, k] * B[j, k]
            out[i, j] = s
    return out


@njit
def angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Geodesic angle [rad] between the rotation blocks ``[:3, :3]`` of ``Ra`` and ``Rb``
    (:func:`workbench.vision.aruco._angle_between`: a nan trace gives pi, as Python's
    ``min``/``max`` clamp does)."""
    s = 0.0
    for i in range(3):
        for j in range(3):
            s += Ra[i, j] * Rb[i, j]
    c = 0.5 * (s - 1.0)
    if c != c:
        return math.pi
    return math.acos(min(1.0, max(-1.0, c)))


@njit
def joint_fit(
    T_camera_palm: np.ndarray,
    T_palm_camera: np.ndarray,
    seeds: np.ndarray,
    X: np.ndarray,
    D: np.ndarray,
    x: np.ndarray,
    counts: np.ndarray,
    n_par: int,
    w2: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    close: float,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`~workbench.vision.markerset.MarkerSetEstimator._joint`'s seed loop: from each
    seed T_palm_object of ``seeds`` (S, 4, 4) in order, :func:`lm_solve`, skipping a seed
    within ``close`` [rad] of one already run and, once a minimum is found, one whose raw
    squared error (:func:`raw_sq_error`) is inf or above 25x the best minimum's SSR plus 4
    px^2 a corner. ``(n, Ts (S, 4, 4), SSR (S,), per-marker RMS (S, M), b (S,), J (S, 2N,
    n_par))``: the first ``n`` entries are the minima found, in the order they were."""
    S = seeds.shape[0]
    N = X.shape[0]
    M = counts.shape[0]
    Ts = np.zeros((S, 4, 4))
    ssr = np.zeros(S)
    pm = np.zeros((S, M))
    bs = np.zeros(S)
    Js = np.zeros((S, 2 * N, n_par))
    tried = np.zeros(S, dtype=np.int64)  # indices of the seeds run
    n_tried = 0
    n = 0
    best = math.inf
    for s in range(S):
        T_seed = seeds[s]
        near = False
        for q in range(n_tried):
            if angle_between(T_seed, seeds[tried[q]]) < close:
                near = True
                break
        if near:
            continue
        if n > 0:
            raw = raw_sq_error(T_camera_palm, T_seed, X, x, fx, fy, cx, cy)
            if raw == math.inf or raw > 25.0 * best + 4.0 * N:
                continue
        tried[n_tried] = s
        n_tried += 1
        ok, T, e2, pmk, b, J = lm_solve(
            T_camera_palm, T_palm_camera, T_seed, X, D, x, counts, n_par, w2, fx, fy, cx, cy
        )
        if ok:
            Ts[n] = T
            ssr[n] = e2
            pm[n] = pmk
            bs[n] = b
            Js[n] = J
            n += 1
            best = min(best, e2)
    return n, Ts, ssr, pm, bs, Js


@njit
def view_extent(
    T_camera_palm: np.ndarray,
    T_palm_object: np.ndarray,
    centres: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    radius: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> tuple[bool, float, float, float, float, float, float]:
    """The pixel extent of the labels that face the camera at ``T_palm_object``
    (:meth:`~workbench.vision.markerset.MarkerSetEstimator._view_box`'s arithmetic): ``(ok,
    u min, v min, u max, v max, the largest facing label's radius over its depth, the
    smallest facing label's)``; ok False
    when no label faces the camera (more than 15 deg from edge-on: ``cos > 0.26 |centre|``)
    or a facing label's corner is within 1 mm of the camera plane. ``centres`` (M, 3),
    ``normals`` (M, 3), ``labels`` (M, 4, 3) in the object frame, ``radius`` (M,) [m]."""
    R = np.empty((3, 3))
    p = np.empty(3)
    for i in range(3):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += T_camera_palm[i, k] * T_palm_object[k, j]
            if j < 3:
                R[i, j] = s
            else:
                p[i] = s
    umin = vmin = math.inf
    umax = vmax = -math.inf
    zmin = math.inf
    side = -math.inf
    small = math.inf
    any_facing = False
    for m in range(centres.shape[0]):
        c0, c1, c2 = centres[m, 0], centres[m, 1], centres[m, 2]
        q0 = c0 * R[0, 0] + c1 * R[0, 1] + c2 * R[0, 2] + p[0]  # camera frame
        q1 = c0 * R[1, 0] + c1 * R[1, 1] + c2 * R[1, 2] + p[1]
        q2 = c0 * R[2, 0] + c1 * R[2, 1] + c2 * R[2, 2] + p[2]
        n0, n1, n2 = normals[m, 0], normals[m, 1], normals[m, 2]
        a0 = n0 * R[0, 0] + n1 * R[0, 1] + n2 * R[0, 2]
        a1 = n0 * R[1, 0] + n1 * R[1, 1] + n2 * R[1, 2]
        a2 = n0 * R[2, 0] + n1 * R[2, 1] + n2 * R[2, 2]
        cos = -(a0 * q0 + a1 * q1 + a2 * q2)
        if not cos > 0.26 * math.sqrt(q0 * q0 + q1 * q1 + q2 * q2):
            continue
        any_facing = True
        r = radius[m] / q2
        if r > side:
            side = r
        if r < small:
            small = r
        for k in range(labels.shape[1]):
            l0, l1, l2 = labels[m, k, 0], labels[m, k, 1], labels[m, k, 2]
            z = l0 * R[2, 0] + l1 * R[2, 1] + l2 * R[2, 2] + p[2]
            if z < zmin:
                zmin = z
            u = (l0 * R[0, 0] + l1 * R[0, 1] + l2 * R[0, 2] + p[0]) / z * fx + cx
            v = (l0 * R[1, 0] + l1 * R[1, 1] + l2 * R[1, 2] + p[1]) / z * fy + cy
            umin = min(umin, u)
            umax = max(umax, u)
            vmin = min(vmin, v)
            vmax = max(vmax, v)
    if not any_facing or zmin <= 1e-3:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return True, umin, vmin, umax, vmax, side, small


@njit
def position_variance_max(C: np.ndarray) -> float:
    """The largest eigenvalue of the position block ``C[3:, 3:]`` of a pose covariance (6,
    6) (LAPACK's symmetric solver on the lower triangle, as ``numpy.linalg.eigvalsh``); inf
    when the covariance is not finite (no covariance: a singular fit)."""
    P = C[3:, 3:].copy()
    for i in range(3):
        for j in range(3):
            if not math.isfinite(P[i, j]):
                return math.inf
    return np.linalg.eigvalsh(P).max()
