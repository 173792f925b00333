"""The online tracker: prior pose + tactile sample -> object-frame contacts -> new pose.

This is the loop of Fig. 2 and Fig. 4a. At time ``t + dt`` only the palm-frame contacts are
measured (Eq 17); their object-frame counterparts come from the prior pose (A5 gives the first
one), in one of two modes:

``"anchored"`` (the paper's reading, A2 no slip): a finger that touches down gets its
    object-frame point by projecting its palm contact onto the object surface placed at the
    prior pose (closest point, Fig. 2b). While it stays in contact that point stays anchored to
    the object; it moves only by the displacement of the contact on the fingertip sensor
    between readings (rolling: ``Delta_object = R_object_palm R_palm_sensor (s_t - s_{t-1})``)
    and is re-projected onto the surface. Anchors carry the object's motion, so the tracker sees
    a cylinder turn about its own axis.
``"reproject"`` (ICP-like): every palm contact is projected onto the surface at the prior pose
    at every update. It tolerates fingers sliding over the object but cannot see motion along a
    symmetry of the surface (a cylinder turning about its axis looks still).

Fingers may lift off and touch down between updates (finger gaiting): anchors of fingers that
lift off are forgotten, and a finger that touches down is anchored by projection at the prior
pose -- or, when at least three other fingers stay anchored, at the pose those fix in the same
update (an improvement over projecting at the prior, which lags by one update). With fewer
than three contacts (or contacts that cannot fix a pose) the tracker keeps the
prior pose and reports ``"underdetermined"``, never a guess. With the ``"robust"`` estimator, a
finger whose contact is rejected as slipping is re-anchored by projection at the new pose.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from ..episode import TactileSample
from ..errors import DegenerateContacts
from ..geometry import check_transform
from .estimate import Array, PoseEstimate, make_T
from .paper import solve_paper
from .protocol import SourceUpdate
from .rigid import solve_rigid
from .robust import DEFAULT_THRESHOLD, solve_robust
from .surfaces import Surface

EstimatorName = Literal["paper", "rigid", "robust"]
ModeName = Literal["anchored", "reproject"]
ESTIMATORS: tuple[str, ...] = ("paper", "rigid", "robust")
MODES: tuple[str, ...] = ("anchored", "reproject")


@dataclass(frozen=True)
class TrackerUpdate:
    """What one :meth:`Tracker.update` produced.

    Attributes:
        t: sample time [s].
        T_palm_object: (4, 4) the new pose; the prior, unchanged, when not ``"ok"``.
        status: ``"ok"`` or ``"underdetermined"`` (fewer than three usable contacts).
        estimate: the estimator's :class:`PoseEstimate`, or None when underdetermined.
        fingers: fingers whose contacts were given to the estimator, in order.
        ps_object: (N, 3) their object-frame contacts (anchored or projected) [m].
        ps_palm: (N, 3) their palm-frame contacts [m].
        dropped_fingers: fingers the robust estimator rejected (then re-anchored).
        touched_down: fingers anchored in this update.
        lifted_off: fingers whose anchors were forgotten in this update.
        latency_s: wall time of the update [s].
        message: why the update is underdetermined, when it is.
    """

    t: float
    T_palm_object: Array
    status: str
    estimate: PoseEstimate | None
    fingers: tuple[str, ...]
    ps_object: Array
    ps_palm: Array
    dropped_fingers: tuple[str, ...] = ()
    touched_down: tuple[str, ...] = ()
    lifted_off: tuple[str, ...] = ()
    latency_s: float = 0.0
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @classmethod
    def _construct(cls, **fields: object) -> TrackerUpdate:
        """Build from valid fields, every one given, without the frozen dataclass's per-field
        ``object.__setattr__`` (the tracker's hot path; see ``PoseEstimate._construct``)."""
        obj = object.__new__(cls)
        obj.__dict__.update(fields)
        return obj


@dataclass
class _Anchor:
    p_object: Array
    s_sensor: Array | None = None


@dataclass
class Tracker:
    """Online object-pose tracker from fingertip contacts (see the module docstring).

    Args:
        surface: the object model (closest-point queries in the object frame).
        T_palm_object_initial: (4, 4) the initial pose (A5).
        estimator: ``"rigid"`` (default, least-squares optimal), ``"paper"`` (Eq 5-14) or
            ``"robust"`` (rigid with one-outlier rejection).
        mode: ``"anchored"`` (default) or ``"reproject"``.
        lift: ``u`` of Eq 14 [m] for the paper's estimator with three contacts.
        refine_iterations: Eq 12 iterations for the paper's estimator.
        robust_threshold: outlier residual [m] for the robust estimator.
        normal_sigma_p: how the ``rigid`` fit uses the measured contact normals
            (``normals_palm``): ``"adaptive"`` (the default), a fixed anchor error [m] (> 0),
            or 0 (off: the plain point fit). The fit aligns the surface normals at the anchors
            with the measured normals: each pair enters the Kabsch cross-covariance with
            weight ``sigma_p**2 / sigma_n**2`` (see :meth:`_solve_with_normals`), ``sigma_p``
            the anchors' point error (fixed, or estimated online by covariance matching when
            ``"adaptive"``) and ``sigma_n`` the normal's error per axis, from Eq 18's error
            propagation: ``sigma_n**2 = normal_sigma_deg**2 + ((torque_std / r)**2 +
            force_std**2) / F_n**2`` [rad^2] (``F_n`` the normal force from ``forces_palm``,
            ``r = |ps_sensor|`` the tip radius; a light or oblique contact's normal is less
            sure). Only the ``rigid`` estimator uses it.
        normal_sigma_deg: the surface model's normal error [deg].
        force_std: the F/T force noise [N] the normals' errors assume (ATI Nano17).
        torque_std: the F/T torque noise [N m] the normals' errors assume (ATI Nano17).
        anchor_sigma_min: ``"adaptive"``: the anchors' point error when nothing slips [m] (the
            floor of the estimate).
        normal_window_s: ``"adaptive"``: time constant [s] of the running average of the
            covariance-matching statistic.
        slip_test_sigmas: ``"adaptive"``: the anchors' error is raised only by the part of the
            statistic beyond this many of its standard deviations without slip (a one-sided
            test: normals as noisy as Eq 18 predicts leave the points in charge).
        perturb_object: optional ``f(finger, p_object) -> p_object`` applied to every
            object-frame point the tracker obtains by projection (simulation of the Eq 16
            projection noise); None in normal use.
    """

    surface: Surface
    T_palm_object_initial: ArrayLike
    estimator: EstimatorName = "rigid"
    mode: ModeName = "anchored"
    lift: float = 0.01
    refine_iterations: int = 80
    robust_threshold: float = DEFAULT_THRESHOLD
    normal_sigma_p: float | str = "adaptive"
    normal_sigma_deg: float = 1.0
    force_std: float = 0.003125
    torque_std: float = 1.5625e-5
    anchor_sigma_min: float = 1e-4
    normal_window_s: float = 0.1
    slip_test_sigmas: float = 2.0
    perturb_object: Callable[[str, Array], Array] | None = None
    _T: Array = field(init=False, repr=False)
    _anchors: dict[str, _Anchor] = field(init=False, repr=False, default_factory=dict)
    _t: float | None = field(init=False, repr=False, default=None)
    _sample: TactileSample | None = field(init=False, repr=False, default=None)
    # the stacked anchors of the last update's fingers, valid until an anchor changes
    _stack: tuple[tuple[str, ...], Array] | None = field(init=False, repr=False, default=None)
    # "adaptive" normals: running (numerator, denominator) of the anchor variance, its time
    _match: tuple[float, float, float] | None = field(init=False, repr=False, default=None)
    #: "adaptive" normals: the anchor error sigma_p [m] the last fit used (NaN: none yet)
    anchor_sigma: float = field(init=False, default=math.nan)

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        nsp = self.normal_sigma_p
        if nsp != "adaptive" and not (
            isinstance(nsp, int | float)
            and not isinstance(nsp, bool)
            and math.isfinite(nsp)
            and nsp >= 0
        ):
            raise ValueError(
                f"normal_sigma_p must be 'adaptive' or a finite number >= 0 [m], got {nsp!r}"
            )
        for k in (
            "normal_sigma_deg",
            "force_std",
            "torque_std",
            "anchor_sigma_min",
            "slip_test_sigmas",
        ):
            v = getattr(self, k)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be a finite number >= 0, got {v!r}")
        if not (
            isinstance(self.normal_window_s, int | float)
            and math.isfinite(self.normal_window_s)
            and self.normal_window_s > 0
        ):
            raise ValueError(
                f"normal_window_s must be a number > 0 [s], got {self.normal_window_s!r}"
            )
        if isinstance(nsp, int | float) and nsp > 0 and self.estimator != "rigid":
            raise ValueError("normal_sigma_p is an option of the rigid estimator only")
        self._T = check_transform(self.T_palm_object_initial, name="T_palm_object_initial")

    @property
    def T_palm_object(self) -> Array:
        """The current pose estimate (4, 4)."""
        return self._T.copy()

    @property
    def anchors(self) -> dict[str, Array]:
        """Object-frame anchor of every finger in contact (anchored mode)."""
        return {f: a.p_object.copy() for f, a in self._anchors.items()}

    def reset(self, T_palm_object: ArrayLike) -> None:
        """Restart from a known pose: forget every anchor."""
        self._T = check_transform(T_palm_object, name="T_palm_object")
        self._anchors.clear()
        self._t = None
        self._stack = None
        self._match = None
        self.anchor_sigma = math.nan

    def _project(self, T_palm_object: Array, fingers: list[str], ps_palm: Array) -> Array:
        # the palm contacts in the object frame at that pose: R^T (q - d), as rows
        guess = (ps_palm - T_palm_object[:3, 3]) @ T_palm_object[:3, :3]
        ps, _normals = self.surface.closest_points(guess)
        if self.perturb_object is not None:
            ps = np.array([self.perturb_object(f, p) for f, p in zip(fingers, ps, strict=True)])
        return ps

    def _solve(self, P: Array, Q: Array, *, final: bool = True) -> PoseEstimate:
        if self.estimator == "rigid":
            s = self._sample
            if (
                self.normal_sigma_p != 0
                and s is not None
                and s.normals_palm is not None
                and len(P) == len(s.fingers)
            ):
                return self._solve_with_normals(P, Q, s, final=final)
            return solve_rigid(P, Q)
        if self.estimator == "paper":
            return solve_paper(P, Q, lift=self.lift, refine_iterations=self.refine_iterations)
        return solve_robust(P, Q, threshold=self.robust_threshold)

    def _solve_with_normals(
        self, P: Array, Q: Array, s: TactileSample, *, final: bool = True
    ) -> PoseEstimate:
        """The rigid fit with the contact normals.

        Minimizes ``sum_i |R p_i + d - q_i|^2 / sigma_p^2 + sum_i |R n_i - m_i|^2 / sigma_n,i^2``
        (``n_i`` the surface normal at anchor ``p_i``, object frame; ``m_i`` the measured
        normal, palm frame): Kabsch on the cross-covariance of the centred points plus the
        normal pairs weighted ``sigma_p^2 / sigma_n,i^2``, the translation from the centroids
        (the normals do not involve it). ``sigma_n,i`` per axis from Eq 18 (Tracker docstring).

        ``sigma_p`` (``normal_sigma_p = "adaptive"``): the anchors' error is not visible in the
        points' own residuals (an anchor that slid along a face moves like the object turning),
        but it is in the normals: at the plain point fit ``R_p``, each normal's misalignment
        ``e_i = n_i x R_p^T m_i`` has ``E[sum_i |e_i|^2 / sigma_n,i^2] = 2 N + sigma_p^2
        tr(J_n J_p^-1)`` (2 degrees of freedom per normal from its own noise, plus the point
        fit's rotation error, covariance ``sigma_p^2 J_p^-1``, seen through the normals'
        information ``J_n = sum_i (I - n_i n_i^T) / sigma_n,i^2``; ``J_p = sum_i (|p~_i|^2 I -
        p~_i p~_i^T)``, ``p~`` the centred anchors). Covariance matching (Mehra 1972):
        ``sigma_p^2 = max(anchor_sigma_min^2, (<chi^2 - 2N> - k s) / <tr(J_n J_p^-1)>)``,
        numerator and denominator averaged over the last ``normal_window_s`` (starting from
        "nothing slipped" at the first sample, A5), ``s`` the averaged statistic's standard
        deviation without slip and ``k = slip_test_sigmas``. Normals that agree with the points
        within their noise leave ``sigma_p`` at its floor (the points rule, and in the directions
        the points pin the normals add little); normals that consistently disagree raise it
        where the points cannot be trusted. ``final``: False for the tracker's extra fit that
        anchors touching-down fingers (it does not update the running average).
        """
        est = solve_rigid(P, Q)  # the checks (degenerate contacts raise) and the other fields
        _, No = self.surface.closest_points(P)
        Nm = np.asarray(s.normals_palm, dtype=float)
        n = len(P)
        if s.forces_palm is not None:
            Fn = np.abs(np.einsum("ij,ij->i", np.asarray(s.forces_palm, dtype=float), Nm))
        else:
            Fn = np.full(n, np.inf)
        sensor = self.force_std**2
        if s.ps_sensor is not None:
            r2 = np.einsum("ij,ij->i", s.ps_sensor, s.ps_sensor)
            with np.errstate(divide="ignore"):
                sensor = sensor + np.where(r2 > 0, self.torque_std**2 / r2, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            sn2 = math.radians(self.normal_sigma_deg) ** 2 + np.nan_to_num(
                sensor / np.square(Fn), nan=0.0
            )
        wn = np.where(sn2 > 0, 1.0 / np.maximum(sn2, 1e-300), 0.0)  # 1 / sigma_n^2
        co, cp = P.mean(axis=0), Q.mean(axis=0)
        Pc = P - co
        if self.normal_sigma_p == "adaptive":
            Jp = float(np.einsum("ij,ij->", Pc, Pc)) * np.eye(3) - Pc.T @ Pc
            Jn = float(wn.sum()) * np.eye(3) - (No * wn[:, None]).T @ No
            e = np.cross(No, Nm @ est.T_palm_object[:3, :3])
            num = float(wn @ np.einsum("ij,ij->i", e, e)) - 2.0 * n
            try:
                den = float(np.trace(np.linalg.solve(Jp, Jn)))
            except np.linalg.LinAlgError:
                den = 0.0
            m = self._match
            if m is None:  # the average starts from "nothing slipped" (A5: exact anchors)
                m = (0.0, den, s.t)
            a = 1.0 - math.exp(-max(s.t - m[2], 0.0) / self.normal_window_s)
            num = m[0] + a * (num - m[0])
            den = m[1] + a * (den - m[1])
            if final:
                self._match = (num, den, s.t)
            # chi^2 has variance 4N per sample without slip; the average over the window
            # (an exponential one: variance a / (2 - a) of one sample's) has standard deviation
            # sqrt(4 N a / (2 - a)): only the excess beyond slip_test_sigmas of it raises sigma_p
            margin = self.slip_test_sigmas * math.sqrt(4.0 * n * a / (2.0 - a))
            sp2 = max(self.anchor_sigma_min**2, (num - margin) / den if den > 0 else 0.0)
            if final:
                self.anchor_sigma = math.sqrt(sp2)
        else:
            sp2 = float(self.normal_sigma_p) ** 2
        H = Pc.T @ (Q - cp) + (No * (sp2 * wn)[:, None]).T @ Nm
        U, _, Vt = np.linalg.svd(H)
        D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T))) or 1.0])
        R = Vt.T @ D @ U.T
        T = make_T(R, cp - R @ co)
        r = P @ R.T + T[:3, 3] - Q
        return replace(
            est,
            T_palm_object=T,
            fitting_error=float(np.sqrt(np.mean(np.sum(r * r, axis=1)))),
            residuals=np.linalg.norm(r, axis=1),
        )

    def update(
        self,
        sample: TactileSample | Mapping[str, ArrayLike],
        *,
        t: float | None = None,
    ) -> TrackerUpdate:
        """Fold one tactile sample into the estimate.

        Args:
            sample: a :class:`TactileSample`, or a mapping finger -> palm-frame contact (3,)
                (then pass ``t``).
            t: sample time [s] when ``sample`` is a mapping.

        Returns:
            :class:`TrackerUpdate`. Raises nothing for too few or degenerate contacts: those
            give ``status="underdetermined"`` with the prior pose kept.
        """
        start = time.perf_counter()
        if not isinstance(sample, TactileSample):
            if t is None:
                raise ValueError("t is required when the sample is a mapping")
            names = tuple(sample.keys())
            ps = np.array([np.asarray(sample[f], dtype=float) for f in names]).reshape(-1, 3)
            sample = TactileSample(t=float(t), fingers=names, ps_palm=ps)
        if self._t is not None and not sample.t > self._t:
            raise ValueError(f"sample time must increase: got t={sample.t} after t={self._t}")
        if not math.isfinite(sum(sample.ps_palm.ravel().tolist())):
            bad = [
                f
                for f, p in zip(sample.fingers, sample.ps_palm, strict=True)
                if not np.isfinite(p).all()
            ]
            raise DegenerateContacts(f"palm contacts must be finite at t={sample.t}: {bad}")
        self._t = sample.t
        self._sample = sample
        fingers = list(sample.fingers)
        Q = sample.ps_palm
        anchors = self._anchors
        lifted = (
            tuple(f for f in anchors if f not in sample.fingers)
            if anchors.keys() != set(sample.fingers)
            else ()
        )
        for f in lifted:
            del anchors[f]
        touched: list[str] = []
        if self.mode == "reproject":
            P = self._project(self._T, fingers, Q) if fingers else np.zeros((0, 3))
        else:
            new = [i for i, f in enumerate(fingers) if f not in self._anchors]
            if sample.ps_sensor is not None and sample.Rs_palm_sensor is not None:
                self._roll(sample, {fingers[i] for i in new})
            if new:
                # Anchor new fingers at the freshest pose available: the one the fingers
                # already anchored fix in this update when there are 3 of them, else the prior
                # (Fig. 2b). The former removes the one-step lag of gaiting.
                T_anchor = self._T
                held = [i for i in range(len(fingers)) if i not in new]
                if len(held) >= 3:
                    try:
                        P_held = np.array([self._anchors[fingers[i]].p_object for i in held])
                        T_anchor = self._solve(P_held, Q[held], final=False).T_palm_object
                    except DegenerateContacts:
                        pass
                Pn = self._project(T_anchor, [fingers[i] for i in new], Q[new])
                for k, i in enumerate(new):
                    s = None if sample.ps_sensor is None else sample.ps_sensor[i].copy()
                    self._anchors[fingers[i]] = _Anchor(Pn[k], s)
                    touched.append(fingers[i])
            key = tuple(fingers)
            if touched or lifted or self._stack is None or self._stack[0] != key:
                P = (
                    np.array([self._anchors[f].p_object for f in fingers])
                    if fingers
                    else np.zeros((0, 3))
                )
                self._stack = (key, P)
            else:
                P = self._stack[1]
        if len(fingers) < 3:
            return self._underdetermined(
                sample.t,
                fingers,
                P,
                Q,
                start,
                touched,
                lifted,
                f"{len(fingers)} finger(s) in contact; a pose needs 3",
            )
        try:
            est = self._solve(P, Q)
        except DegenerateContacts as e:
            return self._underdetermined(sample.t, fingers, P, Q, start, touched, lifted, str(e))
        self._T = est.T_palm_object
        dropped = tuple(fingers[i] for i in est.dropped) if est.dropped else ()
        if dropped and self.mode == "anchored":
            idx = [fingers.index(f) for f in dropped]
            Pd = self._project(self._T, list(dropped), Q[idx])
            for k, f in enumerate(dropped):
                a = self._anchors[f]
                a.p_object = Pd[k]
            self._stack = None
        return TrackerUpdate._construct(
            t=sample.t,
            T_palm_object=self._T.copy(),
            status="ok",
            estimate=est,
            fingers=tuple(fingers),
            ps_object=P,
            ps_palm=Q,
            dropped_fingers=dropped,
            touched_down=tuple(touched),
            lifted_off=lifted,
            latency_s=time.perf_counter() - start,
            message="",
        )

    def _roll(self, sample: TactileSample, fresh: set[str]) -> None:
        """Move anchors by the contact's displacement on the fingertip sensor (rolling)."""
        assert sample.ps_sensor is not None and sample.Rs_palm_sensor is not None
        R_object_palm = self._T[:3, :3].T
        moved: list[str] = []
        guesses = []
        for i, f in enumerate(sample.fingers):
            if f in fresh:
                continue
            a = self._anchors[f]
            s_now = sample.ps_sensor[i]
            if a.s_sensor is not None:
                delta_palm = sample.Rs_palm_sensor[i] @ (s_now - a.s_sensor)
                if np.any(delta_palm != 0.0):
                    moved.append(f)
                    guesses.append(a.p_object + R_object_palm @ delta_palm)
            a.s_sensor = s_now.copy()
        if moved:
            ps, _ = self.surface.closest_points(np.array(guesses))
            for f, p in zip(moved, ps, strict=True):
                self._anchors[f].p_object = p
            self._stack = None

    def _underdetermined(
        self,
        t: float,
        fingers: list[str],
        P: Array,
        Q: Array,
        start: float,
        touched: list[str],
        lifted: tuple[str, ...],
        message: str,
    ) -> TrackerUpdate:
        return TrackerUpdate(
            t=t,
            T_palm_object=self._T.copy(),
            status="underdetermined",
            estimate=None,
            fingers=tuple(fingers),
            ps_object=P,
            ps_palm=Q,
            touched_down=tuple(touched),
            lifted_off=lifted,
            latency_s=time.perf_counter() - start,
            message=message,
        )


class TrackerEstimator:
    """A :class:`Tracker` behind the estimator protocol (:mod:`workbench.tactile.protocol`):
    the registered ``paper``, ``rigid`` and ``robust`` estimators. Covariance: None (the fits
    give a pose, not its uncertainty; fusion then uses its own drift model)."""

    def __init__(self, surface: Surface, T_palm_object_initial: ArrayLike, **options: object):
        self.tracker = Tracker(surface, T_palm_object_initial, **options)  # type: ignore[arg-type]

    @property
    def T_palm_object(self) -> Array:
        return self.tracker.T_palm_object

    def reset(self, T_palm_object: ArrayLike) -> None:
        self.tracker.reset(T_palm_object)

    def update(self, sample: TactileSample) -> SourceUpdate:
        u = self.tracker.update(sample)
        est = u.estimate
        return SourceUpdate._construct(
            t=u.t,
            T_palm_object=u.T_palm_object,
            status=u.status,
            covariance=None,
            latency_s=u.latency_s,
            fitting_error=est.fitting_error if est is not None else math.nan,
            correction=est.correction if est is not None else math.nan,
            fingers=u.fingers,
            ps_object=u.ps_object,
            dropped_fingers=u.dropped_fingers,
            message=u.message,
            extras={},
        )
