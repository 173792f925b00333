"""The numpy all-edges corner fit, as it was before its compiled kernels
(:mod:`workbench.vision._edges_jit`): the reference the kernels are tested against
(``tests/test_markerset_edges.py``). A faithful copy; not used by the package."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workbench.vision.markerset import _NEXT4, _NEXT24, _PREV4, _homography_apply

Array = NDArray[np.float64]


def inner_edge_corners(
    image: NDArray[np.uint8],
    corners_ideal: Array,
    lens: Any,
    samples: tuple[Array, Array, int],
    *,
    rounds: int = 2,
) -> tuple[Array, float, float, int] | None:
    """A marker's corners refined on all its black-to-white edges (its bit edges as well as
    its border's), as a homography with one edge shift: ``(corners (4, 2) undistorted px,
    delta [px], RMS [px], samples used)``, None with fewer than 16 usable samples.

    From the edge-line corners ``corners_ideal`` (4, 2) the marker-plane homography places
    every edge sample of ``samples`` (:func:`marker_edge_samples`) in the image; a profile
    across the edge (+-0.4 module, 9 points, bilinear) locates the edge at the gradient's
    centroid; profiles whose step is not within 0.5-1.5x the median (an occluder, a
    neighbouring bit) are left out. The homography (8 parameters) and ``delta``, how far every
    edge sits towards its black side (the gamma-and-blur shift every black-to-white edge
    shows, see the module docstring's edge offset), are fitted by Gauss-Newton on the
    edge points' offsets along their normals; samples more than 4 robust sigmas off are
    dropped and the profiles taken again around the new homography (``rounds`` times). The
    corners are the fitted homography's, i.e. the true square's (``delta`` removed). Each
    edge-line corner rests on the 24 border points of its two edges; the homography on
    every edge of the marker (126-138 points on the 4x4 labels of box_markers), whose
    pixel-phase errors (edges at different sub-pixel positions) partly average out."""
    import cv2

    M, Nm, n = samples
    sq = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]])
    H = cv2.getPerspectiveTransform(
        sq.astype(np.float32), np.asarray(corners_ideal, dtype=np.float32)
    ).astype(np.float64)
    H /= H[2, 2]
    offs = np.linspace(-0.4, 0.4, 9)
    mid = 0.5 * (offs[1:] + offs[:-1])
    keep = np.ones(len(M), dtype=bool)
    delta = 0.0
    P = (M[:, None, :] + offs[None, :, None] * Nm[:, None, :]).reshape(-1, 2)
    x, y = M[:, 0], M[:, 1]
    rms = math.nan
    idx = np.zeros(0, dtype=int)
    for _ in range(int(rounds)):
        grid = lens.distort(_homography_apply(H, P)).reshape(len(M), len(offs), 2)
        prof = cv2.remap(image, grid.astype(np.float32), None, cv2.INTER_LINEAR)
        prof = prof @ np.array([0.299, 0.587, 0.114]) if prof.ndim == 3 else prof.astype(np.float64)
        step = prof[:, -1] - prof[:, 0]
        med = float(np.partition(step, len(step) // 2)[len(step) // 2])
        if not med > 0.0:
            return None
        g = np.maximum(prof[:, 1:] - prof[:, :-1], 0.0)
        oc = (g @ mid) / np.maximum(g.sum(axis=1), 1e-9)  # module units along the normal
        idx = np.flatnonzero(keep & (step > 0.5 * med) & (step < 1.5 * med))
        if len(idx) < 16:
            return None
        pm = _homography_apply(H, M[idx] + oc[idx, None] * Nm[idx])  # measured edge points
        a = _homography_apply(H, M[idx] + 0.5 * Nm[idx]) - _homography_apply(
            H, M[idx] - 0.5 * Nm[idx]
        )
        nu = a / np.linalg.norm(a, axis=1)[:, None]  # image normals, black to white
        h = H.ravel()[:8].copy()
        xi, yi = x[idx], y[idx]
        J = np.empty((len(idx), 9))
        J[:, 8] = -1.0
        for _it in range(2):  # (nearly linear: the second step moves the corners < 1e-4 px)
            w = h[6] * xi + h[7] * yi + 1.0
            u = (h[0] * xi + h[1] * yi + h[2]) / w
            v = (h[3] * xi + h[4] * yi + h[5]) / w
            r = nu[:, 0] * (u - pm[:, 0]) + nu[:, 1] * (v - pm[:, 1]) - delta
            a0, a1 = nu[:, 0] / w, nu[:, 1] / w
            J[:, 0], J[:, 1], J[:, 2] = a0 * xi, a0 * yi, a0
            J[:, 3], J[:, 4], J[:, 5] = a1 * xi, a1 * yi, a1
            c6 = -(a0 * u + a1 * v)
            J[:, 6], J[:, 7] = c6 * xi, c6 * yi
            sc = np.sqrt(np.einsum("ij,ij->j", J, J))
            sc[sc == 0.0] = 1.0
            Js = J / sc
            try:  # scaled normal equations (the columns span 1e-4 .. 1e3)
                st = np.linalg.solve(Js.T @ Js, -(Js.T @ r)) / sc
            except np.linalg.LinAlgError:
                return None
            h += st[:8]
            delta += float(st[8])
        w = h[6] * xi + h[7] * yi + 1.0
        u = (h[0] * xi + h[1] * yi + h[2]) / w
        v = (h[3] * xi + h[4] * yi + h[5]) / w
        r = nu[:, 0] * (u - pm[:, 0]) + nu[:, 1] * (v - pm[:, 1]) - delta
        rms = math.sqrt(float((r * r).mean()))
        ar = np.abs(r)
        s_r = max(1.4826 * float(np.partition(ar, len(ar) // 2)[len(ar) // 2]), 0.01)
        keep[idx[np.abs(r) > 4.0 * s_r]] = False
        H = np.append(h, 1.0).reshape(3, 3)
    if not np.all(np.isfinite(H)):
        return None
    return _homography_apply(H, sq), delta, rms, len(idx)


#: the profile offsets [module] of :func:`inner_edge_corners_many`, their midpoints, and the
#: grey weights of an RGB sample
_IEC_OFFS = np.linspace(-0.4, 0.4, 9)
_IEC_MID = 0.5 * (_IEC_OFFS[1:] + _IEC_OFFS[:-1])
_GRAY = np.array([0.299, 0.587, 0.114])


def inner_edge_corners_many(
    image: NDArray[np.uint8],
    corners_ideal: Sequence[Array],
    lens: Any,
    samples: Sequence[tuple[Array, Array, int]],
    *,
    rounds: int = 2,
) -> list[tuple[Array, float, float, int] | None]:
    """:func:`inner_edge_corners` of several markers of one image at once (the same fit per
    marker, its array work shared: one ``remap`` a round for every marker's profiles, the
    Gauss-Newton steps of all markers as one stacked solve). ``corners_ideal`` (K, 4, 2),
    ``samples`` one per marker; one result per marker, in order."""
    import cv2

    K_ = len(corners_ideal)
    if K_ == 0:
        return []
    Ms = [sm[0] for sm in samples]
    cnt = np.array([len(m) for m in Ms])
    seg = np.repeat(np.arange(K_), cnt)
    M = np.concatenate(Ms)
    Nm = np.concatenate([sm[1] for sm in samples])
    Hs = np.empty((K_, 3, 3))
    for k, (c, sm) in enumerate(zip(corners_ideal, samples, strict=True)):
        n = sm[2]
        sq = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(sq, np.asarray(c, dtype=np.float32)).astype(np.float64)
        Hs[k] = H / H[2, 2]
    offs, mid = _IEC_OFFS, _IEC_MID
    nO = len(offs)
    keep = np.ones(len(M), dtype=bool)
    alive = np.ones(K_, dtype=bool)
    delta = np.zeros(K_)
    rms = np.full(K_, math.nan)
    used = np.zeros(K_, dtype=int)
    P = M[:, None, :] + offs[None, :, None] * Nm[:, None, :]  # (S, O, 2)
    x, y = M[:, 0], M[:, 1]
    ends = np.cumsum(cnt)
    sl = [slice(int(e - c), int(e)) for e, c in zip(ends, cnt, strict=True)]

    def apply(h9: list[Array], pts: Array) -> Array:  # per-sample homographies' 9 entries
        h00, h01, h02, h10, h11, h12, h20, h21, h22 = (
            h9 if pts.ndim == 2 else [hc[:, None] for hc in h9]
        )
        px, py = pts[..., 0], pts[..., 1]
        w = h20 * px + h21 * py + h22
        out = np.empty(pts.shape)
        out[..., 0] = (h00 * px + h01 * py + h02) / w
        out[..., 1] = (h10 * px + h11 * py + h12) / w
        return out

    in_marker = [seg == k for k in range(K_)]

    for _ in range(int(rounds)):
        Hseg = Hs[seg].reshape(-1, 9).T  # (9, S): each entry's column, once a round
        h9 = list(Hseg)
        grid = lens.distort(apply(h9, P).reshape(-1, 2)).reshape(len(M), nO, 2)
        prof = cv2.remap(image, grid.astype(np.float32), None, cv2.INTER_LINEAR)
        prof = prof @ _GRAY if prof.ndim == 3 else prof.astype(np.float64)
        step = prof[:, -1] - prof[:, 0]
        med = np.empty(K_)
        for k in range(K_):
            sk = step[in_marker[k]]
            med[k] = float(np.partition(sk, len(sk) // 2)[len(sk) // 2])
        alive &= med > 0.0
        mseg = med[seg]
        g = np.maximum(prof[:, 1:] - prof[:, :-1], 0.0)
        oc = (g @ mid) / np.maximum(g.sum(axis=1), 1e-9)
        good = keep & (step > 0.5 * mseg) & (step < 1.5 * mseg) & alive[seg]
        n_good = np.bincount(seg[good], minlength=K_)
        alive &= n_good >= 16
        good &= alive[seg]
        used = n_good
        if not alive.any():
            break
        pm = apply(h9, M + oc[:, None] * Nm)
        a = apply(h9, M + 0.5 * Nm) - apply(h9, M - 0.5 * Nm)
        nu = a / np.sqrt(np.add.reduce(a * a, axis=1))[:, None]  # (np.linalg.norm's sum)
        h = Hs.reshape(K_, 9)[:, :8].copy()
        gw = good.astype(np.float64)
        J = np.empty((len(M), 9))
        J[:, 8] = -1.0
        for _it in range(2):
            hs = h[seg]
            w = hs[:, 6] * x + hs[:, 7] * y + 1.0
            u = (hs[:, 0] * x + hs[:, 1] * y + hs[:, 2]) / w
            v = (hs[:, 3] * x + hs[:, 4] * y + hs[:, 5]) / w
            r = nu[:, 0] * (u - pm[:, 0]) + nu[:, 1] * (v - pm[:, 1]) - delta[seg]
            a0, a1 = nu[:, 0] / w, nu[:, 1] / w
            J[:, 0], J[:, 1], J[:, 2] = a0 * x, a0 * y, a0
            J[:, 3], J[:, 4], J[:, 5] = a1 * x, a1 * y, a1
            c6 = -(a0 * u + a1 * v)
            J[:, 6], J[:, 7] = c6 * x, c6 * y
            Jw = J * gw[:, None]
            A = np.stack([Jw[q].T @ J[q] for q in sl])
            b = -np.stack([Jw[q].T @ r[q] for q in sl])
            sc = np.sqrt(A[:, np.arange(9), np.arange(9)])
            sc[sc == 0.0] = 1.0
            A = A / (sc[:, :, None] * sc[:, None, :])
            if not alive.all():
                A[~alive] = np.eye(9)
            try:
                st = np.linalg.solve(A, (b / sc)[:, :, None])[:, :, 0] / sc
            except np.linalg.LinAlgError:
                return [None] * K_
            st[~alive] = 0.0
            h += st[:, :8]
            delta += st[:, 8]
        hs = h[seg]
        w = hs[:, 6] * x + hs[:, 7] * y + 1.0
        u = (hs[:, 0] * x + hs[:, 1] * y + hs[:, 2]) / w
        v = (hs[:, 3] * x + hs[:, 4] * y + hs[:, 5]) / w
        r = nu[:, 0] * (u - pm[:, 0]) + nu[:, 1] * (v - pm[:, 1]) - delta[seg]
        ar = np.abs(r)
        for k in np.flatnonzero(alive).tolist():
            gk = good & in_marker[k]
            rk = ar[gk]
            rms[k] = math.sqrt(float(np.add.reduce(rk * rk)) / len(rk))  # (the mean's sum)
            s_r = max(1.4826 * float(np.partition(rk, len(rk) // 2)[len(rk) // 2]), 0.01)
            keep[gk & (ar > 4.0 * s_r)] = False
        Hs = np.concatenate([h, np.ones((K_, 1))], axis=1).reshape(K_, 3, 3)
    out: list[tuple[Array, float, float, int] | None] = []
    for k in range(K_):
        if not alive[k] or not np.all(np.isfinite(Hs[k])):
            out.append(None)
            continue
        n = samples[k][2]
        sq64 = np.array([[0.0, 0.0], [n, 0.0], [n, n], [0.0, n]])
        out.append((_homography_apply(Hs[k], sq64), float(delta[k]), float(rms[k]), int(used[k])))
    return out


def partial_corners(
    image: NDArray[np.uint8],
    corners_px: Array,
    lens: Any,
    bits: int,
    *,
    shift_px: float = 0.0,
    n_samples: int = 24,
    min_contrast_levels: float = 20.0,
    sigma_floor_px: float = 0.02,
) -> tuple[Array, Array] | None:
    """Edge-line corners of a marker part of whose border is hidden (a fingertip over a
    corner), with a standard deviation per corner: ``(corners (4, 2) undistorted px, sigma
    (4,) [px])``, sigma inf for a corner not found; None when the square is too small or
    shows no marker border.

    The marker's four edges are sampled as :class:`~workbench.vision.aruco.EdgeFitter` does
    (profiles across each edge from the black border into the quiet zone, the edge at the
    gradient's centroid), but at ``n_samples`` points along each edge and robustly: a
    profile whose step (quiet zone minus border) is not within 0.7-1.4x the marker's median
    step (an occluder on it) or whose edge point is more than 3 robust sigmas off its edge's
    line is left out, and the line refitted (at least 6 points an edge). Each corner is where
    its two lines meet, moved out by ``shift_px`` (the border shift the frame's whole markers
    measured, :attr:`~workbench.vision.aruco.EdgeFit.border_shift_px`, so the corners sit
    where those markers' do), and its sigma is the two lines' offset uncertainty at the
    corner (residual RMS, floored at ``sigma_floor_px``, times ``sqrt(1/n + t^2/S_tt)`` for a
    corner ``t`` along the line from its points' centre) over the sine of their angle: a
    corner reached only by extrapolating short lines past a finger gets a large sigma. The
    caller decides which corners to trust (:class:`MarkerSetEstimator` ``partial_*``)."""
    import cv2

    c = lens.undistort(np.asarray(corners_px, dtype=np.float64))
    got = partial_grid(c, bits, n_samples, lens)  # the edge geometry and the sample map
    if got is None:
        return None
    pts, nrm, across, d, g_flat = got
    s = np.linspace(0.08, 0.92, int(n_samples))
    offs = np.linspace(-0.6, 0.6, 13)
    mid = 0.5 * (offs[1:] + offs[:-1])
    g_img = g_flat.reshape(4 * len(s), len(offs), 2)
    prof = cv2.remap(image, g_img.astype(np.float32), None, cv2.INTER_LINEAR)
    prof = prof @ np.array([0.299, 0.587, 0.114]) if prof.ndim == 3 else prof.astype(np.float64)
    step = (prof[:, -1] - prof[:, 0]).reshape(4, len(s))
    med = float(np.median(step))
    if med < min_contrast_levels:
        return None
    g = np.maximum(prof[:, 1:] - prof[:, :-1], 0.0)
    loc = ((g @ mid) / np.maximum(g.sum(axis=1), 1e-9)).reshape(4, len(s)) * across[:, None]
    p = pts + loc[:, :, None] * nrm[:, None, :]  # edge points (4, n, 2), undistorted px
    contrast_ok = (step > 0.7 * med) & (step < 1.4 * med)
    lines: list[tuple[Array, Array, float, Array] | None] = []
    for k in range(4):
        ok = contrast_ok[k].copy()
        for _ in range(5):
            if ok.sum() < 6:
                break
            cen = p[k][ok].mean(axis=0)
            q = p[k][ok] - cen
            u = np.linalg.eigh(q.T @ q)[1][:, 1]
            r_all = (p[k] - cen) @ np.array([-u[1], u[0]])
            sig = max(1.4826 * float(np.median(np.abs(r_all[ok]))), sigma_floor_px)
            new = contrast_ok[k] & (np.abs(r_all) < 3.0 * sig)
            if np.array_equal(new, ok):
                break
            ok = new
        if ok.sum() < 6:
            lines.append(None)
            continue
        cen = p[k][ok].mean(axis=0)
        q = p[k][ok] - cen
        u = np.linalg.eigh(q.T @ q)[1][:, 1]
        if float(u @ d[k]) < 0.0:
            u = -u
        res = q @ np.array([-u[1], u[0]])
        rms = max(math.sqrt(float((res * res).mean())), sigma_floor_px)
        lines.append((cen + shift_px * nrm[k], u, rms, q @ u))
    out = np.full((4, 2), np.nan)
    sigma = np.full(4, np.inf)
    for k in range(4):
        a, b = lines[_PREV4[k]], lines[k]  # corner k: edge k-1 ends there, edge k starts
        if a is None or b is None:
            continue
        cross = float(a[1][0] * b[1][1] - a[1][1] * b[1][0])
        if abs(cross) < 0.2:
            continue
        w = b[0] - a[0]
        x = a[0] + (w[0] * b[1][1] - w[1] * b[1][0]) / cross * a[1]
        sl = []
        for cen, u, rms, t in (a, b):
            tc = float((x - cen) @ u)
            stt = float(((t - t.mean()) ** 2).sum())
            sl.append(rms * math.sqrt(1.0 / len(t) + tc * tc / max(stt, 1e-12)))
        out[k] = x
        sigma[k] = math.hypot(sl[0], sl[1]) / abs(cross)
    return out, sigma


def partial_grid(
    corners_ideal: Array, bits: int, n_samples: int, lens: Any
) -> tuple[Array, Array, Array, Array, Array] | None:
    """The edge geometry and sample map of ``partial_corners`` above (its numpy steps up to
    the ``remap``), as ``workbench.vision._edges_jit.partial_grid`` replaced them: ``(pts
    (4, n, 2), nrm (4, 2), across (4,), d (4, 2), map (4 n 13, 2) float64 [image px])``,
    None where that function gives None before sampling."""
    c = np.asarray(corners_ideal, dtype=np.float64)
    d = c[_NEXT4] - c
    L = np.hypot(d[:, 0], d[:, 1])
    if L.min() < 4.0:
        return None
    d = d / L[:, None]
    nrm = d[:, ::-1] * np.array([1.0, -1.0])  # outward (corners clockwise, y down)
    n_mod = 1.0 / (int(bits) + 2)
    e_prev = c - c[_PREV4]
    e_next = c[_NEXT24] - c[_NEXT4]
    across = 0.5 * (np.abs((e_prev * nrm).sum(1)) + np.abs((e_next * nrm).sum(1))) * n_mod
    if across.min() < 0.5:
        return None
    s = np.linspace(0.08, 0.92, int(n_samples))
    offs = np.linspace(-0.6, 0.6, 13)
    pts = c[:, None, :] + (s[None, :, None] * L[:, None, None]) * d[:, None, :]
    grid = (
        pts[:, :, None, :]
        + (offs[None, :] * across[:, None])[:, None, :, None] * nrm[:, None, None, :]
    )
    return pts, nrm, across, d, lens.distort(grid.reshape(-1, 2))


def partial_gate(
    pc: Array, K: Array, c: Array, sig: Array, max_sigma_px: float, gate_px: float
) -> NDArray[np.intp] | None:
    """The numpy gate of ``MarkerSetEstimator._with_partial`` before its kernel
    (``workbench.vision._edges_jit.partial_gate``): the indices of the corners ``c`` with
    sigma at most ``max_sigma_px`` within ``gate_px`` of the camera-frame corners ``pc``
    projected by ``K``; None when a corner is not in front of the camera."""
    if pc[:, 2].min() <= 1e-6:
        return None
    uv = pc[:, :2] / pc[:, 2:3] * (K[0, 0], K[1, 1]) + K[:2, 2]
    with np.errstate(invalid="ignore"):
        off = np.linalg.norm(c - uv, axis=1)
        return np.flatnonzero((sig <= max_sigma_px) & (off <= gate_px))
