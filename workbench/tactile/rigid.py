"""The least-squares optimal rigid fit (Kabsch/Umeyama without scale) -- the default estimator.

Minimizes ``sum_i w_i || R p_object_i + d - p_palm_i ||^2`` over ``R in SO(3)``, ``d in R^3``
(Arun et al. 1987, Horn 1987, Umeyama 1991). With weighted centroids ``c_o``, ``c_p`` and the
cross-covariance ``H = sum_i w_i (p_object_i - c_o)(p_palm_i - c_p)^T = U S V^T``:
``R = V diag(1, 1, sign det(V U^T)) U^T`` (the reflection fix) and ``d = c_p - R c_o``.
Unlike the paper's affine solve (Eq 8-12) it is optimal for any N >= 3 non-collinear contacts
and needs no synthesized fourth point (Eq 14 adds no information).

:func:`solve_rigid_batch` fits many independent problems at once (B, N, 3) through Horn's
quaternion form, with the largest eigenvalue of Horn's 4x4 matrix found by Newton's method on
its characteristic polynomial (Theobald's QCP, 2005) and the eigenvector from cofactors, all
vectorized; the rare ill-posed members fall back to the SVD.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ..errors import DegenerateContacts
from ._smallfit import ILL_POSED, _det3, horn_quartic, rigid_fit_small
from .estimate import (
    COLLINEAR_RATIO,
    DUPLICATE_TOL,
    Array,
    PoseEstimate,
    check_contacts,
    make_T,
)

#: H's second singular value below this fraction of its first: the contacts only fix a line.
RANK_RATIO = 1e-12
#: Up to this many contacts, solve_rigid runs on Python floats (faster than numpy there).
SMALL_N = 12
_RANGES = [tuple(range(n)) for n in range(SMALL_N + 1)]


def _check_weights(weights: ArrayLike | None, n: int) -> Array | None:
    if weights is None:
        return None
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,):
        raise DegenerateContacts(f"weights must have shape ({n},), got {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        raise DegenerateContacts(f"weights must be finite and >= 0, got {w.tolist()}")
    if np.count_nonzero(w > 0) < 3:
        raise DegenerateContacts(
            f"at least 3 contacts need a positive weight, got weights {w.tolist()}"
        )
    return w / w.sum()


def solve_rigid(
    ps_object: ArrayLike, ps_palm: ArrayLike, *, weights: ArrayLike | None = None
) -> PoseEstimate:
    """Weighted least-squares rigid fit of object-frame contacts onto palm-frame contacts.

    Minimizes ``sum_i w_i || R p_object_i + d - p_palm_i ||^2`` (see the module docstring).
    Up to ``SMALL_N`` contacts the fit runs on Python floats (Horn's quaternion form, the
    tracker's hot path); beyond, or when that form is ill-posed, through numpy's SVD.

    Args:
        ps_object: (N, 3) contacts in the object frame [m], N >= 3, not collinear.
        ps_palm: (N, 3) the same contacts in the palm frame [m].
        weights: (N,) non-negative weights (e.g. inverse noise variance); uniform if None.

    Returns:
        :class:`PoseEstimate` with ``fitting_error`` the RMS residual [m] (Eq 13's form, over
        all N contacts, unweighted), ``residuals`` (N,) [m], ``correction`` 0.0 and
        ``iterations`` 0.

    Raises:
        DegenerateContacts: < 3 contacts, NaN/inf, duplicates, collinear (also after
            weighting: a rank check on the cross-covariance), bad weights, mismatched shapes.
    """
    P = np.asarray(ps_object, dtype=float)
    Q = np.asarray(ps_palm, dtype=float)
    n = P.shape[0] if P.ndim == 2 else -1
    if 3 <= n <= SMALL_N and P.shape == (n, 3) and Q.shape == (n, 3):
        Pl, Ql = P.tolist(), Q.tolist()
        w = None if weights is None else _check_weights(weights, n)
        fit = rigid_fit_small(
            Pl,
            Ql,
            None if w is None else w.tolist(),
            dup_tol=DUPLICATE_TOL,
            collinear_ratio=COLLINEAR_RATIO,
        )
        if isinstance(fit, str):
            raise DegenerateContacts(fit)
        if fit is not None:
            Rl, dl, r = fit
            T = np.array([*Rl[0], dl[0], *Rl[1], dl[1], *Rl[2], dl[2], 0.0, 0.0, 0.0, 1.0]).reshape(
                4, 4
            )
            return PoseEstimate._construct(
                T,
                math.sqrt(sum(x * x for x in r) / n),
                0.0,
                0,
                P,
                Q,
                _RANGES[n],
                (),
                "rigid",
                np.array(r),
            )
    else:
        P, Q = check_contacts(P, Q)
        n = len(P)
        w = _check_weights(weights, n)
    return _solve_rigid_svd(P, Q, w)


def _solve_rigid_svd(P: Array, Q: Array, w: Array | None) -> PoseEstimate:
    """The SVD form of the weighted rigid fit on checked inputs."""
    n = len(P)
    if w is None:
        c_o = P.sum(axis=0) / n
        c_p = Q.sum(axis=0) / n
        H = (P - c_o).T @ (Q - c_p)
    else:
        c_o = w @ P
        c_p = w @ Q
        H = (P - c_o).T @ ((Q - c_p) * w[:, None])
    U, S, Vt = np.linalg.svd(H)
    if S[1] <= RANK_RATIO * S[0]:
        raise DegenerateContacts(
            f"the weighted contacts only fix a line (cross-covariance singular values "
            f"{S.tolist()}); need 3 non-collinear contacts with positive weight"
        )
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0.0:
        Vt = Vt.copy()
        Vt[2] = -Vt[2]
        R = Vt.T @ U.T
    d = c_p - R @ c_o
    resid = Q - P @ R.T - d
    r = np.sqrt(np.einsum("ij,ij->i", resid, resid))
    return PoseEstimate(
        T_palm_object=make_T(R, d),
        fitting_error=float(np.sqrt(np.mean(r * r))),
        correction=0.0,
        iterations=0,
        ps_object=P,
        ps_palm=Q,
        used=tuple(range(n)),
        method="rigid",
        residuals=r,
    )


def _null4(r0: list[Array], r1: list[Array], r2: list[Array]) -> list[Array]:
    """Generalized cross product of three rows of 4 entries each: orthogonal to all three."""
    cols = ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))
    out = []
    for k, (i, j, m) in enumerate(cols):
        det = _det3(r0[i], r0[j], r0[m], r1[i], r1[j], r1[m], r2[i], r2[j], r2[m])
        out.append(det if k % 2 == 0 else -det)
    return out


def solve_rigid_batch(
    ps_object: ArrayLike,
    ps_palm: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    newton_iterations: int = 30,
    chunk: int = 8192,
) -> Array:
    """Vectorized :func:`solve_rigid` over a batch of independent problems.

    Same objective as :func:`solve_rigid` for each member. Works entry by entry on (B,) arrays
    (structure of arrays) so that every numpy call streams contiguous memory.

    Args:
        ps_object: (B, N, 3) object-frame contacts [m].
        ps_palm: (B, N, 3) palm-frame contacts [m].
        weights: optional (B, N) or (N,) non-negative weights.
        newton_iterations: cap on the Newton steps for the largest eigenvalue (it converges
            monotonically from the upper bound ``sqrt(G_o G_p)``; typically < 10 steps).
        chunk: members processed per pass; chunks that fit in the CPU cache run about twice
            as fast as one pass over a large batch.

    Returns:
        Ts_palm_object: (B, 4, 4).

    Raises:
        DegenerateContacts: wrong shapes, N < 3, non-finite values, or a member whose contacts
            are collinear (the message gives its batch index).
    """
    P = np.asarray(ps_object, dtype=float)
    Q = np.asarray(ps_palm, dtype=float)
    if P.ndim != 3 or P.shape[-1] != 3 or P.shape != Q.shape:
        raise DegenerateContacts(
            f"batched contacts must be (B, N, 3) in both frames, got {P.shape} and {Q.shape}"
        )
    nb, n, _ = P.shape
    if n < 3:
        raise DegenerateContacts(f"a pose needs at least 3 contacts, got N={n}")
    if weights is not None:
        wb = np.broadcast_to(np.asarray(weights, dtype=float), P.shape[:2])
    out = np.empty((nb, 4, 4))
    for s in range(0, nb, chunk):
        try:
            out[s : s + chunk] = _solve_chunk(
                P[s : s + chunk],
                Q[s : s + chunk],
                None if weights is None else wb[s : s + chunk],
                newton_iterations,
            )
        except _BadMembers as e:
            raise DegenerateContacts(
                f"contacts of batch members {[s + i for i in e.members]} are {e.what}"
            ) from None
    return out


class _BadMembers(Exception):
    def __init__(self, members: list[int], what: str) -> None:
        self.members, self.what = members, what


def _solve_chunk(P: Array, Q: Array, weights: Array | None, newton_iterations: int) -> Array:
    """One cache-sized pass of :func:`solve_rigid_batch` (inputs already shape-checked)."""
    nb, n, _ = P.shape
    if not (np.isfinite(P).all() and np.isfinite(Q).all()):
        bad_rows = np.flatnonzero(
            ~(np.isfinite(P).all(axis=(1, 2)) & np.isfinite(Q).all(axis=(1, 2)))
        )
        raise _BadMembers(bad_rows[:10].tolist(), "not finite")
    Pt = np.ascontiguousarray(P.transpose(2, 1, 0))  # (3, N, B)
    Qt = np.ascontiguousarray(Q.transpose(2, 1, 0))
    if weights is None:
        w = np.full((n, 1), 1.0 / n)
    else:
        wb = weights
        if not np.isfinite(wb).all() or (wb < 0).any():
            raise _BadMembers([], "given weights that are not finite and >= 0")
        w = np.ascontiguousarray((wb / wb.sum(axis=1, keepdims=True)).T)  # (N, B)
    c_o = np.einsum("inb,nb->ib", Pt, np.broadcast_to(w, (n, nb)))  # (3, B)
    c_p = np.einsum("inb,nb->ib", Qt, np.broadcast_to(w, (n, nb)))
    Pc = Pt - c_o[:, None, :]
    Qc = Qt - c_p[:, None, :]
    Qw = Qc * w
    for name, Xc in (("object", Pc), ("palm", Qc)):
        C = np.einsum("inb,jnb->ijb", Xc, Xc)
        tr = C[0, 0] + C[1, 1] + C[2, 2]
        i2 = (
            C[0, 0] * C[1, 1]
            - C[0, 1] ** 2
            + C[0, 0] * C[2, 2]
            - C[0, 2] ** 2
            + C[1, 1] * C[2, 2]
            - C[1, 2] ** 2
        )
        line = np.sqrt(np.maximum(i2, 0.0)) <= COLLINEAR_RATIO * tr
        if line.any():
            raise _BadMembers(np.nonzero(line)[0][:10].tolist(), f"collinear in the {name} frame")
    Hm = np.einsum("inb,jnb->ijb", Pc, Qw)  # (3, 3, B): sum w p~ q~^T
    Sxx, Sxy, Sxz = Hm[0]
    Syx, Syy, Syz = Hm[1]
    Szx, Szy, Szz = Hm[2]
    # Horn's symmetric 4x4 matrix and its characteristic polynomial, on (B,) arrays
    c2 = -2.0 * np.einsum("ijb,ijb->b", Hm, Hm)
    k, c2, c1, c0 = horn_quartic(Sxx, Sxy, Sxz, Syx, Syy, Syz, Szx, Szy, Szz, c2)
    k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = k
    g_o = np.einsum("inb,inb,nb->b", Pc, Pc, np.broadcast_to(w, (n, nb)))
    g_p = np.einsum("inb,inb,nb->b", Qc, Qc, np.broadcast_to(w, (n, nb)))
    lam = np.sqrt(g_o * g_p)  # upper bound of the largest eigenvalue (Cauchy-Schwarz)
    scale = np.maximum(lam, 1e-300)
    for _ in range(newton_iterations):
        lam2 = lam * lam
        f = (lam2 + c2) * lam2 + c1 * lam + c0
        df = (4.0 * lam2 + 2.0 * c2) * lam + c1
        step = f / np.where(df > 0, df, np.inf)
        lam -= step
        if np.max(np.abs(step) / scale) < 1e-14:
            break
    a00, a11, a22, a33 = k00 - lam, k11 - lam, k22 - lam, k33 - lam
    rows = [[a00, k01, k02, k03], [k01, a11, k12, k13], [k02, k12, a22, k23], [k03, k13, k23, a33]]
    # adj(K - lam I) = prod_j (lam_j - lam) q q^T; two of its columns suffice here: a small
    # pair only sends the member to the SVD (exact collinearity was rejected above).
    v1 = _null4(rows[1], rows[2], rows[3])
    v2 = _null4(rows[0], rows[1], rows[2])
    n1 = v1[0] ** 2 + v1[1] ** 2 + v1[2] ** 2 + v1[3] ** 2
    n2 = v2[0] ** 2 + v2[1] ** 2 + v2[2] ** 2 + v2[3] ** 2
    pick1 = n1 >= n2
    nv = np.sqrt(np.where(pick1, n1, n2))
    ok = nv > ILL_POSED * scale**3
    inv = 1.0 / np.where(ok, nv, 1.0)
    qw, qx, qy, qz = (np.where(pick1, a, b) * inv for a, b in zip(v1, v2, strict=True))
    Ts = np.zeros((nb, 4, 4))
    Ts[:, 0, 0] = 1 - 2 * (qy * qy + qz * qz)
    Ts[:, 0, 1] = 2 * (qx * qy - qz * qw)
    Ts[:, 0, 2] = 2 * (qx * qz + qy * qw)
    Ts[:, 1, 0] = 2 * (qx * qy + qz * qw)
    Ts[:, 1, 1] = 1 - 2 * (qx * qx + qz * qz)
    Ts[:, 1, 2] = 2 * (qy * qz - qx * qw)
    Ts[:, 2, 0] = 2 * (qx * qz - qy * qw)
    Ts[:, 2, 1] = 2 * (qy * qz + qx * qw)
    Ts[:, 2, 2] = 1 - 2 * (qx * qx + qy * qy)
    bad = np.nonzero(~ok)[0]
    if len(bad):
        H = Hm.transpose(2, 0, 1)[bad]
        U, S, Vt = np.linalg.svd(H)
        degenerate = S[:, 1] <= RANK_RATIO * np.maximum(S[:, 0], 1e-300)
        if degenerate.any():
            raise _BadMembers(
                bad[degenerate][:10].tolist(), "collinear (cross-covariance of rank < 2)"
            )
        V, Ut = Vt.transpose(0, 2, 1), U.transpose(0, 2, 1)
        D = np.ones((len(bad), 3))
        D[:, 2] = np.sign(np.linalg.det(np.matmul(V, Ut)))
        Ts[bad, :3, :3] = np.matmul(V * D[:, None, :], Ut)
    R = Ts[:, :3, :3]
    Ts[:, :3, 3] = c_p.T - np.einsum("bij,jb->bi", R, c_o)
    Ts[:, 3, 3] = 1.0
    return Ts
