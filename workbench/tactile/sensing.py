"""Intrinsic contact sensing: the contact point on a fingertip from a 6-axis F/T reading.

Paper Eq 18 (after Liu et al. 2012; Bicchi, Salisbury and Brock 1993): a force/torque
sensor under a convex fingertip surface ``S(p) = 0`` (sensor frame) measures the contact
force ``F`` [N] and the moment ``M`` [N m] about the sensor origin. With a soft-finger
contact the only moment the contact can transmit is a torque ``m = sigma n`` about the
surface normal ``n`` at the contact ``p_c``::

    p_c x F + sigma n(p_c) = M,      S(p_c) = 0.                      (Eq 18)

Closed form for ellipsoid tips (a sphere is the special case). With the tip centre
``c``, ``u = p_c - c`` in the tip's principal axes, ``L = diag(radii)`` and ``u = L w``
(``|w| = 1``), the identity ``(L a) x (L b) = det(L) L^-1 (a x b)`` turns Eq 18 into the
unit-sphere problem ``w x F~ + k w = M~`` with ``F~ = L^-1 F``, ``M~ = L (M - c x F) /
det(L)`` and ``k = K / det(L)`` where ``m = K D u`` (``D = L^-2``, so ``n ~ D u``).
Writing ``beta = F~ . w`` and ``x = beta^2``, the constraint ``|w| = 1`` becomes

    f x^2 + (g^2 + b f - f^2) x - f g^2 = 0,

with ``f = |F~|^2``, ``g = F~ . M~`` and ``b = |M~|^2 - g^2 / f``: a quadratic with exactly
one non-negative root. The contact is compressive (the object pushes *into* the tip,
``F . n < 0``) exactly when ``beta < 0``, so ``beta = -sqrt(x)``, ``k = g / beta`` and
``w = (k M~ + F~ x M~ + beta F~) / (k^2 + f)``: one unique compressive solution, no
iteration. (When ``g = 0`` and the line of action misses the tip, as noise can make it,
``w`` is pushed back onto the tip and :attr:`ContactReading.moment_residual` says by how
much the reading is not explained.)

A force below ``force_threshold`` is "no contact": :func:`sense_contact` then returns a
:class:`ContactReading` with ``in_contact=False`` and ``point``/``normal``/``local_torque``
set to ``None``, never a point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = [
    "NANO17_FORCE_RESOLUTION",
    "NANO17_TORQUE_RESOLUTION",
    "PAPER_ACCURACY_M",
    "AccuracyStudy",
    "ContactReading",
    "EllipsoidTip",
    "SphereTip",
    "accuracy_study",
    "sense_contact",
    "synthesize_wrench",
]

# ATI Nano17, calibration SI-25-0.25 (ATI's published resolution figures).
NANO17_FORCE_RESOLUTION = 1.0 / 320.0  # [N]
NANO17_TORQUE_RESOLUTION = 1.0 / 64.0 * 1e-3  # [N m] (1/64 N mm)
PAPER_ACCURACY_M = 266e-6  # [m] the accuracy the paper quotes for [28] (Sec. IV-B)


def _cross(a: Array, b: Array) -> Array:
    """Row-wise cross product (broadcasting (N, 3) / (3,)); np.cross is slow for few rows."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _norm(a: Array) -> Array:
    """Row norms of (N, 3)."""
    return np.sqrt(np.einsum("ij,ij->i", a, a))


def _vec3(value: ArrayLike, name: str) -> Array:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    return a


def _rows3(value: ArrayLike, name: str) -> Array:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (N, 3), got {np.shape(value)}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
        raise ValueError(f"{name}: expected finite values, rows {bad.tolist()} hold NaN or inf")
    return a


def _rotation(value: ArrayLike | None, name: str) -> Array:
    if value is None:
        return np.eye(3)
    R = np.asarray(value, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise ValueError(f"{name}: expected a finite 3x3 rotation, got shape {R.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise ValueError(f"{name}: expected a rotation (R^T R = I, det = +1), got {R.tolist()}")
    return R


class _QuadricTip:
    """Geometry shared by the tips: ``S(p) = |L^-1 R^T (p - c)|^2 - 1`` (sensor frame)."""

    _arrays: tuple[Array, Array, Array]  # radii (3,), centre (3,), R_sensor_tip (3, 3)

    def surface_value(self, ps_sensor: ArrayLike) -> Array:
        """``S(p)`` for points (N, 3) or (3,) [m]: 0 on the tip, < 0 inside. Shape (N,)."""
        r, c, R = self._arrays
        w = ((_rows3(ps_sensor, "ps_sensor") - c) @ R) / r
        return np.einsum("ij,ij->i", w, w) - 1.0

    def normals(self, ps_sensor: ArrayLike) -> Array:
        """Unit outward normals (N, 3), sensor frame, at points (N, 3) [m] on the tip."""
        r, c, R = self._arrays
        g = ((_rows3(ps_sensor, "ps_sensor") - c) @ R) / r**2
        return (g / np.linalg.norm(g, axis=1, keepdims=True)) @ R.T

    def points_from_directions(self, ws: ArrayLike) -> Array:
        """Tip points (N, 3) [m], ``c + R L w`` for directions ``ws`` (N, 3) (normalized
        here) of the tip's unit-sphere parametrization, in the tip's principal axes."""
        r, c, R = self._arrays
        w = _rows3(ws, "ws")
        w = w / np.linalg.norm(w, axis=1, keepdims=True)
        return (w * r) @ R.T + c


def _tip_center(value: ArrayLike, owner: str) -> tuple[float, float, float]:
    c = _vec3(value, f"{owner}.center")
    return (float(c[0]), float(c[1]), float(c[2]))


@dataclass(frozen=True)
class SphereTip(_QuadricTip):
    """A spherical fingertip: radius [m], center (3,) [m] in the sensor frame."""

    radius: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _arrays: tuple[Array, Array, Array] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            rad = float(self.radius)
        except (TypeError, ValueError):
            raise ValueError(
                f"SphereTip.radius: expected a positive number [m], got {self.radius!r}"
            ) from None
        if not np.isfinite(rad) or rad <= 0:
            raise ValueError(
                f"SphereTip.radius: expected a positive finite radius [m], got {self.radius!r}"
            )
        c = _tip_center(self.center, "SphereTip")
        object.__setattr__(self, "radius", rad)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "_arrays", (np.full(3, rad), np.array(c), np.eye(3)))


@dataclass(frozen=True)
class EllipsoidTip(_QuadricTip):
    """An ellipsoidal fingertip in the sensor frame.

    radii: (3,) semi-axes [m] along the tip's principal axes.
    center: (3,) ellipsoid centre [m] in the sensor frame.
    R_sensor_tip: 3x3 rotation taking the principal axes into the sensor frame
    (default: identity, semi-axes along the sensor's x, y, z).
    """

    radii: tuple[float, float, float]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    R_sensor_tip: tuple[tuple[float, ...], ...] | None = field(default=None, kw_only=True)
    _arrays: tuple[Array, Array, Array] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        r = np.asarray(self.radii, dtype=np.float64)
        if r.shape != (3,) or not np.isfinite(r).all() or (r <= 0).any():
            raise ValueError(
                f"EllipsoidTip.radii: expected 3 positive finite semi-axes [m], got {self.radii!r}"
            )
        c = _tip_center(self.center, "EllipsoidTip")
        R = _rotation(self.R_sensor_tip, "EllipsoidTip.R_sensor_tip")
        object.__setattr__(self, "radii", tuple(float(v) for v in r))
        object.__setattr__(self, "center", c)
        if self.R_sensor_tip is not None:
            object.__setattr__(self, "R_sensor_tip", tuple(tuple(row) for row in R.tolist()))
        object.__setattr__(self, "_arrays", (r, np.array(c), R))


Tip = SphereTip | EllipsoidTip


@dataclass(frozen=True)
class ContactReading:
    """One fingertip's contact from an F/T reading, sensor frame (Eq 18).

    in_contact: False when |F| is below the threshold; then point, normal and
    local_torque are None.
    point: (3,) contact on the tip surface [m]. normal: (3,) unit outward tip normal there.
    local_torque: sigma [N m], the torque about the normal (m = sigma n).
    force: (3,) [N] and moment: (3,) [N m] about the sensor origin, as measured.
    moment_residual: |p x F + sigma n - M| [N m]; 0 for a consistent reading.
    """

    in_contact: bool
    force: Array
    moment: Array
    point: Array | None = None
    normal: Array | None = None
    local_torque: float | None = None
    moment_residual: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "force", _vec3(self.force, "ContactReading.force"))
        object.__setattr__(self, "moment", _vec3(self.moment, "ContactReading.moment"))
        if self.in_contact:
            if self.point is None or self.normal is None or self.local_torque is None:
                raise ValueError("ContactReading: in contact needs point, normal, local_torque")
            object.__setattr__(self, "point", _vec3(self.point, "ContactReading.point"))
            object.__setattr__(self, "normal", _vec3(self.normal, "ContactReading.normal"))
            object.__setattr__(self, "local_torque", float(self.local_torque))
        elif not (self.point is None and self.normal is None and self.local_torque is None):
            raise ValueError("ContactReading: no contact must have point/normal/local_torque None")


def _solve_batch(tip: Tip, Fs: Array, Ms: Array) -> tuple[Array, Array, Array, Array]:
    """Eq 18 for readings (N, 3): contact points, normals, sigmas, moment residuals."""
    r, c, R = tip._arrays
    det_L = float(np.prod(r))
    F_tip = Fs @ R  # R^T F as rows
    M_c = Ms - _cross(c, Fs)  # moment about the tip centre
    Ft = F_tip / r  # L^-1 F
    Mt = (M_c @ R) * r / det_L  # L M_c / det L
    f = np.einsum("ij,ij->i", Ft, Ft)
    g = np.einsum("ij,ij->i", Ft, Mt)
    b = np.maximum(np.einsum("ij,ij->i", Mt, Mt) - g * g / f, 0.0)
    # f x^2 + B x - C = 0, C >= 0: the non-negative root, without cancellation
    B = g * g + b * f - f * f
    C = f * g * g
    disc = np.sqrt(B * B + 4.0 * f * C)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(B <= 0, (disc - B) / (2.0 * f), 2.0 * C / (B + disc))
    x = np.where(np.isfinite(x), np.maximum(x, 0.0), 0.0)
    beta = -np.sqrt(x)
    k = np.divide(g, beta, out=np.zeros_like(g), where=beta < 0)
    w = (k[:, None] * Mt + _cross(Ft, Mt) + beta[:, None] * Ft) / (k * k + f)[:, None]
    w /= _norm(w)[:, None]  # |w| = 1 already unless g = 0 and a miss
    u_tip = w * r
    grad = w / r  # D u = L^-1 w
    grad_norm = _norm(grad)
    n_tip = grad / grad_norm[:, None]
    sigma = k * det_L * grad_norm  # m = K D u, K = k det L, sigma = K |D u|
    ps = u_tip @ R.T + c
    ns = n_tip @ R.T
    res = _norm(_cross(ps, Fs) + sigma[:, None] * ns - Ms)
    return ps, ns, sigma, res


def sense_contact(
    tip: Tip,
    force: ArrayLike,
    moment: ArrayLike,
    *,
    force_threshold: float = 0.05,
) -> ContactReading:
    """Contact point, normal and local torque from one F/T reading (Eq 18), sensor frame.

    tip: the fingertip (:class:`SphereTip` or :class:`EllipsoidTip`).
    force: (3,) [N], the force the object applies to the tip. moment: (3,) [N m] about
    the sensor origin. force_threshold: [N]; a smaller |F| is "no contact".
    Returns the unique compressive solution (F . n < 0); raises ValueError on NaN/inf
    or wrong shapes.
    """
    F = _vec3(force, "force")
    M = _vec3(moment, "moment")
    if not np.isfinite(force_threshold) or force_threshold < 0:
        raise ValueError(
            f"force_threshold: expected a finite value >= 0 [N], got {force_threshold}"
        )
    if float(np.sqrt(F @ F)) < force_threshold or not F.any():
        return ContactReading(in_contact=False, force=F, moment=M)
    ps, ns, sigma, res = _solve_batch(tip, F[None], M[None])
    return ContactReading(
        in_contact=True,
        force=F,
        moment=M,
        point=ps[0],
        normal=ns[0],
        local_torque=float(sigma[0]),
        moment_residual=float(res[0]),
    )


def synthesize_wrench(
    tip: Tip,
    p_contact: ArrayLike,
    force: ArrayLike,
    local_torque: float = 0.0,
    *,
    tol: float = 1e-9,
) -> tuple[Array, Array]:
    """The F/T reading (F (3,) [N], M (3,) [N m]) a contact would produce (Eq 18).

    p_contact: (3,) [m] on the tip (|S(p)| <= tol, else ValueError). force: (3,) [N]
    pushing into the tip (F . n <= 0, else ValueError). local_torque: sigma [N m].
    ``M = p x F + sigma n(p)``.
    """
    p = _vec3(p_contact, "p_contact")
    F = _vec3(force, "force")
    sigma = float(local_torque)
    if not np.isfinite(sigma):
        raise ValueError(f"local_torque: expected a finite value [N m], got {local_torque}")
    s = float(tip.surface_value(p)[0])
    if abs(s) > tol:
        raise ValueError(f"p_contact: expected a point on the tip (|S| <= {tol}), got S = {s:.3g}")
    n = tip.normals(p)[0]
    if float(F @ n) > 0:
        raise ValueError(
            f"force: expected a compressive force (F . n <= 0), got F . n = {F @ n:.3g}"
        )
    return F.copy(), np.cross(p, F) + sigma * n


# ----------------------------------------------------------------------------- accuracy


@dataclass(frozen=True)
class AccuracyStudy:
    """Contact localization error under F/T noise (see :func:`accuracy_study`). Errors [m]."""

    tip: Tip
    n_trials: int
    force_noise_std: float
    torque_noise_std: float
    median_error: float
    p95_error: float
    max_error: float
    errors: Array = field(repr=False)


def accuracy_study(
    tip: Tip,
    *,
    n_trials: int = 5000,
    force_range: tuple[float, float] = (0.5, 3.0),
    friction: float = 0.5,
    local_torque_std: float = 0.2e-3,
    force_noise_std: float = NANO17_FORCE_RESOLUTION,
    torque_noise_std: float = NANO17_TORQUE_RESOLUTION,
    seed: int = 0,
) -> AccuracyStudy:
    """Monte-Carlo contact localization error of :func:`sense_contact` under sensor noise.

    Contacts are drawn on the tip's exposed half (outward normal with a component along
    the sensor's +z, i.e. away from the sensor), forces of magnitude uniform in
    ``force_range`` [N] inside the friction cone of coefficient ``friction`` (pushing into
    the tip), local torques sigma ~ N(0, local_torque_std) [N m]. Gaussian noise of std
    ``force_noise_std`` [N] and ``torque_noise_std`` [N m] per axis is added to F and M
    (defaults: the Nano17 SI-25-0.25 resolution). Error: |p_est - p_true| [m].
    """
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n_trials, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    ps = tip.points_from_directions(w)
    ns = tip.normals(ps)
    flip = ns[:, 2] < 0  # keep the exposed half: reflect w through the tip's equator
    if flip.any():
        _, _, R = tip._arrays
        w_sensor = w @ R.T
        w_sensor[flip, 2] *= -1
        w = w_sensor @ R
        ps = tip.points_from_directions(w)
        ns = tip.normals(ps)
    # force inside the friction cone about -n
    t = rng.normal(size=(n_trials, 3))
    t -= np.einsum("ij,ij->i", t, ns)[:, None] * ns
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    tan = rng.uniform(0, friction, n_trials)
    d = -ns + tan[:, None] * t
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Fs = rng.uniform(*force_range, n_trials)[:, None] * d
    sig = rng.normal(0.0, local_torque_std, n_trials)
    Ms = np.cross(ps, Fs) + sig[:, None] * ns
    Fn = Fs + rng.normal(0.0, force_noise_std, Fs.shape)
    Mn = Ms + rng.normal(0.0, torque_noise_std, Ms.shape)
    p_est, _, _, _ = _solve_batch(tip, Fn, Mn)
    err = np.linalg.norm(p_est - ps, axis=1)
    return AccuracyStudy(
        tip=tip,
        n_trials=n_trials,
        force_noise_std=force_noise_std,
        torque_noise_std=torque_noise_std,
        median_error=float(np.median(err)),
        p95_error=float(np.percentile(err, 95)),
        max_error=float(err.max()),
        errors=err,
    )
