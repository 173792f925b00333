"""``pf``: a particle filter on the object pose from contacts (MUPF, Vezzani et al. 2017).

In the spirit of Vezzani, Pattacini, Battistelli, Chisci, Natale, "Memory Unscented Particle
Filter for 6-DOF Tactile Localization" (T-RO 2017), for tracking: particles are poses on
SE(3), the likelihood of a particle is how well the measured contacts, mapped into the object
frame by that particle, lie on the object surface.

- particles: ``particles`` poses (R_i, d_i) around the initial pose (A5), spread by
  ``initial_sigma_deg`` / ``initial_sigma_m``;
- prediction: every particle is moved by the rigid motion that carries the held contacts
  from the last sample to this one (the object follows the fingers: the previous contacts
  carried by their fingertips' own frames when the sample has them, else the palm contacts'
  own motion, as the ekf's; kept with fewer than three held fingers), then diffused by a
  random walk (``q_rot_deg`` [deg/sqrt(s)], ``q_trans`` [m/sqrt(s)]) plus
  ``motion_fraction`` of that motion, as a left perturbation in the palm frame; anchors
  move by rolling as the Tracker's do (the sensor displacement);
- likelihood: ``exp(-sum_c s_c^2 / (2 sigma_surface^2))`` with ``s_c`` the distance of contact
  ``c`` (mapped into the object frame by the particle) to its closest surface point, and, in
  ``mode="anchored"``, ``exp(-|R_i p_c + d_i - q_c|^2 / (2 sigma_anchor^2))`` for the anchored
  object-frame point ``p_c`` of each finger (set at touch-down by projection at the estimate);
- resampling: systematic, when the effective sample size drops below ``resample_below`` x N,
  followed by a small roughening (``roughen`` of the current spread) against impoverishment;
- estimate: the weighted mean (translation; rotation: the chordal mean, the rotation nearest
  the weighted sum of the matrices); covariance: the weighted covariance of the particles'
  rotation vectors (palm frame, about the mean) and translations
  (:data:`~workbench.tactile.protocol.COVARIANCE_CONVENTION`).

Extras per update: ``particles`` (N), ``n_eff`` (effective sample size before resampling) and
``resampled`` (1 or 0). The cost per update grows with N x contacts closest-point queries (see
``workbench bench``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..episode import TactileSample
from ..geometry import check_transform
from ._filter import begin_update, held_motion, rotation_angle, tip_frames
from .estimate import Array
from .protocol import SourceUpdate, check_options
from .surfaces import Surface

DESCRIPTION = "particle filter on SE(3), contact-to-surface likelihood (MUPF, Vezzani 2017)"

OPTIONS = (
    "mode",
    "particles",
    "sigma_surface",
    "sigma_anchor",
    "q_rot_deg",
    "q_trans",
    "motion_fraction",
    "initial_sigma_deg",
    "initial_sigma_m",
    "resample_below",
    "roughen",
    "seed",
)


def _exp_batch(W: Array) -> Array:
    """Rodrigues for (N, 3) rotation vectors -> (N, 3, 3)."""
    a = np.linalg.norm(W, axis=1)
    safe = np.where(a > 1e-12, a, 1.0)
    k = W / safe[:, None]
    K = np.zeros((len(W), 3, 3))
    K[:, 0, 1] = -k[:, 2]
    K[:, 0, 2] = k[:, 1]
    K[:, 1, 0] = k[:, 2]
    K[:, 1, 2] = -k[:, 0]
    K[:, 2, 0] = -k[:, 1]
    K[:, 2, 1] = k[:, 0]
    s = np.sin(a)[:, None, None]
    c = (1 - np.cos(a))[:, None, None]
    return np.eye(3)[None] + s * K + c * (K @ K)


def _log_batch(R: Array) -> Array:
    """Rotation vectors (N, 3) of (N, 3, 3) rotations (fine up to ~pi)."""
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    s = 0.5 * np.linalg.norm(w, axis=1)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    ang = np.arctan2(s, c)
    f = np.where(s > 1e-12, ang / np.where(s > 1e-12, 2 * s, 1.0), 0.5)
    return w * f[:, None]


class ParticleFilter:
    """The ``pf`` estimator (see the module docstring)."""

    def __init__(
        self,
        surface: Surface,
        T_palm_object_initial: ArrayLike,
        *,
        mode: str = "anchored",
        particles: int = 200,
        sigma_surface: float = 1.0e-3,
        sigma_anchor: float = 2.0e-3,
        q_rot_deg: float = 5.0,
        q_trans: float = 3e-3,
        motion_fraction: float = 0.1,
        initial_sigma_deg: float = 0.5,
        initial_sigma_m: float = 0.5e-3,
        resample_below: float = 0.5,
        roughen: float = 0.2,
        seed: int = 0,
    ) -> None:
        if mode not in ("anchored", "reproject"):
            raise ValueError(f"pf: mode must be 'anchored' or 'reproject', got {mode!r}")
        if int(particles) < 10:
            raise ValueError(f"pf: particles must be >= 10, got {particles!r}")
        self.surface = surface
        self.mode = mode
        self.N = int(particles)
        self.sigma_surface = float(sigma_surface)
        self.sigma_anchor = float(sigma_anchor)
        self.q_rot = math.radians(q_rot_deg)
        self.q_trans = float(q_trans)
        self.motion_fraction = float(motion_fraction)
        self.resample_below = float(resample_below)
        self.roughen = float(roughen)
        self.rng = np.random.default_rng(seed)
        T0 = check_transform(T_palm_object_initial, name="T_palm_object_initial")
        sr, st = math.radians(initial_sigma_deg), float(initial_sigma_m)
        self.R = _exp_batch(self.rng.normal(0.0, sr, (self.N, 3))) @ T0[:3, :3]
        self.d = T0[:3, 3] + self.rng.normal(0.0, st, (self.N, 3))
        self.logw = np.full(self.N, -math.log(self.N))
        self._T = T0
        self._t: float | None = None
        self._q_prev: dict[str, Array] = {}
        self._tips_prev: dict[str, tuple[Array, Array]] = {}
        self._anchors: dict[str, Array] = {}
        self._sensor: dict[str, Array] = {}

    @property
    def T_palm_object(self) -> Array:
        return self._T.copy()

    def _mean(self) -> tuple[Array, Array]:
        w = np.exp(self.logw - self.logw.max())
        w /= w.sum()
        d = w @ self.d
        M = np.einsum("n,nij->ij", w, self.R)
        U, _, Vt = np.linalg.svd(M)
        Rm = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        T = np.eye(4)
        T[:3, :3] = Rm
        T[:3, 3] = d
        W = _log_batch(self.R @ Rm.T)  # left perturbations about the mean, palm frame
        X = np.concatenate([W, self.d - d], axis=1)
        C = (X * w[:, None]).T @ X
        return T, 0.5 * (C + C.T)

    def update(self, sample: TactileSample) -> SourceUpdate:
        start = time.perf_counter()
        Q, dt = begin_update(self._t, sample, self._anchors, self._sensor)
        self._t = sample.t
        fingers = sample.fingers
        # prediction: move with the held contacts, then diffuse
        turn = move = 0.0
        tips = tip_frames(sample)
        held, dT = held_motion(self._q_prev, fingers, Q, self._tips_prev, tips)
        if dT is not None:
            Qp = np.array([self._q_prev[fingers[i]] for i in held])
            self.R = dT[:3, :3][None] @ self.R
            self.d = self.d @ dT[:3, :3].T + dT[:3, 3]
            turn = rotation_angle(dT[:3, :3])
            c0 = Qp.mean(0)
            move = float(np.linalg.norm(dT[:3, :3] @ c0 + dT[:3, 3] - c0))
        self._q_prev = {f: Q[i].copy() for i, f in enumerate(fingers)}
        self._tips_prev = tips
        sr = math.sqrt(self.q_rot**2 * dt + (self.motion_fraction * turn) ** 2)
        st = math.sqrt(self.q_trans**2 * dt + (self.motion_fraction * move) ** 2)
        if sr > 0 or st > 0:
            dR = _exp_batch(self.rng.normal(0.0, sr, (self.N, 3)))
            # rotate about the contacts' centroid, not the palm origin
            c = Q.mean(0) if len(Q) else self._T[:3, 3]
            self.R = dR @ self.R
            self.d = np.einsum("nij,nj->ni", dR, self.d - c) + c
            self.d += self.rng.normal(0.0, st, (self.N, 3))
        T_pred, _ = self._mean()
        if sample.ps_sensor is not None and sample.Rs_palm_sensor is not None:
            self._roll(sample, T_pred)
        new = [i for i, f in enumerate(fingers) if f not in self._anchors]
        if new:
            guess = (Q[new] - T_pred[:3, 3]) @ T_pred[:3, :3]
            ps, _ = self.surface.closest_points(guess)
            for k, i in enumerate(new):
                self._anchors[fingers[i]] = ps[k]
                if sample.ps_sensor is not None:
                    self._sensor[fingers[i]] = sample.ps_sensor[i].copy()
        n = len(fingers)
        n_eff = float(self.N)
        resampled = 0
        if n:
            # contacts in every particle's object frame: R_i^T (q - d_i)
            P = np.einsum("nji,nfj->nfi", self.R, Q[None] - self.d[:, None])
            c, _ = self.surface.closest_points(P.reshape(-1, 3))
            s2 = np.sum((P.reshape(-1, 3) - c) ** 2, axis=1).reshape(self.N, n)
            ll = -0.5 * s2.sum(1) / self.sigma_surface**2
            if self.mode == "anchored":
                A = np.array([self._anchors[f] for f in fingers])
                r = np.einsum("nij,fj->nfi", self.R, A) + self.d[:, None] - Q[None]
                ll += -0.5 * np.sum(r**2, axis=(1, 2)) / self.sigma_anchor**2
            self.logw = self.logw + ll
            self.logw -= self.logw.max()
            w = np.exp(self.logw)
            w /= w.sum()
            self.logw = np.log(np.maximum(w, 1e-300))
            n_eff = float(1.0 / np.sum(w**2))
            if n_eff < self.resample_below * self.N:
                self._resample(w)
                resampled = 1
        T, C = self._mean()
        self._T = T
        status = "ok" if n >= 3 else "underdetermined"
        if status == "ok" and n:
            Po = (Q - T[:3, 3]) @ T[:3, :3]
            cc, _ = self.surface.closest_points(Po)
            fit = float(np.sqrt(np.mean(np.sum((Po - cc) ** 2, axis=1))))
        else:
            fit = math.nan
        return SourceUpdate._construct(
            t=sample.t,
            T_palm_object=T.copy(),
            status=status,
            covariance=C,
            latency_s=time.perf_counter() - start,
            fitting_error=fit,
            correction=math.nan,
            fingers=tuple(fingers),
            ps_object=np.array([self._anchors[f] for f in fingers]).reshape(-1, 3),
            dropped_fingers=(),
            message="" if n >= 3 else f"{n} finger(s) in contact; a pose needs 3",
            extras={"particles": self.N, "n_eff": n_eff, "resampled": resampled},
        )

    def _roll(self, sample: TactileSample, T: Array) -> None:
        """Anchors move by the contact's displacement on the fingertip sensor (the Tracker's
        rolling rule, through the predicted mean pose)."""
        assert sample.ps_sensor is not None and sample.Rs_palm_sensor is not None
        moved, guesses = [], []
        for i, f in enumerate(sample.fingers):
            s_old = self._sensor.get(f)
            if f in self._anchors and s_old is not None:
                delta = sample.Rs_palm_sensor[i] @ (sample.ps_sensor[i] - s_old)
                if np.any(delta != 0.0):
                    moved.append(f)
                    guesses.append(self._anchors[f] + T[:3, :3].T @ delta)
            self._sensor[f] = sample.ps_sensor[i].copy()
        if moved:
            ps, _ = self.surface.closest_points(np.array(guesses))
            for f, p in zip(moved, ps, strict=True):
                self._anchors[f] = p

    def _resample(self, w: Array) -> None:
        """Systematic resampling, then roughening by ``roughen`` of the particles' spread."""
        pos = (self.rng.random() + np.arange(self.N)) / self.N
        idx = np.minimum(np.searchsorted(np.cumsum(w), pos), self.N - 1)
        self.R = self.R[idx]
        self.d = self.d[idx]
        self.logw = np.full(self.N, -math.log(self.N))
        if self.roughen > 0:
            T, C = self._mean()
            sr = self.roughen * math.sqrt(max(np.trace(C[:3, :3]) / 3.0, 0.0))
            st = self.roughen * math.sqrt(max(np.trace(C[3:, 3:]) / 3.0, 0.0))
            if sr > 0:
                dR = _exp_batch(self.rng.normal(0.0, sr, (self.N, 3)))
                self.R = dR @ self.R
                self.d = np.einsum("nij,nj->ni", dR, self.d - T[:3, 3]) + T[:3, 3]
            if st > 0:
                self.d = self.d + self.rng.normal(0.0, st, (self.N, 3))


def make(surface: Surface, T_palm_object_initial: ArrayLike, **options: Any) -> ParticleFilter:
    check_options("pf", options, OPTIONS)
    return ParticleFilter(surface, T_palm_object_initial, **options)
