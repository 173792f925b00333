"""What the vision side's compiled kernels share (numba).

The per-frame vision work is many small array steps over a few hundred edge samples: numpy's
fixed cost per call, not the arithmetic, is what they cost. The kernels that replace them are
compiled once with numba and cached on disk (``cache=True``: a fresh checkout compiles each
on its first call, a few seconds, and later processes load them). This module and the kernel
modules import numba; the modules that call them import those lazily, so the viewer's start
and the tactile core never load it.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np


def njit(fn: Any) -> Any:
    """numba's ``njit`` as every kernel uses it: cached on disk, no GIL held, numpy's error
    model (a division by zero gives inf/nan, as in the numpy code it replaces)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)


@njit
def solve_small(A: np.ndarray, b: np.ndarray) -> tuple[bool, np.ndarray]:
    """``x`` with ``A x = b`` for a small square ``A`` (n, n) and ``b`` (n,) by Gaussian
    elimination with partial pivoting (LAPACK ``gesv``'s method, which ``numpy.linalg.solve``
    calls); ``(False, zeros)`` when a pivot is exactly zero (singular ``A``). ``A`` and ``b``
    are not changed."""
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    for j in range(n):
        p = j
        big = abs(M[j, j])
        for i in range(j + 1, n):
            if abs(M[i, j]) > big:
                big = abs(M[i, j])
                p = i
        if big == 0.0:
            return False, np.zeros(n)
        if p != j:
            for c in range(n):
                M[j, c], M[p, c] = M[p, c], M[j, c]
            x[j], x[p] = x[p], x[j]
        piv = M[j, j]
        for i in range(j + 1, n):
            f = M[i, j] / piv
            if f != 0.0:
                for c in range(j + 1, n):
                    M[i, c] -= f * M[j, c]
                x[i] -= f * x[j]
    for j in range(n - 1, -1, -1):
        s = x[j]
        for c in range(j + 1, n):
            s -= M[j, c] * x[c]
        x[j] = s / M[j, j]
    return True, x


@njit
def distort_point(x: float, y: float, lp: np.ndarray) -> tuple[float, float]:
    """Image pixel of the ideal pixel (x, y): OpenCV's model with k1, k2, p1, p2, k3, written
    as :meth:`workbench.vision.aruco.Lens.distort` writes it (``lp`` = fx, fy, cx, cy, k1, k2,
    p1, p2, k3)."""
    fx, fy, cx, cy = lp[0], lp[1], lp[2], lp[3]
    k1, k2, p1, p2, k3 = lp[4], lp[5], lp[6], lp[7], lp[8]
    x = (x - cx) / fx
    y = (y - cy) / fy
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd * fx + cx, yd * fy + cy


@njit
def perspective_transform(src: np.ndarray, dst: np.ndarray, out: np.ndarray) -> bool:
    """``cv2.getPerspectiveTransform(src, dst)`` (OpenCV 5.1, ``DECOMP_LU``) into ``out``
    (3, 3) float64, in OpenCV's arithmetic: ``src`` and ``dst`` (4, 2) float32, the products
    ``src * dst`` in float32, the 8 x 8 system solved as OpenCV's ``LUImpl`` solves it
    (partial pivoting, rows scaled by ``-1 / pivot``), ``out[2, 2]`` = 1. False (``out`` not
    to be used) for a point that is not finite or a pivot under ``100 DBL_EPSILON`` (OpenCV
    then takes another way: the caller asks OpenCV)."""
    for i in range(4):
        for j in range(2):
            if not (math.isfinite(src[i, j]) and math.isfinite(dst[i, j])):
                return False
    a = np.zeros((8, 8))
    b = np.empty(8)
    for i in range(4):
        sx, sy = src[i, 0], src[i, 1]
        dx, dy = dst[i, 0], dst[i, 1]
        a[i, 0] = a[i + 4, 3] = np.float64(sx)
        a[i, 1] = a[i + 4, 4] = np.float64(sy)
        a[i, 2] = a[i + 4, 5] = 1.0
        a[i, 6] = np.float64(-sx * dx)  # float32 products, as OpenCV's Point2f
        a[i, 7] = np.float64(-sy * dx)
        a[i + 4, 6] = np.float64(-sx * dy)
        a[i + 4, 7] = np.float64(-sy * dy)
        b[i] = np.float64(dx)
        b[i + 4] = np.float64(dy)
    eps = 2.220446049250313e-16 * 100.0
    for i in range(8):
        k = i
        for j in range(i + 1, 8):
            if abs(a[j, i]) > abs(a[k, i]):
                k = j
        if abs(a[k, i]) < eps:
            return False
        if k != i:
            for j in range(i, 8):
                a[i, j], a[k, j] = a[k, j], a[i, j]
            b[i], b[k] = b[k], b[i]
        d = -1.0 / a[i, i]
        for j in range(i + 1, 8):
            alpha = a[j, i] * d
            for c in range(i + 1, 8):
                a[j, c] += alpha * a[i, c]
            b[j] += alpha * b[i]
    for i in range(7, -1, -1):
        s = b[i]
        for c in range(i + 1, 8):
            s -= a[i, c] * b[c]
        b[i] = s / a[i, i]
    for q in range(8):
        if not math.isfinite(b[q]):
            return False
        out[q // 3, q % 3] = b[q]
    out[2, 2] = 1.0
    return True


@njit
def perspective_many(src: np.ndarray, dst: np.ndarray, out: np.ndarray, ok: np.ndarray) -> bool:
    """:func:`perspective_transform` of ``src[k]`` to ``dst[k]`` into ``out[k]`` for every
    ``k`` with ``ok[k]`` (``src`` (K, 4, 2) or (1, 4, 2) for one shared square, float32;
    ``dst`` (K, 4, 2), float64 rounded to float32 as ``astype`` rounds it, or float32);
    ``ok[k]`` is cleared where OpenCV must be asked. True when none had to be."""
    every = True
    s32 = np.empty((4, 2), dtype=np.float32)
    d32 = np.empty((4, 2), dtype=np.float32)
    for k in range(dst.shape[0]):
        if not ok[k]:
            continue
        sk = k if src.shape[0] > 1 else 0
        for i in range(4):
            for j in range(2):
                s32[i, j] = src[sk, i, j]
                d32[i, j] = np.float32(dst[k, i, j])
        if not perspective_transform(s32, d32, out[k]):
            ok[k] = False
            every = False
    return every
