"""A faithful copy of the numpy edge fit (``workbench.vision.aruco._fit_markers`` and
``_border_shifts`` before their numeric work moved into numba kernels, commit c9aa59c), kept
only as the reference that tests/test_fit_jit.py compares the compiled path with.

Not used by the workbench. The only changes: names are this module's own, and a fitter's
inner-border layout is built here (``_make_layout``) rather than read from the fitter.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workbench.vision.aruco import EdgeFit, EdgeFitter

Array = NDArray[np.float64]


def fit_markers_ref(
    F: list[EdgeFitter], image: NDArray[np.uint8], cs: Array
) -> list[EdgeFit | None]:
    """The reference of ``_fit_markers``: markers sharing bits, lens and contrast limit."""
    return _fit_markers(F, image, np.asarray(cs, dtype=np.float64).reshape(len(F), 4, 2))


#: numpy's reductions without the array methods' Python wrappers (the same loops; a
#: microsecond a call, which a fit makes dozens of)
_sum, _min, _max = np.add.reduce, np.minimum.reduce, np.maximum.reduce


def _fit_markers(F: list[EdgeFitter], image: NDArray[np.uint8], cs: Array) -> list[EdgeFit | None]:
    """The edge fit (see :meth:`EdgeFitter.fit` and the module docstring) of markers whose
    fitters ``F`` share bits, lens and contrast limit, on detected corners ``cs`` (M, 4, 2)
    [image px]. The 4 M edges lie along one axis and every step is one array operation over
    all of them: numpy's per-call cost, not the arithmetic, is what a fit costs, so the steps
    are as few as the fit allows. A marker that fails a step (an edge too short, too little
    contrast, lines that do not cross, corners that wandered) gives None and the others are
    fitted again without it (a rare path)."""
    f0 = F[0]
    cv2 = f0._cv2
    lens = f0.lens
    M = len(F)
    E = 4 * M
    nx, pv, nx2, mk = _edge_index(M)  # next, previous, next but one edge; its marker
    # the fitter's constant layouts, as EdgeFitter.__init__ made them at commit c9aa59c
    flip = np.array([1.0, -1.0])
    x_ = f0._line_s - 0.5
    one_x_xx = np.column_stack([np.ones_like(x_), x_, x_ * x_])
    one_x = np.column_stack([np.ones_like(x_), x_])
    mid_ = 0.5 * (f0._line_offs[1:] + f0._line_offs[:-1])
    g_moments = np.column_stack([np.ones_like(mid_), mid_, mid_**2])

    def without(ok: NDArray[np.bool_]) -> list[EdgeFit | None]:
        res: list[EdgeFit | None] = [None] * M
        idx = np.flatnonzero(ok).tolist()
        if idx:
            for i, f in zip(idx, _fit_markers([F[i] for i in idx], image, cs[idx]), strict=True):
                res[i] = f
        return res

    c = lens.undistort(cs.reshape(E, 2))
    cn = c[nx]
    d = cn - c
    L = np.sqrt(_sum(d * d, 1))  # (E,)
    if _min(L) < 4.0:
        return without(L.reshape(M, 4).min(axis=1) >= 4.0)
    d /= L[:, None]
    nrm = d[:, ::-1] * flip  # (dy, -dx): outward (corners run clockwise, y down)
    n_mod = 1.0 / (f0.bits + 2)
    module = L * n_mod
    # the module across each edge: the two neighbouring edges' extents along its normal
    e_prev = c - c[pv]
    e_next = c[nx2] - cn
    across = 0.5 * (np.abs(_sum(e_prev * nrm, 1)) + np.abs(_sum(e_next * nrm, 1))) * n_mod
    if _min(across) < 0.5:
        return without(across.reshape(M, 4).min(axis=1) >= 0.5)
    ls, lo = f0._line_s, f0._line_offs
    ns, npf = len(ls), len(lo)
    K = 4 * ns
    pts = c[:, None, :] + (ls[None, :, None] * L[:, None, None]) * d[:, None, :]  # (E, ns, 2)
    off = lo[None, :] * across[:, None]  # (E, P) px
    # the sample grid (E, ns, P, 2): x and y apart, each with the P offsets innermost (numpy
    # loops fast along a long last axis, slowly along one of 2)
    gx = pts[:, :, 0, None] + (off * nrm[:, 0, None])[:, None, :]
    gy = pts[:, :, 1, None] + (off * nrm[:, 1, None])[:, None, :]
    if lens.ideal:
        grid32 = np.empty((E * ns, npf, 2), dtype=np.float32)
        grid32[:, :, 0] = gx.reshape(E * ns, npf)
        grid32[:, :, 1] = gy.reshape(E * ns, npf)
    else:
        grid = lens.distort(np.stack([gx, gy], axis=-1))
        grid32 = grid.reshape(E * ns, npf, 2).astype(np.float32)
    prof = cv2.remap(image, grid32, None, cv2.INTER_LINEAR)
    prof = prof @ f0._gray_weights if prof.ndim == 3 else prof.astype(np.float64)
    # contrast of each profile: quiet zone (outer end) minus black border (inner end),
    # against a smooth model of the light over the marker fitted robustly to all 48 profiles:
    # shading, vignetting and exposure vary smoothly across the marker, a finger on the
    # border changes a few neighbouring profiles
    step = prof[:, -1] - prof[:, 0]  # (E ns,)
    srt = np.sort(step.reshape(M, K), axis=1)
    med = 0.5 * (srt[:, (K - 1) // 2] + srt[:, K // 2])  # (M,)
    if _min(med) < f0.min_contrast_levels:
        return without(med >= f0.min_contrast_levels)
    # per edge, linear along it (light and blur differ from edge to edge: an oblique edge
    # with a module of 2-3 px across loses contrast to its neighbouring bits): least squares
    # over the profiles within reach of the model, twice (per edge, the few sums in floats)
    y = step.reshape(E, ns)
    med_l = med.tolist()
    med_e = [med_l[k // 4] for k in range(E)]
    floor = 0.25 * med[mk][:, None] if M > 1 else 0.25 * med_l[0]
    keep = y > (0.5 * med[mk][:, None] if M > 1 else 0.5 * med_l[0])
    for it in range(2):
        kf = keep.astype(np.float64)
        S = (kf @ one_x_xx).tolist()  # per edge: count, sum x, sum x^2
        T = ((kf * y) @ one_x).tolist()  # sum y, sum x y
        slope, icpt = [0.0] * E, [0.0] * E
        for e in range(E):
            n, sx, sxx = S[e]
            sy, sxy = T[e]
            den = n * sxx - sx * sx
            if n >= 6 and abs(den) > 1e-12:
                slope[e] = b = (n * sxy - sx * sy) / den
                icpt[e] = (sy - b * sx) / max(n, 1.0)
            else:
                icpt[e] = med_e[e]
        model = np.maximum(np.array([icpt, slope]).T @ one_x.T, floor)
        if it == 0:
            keep = y > 0.75 * model
    ratio_min = _min((y / model).reshape(M, K), 1)
    g = prof[:, 1:] - prof[:, :-1]  # dark border -> white quiet zone: positive outward
    np.maximum(g, 0.0, out=g)
    G = g @ g_moments  # (E ns, 3): sum, first and second moments over the offsets
    wsum = np.maximum(G[:, 0], 1e-9)
    loc = G[:, 1] / wsum  # in module units
    spread = G[:, 2] / wsum - loc**2
    sdv = np.sqrt(np.maximum(spread, 0.0)).reshape(E, ns) * across[:, None]
    sd = np.sort(sdv.reshape(M, K), axis=1)
    width = 0.5 * (sd[:, (K - 1) // 2] + sd[:, K // 2])
    loc = loc.reshape(E, ns) * across[:, None]
    p = pts + loc[:, :, None] * nrm[:, None, :]  # (E, ns, 2) edge points, ideal px
    cen = _sum(p, 1) / ns
    q = p - cen[:, None, :]
    mom = _sum(q[:, :, :, None] * q[:, :, None, :], 1)  # (E, 2, 2)
    ang = 0.5 * np.arctan2(2.0 * mom[:, 0, 1], mom[:, 0, 0] - mom[:, 1, 1])
    ux, uy = np.cos(ang), np.sin(ang)  # each edge's principal direction
    resid = q[:, :, 1] * ux[:, None] - q[:, :, 0] * uy[:, None]
    per_edge = np.sqrt(_sum(resid * resid, 1) / ns).reshape(M, 4)
    # corner k is where edge k-1 (ending at it) meets edge k (starting at it)
    uxp, uyp = ux[pv], uy[pv]
    cross = uxp * uy - uyp * ux
    if _min(np.abs(cross)) < 1e-3:
        return without(np.abs(cross).reshape(M, 4).min(axis=1) >= 1e-3)
    cp = cen[pv]
    w = cen - cp
    s1 = (w[:, 0] * uy - w[:, 1] * ux) / cross
    out = np.empty((E, 2))
    out[:, 0] = cp[:, 0] + s1 * uxp
    out[:, 1] = cp[:, 1] + s1 * uyp
    mod_min = _min(module.reshape(M, 4), 1)
    wander = _max(np.abs(out - c).reshape(M, 8), 1) > 0.5 * mod_min + 2.0
    if wander.any():  # the fit wandered: not the square the detector found
        return without(~wander)
    shift, spread_b = _border_shifts(F, image, out.reshape(M, 4, 2))
    # move every line out by its marker's common shift (lines k-1 and k through corner k)
    if any(s_ == s_ for s_ in shift):
        lims = (0.25 * mod_min).tolist()
        dl = [
            min(max(s_, -lm), lm) if s_ == s_ else 0.0 for s_, lm in zip(shift, lims, strict=True)
        ]
        cen = cen + (dl[0] if M == 1 else np.array(dl)[mk][:, None]) * nrm
        cp = cen[pv]
        w = cen - cp
        s2 = (w[:, 0] * uy - w[:, 1] * ux) / cross
        out = np.empty((E, 2))
        out[:, 0] = cp[:, 0] + s2 * uxp
        out[:, 1] = cp[:, 1] + s2 * uyp
    corners = out.reshape(M, 4, 2)
    img_px = lens.distort(corners)
    res_max = _max(per_edge, 1).tolist()
    res_mean = (_sum(per_edge, 1) / 4).tolist()
    ratio_l, mod_l, width_l = (
        ratio_min.tolist(),
        _min(across.reshape(M, 4), 1).tolist(),
        width.tolist(),
    )
    return [
        EdgeFit(
            corners_px=img_px[j],
            corners_ideal=corners[j],
            residual_px=res_max[j],
            mean_residual_px=res_mean[j],
            contrast=ratio_l[j],
            contrast_levels=med_l[j],
            module_px=mod_l[j],
            width_px=width_l[j],
            border_shift_px=shift[j],
            border_spread_px=spread_b[j],
        )
        for j in range(M)
    ]


#: Per marker count M: the edges' neighbour indices along the 4 M edges (next, previous,
#: next but one, each edge's marker), for :func:`_fit_markers`.
_EDGE_INDEX: dict[int, tuple[NDArray[np.intp], ...]] = {}


def _edge_index(M: int) -> tuple[NDArray[np.intp], ...]:
    got = _EDGE_INDEX.get(M)
    if got is None:
        base = 4 * np.repeat(np.arange(M), 4)
        k = np.tile(np.arange(4), M)
        got = (base + (k + 1) % 4, base + (k + 3) % 4, base + (k + 2) % 4, base // 4)
        _EDGE_INDEX[M] = got
    return got


#: Per set of fitters (their ids, and the fitters kept so the ids stay theirs): their inner
#: border samples concatenated, for :func:`_border_shifts`.
_INNER_CACHE: dict[tuple[int, ...], tuple[Any, ...]] = {}


def _make_layout(fitters: Sequence[EdgeFitter]) -> tuple[Any, ...]:
    """The fitters' inner border samples concatenated: homogeneous marker-plane points, each
    point's marker (by position in ``fitters``), the points per profile, and each edge's slice
    of the profiles."""
    homs = [f._inner_hom for f in fitters]
    assert all(h is not None for h in homs)
    hom: Array = np.concatenate(homs)  # type: ignore[arg-type]
    npf = fitters[0]._inner_shape[1]
    rows = np.concatenate([np.full(f._inner_shape[0], k) for k, f in enumerate(fitters)])
    bounds: list[tuple[int, int]] = []
    start = 0
    for f in fitters:
        for cnt in f._inner_counts:
            bounds.append((start, start + cnt))
            start += cnt
    return hom, np.repeat(rows, npf), npf, bounds


def _inner_layout(fitters: Sequence[EdgeFitter]) -> tuple[Any, ...]:
    """:func:`_make_layout`, cached per set of fitters (their ids; the fitters are kept with
    it so the ids stay theirs)."""
    key = tuple(id(f) for f in fitters)
    got = _INNER_CACHE.get(key)
    if got is None:
        if len(_INNER_CACHE) > 256:
            _INNER_CACHE.clear()
        got = _INNER_CACHE[key] = (list(fitters), _make_layout(fitters))
    return got[1]


def _border_shifts(
    fitters: Sequence[EdgeFitter], image: NDArray[np.uint8], corners_ideal: Array
) -> tuple[list[float], list[float]]:
    """How far each marker's edge lines sit inside its true edges [px], from the black
    border's width: its inner edge (towards a white bit) is found like the outer one and
    compared with where the fitted corners' homography puts it (one module in). Blur whose
    response is not linear (white saturated by the exposure, a gamma) moves every black-white
    edge into the black by the same ``delta``: the outer edges inward, the inner edges
    outward, so the border looks ``2 delta`` thinner while the module pitch stays right.
    Per marker (fitters sharing the bit count and lens; corners (M, 4, 2) in ideal px): the
    median over its edges of each edge's median ``delta``, and their max - min [px]; NaN
    without two edges that have two samples (a marker with no white bit along two edges).
    One ``remap`` for all."""
    M = len(fitters)
    shift, spread = [math.nan] * M, [math.nan] * M
    have = [k for k, f in enumerate(fitters) if f._inner is not None and f._inner_hom is not None]
    if not have:
        return shift, spread
    F = [fitters[k] for k in have]
    f0 = F[0]
    cv2 = f0._cv2
    h = len(F)
    _, point_marker, npf, bounds = _inner_layout(F)
    lo_in = f0._line_offs_inner
    mid_in = 0.5 * (lo_in[1:] + lo_in[:-1])
    inner_moments = np.column_stack([np.ones_like(mid_in), mid_in])
    inner_span = 1.0 / (lo_in[-1] - lo_in[0])
    # OpenCV's own homographies (a solve of our own differs by 1e-8 px, which can move a
    # bilinear sample across remap's 1/32 px grid), each applied to its marker's points
    sq = f0._inner_square
    cf = corners_ideal.astype(np.float32)
    homs = [
        f._inner_hom @ cv2.getPerspectiveTransform(sq, cf[k]).T  # type: ignore[operator]
        for k, f in zip(have, F, strict=True)
    ]
    hom = homs[0] if h == 1 else np.concatenate(homs)
    w = hom[:, 2]
    bad: set[int] = set()
    if not w.min() > 1e-9:  # a point at or behind the horizon: no shift for its marker
        bad = set(point_marker[~(w > 1e-9)].tolist())
        w = np.where(w > 1e-9, w, 1.0)
    ideal = (hom[:, :2] / w[:, None]).reshape(-1, npf, 2)
    prof = cv2.remap(image, f0.lens.distort(ideal).astype(np.float32), None, cv2.INTER_LINEAR)
    prof = prof @ f0._gray_weights if prof.ndim == 3 else prof.astype(np.float64)
    g = prof[:, 1:] - prof[:, :-1]  # dark border -> white bit: positive into the bit
    np.maximum(g, 0.0, out=g)
    G = g @ inner_moments  # sum, first moment over the offsets
    ws = G[:, 0]
    loc = G[:, 1] / np.maximum(ws, 1e-9)  # module units, + into the bit
    dd = ideal[:, -1] - ideal[:, 0]
    span = np.sqrt((dd * dd).sum(axis=1)) * inner_span  # module across [px]
    good = ((ws > 1e-9) & (prof[:, -1] > prof[:, 0])).tolist()
    # measured - predicted (by the fitted corners, already delta inside, whose module is
    # (L - 2 delta) / n) = -2 delta (1 - 1/n)
    n = f0.bits + 2
    dv = (-loc * span / (2.0 * (1.0 - 1.0 / n))).tolist()
    for j, k in enumerate(have):
        if j in bad:
            continue
        per = []
        for a, b in bounds[4 * j : 4 * j + 4]:
            v = sorted([dv[i] for i in range(a, b) if good[i]])
            m = len(v)
            if m >= 2:
                per.append(0.5 * (v[(m - 1) // 2] + v[m // 2]))
        if len(per) >= 2:
            per.sort()
            m = len(per)
            shift[k] = 0.5 * (per[(m - 1) // 2] + per[m // 2])
            spread[k] = per[-1] - per[0]
    return shift, spread
