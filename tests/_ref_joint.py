"""The marker set's joint fit as numpy code: the reference the compiled kernels
(:mod:`workbench.vision._pnp_jit`) are tested against.

A faithful copy of ``MarkerSetEstimator``'s ``_view_box`` (with the window's motion term and
smallest marker side added since), ``_joint``, ``_residuals``, ``_solve``,
``_cov_of`` and ``_covariance`` (and ``_rodrigues``, ``_per_marker_rms``) as they were before
the kernels replaced them (commit c9aa59c), as a subclass: :class:`RefMarkerSetEstimator`
runs the whole estimator on this numpy fit. Not a test module (no ``test_`` prefix).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workbench.errors import VisionError
from workbench.vision.aruco import _angle_between
from workbench.vision.markerset import MarkerSetEstimator, _JointFit

Array = NDArray[np.float64]

_I3 = np.eye(3)


def _rodrigues(v: NDArray[np.floating[Any]]) -> Array:
    """The rotation matrix (3, 3) of the rotation vector ``v`` (3,) [rad]."""
    th = math.sqrt(float(v @ v))
    if th < 1e-12:
        return _I3.copy()
    # I + sin(th) [k]x + (1 - cos(th)) [k]x^2, entry by entry in floats (a 3 x 3 in numpy
    # costs more in calls than in arithmetic)
    x, y, z = (float(c) / th for c in v)
    s, c1 = math.sin(th), 1.0 - math.cos(th)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array(
        [
            [1.0 + c1 * (-zz - yy), -s * z + c1 * xy, s * y + c1 * xz],
            [s * z + c1 * xy, 1.0 + c1 * (-zz - xx), -s * x + c1 * yz],
            [-s * y + c1 * xz, s * x + c1 * yz, 1.0 + c1 * (-yy - xx)],
        ]
    )


def _per_marker_rms(r: Array, n_markers: int, counts: Sequence[int] | None) -> Array:
    """Every marker's RMS [px] of the residuals ``r`` (2N,): four corners each, or
    ``counts`` corners per marker in order."""
    if counts is None:
        return np.sqrt((r.reshape(n_markers, 8) ** 2).sum(axis=1) / 4.0)
    c = np.asarray(counts, dtype=int)
    sq = (r.reshape(-1, 2) ** 2).sum(axis=1)
    starts = np.concatenate([[0], np.cumsum(c)[:-1]])
    return np.sqrt(np.add.reduceat(sq, starts) / c)


class RefMarkerSetEstimator(MarkerSetEstimator):
    """:class:`MarkerSetEstimator` with the numpy joint fit (the reference)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        import cv2

        super().__init__(*args, **kwargs)
        self._cv2 = cv2
        self._fxy = (self._K[0, 0], self._K[1, 1], self._K[0, 2], self._K[1, 2])
        self._f2 = np.array([self._K[0, 0], self._K[1, 1]])
        self._c2 = np.array([self._K[0, 2], self._K[1, 2]])

    def _extent(self, T_po: Array) -> tuple[float, ...] | None:
        """The pixel extent of the labels facing the camera at ``T_po`` (u min, v min, u max,
        v max) and the largest and smallest facing label's radius over its depth; None when
        none faces it or a label is at the camera."""
        T_co = self._T_camera_palm @ T_po
        R, p = T_co[:3, :3], T_co[:3, 3]
        centre = self._label_centres @ R.T + p  # (M, 3) camera frame
        # labels turned towards the camera (more than 15 deg from edge-on): the others are
        # not detectable, and their outline would only widen the window
        cos = -np.einsum("ij,ij->i", self._normals @ R.T, centre)
        facing = cos > 0.26 * np.sqrt(np.einsum("ij,ij->i", centre, centre))
        if not facing.any():
            return None
        ps = self._labels[facing].reshape(-1, 3) @ R.T + p
        z = ps[:, 2]
        if z.min() <= 1e-3:
            return None
        K = self._K
        u = ps[:, 0] / z * K[0, 0] + K[0, 2]
        v = ps[:, 1] / z * K[1, 1] + K[1, 2]
        r = self._label_radius[facing] / centre[facing, 2]
        return u.min(), v.min(), u.max(), v.max(), float(r.max()), float(r.min())

    def _view_box(
        self, shape: tuple[int, ...], t: float = math.nan
    ) -> tuple[int, int, int, int] | None:
        """Pixel box around the labels that face the camera at the last pose, grown by
        ``roi_margin`` label sides, 8 px and the labels' motion between the two last poses
        ahead by the time since the last (None: use the whole image)."""
        if self._last_T is None:
            return None
        e = self._extent(self._last_T)
        if e is None:
            return None
        K = self._K
        # margin: roi_margin sides of the largest label in view (its diagonal / sqrt 2)
        side = e[4] * K[0, 0] * 1.4142
        m = self.roi_margin * side + 8.0
        dt = self._last_t - self._prev_t
        if self._prev_T is not None and 0.0 < dt <= self.jump_window_s:
            ep = self._extent(self._prev_T)
            ahead = (t - self._last_t) / dt if math.isfinite(t) else 1.0
            if ep is not None and 0.0 <= ahead <= 10.0:
                m += max(abs(e[i] - ep[i]) for i in range(4)) * ahead
        self._side_min_px = e[5] * K[0, 0] * 1.4142 / 1.6
        x0, y0 = max(int(e[0] - m), 0), max(int(e[1] - m), 0)
        x1, y1 = min(int(e[2] + m) + 1, shape[1]), min(int(e[3] + m) + 1, shape[0])
        if x1 - x0 < 16 or y1 - y0 < 16:
            return None
        return x0, y0, x1, y1

    def _joint(
        self,
        used: Sequence[int],
        seeds: Sequence[Array],
        *,
        found_c: dict[int, Array],
        second: bool = False,
    ) -> _JointFit:
        """The joint fit over the corners of markers ``used`` from the seeds T_palm_object
        (:meth:`_solve` from each): the best minimum, and with ``second`` also the best other
        local minimum (more than 1 deg away) in ``alt``, or None.

        The solve runs from the first seed, then only from seeds more than 1 deg from every
        seed already run whose raw squared error is within ``25x`` that of the best minimum so
        far (plus 4 px^2 a corner): a seed that far off (e.g. a marker's wrong IPPE branch,
        which the other markers contradict) cannot end in a minimum that rivals the best one,
        and skipping it saves the solve (the cost that matters at 30 fps)."""
        idx = list(used)
        X = self._X[idx].reshape(-1, 3)
        D = self._D[idx].reshape(-1, 3)
        x = np.concatenate([found_c[k] for k in idx]).reshape(-1, 2)
        n = len(X)
        minima: list[_JointFit] = []
        tried: list[Array] = []
        close = math.radians(1.0)
        K = self._K
        for T_seed in seeds:
            if any(_angle_between(T_seed[:3, :3], R) < close for R in tried):
                continue
            if minima:
                T_co = self._T_camera_palm @ T_seed
                pc = X @ T_co[:3, :3].T + T_co[:3, 3]
                if pc[:, 2].min() <= 1e-6:
                    continue
                uv = pc[:, :2] / pc[:, 2:3] * (K[0, 0], K[1, 1]) + K[:2, 2]
                raw = float(np.sum((uv - x) ** 2))
                if raw > 25.0 * minima[0].ssr + 4.0 * n:
                    continue
            tried.append(T_seed[:3, :3])
            f = self._solve(X, D, x, T_seed, n_markers=len(idx))
            if f is not None:
                minima.append(f)
                minima.sort(key=lambda m: m.ssr)
        if not minima:
            raise VisionError(
                f"the joint fit of markers {idx} found no pose in front of the camera"
            )
        best = minima[0]
        if second:
            for f in minima[1:]:
                if _angle_between(f.T_palm_object[:3, :3], best.T_palm_object[:3, :3]) > close:
                    best = dataclasses.replace(best, alt=f)
                    break
        return best

    def _residuals(
        self, R: Array, t: Array, b: float, X: Array, D: Array, x: Array, n_par: int
    ) -> tuple[Array, Array] | None:
        """Reprojection residuals (2N,) [px] of object corners ``X`` (N, 3) moved ``b`` [m]
        along ``D`` (N, 3) at ``T_camera_object`` = (R, t), and their Jacobian (2N, n_par)
        with respect to (rotation vector in camera axes about the object origin [rad],
        translation [m], and with ``n_par`` 7 the edge offset ``b``); None when a corner is
        behind the camera. Pinhole ``K`` on undistorted corners."""
        q = (X + b * D) @ R.T if n_par == 7 else X @ R.T  # camera axes, about the object origin
        Xc = q + t
        z = Xc[:, 2]
        if z.min() <= 1e-6:
            return None
        iz = 1.0 / z
        xy = Xc[:, :2] * iz[:, None]
        xn, yn = xy[:, 0], xy[:, 1]
        fx, fy, cx, cy = self._fxy
        r = xy * self._f2 + self._c2 - x
        # d(u, v) = a . dXc with a = (fx/z, 0, -fx x/z^2), (0, fy/z, -fy y/z^2), and
        # dXc = dtheta x q + dt (+ b' R D): a . (dtheta x q) = dtheta . (q x a)
        fz, gz = fx * iz, fy * iz
        qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
        J = np.zeros((len(X), 2, n_par))
        Ju, Jv = J[:, 0], J[:, 1]
        Ju[:, 0] = -fz * qy * xn
        Ju[:, 1] = fz * (qz + qx * xn)
        Ju[:, 2] = -fz * qy
        Ju[:, 3] = fz
        Ju[:, 5] = -fz * xn
        Jv[:, 0] = -gz * (qz + qy * yn)
        Jv[:, 1] = gz * qx * yn
        Jv[:, 2] = gz * qx
        Jv[:, 4] = gz
        Jv[:, 5] = -gz * yn
        if n_par == 7:
            RD = D @ R.T
            Ju[:, 6] = fz * (RD[:, 0] - xn * RD[:, 2])
            Jv[:, 6] = gz * (RD[:, 1] - yn * RD[:, 2])
        return r.reshape(-1), J.reshape(-1, n_par)

    def _solve(
        self,
        X: Array,
        D: Array,
        x: Array,
        T0: Array,
        *,
        n_markers: int,
        counts: Sequence[int] | None = None,
    ) -> _JointFit | None:
        """Levenberg-Marquardt on the reprojection error of the corners from ``T0``
        (T_palm_object), with the edge offset ``b`` (one for every marker, Gaussian prior of
        ``edge_offset_sigma_m``) when two or more markers are fitted and ``edge_offset`` is
        on; the covariance from the final Jacobian (:meth:`_cov_of`). ``counts``: corners per
        marker, in order, when not four each (a partly hidden marker's trusted corners)."""
        n_par = 7 if (self._edge_w is not None and n_markers > 1) else 6
        w2 = 0.0 if (n_par == 6 or self._edge_w is None) else self._edge_w**2
        T_co = self._T_camera_palm @ T0
        R, p, b = T_co[:3, :3], T_co[:3, 3], 0.0
        out = self._residuals(R, p, b, X, D, x, n_par)
        if out is None:
            return None
        r, J = out
        cost = float(r @ r) + w2 * b * b
        lam = 1e-6
        cv2 = self._cv2
        for _ in range(20):
            H = J.T @ J
            g = J.T @ r
            if n_par == 7:
                H[6, 6] += w2
                g[6] += w2 * b
            H.flat[:: n_par + 1] *= 1.0 + lam  # the diagonal
            # OpenCV's LU (as LAPACK's, partial pivoting; a third of numpy's call cost);
            # numpy's where it reports a singular matrix, which then raises
            ok, sol = cv2.solve(H, g.reshape(n_par, 1), flags=cv2.DECOMP_LU)
            if not ok:
                try:
                    sol = np.linalg.solve(H, g)
                except np.linalg.LinAlgError:
                    return None
            step = -sol.reshape(n_par)
            small = float(np.abs(step[:6]).max()) < 1e-7  # [rad, m]
            if small and lam < 1e-3:
                break  # converged (the next step would change the pose by less)
            R2 = _rodrigues(step[:3]) @ R
            p2 = p + step[3:6]
            b2 = b + float(step[6]) if n_par == 7 else 0.0
            out = self._residuals(R2, p2, b2, X, D, x, n_par)
            c2 = math.inf if out is None else float(out[0] @ out[0]) + w2 * b2 * b2
            if c2 <= cost:
                # Gauss-Newton converges quadratically here: after a step of 1e-6 [rad, m]
                # the next would move the pose by about its square
                done = (lam < 1e-3 and float(np.abs(step[:6]).max()) < 1e-6) or (
                    cost - c2 <= 1e-10 * cost
                )
                R, p, b, cost = R2, p2, b2, c2
                r, J = out  # type: ignore[misc]
                lam = max(lam * 0.1, 1e-9)
                if done:
                    break
            else:
                lam *= 10.0
                if lam > 1e4:
                    break
        T = np.zeros((4, 4))
        T[:3, :3], T[:3, 3], T[3, 3] = R, p, 1.0
        T = self._T_palm_camera @ T
        ssr = float(r @ r)
        return _JointFit(
            T_palm_object=T,
            ssr=ssr,
            rms_px=math.sqrt(ssr / len(X)),
            per_marker_rms_px=_per_marker_rms(r, n_markers, counts),
            edge_offset_m=b,
            J=J,
            n_par=n_par,
            w2=w2,
        )

    def _cov_of(self, f: _JointFit) -> Array:
        """``s^2 (J^T J)^-1`` (6, 6) of a fit (the pose's block; with the edge offset as a 7th
        parameter its prior enters ``J^T J`` and it is marginalised), ``s^2`` the residual
        variance ``SSR / (2N - n_par)`` floored at ``min_sigma_px^2``."""
        dof = max(len(f.J) - f.n_par, 1)
        s2 = max(f.ssr / dof, self.min_sigma_px**2)
        H = f.J.T @ f.J
        if f.n_par == 7:
            H[6, 6] += f.w2
        try:
            C = s2 * np.linalg.inv(H)[:6, :6]
        except np.linalg.LinAlgError:
            return np.full((6, 6), np.inf)
        # camera axes -> palm axes (rotation about the object origin, translation)
        B = self._B_palm_camera
        return B @ C @ B.T

    def _covariance(self, T_po: Array, X: Array, ssr: float) -> Array:
        """``s^2 (J^T J)^-1`` (6, 6) at ``T_po`` for object points ``X`` (N, 3) (no edge
        offset: one marker)."""
        T_co = self._T_camera_palm @ T_po
        out = self._residuals(T_co[:3, :3], T_co[:3, 3], 0.0, X, X, np.zeros((len(X), 2)), 6)
        if out is None:
            return np.full((6, 6), np.inf)
        J = out[1]
        return self._cov_of(_JointFit(T_po, ssr, math.nan, np.zeros(1), 0.0, J, 6, 0.0))
