"""The result of every pose estimator, and the input checks they share.

All estimators take ``ps_object`` (N, 3), the contacts on the object model in the object frame,
and ``ps_palm`` (N, 3), the same contacts measured in the palm frame (Eq 17), and return a
:class:`PoseEstimate` whose ``T_palm_object`` maps object points into the palm frame (Eq 3):
``p_palm = R p_object + d``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import DegenerateContacts
from ..geometry import describe

Array = NDArray[np.float64]

#: Two contacts closer than this [m] are "duplicates" (a contact given twice).
DUPLICATE_TOL = 1e-9
#: Contacts whose spread across their principal line is below this fraction of their spread
#: along it (second/first singular value of the centred points) are "collinear".
COLLINEAR_RATIO = 1e-6


@dataclass(frozen=True)
class PoseEstimate:
    """One pose estimate from a set of contacts.

    Attributes:
        T_palm_object: (4, 4) estimated transform, object frame -> palm frame.
        fitting_error: RMS residual [m] over the contacts used, Eq 13:
            ``e = ||W - B M~||_F / sqrt(N)``. Not a localization error (that needs ground truth).
        correction: the paper's correction factor ``eps = ||R - R~||_F`` between the linear
            solution's 3x3 block and its nearest rotation (Fig. 5c/d); 0.0 for estimators that
            fit a rotation directly.
        iterations: refinement iterations run (Eq 12); 0 for closed-form estimators.
        ps_object, ps_palm: (N, 3) the contacts actually used (for ``paper`` with three
            contacts this includes the synthesized fourth point of Eq 14, as the last row).
        used: indices into the caller's contacts of the rows used (the synthesized point is -1).
        dropped: indices into the caller's contacts that the estimator rejected (robust).
        method: "paper", "rigid" or "robust".
    """

    T_palm_object: Array
    fitting_error: float
    correction: float
    iterations: int
    ps_object: Array
    ps_palm: Array
    used: tuple[int, ...]
    dropped: tuple[int, ...] = ()
    method: str = "rigid"
    residuals: Array = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        T = np.asarray(self.T_palm_object, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"T_palm_object must be 4x4, got {T.shape}")
        object.__setattr__(self, "T_palm_object", T)

    @classmethod
    def _construct(
        cls,
        T_palm_object: Array,
        fitting_error: float,
        correction: float,
        iterations: int,
        ps_object: Array,
        ps_palm: Array,
        used: tuple[int, ...],
        dropped: tuple[int, ...],
        method: str,
        residuals: Array,
    ) -> PoseEstimate:
        """Build from fields that are already valid (a float64 (4, 4) ``T_palm_object``), without
        the frozen dataclass's per-field ``object.__setattr__`` (about 1 us, half the cost of a
        small fit's wrapper): for the estimators' hot paths, like pydantic's
        ``model_construct``. Every field must be given."""
        obj = object.__new__(cls)
        obj.__dict__.update(
            T_palm_object=T_palm_object,
            fitting_error=fitting_error,
            correction=correction,
            iterations=iterations,
            ps_object=ps_object,
            ps_palm=ps_palm,
            used=used,
            dropped=dropped,
            method=method,
            residuals=residuals,
        )
        return obj

    @property
    def R(self) -> Array:
        return self.T_palm_object[:3, :3]

    @property
    def d(self) -> Array:
        return self.T_palm_object[:3, 3]


def _describe(a: np.ndarray) -> str:
    return describe(a)


def check_contacts(
    ps_object: ArrayLike, ps_palm: ArrayLike, *, min_points: int = 3
) -> tuple[Array, Array]:
    """Validate a pair of contact sets and return them as float64 (N, 3) arrays.

    Raises:
        DegenerateContacts: mismatched or wrong shapes, fewer than ``min_points`` contacts,
            NaN/inf, duplicate contacts (closer than ``DUPLICATE_TOL``), or collinear contacts
            (in either frame) — none of which fixes a pose. The message says what arrived.
    """
    P = np.asarray(ps_object, dtype=float)
    Q = np.asarray(ps_palm, dtype=float)
    if P.ndim != 2 or P.shape[-1] != 3 or Q.ndim != 2 or Q.shape[-1] != 3:
        raise DegenerateContacts(
            f"contacts must be (N, 3) arrays in both frames, got ps_object {P.shape} "
            f"and ps_palm {Q.shape}"
        )
    if P.shape != Q.shape:
        raise DegenerateContacts(
            f"ps_object and ps_palm must hold the same contacts, got {P.shape[0]} in the "
            f"object frame and {Q.shape[0]} in the palm frame"
        )
    n = P.shape[0]
    if n < min_points:
        raise DegenerateContacts(
            f"a pose needs at least {min_points} contacts (2 only fix a line), got {n}"
        )
    if not (np.isfinite(P).all() and np.isfinite(Q).all()):
        bad = sorted(set(np.nonzero(~np.isfinite(P).all(1) | ~np.isfinite(Q).all(1))[0]))
        raise DegenerateContacts(f"contacts must be finite, got NaN/inf in rows {bad}")
    for name, X in (("object", P), ("palm", Q)):
        diff = X[:, None, :] - X[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", diff, diff)
        iu = np.triu_indices(n, 1)
        close = d2[iu] < DUPLICATE_TOL**2
        if close.any():
            k = int(np.argmax(close))
            i, j = int(iu[0][k]), int(iu[1][k])
            raise DegenerateContacts(
                f"contacts {i} and {j} coincide in the {name} frame ({_describe(X[i])}): "
                "a duplicated contact adds no constraint"
            )
        ratio = _spread_ratio(X)
        if ratio <= COLLINEAR_RATIO:
            raise DegenerateContacts(
                f"contacts are collinear in the {name} frame (spread ratio "
                f"{ratio:.2e} <= {COLLINEAR_RATIO:g}); a line leaves the rotation about "
                f"it free. Got {_describe(X)}"
            )
    return P, Q


def _spread_ratio(X: Array) -> float:
    """How far (N, 3) points are from a line: ~ sigma_2 / sigma_1 of the centred points.

    Uses the invariants of the 3x3 scatter ``C`` (eigenvalues l1 >= l2 >= l3 = sigma^2):
    ``I2 / tr(C)^2`` lies within a factor 9 of ``l2 / l1``, so its square root tracks
    ``sigma_2 / sigma_1`` without an SVD. 0 for points on a line, ~0.5 for a round cloud.
    """
    Xc = X - X.mean(axis=0)
    C = Xc.T @ Xc
    tr = C[0, 0] + C[1, 1] + C[2, 2]
    if tr <= 0.0:
        return 0.0
    i2 = (
        C[0, 0] * C[1, 1]
        - C[0, 1] * C[1, 0]
        + C[0, 0] * C[2, 2]
        - C[0, 2] * C[2, 0]
        + C[1, 1] * C[2, 2]
        - C[1, 2] * C[2, 1]
    )
    return float(np.sqrt(max(i2, 0.0)) / tr)


def make_T(R: Array, d: Array) -> Array:
    T = np.empty((4, 4))
    T[:3, :3] = R
    T[:3, 3] = d
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T
