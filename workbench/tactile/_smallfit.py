"""Pure-Python kernels for the small problems the tracker solves at every update.

For a handful of contacts, numpy's per-call overhead (about 1 us a call, 8 us for a 3x3 SVD)
dominates the arithmetic. These kernels do the same mathematics on Python floats: the input
checks of :func:`workbench.tactile.estimate.check_contacts` and Horn's quaternion solution of
the weighted rigid fit (Horn 1987), whose largest eigenvalue is found by Newton's method on the
characteristic polynomial (Theobald 2005) and whose eigenvector comes from cofactors. When that
eigenvector is ill-defined (a repeated top eigenvalue) they return None and the caller uses the
SVD. Results agree with the SVD solution to ~1e-12 (tested).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec = list[float]

#: Cofactor norm (relative to lambda^3) below which the top eigenvalue is too close to the
#: next for the cofactor eigenvector to be accurate; callers then use the SVD.
ILL_POSED = 1e-3


def check_small(Pl: list[Vec], Ql: list[Vec], dup_tol: float, collinear_ratio: float) -> str | None:
    """Return None if the contacts are usable, else a message naming the problem."""
    n = len(Pl)
    for i in range(n):
        p, q = Pl[i], Ql[i]
        if not (
            math.isfinite(p[0])
            and math.isfinite(p[1])
            and math.isfinite(p[2])
            and math.isfinite(q[0])
            and math.isfinite(q[1])
            and math.isfinite(q[2])
        ):
            return f"contacts must be finite, got NaN/inf in row {i}"
    tol2 = dup_tol * dup_tol
    for name, X in (("object", Pl), ("palm", Ql)):
        for i in range(n):
            a = X[i]
            for j in range(i + 1, n):
                b = X[j]
                dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
                if dx * dx + dy * dy + dz * dz < tol2:
                    return (
                        f"contacts {i} and {j} coincide in the {name} frame ({a}): "
                        "a duplicated contact adds no constraint"
                    )
        ratio = spread_ratio(X)
        if ratio <= collinear_ratio:
            return (
                f"contacts are collinear in the {name} frame (spread ratio {ratio:.2e} <= "
                f"{collinear_ratio:g}); a line leaves the rotation about it free. Got {X}"
            )
    return None


def spread_ratio(X: list[Vec]) -> float:
    """~ sigma_2 / sigma_1 of the centred points, from the invariants of their scatter."""
    n = len(X)
    cx = sum(p[0] for p in X) / n
    cy = sum(p[1] for p in X) / n
    cz = sum(p[2] for p in X) / n
    sxx = syy = szz = sxy = sxz = syz = 0.0
    for p in X:
        x, y, z = p[0] - cx, p[1] - cy, p[2] - cz
        sxx += x * x
        syy += y * y
        szz += z * z
        sxy += x * y
        sxz += x * z
        syz += y * z
    tr = sxx + syy + szz
    if tr <= 0.0:
        return 0.0
    i2 = sxx * syy - sxy * sxy + sxx * szz - sxz * sxz + syy * szz - syz * syz
    return math.sqrt(max(i2, 0.0)) / tr


def _det3(a0, a1, a2, b0, b1, b2, c0, c1, c2):  # type: ignore[no-untyped-def]
    """Determinant of a 3x3 matrix given row by row, entry by entry (floats, or (B,) arrays
    element-wise)."""
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


def _null4(
    a0: float,
    a1: float,
    a2: float,
    a3: float,
    b0: float,
    b1: float,
    b2: float,
    b3: float,
    c0: float,
    c1: float,
    c2: float,
    c3: float,
) -> tuple[float, float, float, float, float]:
    """Null vector of the 3x4 rows (a; b; c): their signed 3x3 cofactors, the 2x2 minors of rows
    b and c shared between the four; and its squared norm, last."""
    m01 = b0 * c1 - b1 * c0
    m02 = b0 * c2 - b2 * c0
    m03 = b0 * c3 - b3 * c0
    m12 = b1 * c2 - b2 * c1
    m13 = b1 * c3 - b3 * c1
    m23 = b2 * c3 - b3 * c2
    v0 = a1 * m23 - a2 * m13 + a3 * m12
    v1 = a2 * m03 - a0 * m23 - a3 * m02
    v2 = a0 * m13 - a1 * m03 + a3 * m01
    v3 = a1 * m02 - a0 * m12 - a2 * m01
    return v0, v1, v2, v3, v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3


def horn_quartic(Sxx, Sxy, Sxz, Syx, Syy, Syz, Szx, Szy, Szz, c2=None):  # type: ignore[no-untyped-def]
    """Horn's symmetric 4x4 matrix ``K`` of the cross-covariance ``S`` (its ten distinct
    entries ``k00, k01, k02, k03, k11, k12, k13, k22, k23, k33``; ``q^T K q = tr(R S)`` for
    the unit quaternion ``q`` of ``R``) and its characteristic polynomial ``x^4 + c2 x^2 + c1
    x + c0`` (Horn 1987; Theobald 2005): ``(k, c2, c1, c0)``. Arithmetic only, so the entries
    may be floats or (B,) arrays (the batched fit of :mod:`rigid`); ``c2 = -2 |S|_F^2`` may be
    given when the caller has it cheaper (one einsum over a batch)."""
    k00 = Sxx + Syy + Szz
    k01 = Syz - Szy
    k02 = Szx - Sxz
    k03 = Sxy - Syx
    k11 = Sxx - Syy - Szz
    k12 = Sxy + Syx
    k13 = Szx + Sxz
    k22 = -Sxx + Syy - Szz
    k23 = Syz + Szy
    k33 = -Sxx - Syy + Szz
    if c2 is None:
        c2 = -2.0 * (
            Sxx * Sxx
            + Sxy * Sxy
            + Sxz * Sxz
            + Syx * Syx
            + Syy * Syy
            + Syz * Syz
            + Szx * Szx
            + Szy * Szy
            + Szz * Szz
        )
    c1 = -8.0 * _det3(Sxx, Sxy, Sxz, Syx, Syy, Syz, Szx, Szy, Szz)
    # det K by the 2x2 minors of its first two and last two rows
    m01 = k00 * k11 - k01 * k01
    m02 = k00 * k12 - k02 * k01
    m03 = k00 * k13 - k03 * k01
    m12 = k01 * k12 - k02 * k11
    m13 = k01 * k13 - k03 * k11
    m23 = k02 * k13 - k03 * k12
    n01 = k02 * k13 - k12 * k03
    n02 = k02 * k23 - k22 * k03
    n03 = k02 * k33 - k23 * k03
    n12 = k12 * k23 - k22 * k13
    n13 = k12 * k33 - k23 * k13
    n23 = k22 * k33 - k23 * k23
    c0 = m01 * n23 - m02 * n13 + m03 * n12 + m12 * n03 - m13 * n02 + m23 * n01
    return (k00, k01, k02, k03, k11, k12, k13, k22, k23, k33), c2, c1, c0


def horn_rotation(
    Sxx: float,
    Sxy: float,
    Sxz: float,
    Syx: float,
    Syy: float,
    Syz: float,
    Szx: float,
    Szy: float,
    Szz: float,
    go: float,
    gp: float,
) -> list[Vec] | None:
    """The rotation (rows) maximizing ``tr(R S)`` for the cross-covariance ``S = sum w p q^T``
    (Horn's quaternion form, Theobald's QCP), ``go`` / ``gp`` the weighted scatters ``sum w
    |p|^2`` / ``sum w |q|^2`` (their geometric mean bounds the largest eigenvalue); None when
    the eigenvector is ill-defined (then use the SVD)."""
    k, c2, c1, c0 = horn_quartic(Sxx, Sxy, Sxz, Syx, Syy, Syz, Szx, Szy, Szz)
    k00, k01, k02, k03, k11, k12, k13, k22, k23, k33 = k
    lam = math.sqrt(go * gp)
    if lam <= 0.0:
        return None
    scale = lam
    for _ in range(50):
        lam2 = lam * lam
        f = (lam2 + c2) * lam2 + c1 * lam + c0
        df = (4.0 * lam2 + 2.0 * c2) * lam + c1
        if df <= 0.0:
            break
        step = f / df
        lam -= step
        if abs(step) < 1e-15 * scale:
            break
    # The eigenvector: the null vector of K - lam I from the cofactors of rows 1-3, or of
    # rows 0-2 when those are larger (better conditioned).
    a00, a11, a22, a33 = k00 - lam, k11 - lam, k22 - lam, k33 - lam
    ev = _null4(k01, a11, k12, k13, k02, k12, a22, k23, k03, k13, k23, a33)
    alt = _null4(a00, k01, k02, k03, k01, a11, k12, k13, k02, k12, a22, k23)
    if alt[4] > ev[4]:
        ev = alt
    nv = math.sqrt(ev[4])
    if not nv > ILL_POSED * scale**3:
        return None
    qw, qx, qy, qz = ev[0] / nv, ev[1] / nv, ev[2] / nv, ev[3] / nv
    R0 = [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)]
    R1 = [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)]
    R2 = [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]
    return [R0, R1, R2]


def rigid_fit_small(
    Pl: list[Vec],
    Ql: list[Vec],
    wl: list[float] | None,
    *,
    dup_tol: float | None = None,
    collinear_ratio: float | None = None,
) -> tuple[list[Vec], Vec, list[float]] | str | None:
    """Weighted rigid fit ``min sum w |R p + d - q|^2`` on Python floats, with input checks.

    With ``dup_tol`` and ``collinear_ratio`` given, the checks of :func:`check_small` run
    inside the same passes over the data (finite values, duplicates, collinearity in each frame).

    Returns ``(R rows, d, residuals)``, or a message (str) naming what is wrong with the input,
    or None when the quaternion eigenvector is ill-defined (then use the SVD).
    """
    n = len(Pl)
    if wl is None:
        wl = [1.0 / n] * n
    cox = coy = coz = cpx = cpy = cpz = 0.0
    for i in range(n):
        w = wl[i]
        p, q = Pl[i], Ql[i]
        cox += w * p[0]
        coy += w * p[1]
        coz += w * p[2]
        cpx += w * q[0]
        cpy += w * q[1]
        cpz += w * q[2]
    if dup_tol is not None and not math.isfinite(cox + coy + coz + cpx + cpy + cpz):
        return check_small(Pl, Ql, dup_tol, collinear_ratio or 0.0) or "contacts not finite"
    Sxx = Sxy = Sxz = Syx = Syy = Syz = Szx = Szy = Szz = 0.0
    axx = ayy = azz = axy = axz = ayz = 0.0  # object-frame scatter
    bxx = byy = bzz = bxy = bxz = byz = 0.0  # palm-frame scatter
    go = gp = 0.0
    for i in range(n):
        w = wl[i]
        p, q = Pl[i], Ql[i]
        px, py, pz = p[0] - cox, p[1] - coy, p[2] - coz
        ux, uy, uz = q[0] - cpx, q[1] - cpy, q[2] - cpz
        qx, qy, qz = w * ux, w * uy, w * uz
        Sxx += px * qx
        Sxy += px * qy
        Sxz += px * qz
        Syx += py * qx
        Syy += py * qy
        Syz += py * qz
        Szx += pz * qx
        Szy += pz * qy
        Szz += pz * qz
        axx += px * px
        ayy += py * py
        azz += pz * pz
        axy += px * py
        axz += px * pz
        ayz += py * pz
        bxx += ux * ux
        byy += uy * uy
        bzz += uz * uz
        bxy += ux * uy
        bxz += ux * uz
        byz += uy * uz
        go += w * (px * px + py * py + pz * pz)
        gp += qx * ux + qy * uy + qz * uz
    if dup_tol is not None:
        tol2 = dup_tol * dup_tol
        for i in range(n):
            a, qa = Pl[i], Ql[i]
            for j in range(i + 1, n):
                b, qb = Pl[j], Ql[j]
                dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
                ex, ey, ez = qa[0] - qb[0], qa[1] - qb[1], qa[2] - qb[2]
                if dx * dx + dy * dy + dz * dz < tol2 or ex * ex + ey * ey + ez * ez < tol2:
                    return check_small(Pl, Ql, dup_tol, collinear_ratio or 0.0)
        cr = collinear_ratio or 0.0
        for name, (xx, yy, zz, xy, xz, yz) in (
            ("object", (axx, ayy, azz, axy, axz, ayz)),
            ("palm", (bxx, byy, bzz, bxy, bxz, byz)),
        ):
            tr = xx + yy + zz
            i2 = xx * yy - xy * xy + xx * zz - xz * xz + yy * zz - yz * yz
            ratio = math.sqrt(max(i2, 0.0)) / tr if tr > 0.0 else 0.0
            if ratio <= cr:
                X = Pl if name == "object" else Ql
                return (
                    f"contacts are collinear in the {name} frame (spread ratio {ratio:.2e} <= "
                    f"{cr:g}); a line leaves the rotation about it free. Got {X}"
                )
    R = horn_rotation(Sxx, Sxy, Sxz, Syx, Syy, Syz, Szx, Szy, Szz, go, gp)
    if R is None:
        return None
    d, res = translation_and_residuals(R, (cpx, cpy, cpz), (cox, coy, coz), Pl, Ql)
    return R, d, res


def translation_and_residuals(
    R: list[list[float]],
    cp: Sequence[float],
    co: Sequence[float],
    Pl: Sequence[Sequence[float]],
    Ql: Sequence[Sequence[float]],
) -> tuple[list[float], list[float]]:
    """On floats: the translation ``d = c_p - R c_o`` that carries the object-frame centroid
    ``co`` onto the palm-frame centroid ``cp`` under the rotation ``R`` (rows), and each pair's
    residual ``|R p + d - q|`` [m]."""
    R0, R1, R2 = R
    d0 = cp[0] - (R0[0] * co[0] + R0[1] * co[1] + R0[2] * co[2])
    d1 = cp[1] - (R1[0] * co[0] + R1[1] * co[1] + R1[2] * co[2])
    d2 = cp[2] - (R2[0] * co[0] + R2[1] * co[1] + R2[2] * co[2])
    res = []
    for p, q in zip(Pl, Ql, strict=True):
        ex = R0[0] * p[0] + R0[1] * p[1] + R0[2] * p[2] + d0 - q[0]
        ey = R1[0] * p[0] + R1[1] * p[1] + R1[2] * p[2] + d1 - q[1]
        ez = R2[0] * p[0] + R2[1] * p[1] + R2[2] * p[2] + d2 - q[2]
        res.append(math.sqrt(ex * ex + ey * ey + ez * ez))
    return [d0, d1, d2], res
