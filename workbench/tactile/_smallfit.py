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
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


def _null4(r0: Vec, r1: Vec, r2: Vec) -> Vec:
    return [
        _det3(r0[1], r0[2], r0[3], r1[1], r1[2], r1[3], r2[1], r2[2], r2[3]),
        -_det3(r0[0], r0[2], r0[3], r1[0], r1[2], r1[3], r2[0], r2[2], r2[3]),
        _det3(r0[0], r0[1], r0[3], r1[0], r1[1], r1[3], r2[0], r2[1], r2[3]),
        -_det3(r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2]),
    ]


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
    r0 = [k00 - lam, k01, k02, k03]
    r1 = [k01, k11 - lam, k12, k13]
    r2 = [k02, k12, k22 - lam, k23]
    r3 = [k03, k13, k23, k33 - lam]
    v = _null4(r1, r2, r3)
    nv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]
    v2 = _null4(r0, r1, r2)
    nv2 = v2[0] * v2[0] + v2[1] * v2[1] + v2[2] * v2[2] + v2[3] * v2[3]
    if nv2 > nv:
        v, nv = v2, nv2
    nv = math.sqrt(nv)
    if not nv > ILL_POSED * scale**3:
        return None
    qw, qx, qy, qz = v[0] / nv, v[1] / nv, v[2] / nv, v[3] / nv
    R0 = [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)]
    R1 = [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)]
    R2 = [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]
    d0 = cpx - (R0[0] * cox + R0[1] * coy + R0[2] * coz)
    d1 = cpy - (R1[0] * cox + R1[1] * coy + R1[2] * coz)
    d2 = cpz - (R2[0] * cox + R2[1] * coy + R2[2] * coz)
    res = []
    for p, q in zip(Pl, Ql, strict=True):
        ex = R0[0] * p[0] + R0[1] * p[1] + R0[2] * p[2] + d0 - q[0]
        ey = R1[0] * p[0] + R1[1] * p[1] + R1[2] * p[2] + d1 - q[1]
        ez = R2[0] * p[0] + R2[1] * p[1] + R2[2] * p[2] + d2 - q[2]
        res.append(math.sqrt(ex * ex + ey * ey + ez * ez))
    return [R0, R1, R2], [d0, d1, d2], res
