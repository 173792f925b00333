"""``slip``: a tracker that decides, per contact, stick / roll / slip, and filters the pose.

The anchored tracker (Fig. 2, A2) reads every displacement of a contact on the fingertip
sensor as rolling and moves the contact's object-frame anchor by it. When the tip slides over
the object instead, that reading turns the object too far (``scenes/cylinder_slip.toml``: 20
deg). This estimator keeps, per finger, both readings of the sensor displacement since the
finger touched down:

- ``roll``: the anchor moved by the rolled displacement (the Tracker's rule);
- ``stick``: the anchor where it touched down (the tip slides over a fixed object point, or
  nothing moved);

and lets the contacts say which holds: the pose is fitted under each reading for all fingers
(least-squares rigid fit, Kabsch), the one with the smaller residual is taken, and each finger
then takes whichever of its two anchors lies closer to its measured contact under that pose.
A finger that neither reading explains (residual beyond ``gate`` x ``sigma_anchor``), whose
friction cone is saturated (tangential force >= ``cone`` x mu times the normal force, from
``forces_palm`` / ``normals_palm``; mu from the ``mu`` option or learned online as the force
ratio of contacts the geometry found sliding), **slips**: it constrains the pose only through the
surface (point-to-plane: the contact, mapped into the object frame, lies on the surface) and is
re-anchored at the new pose.

The pose is then the iterated MAP update of a filter (:mod:`workbench.tactile._filter`):
constant-pose process model with a random walk plus a share of the sliding tips' travel (a
tip sliding a distance ``s`` at lever ``r`` can turn the object ``s / r`` unseen), point
measurements for sticking and rolling anchors, plane measurements for every contact (so what
slips still holds the object to the surface). Where the surface constraints leave a direction
free (tips sliding round a cylinder: the turn about its axis) the covariance grows along it
and ``extras["unobservable_deg"]`` reports the standard deviation of the worst-determined
rotation; ``fused`` then takes vision's word there.

Per-update extras: ``slipping``, ``rolling``, ``sticking`` (counts), ``mu_hat`` and
``unobservable_deg``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..episode import TactileSample
from ..errors import DegenerateContacts
from ._filter import left_update, log_so3_rows, map_update
from ._smallfit import rigid_fit_small
from .ekf import ContactFilter
from .estimate import COLLINEAR_RATIO, DUPLICATE_TOL, Array
from .protocol import check_options
from .rigid import solve_rigid
from .surfaces import Surface

DESCRIPTION = "per-contact stick/roll/slip, anchors + point-to-plane, filtered (covariance)"

OPTIONS = (
    "mode",
    "sigma_surface",
    "sigma_anchor",
    "q_rot_deg",
    "q_trans",
    "slide_fraction",
    "initial_sigma_deg",
    "initial_sigma_m",
    "gate",
    "iterations",
    "mu",
    "cone",
    "evidence_rate",
    "hysteresis",
)


class SlipTracker(ContactFilter):
    """The ``slip`` estimator (see the module docstring)."""

    method = "slip"

    def __init__(
        self,
        surface: Surface,
        T_palm_object_initial: ArrayLike,
        *,
        mode: str = "anchored",
        sigma_surface: float = 0.5e-3,
        sigma_anchor: float = 0.5e-3,
        q_rot_deg: float = 20.0,
        q_trans: float = 1e-2,
        slide_fraction: float = 1.0,
        initial_sigma_deg: float = 0.5,
        initial_sigma_m: float = 0.5e-3,
        gate: float = 6.0,
        iterations: int = 2,
        mu: float | None = None,
        cone: float = 0.95,
        evidence_rate: float = 0.05,
        hysteresis: float = 0.25,
    ) -> None:
        super().__init__(
            surface,
            T_palm_object_initial,
            mode=mode,
            process="constant",
            sigma_surface=sigma_surface,
            sigma_anchor=sigma_anchor,
            q_rot_deg=q_rot_deg,
            q_trans=q_trans,
            motion_fraction=0.0,
            initial_sigma_deg=initial_sigma_deg,
            initial_sigma_m=initial_sigma_m,
            gate=gate,
            iterations=iterations,
        )
        if mu is not None and not (math.isfinite(mu) and mu > 0):
            raise ValueError(f"slip: mu must be a positive friction coefficient, got {mu!r}")
        self.mu = mu
        self.cone = float(cone)
        self.slide_fraction = float(slide_fraction)
        self._fixed: dict[str, Array] = {}
        self._fix_reading = False
        self._ev = (0.0, 0.0)
        self._ev_fix_slow = 0.0
        self.evidence_rate = float(evidence_rate)
        self.hysteresis = float(hysteresis)
        self._slipping: set[str] = set()
        self._mu_samples: list[float] = []
        self._size = float(surface.characteristic_size())

    # the touch-down anchor is both readings' start
    def _anchor(self, fingers, Q, idx, T, sample):  # type: ignore[no-untyped-def]
        super()._anchor(fingers, Q, idx, T, sample)
        for i in idx:
            self._fixed[fingers[i]] = self._anchors[fingers[i]].copy()

    def _process(self, dt, turn, move, sample, held):  # type: ignore[no-untyped-def]
        sr = self.q_rot * self.q_rot * dt
        st = self.q_trans * self.q_trans * dt
        # tips that slid last update may turn/move the object unseen by their travel
        travel = 0.0
        if self._slipping:
            for i in held:
                f = sample.fingers[i]
                if f in self._slipping:
                    travel = max(travel, math.dist(sample.ps_palm[i].tolist(), self._q_prev[f]))
        if travel > 0.0:
            lever = max(0.5 * self._size, 1e-3)
            sr += (self.slide_fraction * travel / lever) ** 2
            st += (self.slide_fraction * travel) ** 2
        return np.diag([sr, sr, sr, st, st, st])

    def _force_slip(self, sample: TactileSample) -> tuple[Array | None, Array]:
        """Per contact: friction-cone ratio |f_t| / |f_n| (NaN unknown) and whether the cone
        is saturated (mu given or learned)."""
        n = len(sample.fingers)
        if sample.forces_palm is None or sample.normals_palm is None:
            return None, np.zeros(n, dtype=bool)
        f = sample.forces_palm
        nrm = sample.normals_palm
        nn = np.linalg.norm(nrm, axis=1)
        nrm = nrm / np.where(nn > 0, nn, 1.0)[:, None]
        fn = np.einsum("ij,ij->i", f, nrm)
        ft = np.linalg.norm(f - fn[:, None] * nrm, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(np.abs(fn) > 1e-9, ft / np.abs(fn), np.nan)
        mu = self.mu if self.mu is not None else self.mu_hat
        if mu is None:
            return ratio, np.zeros(n, dtype=bool)
        return ratio, np.nan_to_num(ratio, nan=0.0) >= self.cone * mu

    @property
    def mu_hat(self) -> float | None:
        """Friction coefficient learned from contacts the geometry found sliding (median of
        their force ratios, once 20 are seen), or None."""
        if len(self._mu_samples) < 20:
            return None
        return float(np.median(self._mu_samples))

    def _correct(self, sample: TactileSample, dt: float) -> tuple[Array, Array, dict[str, Any]]:
        fingers = sample.fingers
        Q = sample.ps_palm
        n = len(fingers)
        if n == 0:
            return self._T, self._P, {"extras": self._extras(0, 0, 0)}
        anchors, fixed = self._anchors, self._fixed
        Ql = Q.tolist()
        Ar = [anchors[f].tolist() for f in fingers]
        Af = [fixed[f].tolist() for f in fingers]
        moved = [a != b for a, b in zip(Ar, Af, strict=True)]
        know_mu = self.mu is not None or self.mu_hat is not None
        ratio, cone_slip = self._force_slip(sample) if know_mu else (None, None)
        thr = self.gate * self.sigma_anchor
        # the pose under each reading for all fingers; each fit's residual, smoothed over time
        # (the evidence between the readings builds up with the sensor displacement), decides
        # with hysteresis; each finger then takes whichever of its anchors lies closer
        T_best = self._T
        if self.mode == "anchored" and n >= 3:
            differ = any(moved)
            fits = [_fit(Ar, Ql)]
            fits.append(_fit(Af, Ql) if differ else fits[0])
            a = self.evidence_rate
            er = (1 - a) * self._ev[0] + a * min(fits[0][0], 1.0) ** 2
            ef = (1 - a) * self._ev[1] + a * min(fits[1][0], 1.0) ** 2
            self._ev = (er, ef)
            # the fixed reading's evidence over a 5x longer memory: it is taken only once it has
            # explained the contacts for a while, not as they pass back by their touch-down
            # points at the end of a turn (the foreign box: a 0.06 mm against 0.11 mm moment)
            b = 0.2 * a
            self._ev_fix_slow = (1 - b) * self._ev_fix_slow + b * min(fits[1][0], 1.0) ** 2
            if self._fix_reading and er < self.hysteresis * ef:
                self._fix_reading = False
            elif not self._fix_reading and max(ef, self._ev_fix_slow) < self.hysteresis * er:
                self._fix_reading = True
            fit = fits[1 if self._fix_reading else 0]
            if fit[1] is not None:
                T_best = fit[1]
        # per finger: the residual of each reading under the chosen pose (Python floats: a
        # handful of contacts)
        (r00, r01, r02, d0), (r10, r11, r12, d1), (r20, r21, r22, d2) = T_best[:3].tolist()
        choice: list[bool] = []
        e: list[float] = []
        e_roll: list[float] = []
        e_fix: list[float] = []
        for k in range(n):
            qx, qy, qz = Ql[k]
            best = []
            for px, py, pz in (Ar[k], Af[k]):
                ex = r00 * px + r01 * py + r02 * pz + d0 - qx
                ey = r10 * px + r11 * py + r12 * pz + d1 - qy
                ez = r20 * px + r21 * py + r22 * pz + d2 - qz
                best.append(math.sqrt(ex * ex + ey * ey + ez * ez))
            e_roll.append(best[0])
            e_fix.append(best[1])
            choice.append(best[1] < best[0])
            e.append(best[1] if best[1] < best[0] else best[0])
        far = [x > thr for x in e]
        if self.mode == "reproject":
            slip = [True] * n
        elif cone_slip is not None:
            slip = [a or bool(b) for a, b in zip(far, cone_slip.tolist(), strict=True)]
        else:
            slip = far
        if any(far):
            if ratio is None:
                ratio, _ = self._force_slip(sample)
            if ratio is not None:
                for i in range(n):
                    if far[i] and math.isfinite(ratio[i]):
                        self._mu_samples.append(float(ratio[i]))
                if len(self._mu_samples) > 500:
                    del self._mu_samples[:-500]
        A_list = [Af[k] if choice[k] else Ar[k] for k in range(n)]
        # Sticking and rolling contacts: point terms (their anchors lie on the surface);
        # slipping ones: plane terms. Gauss-Newton from the fit's pose: with point terms only
        # the cost is exactly quadratic in the translation and nearly so in the rotation, one
        # step converges.
        fit_ok = T_best is not self._T
        if fit_ok and not any(slip):
            # every contact sticks or rolls: the fit's pose minimizes the (equally weighted)
            # point terms, so their gradient vanishes there and the MAP pose is one step
            # from it towards the prediction, in closed form
            T, P = _fuse_fit(T_best, A_list, self._T, self._P, self.sigma_anchor)
        else:
            keep = np.array([k for k in range(n) if not slip[k]], dtype=int)
            sl = np.array([k for k in range(n) if slip[k]], dtype=int)
            T, P = self._map(np.array(A_list), Q, keep, sl, T_best if fit_ok else None)
        # both readings keep their history while both are plausible (the evidence between
        # them accumulates with the sensor displacement); a reading the contact clearly
        # contradicts restarts from the other; slipping fingers are re-anchored at the new pose
        for k, f in enumerate(fingers):
            if slip[k]:
                continue
            if choice[k] and e_roll[k] > thr:
                anchors[f] = fixed[f].copy()
            elif not choice[k] and e_fix[k] > thr:
                fixed[f] = anchors[f].copy()
        slipping = [k for k in range(n) if slip[k]]
        if slipping:
            self._anchor(fingers, Q, slipping, T, None)
        self._slipping = {fingers[k] for k in slipping}
        n_roll = sum(1 for k in range(n) if not slip[k] and not choice[k] and moved[k])
        n_stick = n - len(slipping) - n_roll
        return (
            T,
            P,
            {
                "fitting_error": math.sqrt(sum(x * x for x in e) / n),
                "dropped": [fingers[k] for k in slipping],
                "extras": self._extras(len(slipping), n_roll, n_stick, P),
            },
        )

    def _map(
        self, A: Array, Q: Array, keep: Array, sl: Array, T_start: Array | None
    ) -> tuple[Array, Array]:
        T, P, _, _ = map_update(
            self.surface,
            self._T,
            self._P,
            P_point=A[keep],
            Q_point=Q[keep],
            sigma_point=np.full(len(keep), self.sigma_anchor),
            Q_plane=Q[sl],
            sigma_plane=np.full(len(sl), self.sigma_surface),
            iterations=self.iterations,
            T_start=T_start,
        )
        return T, P

    def _extras(self, n_slip: int, n_roll: int, n_stick: int, P: Array | None = None) -> dict:
        P = self._P if P is None else P
        return {
            "slipping": n_slip,
            "rolling": n_roll,
            "sticking": n_stick,
            "mu_hat": math.nan if self.mu_hat is None else self.mu_hat,
            "unobservable_deg": math.degrees(math.sqrt(_max_eig_sym3(P[:3, :3].tolist()))),
        }


def _fit(Al: list[list[float]], Ql: list[list[float]]) -> tuple[float, Array | None]:
    """The rigid fit (Kabsch, :func:`~workbench.tactile.rigid.solve_rigid`) of anchors ``Al``
    onto contacts ``Ql`` (Python floats): ``(RMS residual [m], T (4, 4))``, or ``(inf, None)``
    when the contacts cannot fix a pose."""
    fit = rigid_fit_small(Al, Ql, None, dup_tol=DUPLICATE_TOL, collinear_ratio=COLLINEAR_RATIO)
    if isinstance(fit, str):
        return math.inf, None
    if fit is None:  # ill-posed quaternion form: the SVD
        try:
            est = solve_rigid(np.array(Al), np.array(Ql))
        except DegenerateContacts:
            return math.inf, None
        return est.fitting_error, est.T_palm_object
    Rl, dl, r = fit
    T = np.array(
        [*Rl[0], dl[0], *Rl[1], dl[1], *Rl[2], dl[2], 0.0, 0.0, 0.0, 1.0], dtype=float
    ).reshape(4, 4)
    return math.sqrt(sum(x * x for x in r) / len(r)), T


def _fuse_fit(
    T_fit: Array, A: list[list[float]], T_pred: Array, P_pred: Array, sigma: float
) -> tuple[Array, Array]:
    """MAP of the prediction ``(T_pred, P_pred)`` and point terms whose least-squares optimum is
    ``T_fit`` (anchors ``A``, equal ``sigma``): the point terms' information ``H`` in closed form
    (:func:`~workbench.tactile._filter.normal_equations`), one Gauss-Newton step from the fit.

    With the fit's offset ``e`` from the prediction, the posterior ``P = (P_pred^-1 + H)^-1 =
    (I + P_pred H)^-1 P_pred`` and the step ``-P P_pred^-1 e = -(I + P_pred H)^-1 e`` come from
    one linear solve (no inverse of ``P_pred``)."""
    w = 1.0 / (sigma * sigma)
    (r00, r01, r02, f0), (r10, r11, r12, f1), (r20, r21, r22, f2) = T_fit[:3].tolist()
    sxx = sxy = sxz = syy = syz = szz = mx = my = mz = 0.0
    for px, py, pz in A:
        ax = r00 * px + r01 * py + r02 * pz
        ay = r10 * px + r11 * py + r12 * pz
        az = r20 * px + r21 * py + r22 * pz
        sxx += ax * ax
        sxy += ax * ay
        sxz += ax * az
        syy += ay * ay
        syz += ay * az
        szz += az * az
        mx += ax
        my += ay
        mz += az
    tr = sxx + syy + szz
    H = np.array(
        [
            [tr - sxx, -sxy, -sxz, 0.0, -mz, my],
            [-sxy, tr - syy, -syz, mz, 0.0, -mx],
            [-sxz, -syz, tr - szz, -my, mx, 0.0],
            [0.0, mz, -my, len(A), 0.0, 0.0],
            [-mz, 0.0, mx, 0.0, len(A), 0.0],
            [my, -mx, 0.0, 0.0, 0.0, len(A)],
        ]
    )
    H *= w
    (p00, p01, p02, t0), (p10, p11, p12, t1), (p20, p21, p22, t2) = T_pred[:3].tolist()
    rel = [  # R_fit R_pred^T
        [r00 * p00 + r01 * p01 + r02 * p02, r00 * p10 + r01 * p11 + r02 * p12,
         r00 * p20 + r01 * p21 + r02 * p22],
        [r10 * p00 + r11 * p01 + r12 * p02, r10 * p10 + r11 * p11 + r12 * p12,
         r10 * p20 + r11 * p21 + r12 * p22],
        [r20 * p00 + r21 * p01 + r22 * p02, r20 * p10 + r21 * p11 + r22 * p12,
         r20 * p20 + r21 * p21 + r22 * p22],
    ]  # fmt: skip
    e = np.array([[x] for x in (*log_so3_rows(rel), f0 - t0, f1 - t1, f2 - t2)])
    M = P_pred @ H
    M.flat[::7] += 1.0  # I + P_pred H
    X = np.linalg.solve(M, np.concatenate((P_pred, e), axis=1))
    P = X[:, :6]
    T = left_update(T_fit, -X[:, 6])
    return T, 0.5 * (P + P.T)


def _max_eig_sym3(M: list[list[float]]) -> float:
    """Largest eigenvalue of a symmetric 3x3 given as rows (closed form, Smith 1961), >= 0."""
    a, b, c = M[0][0], M[1][1], M[2][2]
    d, e, f = M[0][1], M[1][2], M[0][2]
    p1 = d * d + e * e + f * f
    q = (a + b + c) / 3.0
    if p1 <= 1e-30 * max(q * q, 1e-300):
        return max(a, b, c, 0.0)
    p2 = (a - q) ** 2 + (b - q) ** 2 + (c - q) ** 2 + 2.0 * p1
    p = math.sqrt(p2 / 6.0)
    B = [[(a - q) / p, d / p, f / p], [d / p, (b - q) / p, e / p], [f / p, e / p, (c - q) / p]]
    detB = (
        B[0][0] * (B[1][1] * B[2][2] - B[1][2] * B[2][1])
        - B[0][1] * (B[1][0] * B[2][2] - B[1][2] * B[2][0])
        + B[0][2] * (B[1][0] * B[2][1] - B[1][1] * B[2][0])
    )
    r = max(-1.0, min(1.0, detB / 2.0))
    return max(q + 2.0 * p * math.cos(math.acos(r) / 3.0), 0.0)


def make(surface: Surface, T_palm_object_initial: ArrayLike, **options: Any) -> SlipTracker:
    check_options("slip", options, OPTIONS)
    return SlipTracker(surface, T_palm_object_initial, **options)
