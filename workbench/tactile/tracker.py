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
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from ..episode import TactileSample
from ..errors import DegenerateContacts
from ..geometry import check_transform
from ._smallfit import horn_rotation, translation_and_residuals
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


#: The normals' gate: chi^2 with 2 degrees of freedom at 0.999 (see Tracker._anchor_variance).
NORMAL_GATE = 13.8


def _normal_sums(
    Nol: list[list[float]], es: list[tuple[float, float, float]], wn: list[float]
) -> tuple[tuple[float, ...], tuple[float, float, float], float]:
    """``J_n = sum w (I - n n^T)`` (xx, yy, zz, xy, xz, yz), ``g = sum w e``, ``sum w |e|^2``."""
    nxx = nyy = nzz = nxy = nxz = nyz = gx = gy = gz = chi2 = 0.0
    for (a, b, c), (ex, ey, ez), w in zip(Nol, es, wn, strict=True):
        if w > 0.0:
            nxx += w * (1.0 - a * a)
            nyy += w * (1.0 - b * b)
            nzz += w * (1.0 - c * c)
            nxy -= w * a * b
            nxz -= w * a * c
            nyz -= w * b * c
            gx += w * ex
            gy += w * ey
            gz += w * ez
            chi2 += w * (ex * ex + ey * ey + ez * ez)
    return (nxx, nyy, nzz, nxy, nxz, nyz), (gx, gy, gz), chi2


#: Rotation directions where the normals' information is below this fraction of their
#: strongest barely count in the corroboration test (they barely move the fit): the test's
#: inverse is regularized by this fraction of the largest eigenvalue.
WEAK_DIRECTION = 0.1


def _eig_sym3(J: tuple[float, ...]) -> tuple[float, float, float]:
    """Eigenvalues (largest first) of a symmetric 3x3 (xx, yy, zz, xy, xz, yz), closed form
    (Smith 1961)."""
    a, b, c, d, e, f = J
    q = (a + b + c) / 3.0
    p1 = d * d + e * e + f * f
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * p1
    if p2 <= 1e-30 * max(q * q, 1e-300):
        return q, q, q
    pp = math.sqrt(p2 / 6.0)
    ba, bb, bc, bd, be, bf = (a - q) / pp, (b - q) / pp, (c - q) / pp, d / pp, e / pp, f / pp
    r = 0.5 * (ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be))
    phi = math.acos(max(-1.0, min(1.0, r))) / 3.0
    l1 = q + 2.0 * pp * math.cos(phi)
    l3 = q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
    return l1, 3.0 * q - l1 - l3, l3


def _inv_shifted_sym3(J: tuple[float, ...], dl: float) -> tuple[float, ...]:
    """``(J + dl I)^-1`` (xx, yy, zz, xy, xz, yz) by the adjugate."""
    a, b, c, d, e, f = J
    a, b, c = a + dl, b + dl, c + dl
    ixx, iyy, izz = b * c - f * f, a * c - e * e, a * b - d * d
    ixy, ixz, iyz = e * f - d * c, d * f - e * b, d * e - a * f
    det = a * ixx + d * ixy + e * ixz
    return (ixx / det, iyy / det, izz / det, ixy / det, ixz / det, iyz / det)


def _strong_inv_sym3(J: tuple[float, ...]) -> tuple[float, ...]:
    """``(J + delta I)^-1`` for a symmetric positive semi-definite 3x3 ``J``, ``delta =
    WEAK_DIRECTION x`` its largest eigenvalue."""
    if J[0] + J[1] + J[2] <= 0.0:
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return _inv_shifted_sym3(J, WEAK_DIRECTION * _eig_sym3(J)[0])


def _share(w: float, nv: list[float], Ji: tuple[float, ...]) -> float:
    """The largest eigenvalue of ``w (I - n n^T) Ji``: the normal's share of the information
    in the rotation direction it pins most (rank <= 2, so from the trace and the 2x2 minors)."""
    x, y, z = nv
    ixx, iyy, izz, ixy, ixz, iyz = Ji
    # n^T Ji (a row), then A = w (Ji - n (n^T Ji))
    ux = x * ixx + y * ixy + z * ixz
    uy = x * ixy + y * iyy + z * iyz
    uz = x * ixz + y * iyz + z * izz
    a00, a01, a02 = w * (ixx - x * ux), w * (ixy - x * uy), w * (ixz - x * uz)
    a10, a11, a12 = w * (ixy - y * ux), w * (iyy - y * uy), w * (iyz - y * uz)
    a20, a21, a22 = w * (ixz - z * ux), w * (iyz - z * uy), w * (izz - z * uz)
    tr = a00 + a11 + a22
    c2 = a00 * a11 - a01 * a10 + a00 * a22 - a02 * a20 + a11 * a22 - a12 * a21
    return 0.5 * (tr + math.sqrt(max(tr * tr - 4.0 * c2, 0.0)))


def _solve_sym3(
    J: tuple[float, ...], g: tuple[float, float, float]
) -> tuple[tuple[float, float, float], int]:
    """``J^+ g`` for a symmetric positive semi-definite 3x3 ``J`` and ``g`` in its range (as
    ``sum w e_i``, ``e_i`` orthogonal to ``n_i``, is), with its rank: ``(J + eps I)^-1 g``,
    ``eps`` = 1e-9 of the trace (the null directions hold no part of ``g``)."""
    tn = J[0] + J[1] + J[2]
    if tn <= 0.0:
        return (0.0, 0.0, 0.0), 0
    rank = sum(1 for lam in _eig_sym3(J) if lam > 1e-7 * tn)
    ixx, iyy, izz, ixy, ixz, iyz = _inv_shifted_sym3(J, 1e-9 * tn)
    gx, gy, gz = g
    return (
        ixx * gx + ixy * gy + ixz * gz,
        ixy * gx + iyy * gy + iyz * gz,
        ixz * gx + iyz * gy + izz * gz,
    ), rank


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
    n_object: Array | None = None  # the surface normal where p_object was projected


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
    # the surface normals at the stacked (or projected) contacts of the last update
    _normals: Array | None = field(init=False, repr=False, default=None)
    # "adaptive" normals: running (numerator, denominator) of the anchor variance, its time
    _match: tuple[float, float, float] | None = field(init=False, repr=False, default=None)
    #: "adaptive" normals: the anchor error sigma_p [m] the last fit used (NaN: none yet)
    anchor_sigma: float = field(init=False, default=math.nan)
    #: "adaptive" normals: the factor on the normals' Eq 18 error the last fit used (>= 1)
    normal_scale: float = field(init=False, default=math.nan)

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
        self._normals = None
        self._match = None
        self.anchor_sigma = math.nan
        self.normal_scale = math.nan

    def _project(
        self, T_palm_object: Array, fingers: list[str], ps_palm: Array
    ) -> tuple[Array, Array]:
        """The palm contacts projected on the surface at that pose: points and normals."""
        # the palm contacts in the object frame at that pose: R^T (q - d), as rows
        guess = (ps_palm - T_palm_object[:3, 3]) @ T_palm_object[:3, :3]
        ps, normals = self.surface.closest_points(guess)
        if self.perturb_object is not None:
            ps = np.array([self.perturb_object(f, p) for f, p in zip(fingers, ps, strict=True)])
        return ps, normals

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
        but it is in the normals. At the plain point fit ``R_p`` each normal's misalignment is
        ``e_i = n_i x R_p^T m_i``; with ``J_n = sum_i (I - n_i n_i^T) / sigma_n,i^2`` (the
        normals' rotational information) and ``g = sum_i e_i / sigma_n,i^2``, the misalignment
        ``chi^2 = sum_i |e_i|^2 / sigma_n,i^2`` splits into the part one rotation explains,
        ``g^T J_n^+ g`` (expectation ``rank J_n`` from the normals' noise, plus ``sigma_p^2
        tr(J_n J_p^-1)`` from the point fit's rotation error, covariance ``sigma_p^2 J_p^-1``,
        ``J_p = sum_i (|p~_i|^2 I - p~_i p~_i^T)`` over the centred anchors), and the rest
        (expectation ``2N - rank``, the normals' own noise only). Covariance matching (Mehra
        1972), every sum averaged over the last ``normal_window_s`` (starting from "nothing
        slipped" at the first sample, A5): the normals' scale ``lam = max(1, <rest> / <2N -
        rank>)`` and ``sigma_p^2 = max(anchor_sigma_min^2, (<explained> / lam - rank - k s) /
        (<tr(J_n J_p^-1)> / lam))``, ``s`` the averaged explained part's standard deviation
        without slip, ``k = slip_test_sigmas``; the normals' weights are then ``sigma_p^2 /
        (lam sigma_n,i^2)``. Normals that agree with the points within their noise leave
        ``sigma_p`` at its floor (the points rule); normals that consistently disagree, in a
        way one rotation explains, raise it where the points cannot be trusted.

        Two checks keep a wrong normal out (an edge contact, a model error): a normal that
        carries more than half of the normals' information in a rotation direction (largest
        eigenvalue of ``w_i (I - n_i n_i^T) (J_n + delta I)^-1`` > 1/2, ``delta`` =
        ``WEAK_DIRECTION`` x the largest eigenvalue of ``J_n``, so that directions the normals
        hardly inform do not count) is not checked by the others (Baarda's
        internal reliability) and is left out, until every normal left is; and a normal that
        the best common rotation leaves more than ``NORMAL_GATE`` (chi^2, 2 degrees of
        freedom, 0.999) from its scaled noise is left out of the update. ``final``: False for
        the tracker's extra fit that anchors touching-down fingers (it does not update the
        running averages).
        """
        est = solve_rigid(P, Q)  # the checks (degenerate contacts raise) and the other fields
        n = len(P)
        No = self._normals
        if No is None or len(No) != n:
            No = self.surface.closest_points(P)[1]
        Pl, Ql, Nol = P.tolist(), Q.tolist(), No.tolist()
        Nml = np.asarray(s.normals_palm, dtype=float).tolist()
        Fl = None if s.forces_palm is None else np.asarray(s.forces_palm, dtype=float).tolist()
        Sl = None if s.ps_sensor is None else np.asarray(s.ps_sensor, dtype=float).tolist()
        # 1 / sigma_n^2 per contact (Eq 18's error propagation, Tracker docstring)
        base2 = math.radians(self.normal_sigma_deg) ** 2
        f2, t2 = self.force_std**2, self.torque_std**2
        wn = []
        for i in range(n):
            sensor = f2
            if Sl is not None:
                sv = Sl[i]
                r2 = sv[0] * sv[0] + sv[1] * sv[1] + sv[2] * sv[2]
                if r2 > 0.0:
                    sensor += t2 / r2
            sn2 = base2
            if Fl is not None:
                fv, mv = Fl[i], Nml[i]
                fn = abs(fv[0] * mv[0] + fv[1] * mv[1] + fv[2] * mv[2])
                sn2 = sn2 + sensor / (fn * fn) if fn > 0.0 else math.inf
            wn.append(1.0 / sn2 if sn2 > 0.0 else 0.0)
        ox = oy = oz = qx0 = qy0 = qz0 = 0.0
        for p, q in zip(Pl, Ql, strict=True):
            ox += p[0]
            oy += p[1]
            oz += p[2]
            qx0 += q[0]
            qy0 += q[1]
            qz0 += q[2]
        co = [ox / n, oy / n, oz / n]
        cp = [qx0 / n, qy0 / n, qz0 / n]
        if self.normal_sigma_p == "adaptive":
            sp2 = self._anchor_variance(
                Pl, Nol, Nml, wn, co, est.T_palm_object[:3, :3].tolist(), s.t, final
            )
        else:
            sp2 = float(self.normal_sigma_p) ** 2
        if not any(w > 0.0 for w in wn):
            return est
        # the cross-covariance of the centred points plus the normal pairs, weight sp2 w_i
        Sxx = Sxy = Sxz = Syx = Syy = Syz = Szx = Szy = Szz = 0.0
        go = gp = 0.0
        for i in range(n):
            p, q = Pl[i], Ql[i]
            px, py, pz = p[0] - co[0], p[1] - co[1], p[2] - co[2]
            qx, qy, qz = q[0] - cp[0], q[1] - cp[1], q[2] - cp[2]
            w = sp2 * wn[i]
            a, b, c = Nol[i]
            u, v, z = Nml[i]
            Sxx += px * qx + w * a * u
            Sxy += px * qy + w * a * v
            Sxz += px * qz + w * a * z
            Syx += py * qx + w * b * u
            Syy += py * qy + w * b * v
            Syz += py * qz + w * b * z
            Szx += pz * qx + w * c * u
            Szy += pz * qy + w * c * v
            Szz += pz * qz + w * c * z
            go += px * px + py * py + pz * pz + w * (a * a + b * b + c * c)
            gp += qx * qx + qy * qy + qz * qz + w * (u * u + v * v + z * z)
        Rl = horn_rotation(Sxx, Sxy, Sxz, Syx, Syy, Syz, Szx, Szy, Szz, go, gp)
        if Rl is not None:
            R0, R1, R2 = Rl
            (d0, d1, d2), r = translation_and_residuals(Rl, cp, co, Pl, Ql)
            T = np.array([*R0, d0, *R1, d1, *R2, d2, 0.0, 0.0, 0.0, 1.0]).reshape(4, 4)
            res = np.array(r)
        else:  # the quaternion form is ill-posed here: the SVD of the same cross-covariance
            H = np.array([[Sxx, Sxy, Sxz], [Syx, Syy, Syz], [Szx, Szy, Szz]])
            U, _, Vt = np.linalg.svd(H)
            D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T))) or 1.0])
            R = Vt.T @ D @ U.T
            T = make_T(R, np.array(cp) - R @ np.array(co))
            res = np.linalg.norm(P @ R.T + T[:3, 3] - Q, axis=1)
            r = res.tolist()
        return PoseEstimate._construct(
            T,
            math.sqrt(sum(x * x for x in r) / n),
            0.0,
            0,
            est.ps_object,
            est.ps_palm,
            est.used,
            (),
            "rigid",
            res,
        )

    def _anchor_variance(
        self,
        Pl: list[list[float]],
        Nol: list[list[float]],
        Nml: list[list[float]],
        wn: list[float],
        co: list[float],
        Rp: list[list[float]],
        t: float,
        final: bool,
    ) -> float:
        """The normals' weight factor ``sigma_p^2 / lam`` by covariance matching (see
        :meth:`_solve_with_normals`), on floats; gated normals get ``wn[i] = 0`` (in place)."""
        n = len(Pl)
        # e_i = n_i x R_p^T m_i: each normal's misalignment at the point fit
        es = []
        for i in range(n):
            a, b, c = Nol[i]
            m = Nml[i]
            u = Rp[0][0] * m[0] + Rp[1][0] * m[1] + Rp[2][0] * m[2]
            v = Rp[0][1] * m[0] + Rp[1][1] * m[1] + Rp[2][1] * m[2]
            z = Rp[0][2] * m[0] + Rp[1][2] * m[1] + Rp[2][2] * m[2]
            es.append((b * z - c * v, c * u - a * z, a * v - b * u))
        m_ = self._match
        lam_prev = max(1.0, m_[1] / m_[2]) if m_ is not None and m_[2] > 0.0 else 1.0
        Jn, g, chi2 = _normal_sums(Nol, es, wn)
        # corroboration: a normal that carries more than half of the normals' information in
        # some rotation direction (the largest eigenvalue of w_i P_i J_n^+ above 1/2) cannot be
        # checked by the others (Baarda's internal reliability); it is left out, so that no
        # single normal can outweigh the points where nothing confirms it
        for _ in range(n):  # until every normal left is corroborated (or none is left)
            Ji = _strong_inv_sym3(Jn)
            cut = False
            for i in range(n):
                if wn[i] > 0.0 and _share(wn[i], Nol[i], Ji) > 0.5:
                    wn[i] = 0.0
                    cut = True
            if not cut:
                break
            Jn, g, chi2 = _normal_sums(Nol, es, wn)
        x, rank = _solve_sym3(Jn, g)
        # the gate: a normal that no common rotation brings within NORMAL_GATE (chi^2, 2
        # degrees of freedom, 0.999) of its (scaled) Eq 18 noise is not the surface's normal
        # at that anchor (an edge, a model error); it is left out of this update
        gated = False
        for i in range(n):
            w = wn[i]
            if w > 0.0:
                a, b, c = Nol[i]
                dn = a * x[0] + b * x[1] + c * x[2]
                rx = es[i][0] - (x[0] - a * dn)
                ry = es[i][1] - (x[1] - b * dn)
                rz = es[i][2] - (x[2] - c * dn)
                if w * (rx * rx + ry * ry + rz * rz) > NORMAL_GATE * lam_prev:
                    wn[i] = 0.0
                    gated = True
        if gated:
            Jn, g, chi2 = _normal_sums(Nol, es, wn)
            x, rank = _solve_sym3(Jn, g)
        expl = g[0] * x[0] + g[1] * x[1] + g[2] * x[2]  # the part one rotation explains
        res_dof = 2 * sum(1 for w in wn if w > 0.0) - rank
        # tr(J_p^-1 J_n) by the adjugate of the symmetric J_p
        jxx = jyy = jzz = jxy = jxz = jyz = 0.0
        for p in Pl:
            px, py, pz = p[0] - co[0], p[1] - co[1], p[2] - co[2]
            jxx += py * py + pz * pz
            jyy += px * px + pz * pz
            jzz += px * px + py * py
            jxy -= px * py
            jxz -= px * pz
            jyz -= py * pz
        kxx, kyy, kzz = jyy * jzz - jyz * jyz, jxx * jzz - jxz * jxz, jxx * jyy - jxy * jxy
        kxy, kxz, kyz = jxz * jyz - jxy * jzz, jxy * jyz - jxz * jyy, jxy * jxz - jxx * jyz
        detp = jxx * kxx + jxy * kxy + jxz * kxz
        nxx, nyy, nzz, nxy, nxz, nyz = Jn
        tr = kxx * nxx + kyy * nyy + kzz * nzz + 2.0 * (kxy * nxy + kxz * nxz + kyz * nyz)
        den = tr / detp if detp > 0.0 else 0.0
        now = (expl, max(chi2 - expl, 0.0), float(max(res_dof, 0)), den)
        if m_ is None:  # the average starts from "nothing slipped" (A5: exact anchors)
            m_ = (float(rank), float(max(res_dof, 0)), float(max(res_dof, 0)), den, t)
        a_ = 1.0 - math.exp(-max(t - m_[4], 0.0) / self.normal_window_s)
        avg = tuple(m_[k] + a_ * (now[k] - m_[k]) for k in range(4))
        # the normals' own scale: what no rotation explains, against its degrees of freedom
        lam = max(1.0, avg[1] / avg[2]) if avg[2] > 0.0 else 1.0
        # without slip the explained part is chi^2(rank) (times lam): variance 2 rank per
        # sample, a / (2 - a) of it after the exponential average; only the excess beyond
        # slip_test_sigmas of its standard deviation raises sigma_p
        margin = self.slip_test_sigmas * math.sqrt(2.0 * rank * a_ / (2.0 - a_))
        sp2 = self.anchor_sigma_min**2
        if avg[3] > 0.0:
            sp2 = max(sp2, (avg[0] / lam - rank - margin) / (avg[3] / lam))
        if final:
            self._match = (*avg, t)
            self.anchor_sigma = math.sqrt(sp2)
            self.normal_scale = math.sqrt(lam)
        return sp2 / lam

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
            P, self._normals = (
                self._project(self._T, fingers, Q) if fingers else (np.zeros((0, 3)), None)
            )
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
                Pn, Nn = self._project(T_anchor, [fingers[i] for i in new], Q[new])
                for k, i in enumerate(new):
                    s = None if sample.ps_sensor is None else sample.ps_sensor[i].copy()
                    self._anchors[fingers[i]] = _Anchor(Pn[k], s, Nn[k])
                    touched.append(fingers[i])
            key = tuple(fingers)
            if touched or lifted or self._stack is None or self._stack[0] != key:
                P = (
                    np.array([self._anchors[f].p_object for f in fingers])
                    if fingers
                    else np.zeros((0, 3))
                )
                ns = [self._anchors[f].n_object for f in fingers]
                self._normals = np.array(ns) if fingers and all(v is not None for v in ns) else None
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
            Pd, Nd = self._project(self._T, list(dropped), Q[idx])
            for k, f in enumerate(dropped):
                a = self._anchors[f]
                a.p_object = Pd[k]
                a.n_object = Nd[k]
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
            ps, ns = self.surface.closest_points(np.array(guesses))
            for f, p, nv in zip(moved, ps, ns, strict=True):
                a = self._anchors[f]
                a.p_object = p
                a.n_object = nv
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
