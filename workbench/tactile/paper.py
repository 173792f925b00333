"""The paper's estimator, exactly as published (Hammoud et al., Section III-A, Eq 5-14).

With points as rows, four contacts give ``W = B M`` (Eq 5-7): ``W`` (4, 3) holds the palm-frame
contacts, ``B = [B1 | B2]`` (4, 4) the object-frame contacts with a column of ones, and
``M = [R^T ; d^T]`` (4, 3). The steps:

1. Eq 8: ``M = B^-1 W`` (exact for four non-coplanar contacts).
2. Eq 9: the 3x3 block ``A = R^T`` is in general not a rotation under noise; its polar
   decomposition by SVD ``A = U S V^T`` gives ``R~ = U V^T`` (with the det fix: the sign of the
   smallest singular direction is flipped when ``det(U V^T) < 0``) and ``P = V S V^T``.
   The correction factor of Fig. 5c/d is ``eps = ||A - R~||_F``.
3. Eq 10-11: the translation is refit with the rotation fixed, ``d~ = B2^+ (W - B1 R~)``; as
   ``B2`` is a column of ones, ``B2^+`` is the mean: ``d~`` is the mean residual.
4. Eq 12: the sequential refinement, iterated ``k = 1..K``:
   ``Delta = (B1 R~_{k-1})^+ (W - B2 d~_{k-1})`` (left pseudo-inverse: ``B1 R~`` is 4x3),
   ``Delta = Delta~ P`` (polar), ``R~_k = R~_{k-1} Delta~``, ``d~_k = B2^+ (W - B1 R~_k)``,
   stopping early when ``||Delta~ - I||_F < tol``. The paper reports ~80 iterations per update.
5. Eq 13: fitting error ``e = ||W - B M~||_F / sqrt(N)``.

Three contacts (Eq 14): a fourth point is synthesized in both frames as the triangle's centroid
lifted ``u`` metres along the triangle's normal (same vertex order in both frames, so the two
normals correspond).

More than four contacts: the paper uses exactly four. This implementation takes the four
contacts whose ``B`` (Eq 6) is best conditioned,
ties broken by order (reciprocal condition number of ``B`` >= ``SINGULAR_RCOND``).
When every choice of four is (nearly) coplanar -- four fingertips around
a cylinder at one height -- ``B`` is singular and Eq 8 has no solution; the method then uses the
three contacts of largest triangle area with the Eq 14 lifted point, the paper's own device for
keeping ``B`` invertible, and says so in ``PoseEstimate.method`` (``"paper-eq14"``).

Note (NOTES.md, Arun 1987, Umeyama 1991): the affine solve + polar projection is not the
least-squares rigid fit; see :func:`workbench.tactile.rigid.solve_rigid` for that.
"""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike

from ..errors import DegenerateContacts
from ._smallfit import check_small
from .estimate import COLLINEAR_RATIO, DUPLICATE_TOL, Array, PoseEstimate, check_contacts, make_T

#: ``B`` whose reciprocal condition number is below this is treated as singular (coplanar).
SINGULAR_RCOND = 1e-6


def polar_rotation(A: Array) -> tuple[Array, Array]:
    """Polar decomposition ``A = R~ P`` (Eq 9) with ``R~`` in SO(3).

    Args:
        A: (3, 3) matrix.
    Returns:
        ``(R~, P)``: the nearest rotation (det fix applied: when ``det(U V^T) < 0`` the
        column of ``U`` of the smallest singular value is negated) and ``P = V S V^T``.
    """
    U, S, Vt = np.linalg.svd(A)
    if np.linalg.det(U @ Vt) < 0.0:
        U = U.copy()
        U[:, -1] = -U[:, -1]
        S = S.copy()
        S[-1] = -S[-1]
    return U @ Vt, (Vt.T * S) @ Vt


def _polar_floats(a: list[float], max_iter: int = 40) -> list[float] | None:
    """The rotation factor of Eq 9 for a row-major 3x3 ``a`` with ``det(a) > 0``, on Python
    floats: Higham's Newton iteration ``X <- (g X + X^-T / g) / 2`` with determinant scaling
    ``g = |det X|^(-1/3)``, which converges quadratically to the orthogonal polar factor
    ``U V^T`` (for ``det(a) > 0`` the same rotation as the SVD form with its det fix).

    Returns None when the det fix would act (``det(a) <= 0``), ``a`` is near singular, or the
    iteration does not settle: then use :func:`polar_rotation`. numpy's per-call cost on 3x3
    arrays is what made the Eq 12 loop slow (80 SVDs per update); this is about 10x cheaper.
    """
    x0, x1, x2, x3, x4, x5, x6, x7, x8 = a
    scale = abs(x0) + abs(x1) + abs(x2) + abs(x3) + abs(x4) + abs(x5) + abs(x6) + abs(x7) + abs(x8)
    if not math.isfinite(scale) or scale == 0.0:
        return None
    for _ in range(max_iter):
        # cofactors of X: X^-T = C / det
        c0 = x4 * x8 - x5 * x7
        c1 = x5 * x6 - x3 * x8
        c2 = x3 * x7 - x4 * x6
        det = x0 * c0 + x1 * c1 + x2 * c2
        if not det > 1e-12 * scale**3:
            return None
        c3 = x2 * x7 - x1 * x8
        c4 = x0 * x8 - x2 * x6
        c5 = x1 * x6 - x0 * x7
        c6 = x1 * x5 - x2 * x4
        c7 = x2 * x3 - x0 * x5
        c8 = x0 * x4 - x1 * x3
        g = det ** (-1.0 / 3.0)
        h = 0.5 / (g * det)
        g *= 0.5
        y0, y1, y2 = g * x0 + h * c0, g * x1 + h * c1, g * x2 + h * c2
        y3, y4, y5 = g * x3 + h * c3, g * x4 + h * c4, g * x5 + h * c5
        y6, y7, y8 = g * x6 + h * c6, g * x7 + h * c7, g * x8 + h * c8
        step = (
            (y0 - x0) ** 2 + (y1 - x1) ** 2 + (y2 - x2) ** 2 + (y3 - x3) ** 2 + (y4 - x4) ** 2
            + (y5 - x5) ** 2 + (y6 - x6) ** 2 + (y7 - x7) ** 2 + (y8 - x8) ** 2
        )  # fmt: skip
        x0, x1, x2, x3, x4, x5, x6, x7, x8 = y0, y1, y2, y3, y4, y5, y6, y7, y8
        scale = 3.0  # X is near orthogonal from here on: |X|_1 ~ 3
        if step < 1e-30:  # |X_k+1 - X_k|_F < 1e-15
            return [x0, x1, x2, x3, x4, x5, x6, x7, x8]
    return None


def _polar(a: list[float]) -> list[float]:
    """Eq 9's rotation factor of row-major ``a``: the float iteration, else the SVD with its
    det fix."""
    r = _polar_floats(a)
    if r is None:
        r = polar_rotation(np.array(a).reshape(3, 3))[0].ravel().tolist()
    return r


def synthesize_fourth(P3: Array, Q3: Array, lift: float) -> tuple[Array, Array]:
    """Eq 14: centroid of the three contacts lifted ``lift`` [m] along the triangle normal.

    Returns the new point in the object frame and in the palm frame, each (3,).
    """
    out = []
    for X in (P3, Q3):
        n = np.cross(X[1] - X[0], X[2] - X[0])
        norm = np.linalg.norm(n)
        if norm < 1e-15:
            raise DegenerateContacts(f"the three contacts are collinear: {X.tolist()}")
        out.append(X.mean(axis=0) + lift * n / norm)
    return out[0], out[1]


def _rcond_B(X: Array) -> float:
    """Reciprocal condition number of ``B = [X | 1]`` (Eq 6) for four contacts X (4, 3)."""
    s = np.linalg.svd(np.hstack([X, np.ones((4, 1))]), compute_uv=False)
    return float(s[-1] / s[0])


def _pick_four(P: Array) -> tuple[tuple[int, ...] | None, float]:
    """The four contacts with the best-conditioned ``B``, or None if all are ~coplanar (ties
    go to the first choice in ``combinations`` order; one batched SVD for every choice)."""
    choices = list(combinations(range(len(P)), 4))
    X = P[np.array(choices)]  # (C, 4, 3)
    Bs = np.concatenate([X, np.ones((len(choices), 4, 1))], axis=2)
    s = np.linalg.svd(Bs, compute_uv=False)
    rc = s[:, -1] / s[:, 0]
    best_rc = float(rc.max())
    k = int(np.argmax(rc * (1 + 1e-12) >= best_rc))
    if best_rc < SINGULAR_RCOND:
        return None, best_rc
    return choices[k], float(rc[k])


def _pick_three(P: Array) -> tuple[int, ...]:
    best, best_area = (0, 1, 2), -1.0
    for idx in combinations(range(len(P)), 3):
        X = P[list(idx)]
        area = float(np.linalg.norm(np.cross(X[1] - X[0], X[2] - X[0])))
        if area > best_area * (1 + 1e-12):
            best, best_area = idx, area
    return best


def solve_paper(
    ps_object: ArrayLike,
    ps_palm: ArrayLike,
    *,
    lift: float = 0.01,
    refine_iterations: int = 80,
    tol: float = 1e-12,
) -> PoseEstimate:
    """The paper's pose estimator (Eq 5-14), exactly as published.

    Minimizes nothing globally: it solves the linear system ``W = B M`` (Eq 8), projects the
    rotation block onto SO(3) (Eq 9), refits the translation (Eq 11) and refines sequentially
    (Eq 12). See the module docstring for the choice of four contacts when more are given.

    Args:
        ps_object: (N, 3) contacts in the object frame [m], N >= 3.
        ps_palm: (N, 3) the same contacts in the palm frame [m].
        lift: ``u`` of Eq 14 [m]: how far the synthesized fourth point is lifted off the
            triangle of three contacts.
        refine_iterations: maximum iterations of Eq 12 (0 disables the refinement).
        tol: the refinement stops when ``||Delta~ - I||_F < tol``.

    Returns:
        A :class:`PoseEstimate` with ``fitting_error`` (Eq 13), ``correction`` (eps of the
        Eq 8 solution) and ``iterations``.

    Raises:
        DegenerateContacts: < 3 contacts, NaN/inf, duplicates, collinear, mismatched shapes.
    """
    P = np.asarray(ps_object, dtype=float)
    Q = np.asarray(ps_palm, dtype=float)
    if P.ndim == 2 and P.shape == Q.shape and P.shape[1] == 3 and 3 <= len(P) <= 12:
        msg = check_small(P.tolist(), Q.tolist(), DUPLICATE_TOL, COLLINEAR_RATIO)  # floats
        if msg is not None:
            raise DegenerateContacts(msg)
    else:
        P, Q = check_contacts(P, Q)
    if not np.isfinite(lift) or lift <= 0.0:
        raise ValueError(f"lift must be a positive length in metres, got {lift}")
    if refine_iterations < 0:
        raise ValueError(f"refine_iterations must be >= 0, got {refine_iterations}")
    method = "paper"
    four, _rc = _pick_four(P) if len(P) >= 4 else (None, 0.0)
    if four is not None:
        used: tuple[int, ...] = four
        P4, Q4 = P[list(four)], Q[list(four)]
    else:
        three = _pick_three(P) if len(P) > 3 else (0, 1, 2)
        p4, q4 = synthesize_fourth(P[list(three)], Q[list(three)], lift)
        P4 = np.vstack([P[list(three)], p4])
        Q4 = np.vstack([Q[list(three)], q4])
        used = (*three, -1)
        if len(P) >= 4:
            method = "paper-eq14"
    B = np.hstack([P4, np.ones((4, 1))])
    W = Q4
    # Eq 8
    M = np.linalg.solve(B, W)
    A: Array = np.asarray(M[:3], dtype=np.float64)  # = R^T in the paper's row convention (Eq 7)
    B1 = B[:, :3]
    # Eq 9 (in the paper's row convention, R_p = R^T)
    r = _polar(A.ravel().tolist())
    correction = float(np.linalg.norm(A - np.array(r).reshape(3, 3)))
    # Eq 11 and Eq 12 on Python floats (3x3 products; numpy's per-call cost dominated them).
    # With B2 a column of ones, B2^+ (W - B1 R~) is the mean row: d~ = mean(W) - mean(B1) R~.
    # (B1 R~)^+ = R~^T B1^+ for a rotation R~, and B1^+ (W - B2 d~) = G - g d~^T with
    # G = B1^+ W and g = B1^+ 1: one pseudo-inverse per solve, not per iteration.
    B1_pinv = np.linalg.pinv(B1)
    G = (B1_pinv @ W).ravel().tolist()
    gx, gy, gz = B1_pinv.sum(axis=1).tolist()
    wx, wy, wz = W.mean(axis=0).tolist()
    bx, by, bz = B1.mean(axis=0).tolist()

    def refit(r: list[float]) -> tuple[float, float, float]:  # Eq 11
        return (
            wx - (bx * r[0] + by * r[3] + bz * r[6]),
            wy - (bx * r[1] + by * r[4] + bz * r[7]),
            wz - (bx * r[2] + by * r[5] + bz * r[8]),
        )

    dx, dy, dz = refit(r)
    iterations = 0
    for _ in range(refine_iterations):
        # Delta = R~^T (G - g d~^T)
        e = (
            G[0] - gx * dx, G[1] - gx * dy, G[2] - gx * dz,
            G[3] - gy * dx, G[4] - gy * dy, G[5] - gy * dz,
            G[6] - gz * dx, G[7] - gz * dy, G[8] - gz * dz,
        )  # fmt: skip
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
        delta = [
            r0 * e[0] + r3 * e[3] + r6 * e[6], r0 * e[1] + r3 * e[4] + r6 * e[7],
            r0 * e[2] + r3 * e[5] + r6 * e[8],
            r1 * e[0] + r4 * e[3] + r7 * e[6], r1 * e[1] + r4 * e[4] + r7 * e[7],
            r1 * e[2] + r4 * e[5] + r7 * e[8],
            r2 * e[0] + r5 * e[3] + r8 * e[6], r2 * e[1] + r5 * e[4] + r8 * e[7],
            r2 * e[2] + r5 * e[5] + r8 * e[8],
        ]  # fmt: skip
        q0, q1, q2, q3, q4, q5, q6, q7, q8 = _polar(delta)  # Delta = Delta~ P
        r = [
            r0 * q0 + r1 * q3 + r2 * q6, r0 * q1 + r1 * q4 + r2 * q7, r0 * q2 + r1 * q5 + r2 * q8,
            r3 * q0 + r4 * q3 + r5 * q6, r3 * q1 + r4 * q4 + r5 * q7, r3 * q2 + r4 * q5 + r5 * q8,
            r6 * q0 + r7 * q3 + r8 * q6, r6 * q1 + r7 * q4 + r8 * q7, r6 * q2 + r7 * q5 + r8 * q8,
        ]  # fmt: skip
        dx, dy, dz = refit(r)
        iterations += 1
        off = (
            (q0 - 1.0) ** 2 + q1 * q1 + q2 * q2 + q3 * q3 + (q4 - 1.0) ** 2 + q5 * q5
            + q6 * q6 + q7 * q7 + (q8 - 1.0) ** 2
        )  # fmt: skip
        if math.sqrt(off) < tol:
            break
    Rp = np.array(r).reshape(3, 3)
    d = np.array([dx, dy, dz])
    M_fit = np.vstack([Rp, d[None, :]])
    resid = W - B @ M_fit
    fitting_error = float(np.linalg.norm(resid) / np.sqrt(len(W)))  # Eq 13
    return PoseEstimate(
        T_palm_object=make_T(Rp.T, d),
        fitting_error=fitting_error,
        correction=correction,
        iterations=iterations,
        ps_object=P4,
        ps_palm=Q4,
        used=used,
        method=method,
        residuals=np.linalg.norm(resid, axis=1),
    )
