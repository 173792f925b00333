"""A robust rigid fit that finds and drops one contact that slipped or is wrong.

Objective: the weighted least-squares rigid fit of :mod:`workbench.tactile.rigid` over the
contacts that remain after at most one rejection. Test: fit all N >= 4 contacts; if the RMS
residual (Eq 13's form) exceeds ``threshold``, refit N times leaving one contact out and take the
left-out contact ``k`` whose removal leaves the smallest RMS residual. It is rejected when that
residual is within ``threshold`` while contact ``k`` itself lies farther than ``threshold`` from
the leave-one-out fit -- the rest agree on a rigid motion and ``k`` does not. With four contacts
the remaining three still discriminate: three contacts fit exactly only if their triangle has
the same side lengths in both frames, which a slipped contact breaks.

A left-out contact is only considered when the others are well spread (not close to a line,
``MIN_SUBSET_SPREAD``): three nearly collinear contacts fit exactly under a pose flipped about
their line, and would wrongly outvote a good fourth.

With three contacts nothing can be rejected (two do not fix a pose), so the result is the
plain rigid fit.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from ..errors import DegenerateContacts
from .estimate import PoseEstimate, _spread_ratio
from .rigid import solve_rigid

#: Default residual [m] above which a contact counts as slipped or wrong.
DEFAULT_THRESHOLD = 0.002
#: A leave-one-out subset whose spread ratio (~ sigma_2 / sigma_1, see
#: :func:`workbench.tactile.estimate._spread_ratio`) is below this fraction of the full set's
#: is too close to a line to be trusted: its exact fit can flip the pose about that line.
MIN_SUBSET_SPREAD = 0.25


def solve_robust(
    ps_object: ArrayLike,
    ps_palm: ArrayLike,
    *,
    weights: ArrayLike | None = None,
    threshold: float = DEFAULT_THRESHOLD,
) -> PoseEstimate:
    """Rigid fit that detects and drops one outlying contact (slip or a bad reading).

    Args:
        ps_object: (N, 3) object-frame contacts [m].
        ps_palm: (N, 3) palm-frame contacts [m].
        weights: (N,) optional non-negative weights.
        threshold: residual [m] beyond which a contact is an outlier (> 0).

    Returns:
        :class:`PoseEstimate` with ``method="robust"``; ``dropped`` holds the index of the
        rejected contact (empty when none), ``used`` the indices fitted, and ``residuals`` the
        distance of *every* input contact (the dropped one included) from the returned pose.

    Raises:
        DegenerateContacts: as :func:`solve_rigid` for the full set.
    """
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a positive length in metres, got {threshold}")
    full = solve_rigid(ps_object, ps_palm, weights=weights)
    P, Q = full.ps_object, full.ps_palm
    n = len(P)
    w = None if weights is None else np.asarray(weights, dtype=float)
    if n < 4 or full.fitting_error <= threshold:
        return replace(full, method="robust")
    best: tuple[float, int, PoseEstimate] | None = None
    full_spread = _spread_ratio(P)
    for k in range(n):
        keep = [i for i in range(n) if i != k]
        if _spread_ratio(P[keep]) < MIN_SUBSET_SPREAD * full_spread:
            continue  # the others nearly fix only a line: they cannot outvote k
        try:
            fit = solve_rigid(P[keep], Q[keep], weights=None if w is None else w[keep])
        except DegenerateContacts:
            continue  # the others are collinear: k cannot be the one to drop
        if best is None or fit.fitting_error < best[0]:
            best = (fit.fitting_error, k, fit)
    if best is None:
        return replace(full, method="robust")
    rest_error, k, fit = best
    T = fit.T_palm_object
    miss = float(np.linalg.norm(T[:3, :3] @ P[k] + T[:3, 3] - Q[k]))
    if rest_error <= threshold < miss:
        used = tuple(i for i in range(n) if i != k)
        return _as_robust(fit, P, Q, used=used, dropped=(k,))
    return replace(full, method="robust")


def _as_robust(
    fit: PoseEstimate,
    P: np.ndarray,
    Q: np.ndarray,
    *,
    used: tuple[int, ...],
    dropped: tuple[int, ...],
) -> PoseEstimate:
    T = fit.T_palm_object
    r = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1)
    return PoseEstimate(
        T_palm_object=T,
        fitting_error=float(np.sqrt(np.mean(r[list(used)] ** 2))),
        correction=0.0,
        iterations=0,
        ps_object=P[list(used)],
        ps_palm=Q[list(used)],
        used=used,
        dropped=dropped,
        method="robust",
        residuals=r,
    )
