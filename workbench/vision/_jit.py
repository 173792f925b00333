"""What the vision side's compiled kernels share (numba).

The per-frame vision work is many small array steps over a few hundred edge samples: numpy's
fixed cost per call, not the arithmetic, is what they cost. The kernels that replace them are
compiled once with numba and cached on disk (``cache=True``: a fresh checkout compiles each
on its first call, a few seconds, and later processes load them). This module and the kernel
modules import numba; the modules that call them import those lazily, so the viewer's start
and the tactile core never load it.
"""

from __future__ import annotations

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
