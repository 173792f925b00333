"""The compiled kernels of the edge fit (:func:`workbench.vision.aruco._fit_markers` and
:func:`~workbench.vision.aruco._border_shifts`).

The fit of M markers is ``Lens.undistort`` of the detected corners and two ``cv2.remap``
calls; all the array work around them is four kernels here, each over the 4 M edges at once:

1. :func:`edge_grid`: the undistorted corners' edges, their lengths, normals and module
   across, and the sample grid of the profiles across them, distorted (OpenCV's
   five-coefficient model, the arithmetic of :meth:`workbench.vision.aruco.Lens.distort`)
   and rounded to float32 for ``remap``;
2. :func:`edge_lines` (after the first ``remap``): grey levels, each profile's contrast and
   the smooth light model, the gradient centroids and widths, the line fits, their residuals
   and intersections, the wander check;
3. :func:`inner_grid`: the inner border's sample points mapped by each marker's homography
   (OpenCV's ``getPerspectiveTransform`` of the fitted corners, which the caller computes)
   and distorted;
4. :func:`border_fit` (after the second ``remap``): each marker's border shift and spread,
   the lines moved out by the shift, intersected again and distorted.

The caller allocates what they fill (a numba function's returned arrays cost about a
microsecond each to hand back, as much as a numpy step): ``st`` (M,) int64 each marker's
status (0: fitted so far, else why not, :data:`FAILED`), ``geo`` (4 M, :func:`geo_columns`)
per edge and ``mk`` (M, :data:`MK`) per marker (columns below), the sample grids.

Every step is that of the numpy code these replace (tests/_ref_fit_edges.py keeps a copy):
the same formulas in the same order element by element, so the elementwise arithmetic is
the same to the bit (the edge profiles' float32 samples for ``remap`` too); sums that numpy
did by matrix products (BLAS, in its own order: the light model's and the gradients' sums,
the grey levels, the inner border's homography) are summed in order here and may differ in
the last bit (on the shipped scenes the corners then differ by at most 2.3e-13 px).
A marker that fails a step is left out of the later ones (the numpy code fitted the others
again without it: each marker's fit is its own, so that is the same).
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import distort_point, njit

#: ``st`` of a marker: 0 fitted so far; otherwise why not.
FAILED = {1: "edge shorter than 4 px", 2: "module across below 0.5 px", 3: "low contrast",
          4: "neighbouring lines (nearly) parallel", 5: "corners wandered"}  # fmt: skip

#: Sample coordinate given to ``remap`` for a marker no longer fitted (outside every image).
_OUTSIDE = -1000.0

# ``geo`` columns (per edge): outward unit normal, module along and across [px], the line's
# centroid and direction, its intersection with the previous edge's line (the corner the
# edge starts at) [ideal px], the centroid moved by the border shift and that intersection
# again; then the profiles' centres (ns x, y pairs)
G_NRM, G_MOD, G_ACR, G_CEN, G_U, G_OUT, G_CEN2, G_OUT2, G_PTS = 0, 2, 3, 4, 6, 8, 10, 12, 14
# ``mk`` columns (per marker): median contrast [grey levels], worst contrast over the light
# model, median edge width, smallest module along and across [px], worst and mean edge RMS
# residual [px], border shift and spread [px]
K_MED, K_RATIO, K_WIDTH, K_MOD, K_ACR, K_RMAX, K_RMEAN, K_SHIFT, K_SPREAD = range(9)
MK = 9


def geo_columns(ns: int) -> int:
    """``geo``'s width for ``ns`` profiles an edge."""
    return G_PTS + 2 * ns


def grid_shape(n: int) -> tuple[int, int]:
    """The shape of a sample grid of ``n`` points for
    :func:`workbench.vision.aruco.remap_points` (its rows of 64; the kernels pad the rest
    with points outside the image), so that it need not copy it."""
    return -(-n // 64) * 64, 2


@njit
def distort_points(p: np.ndarray, lp: np.ndarray) -> np.ndarray:
    """:func:`~workbench.vision._jit.distort_point` of every point of ``p`` (N, 2)."""
    out = np.empty_like(p)
    for i in range(p.shape[0]):
        out[i, 0], out[i, 1] = distort_point(p[i, 0], p[i, 1], lp)
    return out


@njit
def _min_nan(a: np.ndarray, start: int, n: int) -> float:
    """``np.minimum.reduce(a[start:start + n])`` (NaN if any is NaN)."""
    m = a[start]
    for i in range(start + 1, start + n):
        v = a[i]
        if m != m:
            break
        if v != v or v < m:
            m = v
    return m


@njit
def _max_nan(a: np.ndarray, start: int, n: int) -> float:
    """``np.maximum.reduce(a[start:start + n])`` (NaN if any is NaN)."""
    m = a[start]
    for i in range(start + 1, start + n):
        v = a[i]
        if m != m:
            break
        if v != v or v > m:
            m = v
    return m


@njit
def _pairwise_sum(a: np.ndarray, start: int, n: int) -> float:
    """``np.add.reduce`` of ``a[start:start + n]`` in numpy's order (its pairwise summation
    of a contiguous run: in order below 8 values, eight partial sums for 8 to 128); at most
    128 values (numpy halves longer runs: a recursion, which numba's cache does not load)."""
    if n < 8:
        s = 0.0
        for i in range(start, start + n):
            s += a[i]
        return s
    if n <= 128:
        r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
        r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
        i = 8
        while i < n - (n % 8):
            j = start + i
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
            i += 8
        s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            s += a[start + i]
            i += 1
        return s
    raise ValueError("_pairwise_sum takes at most 128 values")


@njit
def _median_of(v: np.ndarray) -> float:
    """The median of ``v`` (1-D, not empty) as :func:`workbench.vision.aruco._median`."""
    s = np.sort(v)
    k = s.shape[0]
    return 0.5 * (s[(k - 1) // 2] + s[k // 2])


@njit
def _gray(prof: np.ndarray, wts: np.ndarray, N: int, P: int) -> np.ndarray:
    """Grey levels (N, P) of the samples ``prof`` (N P, 1 or 3) (profile by profile): the
    channels weighted by ``wts`` for colour, the value for grey."""
    ch = prof.shape[1]
    out = np.empty((N, P))
    if ch != 1 and ch != 3:
        raise ValueError("the edge fit takes grey or RGB images (1 or 3 channels)")
    w0, w1, w2 = wts[0], wts[1], wts[2]
    for i in range(N):
        for j in range(P):
            q = i * P + j
            if ch == 3:
                out[i, j] = prof[q, 0] * w0 + prof[q, 1] * w1 + prof[q, 2] * w2
            else:
                out[i, j] = prof[q, 0]
    return out


@njit
def edge_grid(
    c: np.ndarray,
    bits: int,
    ls: np.ndarray,
    lo: np.ndarray,
    mode: int,
    lp: np.ndarray,
    st: np.ndarray,
    geo: np.ndarray,
    grid: np.ndarray,
) -> int:
    """The profiles across the edges of M markers, from their undistorted corners ``c``
    (4 M, 2), clockwise: ``ls`` (ns,) the profiles' places along an edge (fraction of its
    length), ``lo`` (P,) the samples' offsets across it (module units). Fills ``st`` (1: an
    edge shorter than 4 px, 2: a module across below 0.5 px), ``geo``'s normal, module and
    profile centre columns, and ``grid`` (:func:`grid_shape` of 4 M ns P samples, profile by
    profile, each from the black border out) the sample points: ``mode`` 0 ideal
    pixels (no distortion), 1 image pixels (distorted by ``lp``, see
    :func:`~workbench.vision._jit.distort_point`), 2 ideal pixels for the caller to distort
    (``grid`` float64 then; float32, rounded as numpy rounds, otherwise). A failed marker's
    samples lie outside the image. Returns how many markers are still fitted."""
    E = c.shape[0]
    M = E // 4
    ns = ls.shape[0]
    P = lo.shape[0]
    n_mod = 1.0 / (bits + 2)
    d = np.empty((E, 2))
    L = np.empty(E)
    across = np.empty(E)
    for e in range(E):
        nx = e - e % 4 + (e % 4 + 1) % 4
        d0 = c[nx, 0] - c[e, 0]
        d1 = c[nx, 1] - c[e, 1]
        le = math.sqrt(d0 * d0 + d1 * d1)
        L[e] = le
        d0 /= le
        d1 /= le
        d[e, 0] = d0
        d[e, 1] = d1
        geo[e, G_NRM] = d1 * 1.0  # (dy, -dx): outward (corners run clockwise, y down)
        geo[e, G_NRM + 1] = d0 * -1.0
        geo[e, G_MOD] = le * n_mod
    for m in range(M):
        st[m] = 1 if _min_nan(L, 4 * m, 4) < 4.0 else 0
    # the module across each edge: the two neighbouring edges' extents along its normal
    for e in range(E):
        base = e - e % 4
        nx = base + (e % 4 + 1) % 4
        pv = base + (e % 4 + 3) % 4
        nx2 = base + (e % 4 + 2) % 4
        n0, n1 = geo[e, G_NRM], geo[e, G_NRM + 1]
        a = (c[e, 0] - c[pv, 0]) * n0 + (c[e, 1] - c[pv, 1]) * n1
        b = (c[nx2, 0] - c[nx, 0]) * n0 + (c[nx2, 1] - c[nx, 1]) * n1
        across[e] = 0.5 * (abs(a) + abs(b)) * n_mod
        geo[e, G_ACR] = across[e]
    n_ok = 0
    for m in range(M):
        if st[m] == 0 and _min_nan(across, 4 * m, 4) < 0.5:
            st[m] = 2
        if st[m] == 0:
            n_ok += 1
    q = 0  # the next sample's place in the grid
    for e in range(E):
        ok = st[e // 4] == 0
        n0, n1 = geo[e, G_NRM], geo[e, G_NRM + 1]
        for i in range(ns):
            t = ls[i] * L[e]
            px = c[e, 0] + t * d[e, 0]
            py = c[e, 1] + t * d[e, 1]
            geo[e, G_PTS + 2 * i] = px
            geo[e, G_PTS + 2 * i + 1] = py
            for j in range(P):
                if ok:
                    o = lo[j] * across[e]
                    gx = px + o * n0
                    gy = py + o * n1
                    if mode == 1:
                        gx, gy = distort_point(gx, gy, lp)
                else:
                    gx = gy = _OUTSIDE
                grid[q, 0] = gx
                grid[q, 1] = gy
                q += 1
    grid[q:] = _OUTSIDE
    return n_ok


@njit
def edge_lines(
    prof: np.ndarray,
    wts: np.ndarray,
    ls: np.ndarray,
    lo: np.ndarray,
    min_contrast: float,
    c: np.ndarray,
    st: np.ndarray,
    geo: np.ndarray,
    mk: np.ndarray,
    cf: np.ndarray,
) -> int:
    """The edge lines from the samples ``prof`` (4 M ns P, 1 or 3 channels) on the grid of
    :func:`edge_grid` (``ls``, ``lo``, ``c``, ``st``, ``geo`` as there; ``wts`` the channels'
    grey weights). Updates ``st`` (3: the median profile contrast below ``min_contrast``
    [grey levels], 4: neighbouring lines within 1e-3 of parallel, 5: a corner more than half
    a module + 2 px from the detected one); fills ``geo``'s line and corner columns, ``mk``'s
    contrast, width, module and residual columns and ``cf`` (M, 4, 2) float32 the corners
    (for ``getPerspectiveTransform``). Returns how many markers are still fitted."""
    E = c.shape[0]
    M = E // 4
    ns = ls.shape[0]
    P = lo.shape[0]
    K = 4 * ns
    g = _gray(prof, wts, E * ns, P)
    # contrast of each profile: quiet zone (outer end) minus black border (inner end)
    step = np.empty(E * ns)
    for r in range(E * ns):
        step[r] = g[r, P - 1] - g[r, 0]
    for m in range(M):
        if st[m] == 0:
            mk[m, K_MED] = _median_of(step[m * K : (m + 1) * K])
            if mk[m, K_MED] < min_contrast:
                st[m] = 3
    # against a smooth model of the light: per edge linear along it, least squares over the
    # profiles within reach of the model, twice
    x = ls - 0.5
    model = np.empty(E * ns)
    keep = np.empty(ns, dtype=np.bool_)
    for e in range(E):
        m = e // 4
        if st[m] != 0:
            continue
        md = mk[m, K_MED]
        floor = 0.25 * md
        half = 0.5 * md
        r0 = e * ns
        for i in range(ns):
            keep[i] = step[r0 + i] > half
        for it in range(2):
            n = sx = sxx = sy = sxy = 0.0
            for i in range(ns):
                if keep[i]:
                    yi = step[r0 + i]
                    n += 1.0
                    sx += x[i]
                    sxx += x[i] * x[i]
                    sy += yi
                    sxy += yi * x[i]
            den = n * sxx - sx * sx
            slope = 0.0
            if n >= 6 and abs(den) > 1e-12:
                slope = (n * sxy - sx * sy) / den
                icpt = (sy - slope * sx) / max(n, 1.0)
            else:
                icpt = md
            for i in range(ns):
                v = icpt + slope * x[i]
                model[r0 + i] = floor if v < floor else v  # np.maximum (NaN stays)
            if it == 0:
                for i in range(ns):
                    keep[i] = step[r0 + i] > 0.75 * model[r0 + i]
    for m in range(M):
        if st[m] == 0:
            rm = step[m * K] / model[m * K]
            for r in range(m * K + 1, (m + 1) * K):
                v = step[r] / model[r]
                if rm != rm:
                    break
                if v != v or v < rm:
                    rm = v
            mk[m, K_RATIO] = rm
    # gradient centroids (dark border -> white quiet zone: positive outward) and spreads
    mid = 0.5 * (lo[1:] + lo[:-1])
    mid2 = mid * mid  # numpy's mid**2
    loc = np.empty(E * ns)
    sdv = np.empty(E * ns)
    for e in range(E):
        if st[e // 4] != 0:
            continue
        acr = geo[e, G_ACR]
        for i in range(ns):
            r = e * ns + i
            G0 = G1 = G2 = 0.0
            for j in range(P - 1):
                gj = g[r, j + 1] - g[r, j]
                if gj < 0.0:
                    gj = 0.0
                G0 += gj
                G1 += gj * mid[j]
                G2 += gj * mid2[j]
            wsum = 1e-9 if G0 < 1e-9 else G0  # np.maximum (NaN stays)
            lc = G1 / wsum  # module units
            spread = G2 / wsum - lc * lc
            if spread < 0.0:
                spread = 0.0
            sdv[r] = math.sqrt(spread) * acr
            loc[r] = lc * acr
    for m in range(M):
        if st[m] == 0:
            mk[m, K_WIDTH] = _median_of(sdv[m * K : (m + 1) * K])
    # the lines: centroid and principal direction of each edge's points, RMS residual
    p = np.empty((ns, 2))
    res2 = np.empty(ns)
    per_edge = np.empty(E)
    for e in range(E):
        if st[e // 4] != 0:
            continue
        n0, n1 = geo[e, G_NRM], geo[e, G_NRM + 1]
        s0 = s1 = 0.0
        for i in range(ns):
            lc = loc[e * ns + i]
            p[i, 0] = geo[e, G_PTS + 2 * i] + lc * n0
            p[i, 1] = geo[e, G_PTS + 2 * i + 1] + lc * n1
            s0 += p[i, 0]
            s1 += p[i, 1]
        c0 = s0 / ns
        c1 = s1 / ns
        m00 = m01 = m11 = 0.0
        for i in range(ns):
            q0 = p[i, 0] - c0
            q1 = p[i, 1] - c1
            m00 += q0 * q0
            m01 += q0 * q1
            m11 += q1 * q1
        ang = 0.5 * math.atan2(2.0 * m01, m00 - m11)
        ux, uy = math.cos(ang), math.sin(ang)
        for i in range(ns):
            rs = (p[i, 1] - c1) * ux - (p[i, 0] - c0) * uy
            res2[i] = rs * rs
        per_edge[e] = math.sqrt(_pairwise_sum(res2, 0, ns) / ns)
        geo[e, G_CEN] = c0
        geo[e, G_CEN + 1] = c1
        geo[e, G_U] = ux
        geo[e, G_U + 1] = uy
    # corner k is where edge k-1 (ending at it) meets edge k (starting at it)
    cross = np.zeros(E)
    for e in range(E):
        if st[e // 4] != 0:
            continue
        pv = e - e % 4 + (e % 4 + 3) % 4
        cross[e] = abs(geo[pv, G_U] * geo[e, G_U + 1] - geo[pv, G_U + 1] * geo[e, G_U])
    dev = np.empty(8)
    n_ok = 0
    for m in range(M):
        if st[m] != 0:
            continue
        if _min_nan(cross, 4 * m, 4) < 1e-3:
            st[m] = 4
            continue
        _intersect(geo, m, G_CEN, G_OUT)
        mk[m, K_MOD] = _min_nan(geo[:, G_MOD], 4 * m, 4)
        mk[m, K_ACR] = _min_nan(geo[:, G_ACR], 4 * m, 4)
        mk[m, K_RMAX] = _max_nan(per_edge, 4 * m, 4)
        mk[m, K_RMEAN] = _pairwise_sum(per_edge, 4 * m, 4) / 4
        for k in range(4):
            dev[2 * k] = abs(geo[4 * m + k, G_OUT] - c[4 * m + k, 0])
            dev[2 * k + 1] = abs(geo[4 * m + k, G_OUT + 1] - c[4 * m + k, 1])
            cf[m, k, 0] = geo[4 * m + k, G_OUT]
            cf[m, k, 1] = geo[4 * m + k, G_OUT + 1]
        if _max_nan(dev, 0, 8) > 0.5 * mk[m, K_MOD] + 2.0:  # not the square detected
            st[m] = 5
        else:
            n_ok += 1
    return n_ok


@njit
def _intersect(geo: np.ndarray, m: int, col_cen: int, col_out: int) -> None:
    """Marker ``m``'s corners into ``geo[:, col_out:col_out + 2]``: corner k where line k-1
    (through ``geo[:, col_cen:col_cen + 2]`` along the direction ``G_U``) meets line k."""
    for e in range(4 * m, 4 * m + 4):
        pv = e - e % 4 + (e % 4 + 3) % 4
        uxp, uyp = geo[pv, G_U], geo[pv, G_U + 1]
        ux, uy = geo[e, G_U], geo[e, G_U + 1]
        cross = uxp * uy - uyp * ux
        w0 = geo[e, col_cen] - geo[pv, col_cen]
        w1 = geo[e, col_cen + 1] - geo[pv, col_cen + 1]
        s = (w0 * uy - w1 * ux) / cross
        geo[e, col_out] = geo[pv, col_cen] + s * uxp
        geo[e, col_out + 1] = geo[pv, col_cen + 1] + s * uyp


@njit
def inner_grid(
    hom: np.ndarray,
    point_marker: np.ndarray,
    npf: int,
    use: np.ndarray,
    H: np.ndarray,
    mode: int,
    lp: np.ndarray,
    grid: np.ndarray,
    span: np.ndarray,
    bad: np.ndarray,
) -> None:
    """The samples across the inner border edges: the marker-plane points ``hom`` (N, 3)
    (homogeneous, ``npf`` a profile, each of marker ``point_marker``) mapped by their
    marker's homography ``H`` (M, 3, 3) where ``use`` (M,) says so (elsewhere outside the
    image), into ``grid`` (:func:`grid_shape` of N) as in :func:`edge_grid` (``mode``, ``lp``).
    Fills ``span`` (N / npf,) each profile's length [ideal px] and ``bad`` (M,): a point at
    or behind the horizon (its marker gets no shift)."""
    N = hom.shape[0]
    for m in range(use.shape[0]):
        bad[m] = False
    x0 = y0 = 0.0
    for i in range(N):
        m = point_marker[i]
        r, j = i // npf, i % npf
        if not use[m]:
            grid[i, 0] = _OUTSIDE
            grid[i, 1] = _OUTSIDE
            span[r] = 0.0
            continue
        a, b, h = hom[i, 0], hom[i, 1], hom[i, 2]
        x = a * H[m, 0, 0] + b * H[m, 0, 1] + h * H[m, 0, 2]
        y = a * H[m, 1, 0] + b * H[m, 1, 1] + h * H[m, 1, 2]
        w = a * H[m, 2, 0] + b * H[m, 2, 1] + h * H[m, 2, 2]
        if not w > 1e-9:
            bad[m] = True
            w = 1.0
        x = x / w
        y = y / w
        if j == 0:
            x0, y0 = x, y
        elif j == npf - 1:
            d0 = x - x0
            d1 = y - y0
            span[r] = math.sqrt(d0 * d0 + d1 * d1)
        if mode == 1:
            x, y = distort_point(x, y, lp)
        grid[i, 0] = x
        grid[i, 1] = y
    grid[N:] = _OUTSIDE


@njit
def border_fit(
    prof: np.ndarray,
    wts: np.ndarray,
    span: np.ndarray,
    bounds: np.ndarray,
    use: np.ndarray,
    bad: np.ndarray,
    lo: np.ndarray,
    n: int,
    mode: int,
    lp: np.ndarray,
    st: np.ndarray,
    geo: np.ndarray,
    mk: np.ndarray,
    corners: np.ndarray,
    img: np.ndarray,
) -> None:
    """The border shifts and the final corners. From the samples ``prof`` (N, 1 or 3
    channels) on the grid of :func:`inner_grid` (``span``, ``use``, ``bad`` as there;
    ``bounds`` (4 M, 2) each edge's range of profiles, ``lo`` (P,) the offsets [module],
    ``n`` the marker's modules a side) per marker (``mk``'s shift and spread columns): the
    median over the edges of each edge's median ``delta`` (measured - predicted module
    across = ``-2 delta (1 - 1/n)``), and their max - min; NaN without two edges that have two
    samples. Then each fitted marker's lines (``geo``) moved out by its shift (clamped to a
    quarter of its smallest module; not moved where NaN) and intersected again: ``corners``
    (M, 4, 2) [ideal px] and ``img`` the same distorted (mode 1; a copy in mode 0 and 2,
    where the caller distorts)."""
    M = st.shape[0]
    P = lo.shape[0]
    R = span.shape[0]
    mid = 0.5 * (lo[1:] + lo[:-1])
    span_k = 1.0 / (lo[-1] - lo[0])
    den = 2.0 * (1.0 - 1.0 / n)
    dv = np.empty(R)
    good = np.zeros(R, dtype=np.bool_)
    per = np.empty(4)
    g = _gray(prof, wts, R, P)
    for m in range(M):
        mk[m, K_SHIFT] = math.nan
        mk[m, K_SPREAD] = math.nan
        if st[m] != 0 or not use[m] or bad[m]:
            continue
        for k in range(4):
            for r in range(bounds[4 * m + k, 0], bounds[4 * m + k, 1]):
                G0 = G1 = 0.0
                for j in range(P - 1):
                    gj = g[r, j + 1] - g[r, j]  # dark border -> white bit: + into the bit
                    if gj < 0.0:
                        gj = 0.0
                    G0 += gj
                    G1 += gj * mid[j]
                lc = G1 / (1e-9 if G0 < 1e-9 else G0)  # module units
                dv[r] = -lc * (span[r] * span_k) / den
                good[r] = G0 > 1e-9 and g[r, P - 1] > g[r, 0]
        n_per = 0
        for k in range(4):
            a, b = bounds[4 * m + k, 0], bounds[4 * m + k, 1]
            cnt = 0
            for r in range(a, b):
                if good[r]:
                    cnt += 1
            if cnt >= 2:
                v = np.empty(cnt)
                q = 0
                for r in range(a, b):
                    if good[r]:
                        v[q] = dv[r]
                        q += 1
                per[n_per] = _median_of(v)
                n_per += 1
        if n_per >= 2:
            s = np.sort(per[:n_per])
            mk[m, K_SHIFT] = 0.5 * (s[(n_per - 1) // 2] + s[n_per // 2])
            mk[m, K_SPREAD] = s[n_per - 1] - s[0]
    # move every line out by its marker's shift (lines k-1 and k through corner k)
    for m in range(M):
        if st[m] != 0:
            continue
        s = mk[m, K_SHIFT]
        col = G_OUT
        if s == s:
            lm = 0.25 * mk[m, K_MOD]
            dl = min(max(s, -lm), lm)
            for e in range(4 * m, 4 * m + 4):
                geo[e, G_CEN2] = geo[e, G_CEN] + dl * geo[e, G_NRM]
                geo[e, G_CEN2 + 1] = geo[e, G_CEN + 1] + dl * geo[e, G_NRM + 1]
            _intersect(geo, m, G_CEN2, G_OUT2)
            col = G_OUT2
        for k in range(4):
            x, y = geo[4 * m + k, col], geo[4 * m + k, col + 1]
            corners[m, k, 0] = x
            corners[m, k, 1] = y
            if mode == 1:
                x, y = distort_point(x, y, lp)
            img[m, k, 0] = x
            img[m, k, 1] = y
