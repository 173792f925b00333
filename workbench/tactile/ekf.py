"""``ekf``: an extended Kalman filter on the object pose from contacts (Pfanne et al. 2018).

In the spirit of Pfanne, Chalon, Stulp, Albu-Schaeffer, "Fusing joint measurements and visual
features for in-hand object pose estimation" (RA-L 2018), touch part:

- state: the pose ``T_palm_object`` with a (6, 6) error covariance ``P``
  (:data:`~workbench.tactile.protocol.COVARIANCE_CONVENTION`);
- process model (``process``): ``"fingers"`` (default) -- the object moves with the fingers in
  contact, so the prediction is the rigid motion that carries the held contacts from the last
  sample to this one: the object's points at the previous contacts carried by their
  fingertips' own frames (finger kinematics, Eq 17) when the sample has them (``ps_sensor``
  and ``Rs_palm_sensor``), else the palm contacts' own motion (the kinematic prediction of the
  paper; with fewer than three held fingers the pose is kept) -- or ``"constant"`` (constant
  pose). Process noise: a random walk
  (``q_rot_deg`` [deg/sqrt(s)], ``q_trans`` [m/sqrt(s)]) plus ``motion_fraction`` of the
  predicted motion as a standard deviation;
- measurements, per palm contact ``q`` (Eq 17): the contact mapped into the object frame lies on
  the surface, signed distance ``n . (R^T (q - d) - c)`` through the surface's closest point
  ``c`` and normal ``n`` (``sigma_surface``); and, in ``mode="anchored"``, the anchored
  correspondence: the object-frame point the finger touched down on (projection at the
  predicted pose, Fig. 2b, moved by rolling as the Tracker does) maps to ``q``
  (``sigma_anchor``). ``mode="reproject"`` uses the surface measurements alone;
- update: iterated EKF (Gauss-Newton on the MAP cost, ``iterations``), with a chi-square gate
  on the anchored residuals: an anchor beyond ``gate`` standard deviations is left out of that
  update and re-anchored at the posterior (its contact slipped).

Status ``"ok"`` with three or more contacts, ``"underdetermined"`` with fewer (the filter still
runs its prediction and update, but the pose is not claimed).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..episode import TactileSample
from ..geometry import check_transform
from ._filter import (
    begin_update,
    held_motion,
    map_update,
    process_noise,
    rotation_angle,
    tip_frames,
)
from .estimate import Array
from .protocol import SourceUpdate, check_options
from .surfaces import Surface

DESCRIPTION = "EKF on the pose, contact-on-surface + anchored measurements (Pfanne 2018)"

OPTIONS = (
    "mode",
    "process",
    "sigma_surface",
    "sigma_anchor",
    "q_rot_deg",
    "q_trans",
    "motion_fraction",
    "initial_sigma_deg",
    "initial_sigma_m",
    "gate",
    "iterations",
)


class ContactFilter:
    """The loop the filtering estimators share: time and input checks, lift-off, the
    prediction from the held contacts, rolling anchors, touch-down anchors, then
    :meth:`_correct` (the measurement update each subclass defines)."""

    method = "filter"

    def __init__(
        self,
        surface: Surface,
        T_palm_object_initial: ArrayLike,
        *,
        mode: str = "anchored",
        process: str = "fingers",
        sigma_surface: float = 0.5e-3,
        sigma_anchor: float = 1.5e-3,
        q_rot_deg: float = 20.0,
        q_trans: float = 1e-2,
        motion_fraction: float = 0.1,
        initial_sigma_deg: float = 0.5,
        initial_sigma_m: float = 0.5e-3,
        gate: float = 4.0,
        iterations: int = 3,
    ) -> None:
        if mode not in ("anchored", "reproject"):
            raise ValueError(f"{self.method}: mode must be 'anchored' or 'reproject', got {mode!r}")
        if process not in ("fingers", "constant"):
            raise ValueError(
                f"{self.method}: process must be 'fingers' or 'constant', got {process!r}"
            )
        for k, v in (
            ("sigma_surface", sigma_surface),
            ("sigma_anchor", sigma_anchor),
            ("gate", gate),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{self.method}: {k} must be > 0, got {v!r}")
        self.surface = surface
        self.mode = mode
        self.process = process
        self.sigma_surface = float(sigma_surface)
        self.sigma_anchor = float(sigma_anchor)
        self.q_rot = math.radians(q_rot_deg)
        self.q_trans = float(q_trans)
        self.motion_fraction = float(motion_fraction)
        self.gate = float(gate)
        self.iterations = int(iterations)
        self._T = check_transform(T_palm_object_initial, name="T_palm_object_initial")
        sr = math.radians(initial_sigma_deg) ** 2
        st = initial_sigma_m**2
        self._P = np.diag([sr, sr, sr, st, st, st])
        self._t: float | None = None
        self._anchors: dict[str, Array] = {}
        self._sensor: dict[str, Array] = {}
        self._q_prev: dict[str, Array] = {}
        self._tips_prev: dict[str, tuple[Array, Array]] = {}

    @property
    def T_palm_object(self) -> Array:
        return self._T.copy()

    @property
    def covariance(self) -> Array:
        return self._P.copy()

    # ---------------------------------------------------------------- the shared loop

    def update(self, sample: TactileSample) -> SourceUpdate:
        start = time.perf_counter()
        Q, dt = begin_update(self._t, sample, self._anchors, self._sensor)
        self._t = sample.t
        fingers = sample.fingers
        # prediction: the object follows the held contacts
        turn = move = 0.0
        tips = tip_frames(sample)
        if self.process == "fingers":
            held, dT = held_motion(self._q_prev, fingers, Q, self._tips_prev, tips)
        else:  # a constant-pose model needs no fit of the fingers' motion
            held, dT = [i for i, f in enumerate(fingers) if f in self._q_prev], None
        if dT is not None:
            Qp = np.array([self._q_prev[fingers[i]] for i in held])
            self._T = dT @ self._T
            turn = rotation_angle(dT[:3, :3])
            move = float(np.linalg.norm(dT[:3, 3] + dT[:3, :3] @ Qp.mean(0) - Qp.mean(0)))
        self._P = self._P + self._process(dt, turn, move, sample, held)
        Qc = Q.copy()
        self._q_prev = {f: Qc[i] for i, f in enumerate(fingers)}
        self._tips_prev = tips
        # rolling: anchors move by the contact's displacement on the fingertip sensor
        if sample.ps_sensor is not None and sample.Rs_palm_sensor is not None:
            self._roll(sample)
        touched = [i for i, f in enumerate(fingers) if f not in self._anchors]
        if touched:
            self._anchor(fingers, Q, touched, self._T, sample)
        T, P, info = self._correct(sample, dt)
        self._T, self._P = T, P
        n = len(fingers)
        status = "ok" if n >= 3 else "underdetermined"
        P_obj = np.array([self._anchors[f] for f in fingers]) if n else np.zeros((0, 3))
        return SourceUpdate._construct(
            t=sample.t,
            T_palm_object=self._T.copy(),
            status=status,
            covariance=self._P.copy(),
            latency_s=time.perf_counter() - start,
            fitting_error=info.get("fitting_error", math.nan),
            correction=math.nan,
            fingers=tuple(fingers),
            ps_object=P_obj,
            dropped_fingers=tuple(info.get("dropped", ())),
            message="" if n >= 3 else f"{n} finger(s) in contact; a pose needs 3",
            extras=info.get("extras", {}),
        )

    def _process(
        self, dt: float, turn: float, move: float, sample: TactileSample, held: list[int]
    ) -> Array:
        return process_noise(
            dt,
            turn,
            move,
            q_rot=self.q_rot,
            q_trans=self.q_trans,
            motion_fraction=self.motion_fraction,
        )

    def _roll(self, sample: TactileSample) -> None:
        assert sample.ps_sensor is not None and sample.Rs_palm_sensor is not None
        R_op = self._T[:3, :3].T
        moved, guesses = [], []
        for i, f in enumerate(sample.fingers):
            s_now = sample.ps_sensor[i]
            s_old = self._sensor.get(f)
            if f in self._anchors and s_old is not None:
                delta = sample.Rs_palm_sensor[i] @ (s_now - s_old)
                if np.any(delta != 0.0):
                    moved.append(f)
                    guesses.append(self._anchors[f] + R_op @ delta)
            self._sensor[f] = s_now.copy()
        if moved:
            ps, _ = self.surface.closest_points(np.array(guesses))
            for f, p in zip(moved, ps, strict=True):
                self._anchors[f] = p

    def _anchor(
        self,
        fingers: tuple[str, ...],
        Q: Array,
        idx: list[int],
        T: Array,
        sample: TactileSample | None,
    ) -> None:
        """Anchor fingers ``idx`` at the projection of their contacts at pose ``T``."""
        guess = (Q[idx] - T[:3, 3]) @ T[:3, :3]
        ps, _ = self.surface.closest_points(guess)
        for k, i in enumerate(idx):
            self._anchors[fingers[i]] = ps[k]
            if sample is not None and sample.ps_sensor is not None:
                self._sensor[fingers[i]] = sample.ps_sensor[i].copy()

    def _correct(self, sample: TactileSample, dt: float) -> tuple[Array, Array, dict[str, Any]]:
        raise NotImplementedError


class EKFEstimator(ContactFilter):
    """The ``ekf`` estimator (see the module docstring)."""

    method = "ekf"

    def _correct(self, sample: TactileSample, dt: float) -> tuple[Array, Array, dict[str, Any]]:
        fingers = sample.fingers
        Q = sample.ps_palm
        n = len(fingers)
        if n == 0:
            return self._T, self._P, {}
        use = list(range(n)) if self.mode == "anchored" else []
        dropped: list[str] = []
        sig_b = np.full(n, self.sigma_surface)
        for _ in range(2):
            P_pt = np.array([self._anchors[fingers[i]] for i in use]).reshape(-1, 3)
            T, P, r_pt, s_pl = map_update(
                self.surface,
                self._T,
                self._P,
                P_point=P_pt,
                Q_point=Q[use],
                sigma_point=np.full(len(use), self.sigma_anchor),
                Q_plane=Q,
                sigma_plane=sig_b,
                iterations=self.iterations,
            )
            # chi-square gate on the anchored residuals (3 dof)
            bad = [
                use[k]
                for k in range(len(use))
                if float(r_pt[k] @ r_pt[k]) > (self.gate * self.sigma_anchor) ** 2
            ]
            if not bad or len(bad) == len(use):
                break
            use = [i for i in use if i not in bad]
            dropped = [fingers[i] for i in bad]
        if dropped:
            self._anchor(fingers, Q, [fingers.index(f) for f in dropped], T, None)
        res = [float(np.sqrt(np.mean(s_pl**2)))]
        return T, P, {"fitting_error": res[0], "dropped": dropped}


def make(surface: Surface, T_palm_object_initial: ArrayLike, **options: Any) -> EKFEstimator:
    check_options("ekf", options, OPTIONS)
    return EKFEstimator(surface, T_palm_object_initial, **options)
