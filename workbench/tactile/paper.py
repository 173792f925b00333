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

from itertools import combinations

import numpy as np
from numpy.typing import ArrayLike

from ..errors import DegenerateContacts
from .estimate import Array, PoseEstimate, check_contacts, make_T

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
    """The four contacts with the best-conditioned ``B``, or None if all are ~coplanar."""
    best, best_rc = None, -1.0
    for idx in combinations(range(len(P)), 4):
        rc = _rcond_B(P[list(idx)])
        if rc > best_rc * (1 + 1e-12):
            best, best_rc = idx, rc
    if best_rc < SINGULAR_RCOND:
        return None, best_rc
    return best, best_rc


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
    P, Q = check_contacts(ps_object, ps_palm)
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
    B1, B2 = B[:, :3], B[:, 3:]
    B2_pinv = np.linalg.pinv(B2)  # = 1/4 [1 1 1 1]
    # Eq 9 (in the paper's row convention, R_p = R^T)
    Rp, _P = polar_rotation(A)
    correction = float(np.linalg.norm(A - Rp))
    # Eq 11
    d = (B2_pinv @ (W - B1 @ Rp)).ravel()
    # Eq 12
    iterations = 0
    I3 = np.eye(3)
    # (B1 R~)^+ = R~^T B1^+ for a rotation R~: one pseudo-inverse per solve, not per iteration
    B1_pinv = np.linalg.pinv(B1)
    for _ in range(refine_iterations):
        Delta = Rp.T @ (B1_pinv @ (W - B2 @ d[None, :]))
        Delta_rot, _Pd = polar_rotation(Delta)
        Rp = Rp @ Delta_rot
        d = (B2_pinv @ (W - B1 @ Rp)).ravel()
        iterations += 1
        if np.linalg.norm(Delta_rot - I3) < tol:
            break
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
