"""Touch and vision together: the ``fused`` estimate (pure numpy; no cv2, no rendering).

Touch (the tracker, Eq 5-14) is available at every tactile sample and is unaffected by
occlusion, but it integrates: each update starts from the previous pose (Fig. 2), so slip and
contact noise accumulate into a drift that touch alone cannot see. Vision (ArUco) is absolute,
but noisy (the paper: 4-5 deg mean error) and lost whenever fingers hide the marker. Bimbo et al.
(2013) corrected vision with touch; here touch carries the pose and vision, whenever it is
trusted, slowly pulls out the drift.

The model: the fused pose is touch's pose with a correction in the object frame,

    T_fused(t) = T_touch(t) @ C(t),    C = make_T(R_c, d_c)

(a right correction rotates about the object's own origin, so correcting orientation does not
move the object in the palm). The correction's error is tracked as two scalar variances, one
for rotation ``P_r`` [rad^2] and one for translation ``P_t`` [m^2] (isotropic per axis):

- prediction: the touch error is a random walk, so between events ``P += q * dt`` with
  ``q_r = touch_drift_deg^2 / s`` and ``q_t = touch_drift_m^2 / s`` (how fast touch is expected to
  drift; more when the tracker is underdetermined, when it cannot follow the object at all);
  and it grows with touch's own motion, as odometry does: slip, and rolling that the tracker's
  model gets wrong, put an error into touch in proportion to how far it turns and moves the
  object, the same way along one motion (systematic, not a random walk). So at every touch
  update the standard deviation grows by ``touch_slip_fraction`` of the touch motion:
  ``sqrt(P_r) += f * |angle(R_prev^T R_new)|`` and ``sqrt(P_t) += f * |d_new - d_prev|``,
  about the turn's own axis and along the move's own direction (object frame; the variances
  then become 3x3): contacts that creep or slip while the object turns about ``u`` corrupt the
  turn about ``u``, not the tilts the contacts' faces pin (``touch_slip_along_motion``; False:
  about every axis). On ``physics_box_lowfriction`` this keeps touch's word on the tilt vision
  gets 2.6 deg wrong at the +25 deg hold: fused 2.04 -> 1.20 deg max;
- update with a trusted vision pose ``T_v``: the innovation ``D = inv(T_touch C) T_v`` as a
  rotation vector ``w`` and a translation ``e`` (object frame); the weight of vision is the
  scalar Kalman gain ``K = P / (P + R)`` with ``R`` the vision variance (``vision_sigma_deg``,
  ``vision_sigma_m``, inflated by ``(ambiguity_ref / ratio)^2`` when the two IPPE solutions were
  close, i.e. the out-of-plane rotation is poorly determined, and by
  ``(sin frontal_ref / sin view_angle)^2`` when the marker is seen nearly head-on: the
  foreshortening a tilt causes changes with the sine of the viewing angle, so the tilt error of
  a head-on marker grows as ``1 / sin`` (measured on the shipped cylinder scene: 0.2 deg at a
  21 deg view, 6.6 deg at 0.6 deg, the 34x that ``1 / sin`` predicts); then
  ``C <- C @ make_T(exp(K_r w), K_t e)`` and ``P <- (1 - K) P``. An innovation beyond
  ``gate_sigma`` standard deviations (``sqrt(P + R)``) is rejected as a vision outlier.

So right after a long occlusion (P large) vision corrects touch quickly, and while the marker
is in view the fused estimate averages vision over a time constant of roughly
``sqrt(R / q)`` seconds, never following its frame-to-frame noise. The initial pose is known
(A5), so ``P`` starts at ``initial_sigma^2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .geometry import check_transform, inv_T, make_T, rotation_angle

Array = NDArray[np.float64]

__all__ = ["FusedEstimator", "FusionParams", "FusionUpdate"]


def _log_R(R: Array) -> Array:
    """Rotation vector (3,) [rad] of a rotation matrix (robust near 0; fine up to ~pi)."""
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = 0.5 * np.linalg.norm(w)
    c = 0.5 * (np.trace(R) - 1.0)
    angle = math.atan2(s, c)
    if s < 1e-12:
        return 0.5 * w
    return w * (angle / (2.0 * s))


def _exp_R(w: Array) -> Array:
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * (K @ K)


@dataclass(frozen=True)
class FusionParams:
    """Noise model of the fusion (see the module docstring).

    touch_drift_deg, touch_drift_m: random-walk growth of the touch error per sqrt(second)
    [deg/sqrt(s), m/sqrt(s)] while the tracker is ok; ``underdetermined_factor`` multiplies the
    growth rate (the variance rate) while it is not. vision_sigma_deg, vision_sigma_m: one
    vision pose's standard error [deg, m]. ambiguity_ref: IPPE error ratio below which the
    vision rotation variance is inflated by ``(ambiguity_ref / ratio)^2``. gate_sigma: innovation
    gate [standard deviations]. initial_sigma_deg, initial_sigma_m: uncertainty of the known
    initial pose. touch_slip_fraction: growth of touch's error standard deviation per unit of its
    own motion (rotation angle, translation) [1]; 0 turns the motion term off. frontal_ref_deg:
    viewing angle (marker normal to line of sight) below which the vision rotation variance is
    inflated by ``(sin frontal_ref / sin max(angle, frontal_min_deg))^2`` [deg]; 0 turns it off.
    touch_slip_along_motion: the motion term grows the variance about touch's turn axis and
    along its move only (3x3 variances), not about every axis; False: isotropic.
    """

    touch_drift_deg: float = 0.5
    touch_drift_m: float = 0.0005
    touch_slip_fraction: float = 0.1
    frontal_ref_deg: float = 20.0
    frontal_min_deg: float = 0.5
    underdetermined_factor: float = 25.0
    vision_sigma_deg: float = 4.0
    vision_sigma_m: float = 0.005
    ambiguity_ref: float = 3.0
    gate_sigma: float = 3.0
    initial_sigma_deg: float = 0.5
    initial_sigma_m: float = 0.0005
    touch_slip_along_motion: bool = True

    def __post_init__(self) -> None:
        for name in (
            "touch_drift_deg",
            "touch_drift_m",
            "vision_sigma_deg",
            "vision_sigma_m",
            "gate_sigma",
            "underdetermined_factor",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FusionParams.{name} must be a positive number, got {v!r}")
        for name in (
            "initial_sigma_deg",
            "initial_sigma_m",
            "ambiguity_ref",
            "touch_slip_fraction",
            "frontal_ref_deg",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"FusionParams.{name} must be >= 0, got {v!r}")


@dataclass(frozen=True)
class FusionUpdate:
    """Result of folding one vision pose in: whether it was used, the gains and innovation."""

    t: float
    accepted: bool
    gain_rotation: float
    gain_translation: float
    innovation_deg: float
    innovation_m: float


class FusedEstimator:
    """Touch pose corrected by trusted vision poses (the ``fused`` source).

    Feed events in time order: :meth:`touch` at every tactile update (its pose and whether the
    tracker was ok), :meth:`vision` for every trusted vision pose. :attr:`T_palm_object` is the
    fused pose (4, 4) after the latest event.
    """

    def __init__(self, T_palm_object_initial: ArrayLike, *, params: FusionParams | None = None):
        self.params = params or FusionParams()
        p = self.params
        self._T_touch = check_transform(T_palm_object_initial, name="T_palm_object_initial")
        self._C = np.eye(4)
        self._P_r = math.radians(p.initial_sigma_deg) ** 2
        self._P_t = p.initial_sigma_m**2
        self._q_r = math.radians(p.touch_drift_deg) ** 2
        self._q_t = p.touch_drift_m**2
        self._R_r = math.radians(p.vision_sigma_deg) ** 2
        self._R_t = p.vision_sigma_m**2
        self._t: float | None = None
        self._touch_ok = True
        # Covariance mode (once touch gives its own covariance): 3x3 object-frame variances of
        # the correction's rotation and translation instead of the isotropic scalars.
        self._M_r: Array | None = None
        self._M_t: Array | None = None
        self._cov_prev: tuple[Array, Array] | None = None
        self.rejected = 0
        self.accepted = 0

    @property
    def T_palm_object(self) -> Array:
        """The fused pose (4, 4): touch's pose with the vision correction applied."""
        return self._T_touch @ self._C

    @property
    def sigma_deg(self) -> float:
        """Current rotation standard deviation of the correction [deg] (RMS over the axes)."""
        if self._M_r is not None:
            return math.degrees(math.sqrt(float(np.trace(self._M_r)) / 3.0))
        return math.degrees(math.sqrt(self._P_r))

    @property
    def rotation_covariance(self) -> Array:
        """(3, 3) rotation covariance of the correction in the object frame [rad^2]."""
        return self._M_r.copy() if self._M_r is not None else self._P_r * np.eye(3)

    def _grow(self, dP_r: float, dP_t: float) -> None:
        if self._M_r is not None and self._M_t is not None:
            self._M_r += dP_r * np.eye(3)
            self._M_t += dP_t * np.eye(3)
        else:
            self._P_r += dP_r
            self._P_t += dP_t

    def _predict(self, t: float) -> None:
        if self._t is not None and t > self._t:
            dt = t - self._t
            f = 1.0 if self._touch_ok else self.params.underdetermined_factor
            self._grow(f * self._q_r * dt, f * self._q_t * dt)
        if self._t is None or t > self._t:
            self._t = t

    def _touch_covariance(self, T_palm_object_touch: ArrayLike, covariance: ArrayLike) -> None:
        """Weigh touch by its own covariance: what the estimator says it lost, direction by
        direction, the correction (which vision estimated against touch) loses too.

        The (6, 6) covariance (palm-frame rotation vector, then translation) is turned into
        the object frame (``R^T S R``, the frame the correction lives in) and its growth since
        the last touch update (the positive part: an estimator growing sure again does not
        make an earlier correction surer) is added to the correction's 3x3 variances. Along a
        direction touch cannot observe (the axis of a cylinder the tips slide round) the
        variance then grows with touch's and vision's word wins there at the next frame.
        The isotropic drift model keeps running beside it, as a floor."""
        S = np.asarray(covariance, dtype=float).reshape(6, 6)
        R = np.asarray(T_palm_object_touch, dtype=float)[:3, :3]
        S_r = R.T @ S[:3, :3] @ R
        S_t = R.T @ S[3:, 3:] @ R
        if self._M_r is None:
            self._M_r = self._P_r * np.eye(3)
            self._M_t = self._P_t * np.eye(3)
        assert self._M_t is not None
        if self._cov_prev is not None:
            self._M_r += _psd_part(S_r - self._cov_prev[0])
            self._M_t += _psd_part(S_t - self._cov_prev[1])
        self._cov_prev = (S_r, S_t)

    def _grow_along_motion(self, T_new: Array, s_r: float, s_t: float) -> None:
        """Grow the correction's standard deviation by ``s_r`` about touch's turn axis and by
        ``s_t`` along its move (object frame), not about every axis: contacts that slip or
        creep while the object turns about ``u`` put their error into the turn about ``u``
        (and the move), while the directions the contacts' surfaces pin (a face's tilt) keep
        their certainty. Switches the correction to 3x3 variances."""
        if self._M_r is None or self._M_t is None:
            self._M_r = self._P_r * np.eye(3)
            self._M_t = self._P_t * np.eye(3)
        R_old = self._T_touch[:3, :3]
        for M, v, s in (
            (self._M_r, _log_R(R_old.T @ T_new[:3, :3]), s_r),
            (self._M_t, T_new[:3, :3].T @ (T_new[:3, 3] - self._T_touch[:3, 3]), s_t),
        ):
            n = float(np.linalg.norm(v))
            if n <= 0.0 or s <= 0.0:
                continue
            u = v / n
            p = max(float(u @ M @ u), 0.0)
            M += ((math.sqrt(p) + s) ** 2 - p) * np.outer(u, u)

    def touch(
        self,
        t: float,
        T_palm_object_touch: ArrayLike,
        *,
        ok: bool = True,
        covariance: ArrayLike | None = None,
    ) -> Array:
        """Take touch's pose at ``t`` [s] (``ok``: the tracker was determined); return fused.

        ``covariance``: the touch estimator's own (6, 6) pose covariance, when it gives one
        (:data:`workbench.tactile.protocol.COVARIANCE_CONVENTION`); see :meth:`_touch_covariance`.
        """
        self._predict(t)
        if covariance is not None:
            self._touch_covariance(T_palm_object_touch, covariance)
        T_new = np.asarray(T_palm_object_touch, dtype=float)
        f = self.params.touch_slip_fraction
        if f > 0.0:
            turn = float(rotation_angle(self._T_touch[:3, :3].T @ T_new[:3, :3]))
            move = float(np.linalg.norm(T_new[:3, 3] - self._T_touch[:3, 3]))
            if self.params.touch_slip_along_motion and (turn > 0.0 or move > 0.0):
                self._grow_along_motion(T_new, f * turn, f * move)
            elif self._M_r is not None:
                p_r = float(np.trace(self._M_r)) / 3.0
                p_t = float(np.trace(self._M_t)) / 3.0  # type: ignore[arg-type]
                self._grow(
                    (math.sqrt(p_r) + f * turn) ** 2 - p_r, (math.sqrt(p_t) + f * move) ** 2 - p_t
                )
            else:
                self._P_r = (math.sqrt(self._P_r) + f * turn) ** 2
                self._P_t = (math.sqrt(self._P_t) + f * move) ** 2
        self._T_touch = T_new
        self._touch_ok = bool(ok)
        return self.T_palm_object

    def vision(
        self,
        t: float,
        T_palm_object_vision: ArrayLike,
        *,
        ambiguity_ratio: float = math.inf,
        view_angle_deg: float = math.nan,
    ) -> FusionUpdate:
        """Fold a trusted vision pose taken at ``t`` [s] into the correction (``ambiguity_ratio``
        and ``view_angle_deg`` [deg] from the vision estimate, when known)."""
        self._predict(t)
        p = self.params
        T_v = np.asarray(T_palm_object_vision, dtype=float)
        D = inv_T(self._T_touch @ self._C) @ T_v
        w = _log_R(D[:3, :3])
        e = D[:3, 3]
        R_r = self._R_r
        if math.isfinite(ambiguity_ratio) and ambiguity_ratio > 0 and p.ambiguity_ref > 0:
            R_r *= max(1.0, (p.ambiguity_ref / ambiguity_ratio) ** 2)
        if math.isfinite(view_angle_deg) and view_angle_deg < p.frontal_ref_deg:
            a = math.radians(max(view_angle_deg, p.frontal_min_deg))
            R_r *= (math.sin(math.radians(p.frontal_ref_deg)) / math.sin(a)) ** 2
        if self._M_r is not None:
            return self._vision_matrix(t, w, e, R_r)
        # Per-axis variances: the gate compares the innovation norm (3 axes) with sqrt(3) sigma.
        ang = float(np.linalg.norm(w))
        dist = float(np.linalg.norm(e))
        gate_r = p.gate_sigma * math.sqrt(3.0 * (self._P_r + R_r))
        gate_t = p.gate_sigma * math.sqrt(3.0 * (self._P_t + self._R_t))
        if ang > gate_r or dist > gate_t:
            self.rejected += 1
            return FusionUpdate(t, False, 0.0, 0.0, math.degrees(ang), dist)
        K_r = self._P_r / (self._P_r + R_r)
        K_t = self._P_t / (self._P_t + self._R_t)
        self._C = self._C @ make_T(_exp_R(K_r * w), K_t * e)
        self._P_r *= 1.0 - K_r
        self._P_t *= 1.0 - K_t
        self.accepted += 1
        return FusionUpdate(t, True, K_r, K_t, math.degrees(ang), dist)

    def _vision_matrix(self, t: float, w: Array, e: Array, R_r: float) -> FusionUpdate:
        """The vision update in covariance mode: 3x3 Kalman gains per block, Mahalanobis gate
        (the scalar gate's ``|x| > g sqrt(3 (P + R))`` becomes ``x^T S^-1 x > 3 g^2``)."""
        assert self._M_r is not None and self._M_t is not None
        p = self.params
        S_r = self._M_r + R_r * np.eye(3)
        S_t = self._M_t + self._R_t * np.eye(3)
        ang = float(np.linalg.norm(w))
        dist = float(np.linalg.norm(e))
        g2 = 3.0 * p.gate_sigma**2
        if float(w @ np.linalg.solve(S_r, w)) > g2 or float(e @ np.linalg.solve(S_t, e)) > g2:
            self.rejected += 1
            return FusionUpdate(t, False, 0.0, 0.0, math.degrees(ang), dist)
        K_r = self._M_r @ np.linalg.inv(S_r)
        K_t = self._M_t @ np.linalg.inv(S_t)
        self._C = self._C @ make_T(_exp_R(K_r @ w), K_t @ e)
        I3 = np.eye(3)
        self._M_r = (I3 - K_r) @ self._M_r
        self._M_r = 0.5 * (self._M_r + self._M_r.T)
        self._M_t = (I3 - K_t) @ self._M_t
        self._M_t = 0.5 * (self._M_t + self._M_t.T)
        self.accepted += 1
        # the gain reported is the largest along any axis (how far vision's word was taken)
        k_r = float(np.max(np.linalg.eigvals(K_r).real))
        k_t = float(np.max(np.linalg.eigvals(K_t).real))
        return FusionUpdate(t, True, k_r, k_t, math.degrees(ang), dist)

    def vision_candidates(
        self,
        t: float,
        Ts_palm_object_candidates: ArrayLike,
        *,
        view_angle_deg: float = math.nan,
        margin_deg: float = 5.0,
    ) -> tuple[FusionUpdate, int | None]:
        """An *ambiguous* vision frame (two near-equally good IPPE poses (n, 4, 4)): take the
        candidate consistent with touch, i.e. nearest (geodesic angle) the fused pose, when it
        is nearer than the other by more than ``margin_deg`` [deg], and fold it in as
        :meth:`vision` does (same gate). Returns the update and the index taken (None: none,
        the update then not accepted)."""
        Ts = np.asarray(Ts_palm_object_candidates, dtype=float).reshape(-1, 4, 4)
        Ts = Ts[np.all(np.isfinite(Ts.reshape(len(Ts), -1)), axis=1)]
        R_f = self.T_palm_object[:3, :3]
        d = [math.degrees(float(rotation_angle(R_f.T @ T[:3, :3]))) for T in Ts]
        if not d:
            return FusionUpdate(t, False, 0.0, 0.0, math.nan, math.nan), None
        k = int(np.argmin(d))
        if len(d) > 1 and sorted(d)[1] - d[k] <= margin_deg:
            self._predict(t)
            return FusionUpdate(t, False, 0.0, 0.0, d[k], math.nan), None
        # the candidates' errors were near-equal: weigh it as a maximally ambiguous view
        # (ratio 1: the rotation variance inflated by ambiguity_ref^2)
        up = self.vision(t, Ts[k], ambiguity_ratio=1.0, view_angle_deg=view_angle_deg)
        return up, (k if up.accepted else None)


def _psd_part(A: Array) -> Array:
    """The positive semi-definite part of a symmetric matrix (negative eigenvalues dropped)."""
    A = 0.5 * (A + A.T)
    lam, V = np.linalg.eigh(A)
    lam = np.clip(lam, 0.0, None)
    return (V * lam) @ V.T
