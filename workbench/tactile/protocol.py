"""One protocol for every tactile estimator: a sample in, a :class:`SourceUpdate` out.

An *estimator* follows the object pose from the tactile stream. It is built by a factory
registered under a name (:mod:`workbench.tactile.registry`)::

    est = factory(surface, T_palm_object_initial, **options)
    u = est.update(sample)          # one TactileSample -> SourceUpdate

and the pipeline (:func:`workbench.pipeline.run_episode`) knows estimators only through this
protocol: it calls ``update`` on every tactile sample, in time order, and stores what comes back
as the source ``tactile_<name>``.

Statuses (:data:`STATUSES`):

- ``"ok"``: a pose estimate the estimator stands by (``covariance`` says how well, when given);
- ``"uncertain"``: a pose is given, but the estimator judges it not determined by the contacts
  (e.g. a filter whose spread exceeds its bound); the pipeline does not count it as a pose;
- ``"underdetermined"``: too few or degenerate contacts (fewer than three, collinear): the
  estimator holds its prior pose and says so, never a guess;
- ``"lost"``: the estimator gave up (e.g. every particle's likelihood vanished) until reset.

Only ``"ok"`` poses reach tracks, estimates.csv and the metrics; the others are reported as
their status. ``T_palm_object`` is the pose the estimator holds after the update (its prior,
unchanged, when not ``"ok"``; None only when it holds none), so a consumer such as fusion can
keep following it.

Covariance convention (:data:`COVARIANCE_CONVENTION`): a (6, 6) matrix of the pose error
``T_true = make_T(exp([w]) R, d + v)``, ordered ``(w, v)``: ``w`` the rotation as a rotation
vector in the palm frame [rad] (a left perturbation), then ``v`` the translation in the palm
frame [m]. Units rad^2, rad m, m^2. None when the estimator does not estimate it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from .estimate import Array

if TYPE_CHECKING:
    from ..episode import TactileSample

__all__ = [
    "COVARIANCE_CONVENTION",
    "POSE_STATUSES",
    "STATUSES",
    "Estimator",
    "EstimatorFactory",
    "SourceUpdate",
]

STATUSES: tuple[str, ...] = ("ok", "uncertain", "underdetermined", "lost")
#: Statuses under which ``T_palm_object`` is a pose the estimator stands by.
POSE_STATUSES: tuple[str, ...] = ("ok",)
COVARIANCE_CONVENTION = (
    "6x6 over (w, v): w rotation vector of the pose error in the palm frame [rad] "
    "(T_true = exp([w]) T_est rotation, left perturbation), v translation error in the palm "
    "frame [m]"
)


@dataclass(frozen=True)
class SourceUpdate:
    """What one estimator update produced (see the module docstring).

    Attributes:
        t: sample time [s].
        T_palm_object: (4, 4) the pose held after the update (the prior when not ``"ok"``), or
            None when the estimator holds none.
        status: one of :data:`STATUSES`.
        covariance: (6, 6) pose error covariance (:data:`COVARIANCE_CONVENTION`) or None.
        latency_s: wall time of the update [s].
        fitting_error: RMS residual of the contacts against the model at the new pose [m]
            (Eq 13 for the fits); NaN when not defined.
        correction: the paper's correction factor eps (Fig. 5c/d); NaN when not defined.
        fingers: fingers whose contacts were used, in order.
        ps_object: (N, 3) their object-frame contacts [m] (anchored, projected or as the
            estimator matched them).
        dropped_fingers: fingers rejected in this update (outliers, slipping contacts).
        message: why the status is not ``"ok"``, when it is not.
        extras: per-update extras of that estimator (scalars become per-sample track columns):
            e.g. ``particles``, ``n_eff`` (particle filter), ``slipping`` fingers (slip tracker).
    """

    t: float
    T_palm_object: Array | None
    status: str
    covariance: Array | None = None
    latency_s: float = 0.0
    fitting_error: float = float("nan")
    correction: float = float("nan")
    fingers: tuple[str, ...] = ()
    ps_object: Array = field(default_factory=lambda: np.zeros((0, 3)))
    dropped_fingers: tuple[str, ...] = ()
    message: str = ""
    extras: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")
        if self.T_palm_object is not None:
            T = np.asarray(self.T_palm_object, dtype=float)
            if T.shape != (4, 4):
                raise ValueError(f"T_palm_object must be 4x4 or None, got {T.shape}")
            object.__setattr__(self, "T_palm_object", T)
        if self.covariance is not None:
            C = np.asarray(self.covariance, dtype=float)
            if C.shape != (6, 6):
                raise ValueError(f"covariance must be 6x6 or None, got {C.shape}")
            object.__setattr__(self, "covariance", C)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @classmethod
    def _construct(cls, **fields: Any) -> SourceUpdate:
        """Build from valid fields, every one given, without validation (hot paths)."""
        obj = object.__new__(cls)
        obj.__dict__.update(fields)
        return obj


@runtime_checkable
class Estimator(Protocol):
    """A tactile pose estimator: ``update(sample) -> SourceUpdate``, samples in time order."""

    def update(self, sample: TactileSample) -> SourceUpdate: ...


#: ``factory(surface, T_palm_object_initial, **options) -> Estimator``.
EstimatorFactory = Callable[..., Estimator]


def check_options(name: str, options: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    """Raise one ValueError naming the estimator when ``options`` holds a key not in ``allowed``."""
    bad = sorted(set(options) - set(allowed))
    if bad:
        raise ValueError(f"estimator {name!r} takes options {sorted(allowed)}, got unknown {bad}")


def as_pose(T: ArrayLike) -> Array:
    return np.asarray(T, dtype=float).reshape(4, 4)
