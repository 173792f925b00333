"""Compiled kernels of the all-edges corner fit
(:func:`workbench.vision.markerset.inner_edge_corners_many`).

A round of that fit lays a profile across every black-to-white edge sample of every marker
by the marker's homography, samples the image there (``cv2.remap``, outside these kernels, so
the sampled values are OpenCV's own), and fits each marker's homography and edge shift to the
edge points by Gauss-Newton. :func:`profile_grid` makes the sample map (the homographies
applied, and the lens distortion of an OpenCV 5-coefficient model); :func:`fit_round` does
everything between one ``remap`` and the next. Both loop over the samples once where the
numpy version made some sixty array calls a round (see ``markerset`` for the method).
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import distort_point, njit, solve_small


@njit
def profile_grid(
    Hs: np.ndarray,
    seg: np.ndarray,
    M: np.ndarray,
    Nm: np.ndarray,
    offs: np.ndarray,
    distort: bool,
    lp: np.ndarray,
    out: np.ndarray,
) -> None:
    """Writes the sample map into ``out`` (S, O, 2) [image px]: sample ``s`` (marker
    ``seg[s]``, module point ``M[s]``, unit normal ``Nm[s]``) at offset ``offs[o]``
    [module] along its normal, through its marker's homography ``Hs[seg[s]]`` (3, 3) and,
    with ``distort``, OpenCV's 5-coefficient distortion (``lp`` = fx, fy, cx, cy, k1, k2, p1,
    p2, k3: :func:`~workbench.vision._jit.distort_point`); without it the undistorted points
    (for an ideal lens, or one this kernel does not model)."""
    for s in range(M.shape[0]):
        H = Hs[seg[s]]
        for o in range(offs.shape[0]):
            px = M[s, 0] + offs[o] * Nm[s, 0]
            py = M[s, 1] + offs[o] * Nm[s, 1]
            w = H[2, 0] * px + H[2, 1] * py + H[2, 2]
            u = (H[0, 0] * px + H[0, 1] * py + H[0, 2]) / w
            v = (H[1, 0] * px + H[1, 1] * py + H[1, 2]) / w
            if distort:
                u, v = distort_point(u, v, lp)
            out[s, o, 0] = u
            out[s, o, 1] = v


@njit
def _upper_median(a: np.ndarray) -> float:
    """The element at sorted index ``len // 2`` (``np.partition(a, n // 2)[n // 2]``), by
    selection on a copy (Hoare's), which costs a sixth of numba's ``np.sort`` on 130
    elements; with a nan in ``a``, from the sorted copy (nan sorts last, as numpy's)."""
    n = a.shape[0]
    b = a.copy()
    for i in range(n):
        if math.isnan(b[i]):
            return np.sort(a)[n // 2]
    k = n // 2
    lo, hi = 0, n - 1
    while lo < hi:
        piv = b[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while b[i] < piv:
                i += 1
            while b[j] > piv:
                j -= 1
            if i <= j:
                b[i], b[j] = b[j], b[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return b[k]


@njit
def _apply(H: np.ndarray, x: float, y: float) -> tuple[float, float]:
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w


@njit
def fit_round(
    raw: np.ndarray,
    M: np.ndarray,
    Nm: np.ndarray,
    seg: np.ndarray,
    starts: np.ndarray,
    mid: np.ndarray,
    Hs: np.ndarray,
    delta: np.ndarray,
    keep: np.ndarray,
    alive: np.ndarray,
    rms: np.ndarray,
    used: np.ndarray,
) -> bool:
    """One round of the all-edges fit on the profiles ``raw`` (S, O, C) uint8 that ``remap``
    sampled on :func:`profile_grid`'s map at ``Hs`` (C = 3: RGB, taken as grey 0.299 R +
    0.587 G + 0.114 B; C = 1: grey); ``starts`` (K + 1,) each marker's first sample (the
    samples are grouped by marker), ``mid`` (O - 1,) the offsets' midpoints [module].
    Updates in place: ``Hs`` (K, 3, 3, ``[2, 2]`` = 1) and ``delta`` (K,) [px] by two
    Gauss-Newton steps, ``keep`` (S,) (samples more than 4 robust sigmas off dropped for the
    next round), ``alive`` (K,) (a marker with no positive median step or fewer than 16
    usable samples is dead), ``rms`` (K,) [px] and ``used`` (K,) (usable samples). False when
    a normal-equation solve of a live marker is singular (the caller gives up on every
    marker, as the numpy version's stacked solve did)."""
    S, O = raw.shape[0], raw.shape[1]
    K = Hs.shape[0]
    prof = _grey(raw)
    good = np.zeros(S, dtype=np.bool_)
    oc = np.empty(S)
    for k in range(K):
        a, b = starts[k], starts[k + 1]
        step = np.empty(b - a)
        for s in range(a, b):
            step[s - a] = prof[s, O - 1] - prof[s, 0]
        med = _upper_median(step)
        if not med > 0.0:
            alive[k] = False
        n_good = 0
        for s in range(a, b):
            st = step[s - a]
            g_sum = 0.0
            g_mom = 0.0
            for o in range(O - 1):
                g = prof[s, o + 1] - prof[s, o]
                if g > 0.0:
                    g_sum += g
                    g_mom += g * mid[o]
            oc[s] = g_mom / max(g_sum, 1e-9)
            ok = keep[s] and st > 0.5 * med and st < 1.5 * med and alive[k]
            good[s] = ok
            if ok:
                n_good += 1
        used[k] = n_good
        if n_good < 16:
            alive[k] = False
    any_alive = False
    for k in range(K):
        any_alive = any_alive or alive[k]
    if not any_alive:
        return True
    # measured edge points and the image normals (black to white), by this round's H
    pmx = np.empty(S)
    pmy = np.empty(S)
    nux = np.empty(S)
    nuy = np.empty(S)
    for s in range(S):
        H = Hs[seg[s]]
        mx, my, nx, ny = M[s, 0], M[s, 1], Nm[s, 0], Nm[s, 1]
        pmx[s], pmy[s] = _apply(H, mx + oc[s] * nx, my + oc[s] * ny)
        ax, ay = _apply(H, mx + 0.5 * nx, my + 0.5 * ny)
        bx, by = _apply(H, mx - 0.5 * nx, my - 0.5 * ny)
        dx, dy = ax - bx, ay - by
        nn = math.sqrt(dx * dx + dy * dy)
        nux[s], nuy[s] = dx / nn, dy / nn
    Jm = np.empty((S, 9))  # a marker's usable rows of the Jacobian, and its residuals
    rm = np.empty(S)
    for k in range(K):
        if not alive[k]:
            continue
        a, b = starts[k], starts[k + 1]
        h = np.empty(8)
        for q in range(8):
            h[q] = Hs[k, q // 3, q % 3]
        d = delta[k]
        for _it in range(2):
            n = 0
            for s in range(a, b):
                if not good[s]:
                    continue
                x, y = M[s, 0], M[s, 1]
                w = h[6] * x + h[7] * y + 1.0
                u = (h[0] * x + h[1] * y + h[2]) / w
                v = (h[3] * x + h[4] * y + h[5]) / w
                rm[n] = nux[s] * (u - pmx[s]) + nuy[s] * (v - pmy[s]) - d
                a0, a1 = nux[s] / w, nuy[s] / w
                c6 = -(a0 * u + a1 * v)
                Jm[n, 0], Jm[n, 1], Jm[n, 2] = a0 * x, a0 * y, a0
                Jm[n, 3], Jm[n, 4], Jm[n, 5] = a1 * x, a1 * y, a1
                Jm[n, 6], Jm[n, 7], Jm[n, 8] = c6 * x, c6 * y, -1.0
                n += 1
            Jn = Jm[:n]
            A = np.dot(Jn.T, Jn)  # BLAS, as the numpy version's products
            g = -np.dot(Jn.T, rm[:n])
            sc = np.empty(9)
            for p in range(9):
                sc[p] = math.sqrt(A[p, p]) if A[p, p] > 0.0 else 1.0
            for p in range(9):
                for q in range(9):
                    A[p, q] /= sc[p] * sc[q]
                g[p] /= sc[p]
            ok, st = solve_small(A, g)
            if not ok:
                return False
            for p in range(8):
                h[p] += st[p] / sc[p]
            d += st[8] / sc[8]
        # final residuals: RMS over the usable samples, and the robust drop for the next round
        n = 0
        ss = 0.0
        ar = np.empty(b - a)
        for s in range(a, b):
            x, y = M[s, 0], M[s, 1]
            w = h[6] * x + h[7] * y + 1.0
            u = (h[0] * x + h[1] * y + h[2]) / w
            v = (h[3] * x + h[4] * y + h[5]) / w
            ar[s - a] = abs(nux[s] * (u - pmx[s]) + nuy[s] * (v - pmy[s]) - d)
            if good[s]:
                ss += ar[s - a] * ar[s - a]
                n += 1
        rk = np.empty(n)
        i = 0
        for s in range(a, b):
            if good[s]:
                rk[i] = ar[s - a]
                i += 1
        rms[k] = math.sqrt(ss / n)
        s_r = max(1.4826 * _upper_median(rk), 0.01)
        for s in range(a, b):
            if good[s] and ar[s - a] > 4.0 * s_r:
                keep[s] = False
        for q in range(8):
            Hs[k, q // 3, q % 3] = h[q]
        Hs[k, 2, 2] = 1.0
        delta[k] = d
    return True


@njit
def fit_round_next(
    raw: np.ndarray,
    M: np.ndarray,
    Nm: np.ndarray,
    seg: np.ndarray,
    starts: np.ndarray,
    mid: np.ndarray,
    Hs: np.ndarray,
    delta: np.ndarray,
    keep: np.ndarray,
    alive: np.ndarray,
    rms: np.ndarray,
    used: np.ndarray,
    offs: np.ndarray,
    distort: bool,
    lp: np.ndarray,
    grid: np.ndarray,
    more: bool,
) -> int:
    """:func:`fit_round`, then, with ``more`` and a marker still alive, the next round's
    sample map at the new ``Hs`` (:func:`profile_grid` into ``grid``): one call a round.
    -1 when :func:`fit_round` gives False (a singular solve), 0 when no marker is alive,
    else 1."""
    if not fit_round(raw, M, Nm, seg, starts, mid, Hs, delta, keep, alive, rms, used):
        return -1
    any_alive = False
    for k in range(alive.shape[0]):
        any_alive = any_alive or alive[k]
    if not any_alive:
        return 0
    if more:
        profile_grid(Hs, seg, M, Nm, offs, distort, lp, grid)
    return 1


@njit
def _grey(raw: np.ndarray) -> np.ndarray:
    """(N, O) float grey levels of ``remap`` samples (N, O, C) uint8 (C = 3: 0.299 R +
    0.587 G + 0.114 B)."""
    N, O, C = raw.shape
    out = np.empty((N, O))
    for s in range(N):
        for o in range(O):
            if C == 3:
                out[s, o] = 0.299 * raw[s, o, 0] + 0.587 * raw[s, o, 1] + 0.114 * raw[s, o, 2]
            else:
                out[s, o] = raw[s, o, 0]
    return out


@njit
def _principal(px: np.ndarray, py: np.ndarray, ok: np.ndarray) -> tuple[float, float, float, float]:
    """Centre and unit principal direction of the points ``ok`` (the eigenvector of the
    largest eigenvalue of their scatter matrix, ``numpy.linalg.eigh``'s up to its sign)."""
    n = 0
    cx = cy = 0.0
    for i in range(px.shape[0]):
        if ok[i]:
            cx += px[i]
            cy += py[i]
            n += 1
    cx /= n
    cy /= n
    sxx = sxy = syy = 0.0
    for i in range(px.shape[0]):
        if ok[i]:
            dx, dy = px[i] - cx, py[i] - cy
            sxx += dx * dx
            sxy += dx * dy
            syy += dy * dy
    th = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return cx, cy, math.cos(th), math.sin(th)


@njit
def _min4(a: np.ndarray) -> float:
    """``a.min()`` of a (4,) array as numpy gives it: nan when any element is nan."""
    m = a[0]
    for k in range(1, 4):
        if math.isnan(a[k]) or a[k] < m:
            m = a[k]
        if math.isnan(m):
            return m
    return m


@njit
def partial_grid(
    c: np.ndarray,
    n_mod: float,
    s: np.ndarray,
    offs: np.ndarray,
    distort: bool,
    lp: np.ndarray,
    out: np.ndarray,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The edge geometry and the sample map of :func:`workbench.vision.markerset.partial_corners`
    from the marker's corners ``c`` (4, 2) [undistorted px, clockwise, y down], ``n_mod`` one
    module over the side (1 / (bits + 2)), ``s`` (ns,) the sample positions along each edge
    [fraction of it] and ``offs`` (O,) the profile offsets [module]: ``(status, pts (4, ns, 2),
    nrm (4, 2), across (4,), d (4, 2))``, the points along the edges, their outward unit
    normals, the module across each edge [px] and the edges' unit directions; the profiles
    (4 ns, O) written into ``out`` (at least 4 ns O, 2; float32 [image px]), through
    OpenCV's 5-coefficient distortion ``lp`` with ``distort``
    (:func:`~workbench.vision._jit.distort_point`). ``status`` 0, or 1 with an edge shorter
    than 4 px, 2 with a module across an edge narrower than 0.5 px (then ``out`` is not
    written). Each value as the numpy version computes it (``tests/_ref_edges.py``)."""
    ns, O = s.shape[0], offs.shape[0]
    d = np.empty((4, 2))
    L = np.empty(4)
    nrm = np.empty((4, 2))
    across = np.empty(4)
    pts = np.empty((4, ns, 2))
    for k in range(4):
        j = (k + 1) % 4
        d[k, 0] = c[j, 0] - c[k, 0]
        d[k, 1] = c[j, 1] - c[k, 1]
        L[k] = math.hypot(d[k, 0], d[k, 1])
    if _min4(L) < 4.0:
        return 1, pts, nrm, across, d
    for k in range(4):
        d[k, 0] /= L[k]
        d[k, 1] /= L[k]
        nrm[k, 0] = d[k, 1]  # outward (corners clockwise, y down)
        nrm[k, 1] = d[k, 0] * -1.0
    for k in range(4):
        p, j, q = (k + 3) % 4, (k + 1) % 4, (k + 2) % 4
        ep = (c[k, 0] - c[p, 0]) * nrm[k, 0] + (c[k, 1] - c[p, 1]) * nrm[k, 1]
        en = (c[q, 0] - c[j, 0]) * nrm[k, 0] + (c[q, 1] - c[j, 1]) * nrm[k, 1]
        across[k] = 0.5 * (abs(ep) + abs(en)) * n_mod
    if _min4(across) < 0.5:
        return 2, pts, nrm, across, d
    r = 0
    for k in range(4):
        for i in range(ns):
            sl = s[i] * L[k]
            px = c[k, 0] + sl * d[k, 0]
            py = c[k, 1] + sl * d[k, 1]
            pts[k, i, 0] = px
            pts[k, i, 1] = py
            for o in range(O):
                a = offs[o] * across[k]
                u = px + a * nrm[k, 0]
                v = py + a * nrm[k, 1]
                if distort:
                    u, v = distort_point(u, v, lp)
                out[r, 0] = u
                out[r, 1] = v
                r += 1
    return 0, pts, nrm, across, d


@njit
def partial_lines(
    raw: np.ndarray,
    pts: np.ndarray,
    nrm: np.ndarray,
    across: np.ndarray,
    d: np.ndarray,
    mid: np.ndarray,
    shift_px: float,
    min_contrast_levels: float,
    sigma_floor_px: float,
) -> tuple[bool, np.ndarray, np.ndarray]:
    """The robust edge lines and corners of :func:`workbench.vision.markerset.partial_corners`
    from its profiles ``raw`` (4 ns, O, C) uint8 across the four edges at the points ``pts``
    (4, ns, 2) [undistorted px] along outward normals ``nrm`` (4, 2), ``across`` (4,) the
    module across each edge [px], ``d`` (4, 2) the edges' directions: ``(found, corners (4,
    2), sigma (4,))``, ``found`` False when the median contrast is below
    ``min_contrast_levels`` (see that function for the method)."""
    E, ns = pts.shape[0], pts.shape[1]
    prof = _grey(raw)
    O = prof.shape[1]
    step = np.empty(E * ns)
    for s in range(E * ns):
        step[s] = prof[s, O - 1] - prof[s, 0]
    med = np.median(step)
    out = np.full((4, 2), np.nan)
    sigma = np.full(4, np.inf)
    if med < min_contrast_levels:
        return False, out, sigma
    lines = np.zeros((4, 6))  # centre (moved out by the shift), direction, RMS, S_tt
    n_of = np.zeros(4, dtype=np.int64)
    for k in range(E):
        px = np.empty(ns)
        py = np.empty(ns)
        cok = np.zeros(ns, dtype=np.bool_)
        for i in range(ns):
            s = k * ns + i
            g_sum = g_mom = 0.0
            for o in range(O - 1):
                g = prof[s, o + 1] - prof[s, o]
                if g > 0.0:
                    g_sum += g
                    g_mom += g * mid[o]
            loc = g_mom / max(g_sum, 1e-9) * across[k]
            px[i] = pts[k, i, 0] + loc * nrm[k, 0]
            py[i] = pts[k, i, 1] + loc * nrm[k, 1]
            cok[i] = step[s] > 0.7 * med and step[s] < 1.4 * med
        ok = cok.copy()
        for _ in range(5):
            if ok.sum() < 6:
                break
            cx, cy, ux, uy = _principal(px, py, ok)
            r_all = np.empty(ns)
            for i in range(ns):
                r_all[i] = (px[i] - cx) * -uy + (py[i] - cy) * ux
            sig = max(1.4826 * np.median(np.abs(r_all[ok])), sigma_floor_px)
            new = cok & (np.abs(r_all) < 3.0 * sig)
            same = True
            for i in range(ns):
                if new[i] != ok[i]:
                    same = False
            if same:
                break
            ok = new
        n = int(ok.sum())
        if n < 6:
            continue
        cx, cy, ux, uy = _principal(px, py, ok)
        if ux * d[k, 0] + uy * d[k, 1] < 0.0:
            ux, uy = -ux, -uy
        ss = st = stt = 0.0
        for i in range(ns):
            if ok[i]:
                qx, qy = px[i] - cx, py[i] - cy
                res = qx * -uy + qy * ux
                ss += res * res
                st += qx * ux + qy * uy
        tm = st / n
        for i in range(ns):
            if ok[i]:
                t = (px[i] - cx) * ux + (py[i] - cy) * uy
                stt += (t - tm) * (t - tm)
        rms = max(math.sqrt(ss / n), sigma_floor_px)
        lines[k, 0] = cx + shift_px * nrm[k, 0]
        lines[k, 1] = cy + shift_px * nrm[k, 1]
        lines[k, 2], lines[k, 3], lines[k, 4], lines[k, 5] = ux, uy, rms, stt
        n_of[k] = n
    for k in range(4):
        j = (k + 3) % 4  # corner k: edge k-1 ends there, edge k starts
        if n_of[j] == 0 or n_of[k] == 0:
            continue
        a, b = lines[j], lines[k]
        cross = a[2] * b[3] - a[3] * b[2]
        if abs(cross) < 0.2:
            continue
        wx, wy = b[0] - a[0], b[1] - a[1]
        f = (wx * b[3] - wy * b[2]) / cross
        x0, x1 = a[0] + f * a[2], a[1] + f * a[3]
        var = 0.0
        for ln, n in ((a, n_of[j]), (b, n_of[k])):
            # t from the line's (shifted) centre, as the numpy version measured it
            tc = (x0 - ln[0]) * ln[2] + (x1 - ln[1]) * ln[3]
            sl = ln[4] * math.sqrt(1.0 / n + tc * tc / max(ln[5], 1e-12))
            var += sl * sl
        out[k, 0], out[k, 1] = x0, x1
        sigma[k] = math.sqrt(var) / abs(cross)
    return True, out, sigma


@njit
def partial_gate(
    pc: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    c: np.ndarray,
    sig: np.ndarray,
    max_sigma_px: float,
    gate_px: float,
) -> np.ndarray:
    """The corners of a partly hidden marker that the joint fit may take
    (:meth:`workbench.vision.markerset.MarkerSetEstimator._with_partial`): the indices of the
    corners ``c`` (4, 2) [undistorted px] with sigma ``sig`` (4,) at most ``max_sigma_px``
    that lie within ``gate_px`` of the camera-frame corners ``pc`` (4, 3) [m] projected by the
    pinhole (fx, fy, cx, cy); none when a corner is not in front of the camera (z at most
    1e-6 m). A nan corner is never within the gate. The numpy version's values
    (``tests/_ref_edges.py``)."""
    z = pc[0, 2]
    for i in range(1, pc.shape[0]):
        if math.isnan(z):
            break
        if math.isnan(pc[i, 2]) or pc[i, 2] < z:
            z = pc[i, 2]
    out = np.empty(0, dtype=np.int64)
    if z <= 1e-6:
        return out
    n = 0
    ok = np.zeros(pc.shape[0], dtype=np.bool_)
    for i in range(pc.shape[0]):
        u = pc[i, 0] / pc[i, 2] * fx + cx
        v = pc[i, 1] / pc[i, 2] * fy + cy
        du, dv = c[i, 0] - u, c[i, 1] - v
        off = math.sqrt(du * du + dv * dv)
        if sig[i] <= max_sigma_px and off <= gate_px:
            ok[i] = True
            n += 1
    out = np.empty(n, dtype=np.int64)
    n = 0
    for i in range(pc.shape[0]):
        if ok[i]:
            out[n] = i
            n += 1
    return out


@njit
def square_corners(sq: np.ndarray, Hs: np.ndarray, alive: np.ndarray, out: np.ndarray) -> None:
    """Every marker's square ``sq`` (K, 4, 2) through its homography ``Hs`` (K, 3, 3) into
    ``out`` (K, 4, 2) (``H (x, y, 1)`` over its third coordinate, summed left to right), and
    ``alive`` (K,) cleared for a homography that is not finite (its corners are then not
    used)."""
    for k in range(Hs.shape[0]):
        for i in range(3):
            for j in range(3):
                if not math.isfinite(Hs[k, i, j]):
                    alive[k] = False
        for i in range(4):
            x, y = sq[k, i, 0], sq[k, i, 1]
            h0 = x * Hs[k, 0, 0] + y * Hs[k, 0, 1] + Hs[k, 0, 2]
            h1 = x * Hs[k, 1, 0] + y * Hs[k, 1, 1] + Hs[k, 1, 2]
            h2 = x * Hs[k, 2, 0] + y * Hs[k, 2, 1] + Hs[k, 2, 2]
            out[k, i, 0] = h0 / h2
            out[k, i, 1] = h1 / h2
