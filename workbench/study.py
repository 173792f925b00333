"""The noise study of the paper's Section IV (Fig. 3), and the same study for the workbench.

What the paper says: contact points are generated in both frames; two noises are added, "(1)
sensor measurement errors and (2) inaccuracies in the estimation of contact points relative to
the object frame" (Eq 15, Eq 16), "simulated through iterative updates, incorporating random
noise v_sensor based on the step size Delta(V_sensor)", the object-frame noise "propagated
through projection". Ten 20 s trajectories per noise level, levels up to 10 %; the result
(Fig. 3) reaches about 6 deg and 0.2 cm at 10 %, robust up to about 8 %.

"Noise %" is not defined further. Two readings are implemented (``reading``):

``"step"`` (the default; the one that reproduces Fig. 3): a reading's noise is ``p`` percent
    of its *step size* since the previous update (Eq 15: ``V^ = V + Delta(V) v``, ``v ~ N(0, I)``
    per axis), and, as the paper's loop re-estimates every object-frame contact at every update
    from the previous one ("iterative updates", Fig. 4a), the object-frame contacts carry their
    errors from update to update (Eq 16 with ``Delta`` = the contact's step): a random walk on
    the object surface, ``c^_k = closest(c^_{k-1} + p Delta_k u_k)``. The errors then grow
    smoothly with ``p``, with the paper's magnitude at 10 %, and a better solver alone barely
    helps: the error is the drift of the carried contacts.
``"size"``: the noise is ``p`` percent of the object's characteristic size (a cylinder's
    diameter), fresh at every update, on both the palm and the object-frame contacts. At 1-2 %
    the paper's affine solve already errs by degrees (its B matrix is ill-conditioned for four
    fingertips on one side of a cylinder) and it breaks down long before 10 %: far from Fig. 3.

Rows of the study (``DIR/sweep.csv``, one per estimator and level):

- ``paper``: the paper's method: :func:`workbench.tactile.solve_paper` (Eq 5-14) on the
  object-frame contacts the paper's loop re-estimates at every update (above).
- ``rigid`` and ``robust``: the workbench's :class:`workbench.tactile.Tracker` in its default
  ``"anchored"`` mode with that solver: an object-frame contact is obtained once, when the
  finger touches down (projection at the prior pose, with the Eq 16 noise of that projection),
  and then stays anchored to the object (A2), moved only by measured rolling (none in this
  contact-level simulation). Anchors that do not drift are what beats the paper's error; the
  ablation file ``DIR/sweep_ablation.csv`` has every solver under both loops, which shows that
  the solver alone does not.

Simulation (contact level, no hand kinematics, for speed; documented choice): the scene's
contacts (object frame, fixed: A2), the scene's ``[motion]`` of kind ``"random"`` drawn with
seeds ``seed + j`` for trajectory ``j``, sampled at the motion's ``tactile_rate``. Errors: the
geodesic rotation angle [deg] and the position error [cm] of every sample of every
trajectory; ``mean`` and the 95 % range (2.5th and 97.5th percentiles, ``lo``/``hi``).

The work is vectorized over trajectories and samples: the estimators run in batches
(:func:`paper_batch`, :func:`robust_batch`, ``solve_rigid_batch``) that reproduce the single-
problem functions (tests compare them, and the batched tracker with the real
:class:`~workbench.tactile.Tracker`, sample by sample).
"""

from __future__ import annotations

import csv
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .errors import SceneError

if TYPE_CHECKING:
    from .scene import Scene
    from .tactile.surfaces import Surface

Array = NDArray[np.float64]

__all__ = [
    "CSV_COLUMNS",
    "READINGS",
    "SweepRow",
    "StudyTrial",
    "bench_sweep",
    "paper_batch",
    "plot_sweep",
    "robust_batch",
    "run_sweep",
    "simulate_trial",
    "estimate_trial",
    "write_sweep_csv",
]

CSV_COLUMNS = (
    "estimator",
    "noise_percent",
    "rot_err_mean_deg",
    "rot_err_lo_deg",
    "rot_err_hi_deg",
    "trans_err_mean_cm",
    "trans_err_lo_cm",
    "trans_err_hi_cm",
)
READINGS = ("step", "size")
LOOPS = ("paper", "tracker")

READING_TEXT = {
    "step": "noise % = percent of each reading's step size; object-frame errors carried "
    "from update to update (Eq 15/16 as iterative updates)",
    "size": "noise % = percent of the object's size (diameter), fresh at every update",
}

#: Which loop each row of sweep.csv uses: the paper's method for "paper", the workbench's
#: anchored tracker for the others.
MAIN_ROWS = {"paper": "paper", "rigid": "tracker", "robust": "tracker"}


@dataclass(frozen=True)
class SweepRow:
    """One line of sweep.csv (see :data:`CSV_COLUMNS`); errors in degrees and centimetres."""

    estimator: str
    noise_percent: float
    rot_err_mean_deg: float
    rot_err_lo_deg: float
    rot_err_hi_deg: float
    trans_err_mean_cm: float
    trans_err_lo_cm: float
    trans_err_hi_cm: float

    def as_list(self) -> list[Any]:
        return [getattr(self, c) for c in CSV_COLUMNS]


@dataclass(frozen=True)
class StudyTrial:
    """One noisy trajectory of the contact-level simulation.

    ``Ts_true`` (K, 4, 4) ground truth; ``ps_palm`` (K, F, 3) measured palm contacts (Eq 15);
    ``ps_object_loop`` (K, F, 3) the object-frame contacts of the paper's loop (Eq 16, carried
    or fresh by reading); ``anchor_noise`` (F, 3) the Eq 16 noise of the tracker's projection
    at touch-down [m]; ``reanchor_noise`` (K, F, 3) the Eq 16 noise of a projection at sample
    k, should the robust tracker re-anchor a finger there; ``contacts`` (F, 3) the true
    object-frame contacts.
    """

    Ts_true: Array
    ps_palm: Array
    ps_object_loop: Array
    anchor_noise: Array
    reanchor_noise: Array
    contacts: Array


def _scene_parts(scene: Scene) -> tuple[Surface, Array, Array]:
    if scene.motion.kind != "random":
        raise SceneError(
            f"{scene.path}: [motion] kind: the noise study needs kind = 'random' (in-hand "
            f"trajectories drawn per seed), got {scene.motion.kind!r}"
        )
    C = np.array([c.p_object for c in scene.contacts.values()])
    return scene.surface, C, scene.T_palm_object


def simulate_trial(
    scene: Scene, percent: float, reading: str, trajectory: int, *, seed: int = 0
) -> StudyTrial:
    """Simulate trajectory ``trajectory`` at ``percent`` noise under ``reading``.

    The motion is the scene's random motion with seed ``seed + trajectory``; the noise is
    drawn from ``numpy.random.default_rng((seed, trajectory, round(percent * 1000)))``.
    """
    if reading not in READINGS:
        raise ValueError(f"reading must be one of {READINGS}, got {reading!r}")
    surface, C, T0 = _scene_parts(scene)
    motion = replace(scene.motion, seed=int(seed + trajectory))
    Ts = T0 @ motion.relative_poses(motion.tactile_times())
    K, F = len(Ts), len(C)
    P = np.einsum("kij,fj->kfi", Ts[:, :3, :3], C) + Ts[:, None, :3, 3]
    rng = np.random.default_rng((int(seed), int(trajectory), int(round(percent * 1000))))
    s = percent / 100.0
    v = rng.normal(size=(K, F, 3))
    u = rng.normal(size=(K, F, 3))
    u0 = rng.normal(size=(F, 3))
    w = rng.normal(size=(K, F, 3))
    if reading == "step":
        step = np.zeros((K, F))
        step[1:] = np.linalg.norm(np.diff(P, axis=0), axis=2)
        P_hat = P + (s * step)[:, :, None] * v
        C_loop = np.empty_like(P)
        c = C.copy()
        C_loop[0] = c
        for k in range(1, K):
            c, _ = surface.closest_points(c + (s * step[k])[:, None] * u[k])
            C_loop[k] = c
        anchor_noise = np.zeros((F, 3))  # the touch-down projection at k = 0: step 0
        reanchor_noise = (s * step)[:, :, None] * w
    else:
        size = float(surface.characteristic_size())
        P_hat = P + s * size * v
        C_loop, _ = surface.closest_points((C[None] + s * size * u).reshape(-1, 3))
        C_loop = C_loop.reshape(K, F, 3)
        anchor_noise = s * size * u0
        reanchor_noise = s * size * w
    return StudyTrial(Ts, P_hat, C_loop, anchor_noise, reanchor_noise, C)


# ----------------------------------------------------------------------------- batched solvers


def _cof_det(X: Array) -> tuple[Array, Array]:
    """Cofactor matrices (B, 3, 3) and determinants (B,) of a batch of 3x3 matrices."""
    a, b, c = X[:, 0, 0], X[:, 0, 1], X[:, 0, 2]
    d, e, f = X[:, 1, 0], X[:, 1, 1], X[:, 1, 2]
    g, h, i = X[:, 2, 0], X[:, 2, 1], X[:, 2, 2]
    C = np.empty_like(X)
    C[:, 0, 0] = e * i - f * h
    C[:, 0, 1] = f * g - d * i
    C[:, 0, 2] = d * h - e * g
    C[:, 1, 0] = c * h - b * i
    C[:, 1, 1] = a * i - c * g
    C[:, 1, 2] = b * g - a * h
    C[:, 2, 0] = b * f - c * e
    C[:, 2, 1] = c * d - a * f
    C[:, 2, 2] = a * e - b * d
    det = a * C[:, 0, 0] + b * C[:, 0, 1] + c * C[:, 0, 2]
    return C, det


def _polar_batch(A: Array, *, max_iter: int = 30) -> Array:
    """The rotation of the polar decomposition (Eq 9) for a batch (B, 3, 3), as
    :func:`workbench.tactile.polar_rotation` computes it by SVD (with its det fix).

    Matrices with det > 0 use the scaled Newton iteration ``X <- (g X + (g X)^-T) / 2``
    (``g = |det X|^(-1/3)``), which converges quadratically to the same orthogonal factor
    ``U V^T``; the others (where the det fix applies) go through the SVD."""
    A = np.asarray(A, dtype=float)
    out = np.empty_like(A)
    C, det = _cof_det(A)
    pos = det > 1e-300
    if pos.any():
        X = A[pos].copy()
        C, det = C[pos], det[pos]
        for _ in range(max_iter):
            g = np.abs(det) ** (-1.0 / 3.0)
            Xn = 0.5 * (g[:, None, None] * X + C / (g * det)[:, None, None])
            delta = np.max(np.abs(Xn - X))
            X = Xn
            C, det = _cof_det(X)
            if delta < 1e-15:
                break
        # one unscaled step polishes to the last bit
        out[pos] = 0.5 * (X + C / det[:, None, None])
    neg = ~pos
    if neg.any():
        U, _S, Vt = np.linalg.svd(A[neg])
        flip = np.linalg.det(U @ Vt) < 0.0
        U[flip, :, -1] *= -1.0
        out[neg] = U @ Vt
    return out


def paper_batch(
    ps_object: Array,
    ps_palm: Array,
    *,
    lift: float = 0.01,
    refine_iterations: int = 80,
    tol: float = 1e-12,
) -> Array:
    """:func:`workbench.tactile.solve_paper` for a batch of four-contact problems (B, 4, 3).

    Same steps (Eq 8, 9, 11, 12 with the same early stop per member); members whose ``B`` is
    (nearly) singular are handed to ``solve_paper`` itself (its Eq 14 fallback).
    Returns ``Ts_palm_object`` (B, 4, 4).
    """
    from .tactile import solve_paper
    from .tactile.paper import SINGULAR_RCOND

    P = np.asarray(ps_object, dtype=float)
    Q = np.asarray(ps_palm, dtype=float)
    nb = len(P)
    Bm = np.concatenate([P, np.ones((nb, 4, 1))], axis=2)
    s = np.linalg.svd(Bm, compute_uv=False)
    ok = s[:, -1] / s[:, 0] >= SINGULAR_RCOND
    out = np.tile(np.eye(4), (nb, 1, 1))
    idx = np.nonzero(ok)[0]
    if len(idx):
        B = Bm[idx]
        W = Q[idx]
        M = np.linalg.solve(B, W)
        A = M[:, :3]
        B1 = B[:, :, :3]
        # pinv(B1 R) = R^T pinv(B1) for a rotation R: one pseudo-inverse per member.
        B1_pinv = np.linalg.pinv(B1)
        Rp = _polar_batch(A)
        d = (W - B1 @ Rp).mean(axis=1)
        active = np.ones(len(idx), dtype=bool)
        I3 = np.eye(3)
        for _ in range(refine_iterations):
            a = np.nonzero(active)[0]
            if not len(a):
                break
            Ra = Rp[a]
            Delta = np.swapaxes(Ra, 1, 2) @ (B1_pinv[a] @ (W[a] - d[a][:, None, :]))
            Dr = _polar_batch(Delta)
            Ra = Ra @ Dr
            Rp[a] = Ra
            d[a] = (W[a] - B1[a] @ Ra).mean(axis=1)
            done = np.linalg.norm(Dr - I3, axis=(1, 2)) < tol
            active[a[done]] = False
        out[idx, :3, :3] = np.swapaxes(Rp, 1, 2)
        out[idx, :3, 3] = d
    for i in np.nonzero(~ok)[0]:
        out[i] = solve_paper(
            P[i], Q[i], lift=lift, refine_iterations=refine_iterations, tol=tol
        ).T_palm_object
    return out


def _rigid_batch_safe(P: Array, Q: Array) -> Array:
    from .errors import DegenerateContacts
    from .tactile import solve_rigid, solve_rigid_batch

    try:
        return solve_rigid_batch(P, Q)
    except DegenerateContacts:
        out = np.empty((len(P), 4, 4))
        for i in range(len(P)):
            try:
                out[i] = solve_rigid(P[i], Q[i]).T_palm_object
            except DegenerateContacts:
                out[i] = np.nan
        return out


def _rms(P: Array, Q: Array, T: Array) -> Array:
    r = np.einsum("bij,bnj->bni", T[:, :3, :3], P) + T[:, None, :3, 3] - Q
    return np.sqrt(np.mean(np.sum(r * r, axis=2), axis=1))


def _spread_ratio_batch(P: Array) -> Array:
    """:func:`workbench.tactile.estimate._spread_ratio` for (B, N, 3) -> (B,)."""
    Xc = P - P.mean(axis=1, keepdims=True)
    C = np.einsum("bni,bnj->bij", Xc, Xc)
    tr = np.trace(C, axis1=1, axis2=2)
    i2 = (
        C[:, 0, 0] * C[:, 1, 1]
        - C[:, 0, 1] * C[:, 1, 0]
        + C[:, 0, 0] * C[:, 2, 2]
        - C[:, 0, 2] * C[:, 2, 0]
        + C[:, 1, 1] * C[:, 2, 2]
        - C[:, 1, 2] * C[:, 2, 1]
    )
    return np.sqrt(np.maximum(i2, 0.0)) / np.where(tr > 0, tr, np.inf)


def robust_batch(
    ps_object: Array,
    ps_palm: Array,
    *,
    threshold: float | None = None,
    return_dropped: bool = False,
) -> Any:
    """:func:`workbench.tactile.solve_robust` for a batch (B, N, 3), N >= 4: the rigid fit,
    or the best leave-one-out fit when the full fit's RMS residual exceeds ``threshold`` [m],
    the rest agree within it and the left-out contact misses by more. Returns (B, 4, 4), and
    with ``return_dropped`` also the dropped contact of each member (B,) (-1: none)."""
    from .tactile.robust import DEFAULT_THRESHOLD, MIN_SUBSET_SPREAD

    thr = DEFAULT_THRESHOLD if threshold is None else float(threshold)
    P = np.asarray(ps_object, dtype=float)
    Q = np.asarray(ps_palm, dtype=float)
    full = _rigid_batch_safe(P, Q)
    n = P.shape[1]
    dropped = np.full(len(P), -1)
    bad = np.nonzero(_rms(P, Q, full) > thr)[0]
    if n < 4 or not len(bad):
        return (full, dropped) if return_dropped else full
    Pb, Qb = P[bad], Q[bad]
    errs = np.full((len(bad), n), np.inf)
    fits = np.empty((n, len(bad), 4, 4))
    full_spread = _spread_ratio_batch(Pb)
    for k in range(n):
        keep = [i for i in range(n) if i != k]
        fk = _rigid_batch_safe(Pb[:, keep], Qb[:, keep])
        fits[k] = fk
        e = _rms(Pb[:, keep], Qb[:, keep], fk)
        spread_ok = _spread_ratio_batch(Pb[:, keep]) >= MIN_SUBSET_SPREAD * full_spread
        errs[:, k] = np.where(np.isfinite(e) & spread_ok, e, np.inf)
    # the first minimum, as solve_robust's strict '<' over k = 0..n-1
    kbest = np.argmin(errs, axis=1)
    rest = errs[np.arange(len(bad)), kbest]
    T = fits[kbest, np.arange(len(bad))]
    pk = Pb[np.arange(len(bad)), kbest]
    qk = Qb[np.arange(len(bad)), kbest]
    miss = np.linalg.norm(np.einsum("bij,bj->bi", T[:, :3, :3], pk) + T[:, :3, 3] - qk, axis=1)
    take = (rest <= thr) & (thr < miss)
    out = full.copy()
    out[bad[take]] = T[take]
    dropped[bad[take]] = kbest[take]
    return (out, dropped) if return_dropped else out


def _solve_batch(estimator: str, P: Array, Q: Array) -> Array:
    if estimator == "paper":
        return paper_batch(P, Q)
    if estimator == "rigid":
        return _rigid_batch_safe(P, Q)
    if estimator == "robust":
        return robust_batch(P, Q)
    raise ValueError(f"unknown estimator {estimator!r}")


def tracker_anchors(surface: Surface, trial: StudyTrial) -> Array:
    """The anchors :class:`~workbench.tactile.Tracker` (``"anchored"``) sets at touch-down:
    the first palm contacts projected at the initial pose, plus the Eq 16 noise of that
    projection (the tracker's ``perturb_object`` hook). (F, 3)."""
    from .geometry import inv_T, transform_points

    guess = transform_points(inv_T(trial.Ts_true[0]), trial.ps_palm[0])
    ps, _ = surface.closest_points(guess)
    return ps + trial.anchor_noise


def estimate_trial(
    surface: Surface, trials: Sequence[StudyTrial], estimator: str, loop: str
) -> Array:
    """Estimates (T, K, 4, 4) for trials of equal length, with ``estimator`` in ``loop``:
    ``"paper"`` (object-frame contacts re-estimated at every update) or ``"tracker"``
    (anchored at touch-down, as :class:`~workbench.tactile.Tracker` does without rolling; with
    the robust estimator a rejected finger is re-anchored by projection at the new pose, with
    the Eq 16 noise of that projection, as the Tracker does)."""
    if loop not in LOOPS:
        raise ValueError(f"loop must be one of {LOOPS}, got {loop!r}")
    K, F = trials[0].ps_palm.shape[:2]
    if loop == "paper":
        Q = np.concatenate([t.ps_palm for t in trials])
        P = np.concatenate([t.ps_object_loop for t in trials])
        return _solve_batch(estimator, P, Q).reshape(len(trials), K, 4, 4)
    anchors = np.stack([tracker_anchors(surface, t) for t in trials])  # (T, F, 3)
    if estimator != "robust":
        Q = np.concatenate([t.ps_palm for t in trials])
        P = np.concatenate([np.broadcast_to(a, (K, F, 3)) for a in anchors])
        return _solve_batch(estimator, P, Q).reshape(len(trials), K, 4, 4)
    from .geometry import inv_T

    Qs = np.stack([t.ps_palm for t in trials])  # (T, K, F, 3)
    out = np.empty((len(trials), K, 4, 4))
    for k in range(K):
        Tk, dropped = robust_batch(anchors, Qs[:, k], return_dropped=True)
        out[:, k] = Tk
        for m in np.nonzero(dropped >= 0)[0]:
            f = int(dropped[m])
            Ti = inv_T(Tk[m])
            p, _ = surface.closest_points((Ti[:3, :3] @ Qs[m, k, f] + Ti[:3, 3])[None])
            anchors[m, f] = p[0] + trials[int(m)].reanchor_noise[k, f]
    return out


#: Estimators with a batched copy here (both loops); any other registered estimator runs
#: through the registry, one trial at a time, in the tracker loop only.
BATCHED = ("paper", "rigid", "robust")


def estimate_trial_registered(
    surface: Surface, trials: Sequence[StudyTrial], estimator: str, *, dt: float = 0.01
) -> Array:
    """Estimates (T, K, 4, 4) of any registered estimator (``make_estimator``) fed each trial's
    palm contacts (Eq 15) as tactile samples ``dt`` apart, from the trial's initial truth (A5).
    The estimator takes its object-frame contacts itself (the Eq 16 projection noise of the
    batched tracker loop is not applied). A sample it does not call ``ok`` counts as failed."""
    from .episode import TactileSample
    from .tactile.registry import make_estimator

    K, F = trials[0].ps_palm.shape[:2]
    fingers = tuple(f"f{i}" for i in range(F))
    out = np.full((len(trials), K, 4, 4), np.nan)
    for m, trial in enumerate(trials):
        est = make_estimator(estimator, surface, trial.Ts_true[0])
        for k in range(K):
            u = est.update(TactileSample(t=k * dt, fingers=fingers, ps_palm=trial.ps_palm[k]))
            if u.status == "ok" and u.T_palm_object is not None:
                out[m, k] = u.T_palm_object
    return out


def _errors(Ts_hat: Array, Ts_true: Array) -> tuple[Array, Array]:
    from .geometry import rotation_error_deg

    rot = np.asarray(rotation_error_deg(Ts_hat[..., :3, :3], Ts_true[..., :3, :3]), dtype=float)
    trans = np.linalg.norm(Ts_hat[..., :3, 3] - Ts_true[..., :3, 3], axis=-1) * 100.0
    bad = ~np.isfinite(rot) | ~np.isfinite(trans)
    rot[bad] = 180.0  # a failed estimate counts as the worst possible
    trans[bad] = np.nan
    return rot.ravel(), trans.ravel()


def _row(name: str, level: float, rot: Array, trans: Array) -> SweepRow:
    tr = trans[np.isfinite(trans)]
    if not len(tr):
        tr = np.array([np.nan])
    return SweepRow(
        estimator=name,
        noise_percent=float(level),
        rot_err_mean_deg=float(np.mean(rot)),
        rot_err_lo_deg=float(np.percentile(rot, 2.5)),
        rot_err_hi_deg=float(np.percentile(rot, 97.5)),
        trans_err_mean_cm=float(np.mean(tr)),
        trans_err_lo_cm=float(np.percentile(tr, 2.5)),
        trans_err_hi_cm=float(np.percentile(tr, 97.5)),
    )


@dataclass(frozen=True)
class SweepResult:
    """``rows``: sweep.csv (``paper`` in the paper's loop, the others in the workbench
    tracker); ``ablation``: every estimator in both loops (names ``<estimator>@<loop>``)."""

    rows: tuple[SweepRow, ...]
    ablation: tuple[SweepRow, ...]
    reading: str
    wall_time_s: float
    samples_per_level: int


def run_sweep(
    scene: Scene,
    *,
    reading: str | None = None,
    levels: Sequence[float] | None = None,
    trajectories: int | None = None,
    estimators: Sequence[str] | None = None,
    progress: bool = False,
) -> SweepResult:
    """Run the noise study of a scene with a ``[sweep]`` table (defaults from it)."""
    if scene.sweep is None and (levels is None or trajectories is None):
        raise SceneError(f"{scene.path}: the noise study needs a [sweep] table")
    sw = scene.sweep
    reading = reading or (sw.reading if sw else "step")
    if reading not in READINGS:
        raise ValueError(f"reading must be one of {READINGS}, got {reading!r}")
    lv = tuple(levels if levels is not None else sw.levels)  # type: ignore[union-attr]
    ntraj = int(trajectories if trajectories is not None else sw.trajectories)  # type: ignore[union-attr]
    ests = tuple(estimators if estimators is not None else sw.estimators)  # type: ignore[union-attr]
    seed = sw.seed if sw else 0
    t0 = time.perf_counter()
    rows: list[SweepRow] = []
    abl: list[SweepRow] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(lv), desc=f"sweep ({reading} reading)", unit="level")
    samples = 0
    for level in lv:
        trials = [simulate_trial(scene, level, reading, j, seed=seed) for j in range(ntraj)]
        Ts_true = np.stack([t.Ts_true for t in trials])
        samples = Ts_true.shape[0] * Ts_true.shape[1]
        cache: dict[tuple[str, str], tuple[Array, Array]] = {}
        for est in ests:
            if est not in BATCHED:
                Ts_hat = estimate_trial_registered(scene.surface, trials, est)
                rot, trans = _errors(Ts_hat, Ts_true)
                cache[(est, "tracker")] = (rot, trans)
                abl.append(_row(f"{est}@tracker", level, rot, trans))
            for loop in LOOPS if est in BATCHED else ():
                rot, trans = _errors(estimate_trial(scene.surface, trials, est, loop), Ts_true)
                cache[(est, loop)] = (rot, trans)
                abl.append(_row(f"{est}@{loop}", level, rot, trans))
            rot, trans = cache[(est, MAIN_ROWS.get(est, "tracker"))]
            rows.append(_row(est, level, rot, trans))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    order = {e: i for i, e in enumerate(ests)}
    rows.sort(key=lambda r: (order[r.estimator], r.noise_percent))
    abl.sort(key=lambda r: (r.estimator, r.noise_percent))
    return SweepResult(tuple(rows), tuple(abl), reading, time.perf_counter() - t0, samples)


# ----------------------------------------------------------------------------- output


def write_sweep_csv(rows: Sequence[SweepRow], path: str | Path) -> Path:
    """Write rows with exactly :data:`CSV_COLUMNS` (degrees, centimetres)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow(
                [r.estimator, f"{r.noise_percent:g}"] + [f"{v:.6g}" for v in r.as_list()[2:]]
            )
    return p


def plot_sweep(rows: Sequence[SweepRow], path: str | Path, *, reading: str) -> Path:
    """Fig. 3 of the paper for these rows: orientation and translation error against noise,
    mean line and 95 % band per estimator; the reading of "noise %" in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colours = {"paper": "tab:red", "rigid": "tab:blue", "robust": "tab:green"}
    labels = {
        "paper": "paper (Eq 5-14, paper's loop)",
        "rigid": "rigid (workbench tracker, anchored)",
        "robust": "robust (workbench tracker, anchored)",
    }
    names = list(dict.fromkeys(r.estimator for r in rows))
    for name in names:
        rs = sorted((r for r in rows if r.estimator == name), key=lambda r: r.noise_percent)
        x = [r.noise_percent for r in rs]
        c = colours.get(name)
        for ax, m, lo, hi in (
            (axes[0], "rot_err_mean_deg", "rot_err_lo_deg", "rot_err_hi_deg"),
            (axes[1], "trans_err_mean_cm", "trans_err_lo_cm", "trans_err_hi_cm"),
        ):
            ax.plot(
                x,
                [getattr(r, m) for r in rs],
                "--s" if name == "robust" else "-o",
                ms=3,
                color=c,
                label=labels.get(name, name),
            )
            ax.fill_between(
                x,
                [getattr(r, lo) for r in rs],
                [getattr(r, hi) for r in rs],
                color=c,
                alpha=0.15,
                lw=0,
            )
    axes[0].set_ylabel("orientation error [deg]")
    axes[1].set_ylabel("translation error [cm]")
    for ax in axes:
        ax.set_xlabel("noise [%]")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(
        "Effect of noise on the pose error (cf. paper Fig. 3): mean and 95 % range\n"
        f"reading: {READING_TEXT.get(reading, reading)}",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def format_table(rows: Sequence[SweepRow]) -> str:
    """A plain-text table of the rows (for the CLI and reports)."""
    head = "estimator        noise%   rot mean    lo     hi  [deg]   trans mean   lo     hi  [cm]"
    lines = [head]
    for r in rows:
        lines.append(
            f"{r.estimator:<15} {r.noise_percent:6g}   {r.rot_err_mean_deg:8.3f} "
            f"{r.rot_err_lo_deg:6.3f} {r.rot_err_hi_deg:6.3f}        {r.trans_err_mean_cm:8.4f} "
            f"{r.trans_err_lo_cm:6.4f} {r.trans_err_hi_cm:6.4f}"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- benchmark


def _shipped_sweep_scene() -> Path:
    return Path(__file__).resolve().parents[1] / "scenes" / "noise_sweep.toml"


def bench_sweep(*, quick: bool = False) -> list[dict[str, Any]]:
    """Wall time of the whole noise study of ``scenes/noise_sweep.toml`` (its default reading),
    beside the same study done with one call of the single-problem solvers per sample
    (``solve_paper``, ``solve_rigid``, ``solve_robust``, in both loops), extrapolated from 200
    samples of each measured in the same run."""
    from .scene import load_scene
    from .tactile import solve_paper, solve_rigid, solve_robust

    scene = load_scene(_shipped_sweep_scene())
    assert scene.sweep is not None
    if quick:
        scene = replace(scene, sweep=replace(scene.sweep, levels=scene.sweep.levels[::4]))
    res = run_sweep(scene)
    sw = scene.sweep
    assert sw is not None
    n_levels = len(sw.levels)
    total = res.samples_per_level * n_levels
    trial = simulate_trial(scene, 5.0, sw.reading, 0)
    m = min(200, len(trial.ps_palm))
    per = 0.0
    for solve in (solve_paper, solve_rigid, solve_robust):
        t0 = time.perf_counter()
        for k in range(m):
            solve(trial.ps_object_loop[k], trial.ps_palm[k])
        per += (time.perf_counter() - t0) / m
    return [
        {
            "name": f"noise sweep ({n_levels} levels x {sw.trajectories} trajectories x "
            f"{len(trial.ps_palm)} samples, 3 estimators x 2 loops, {sw.reading} reading)",
            "value": res.wall_time_s,
            "unit": "s",
            "baseline_name": "per-sample solver calls (extrapolated)",
            "baseline_value": 2 * per * total,
            "target": "< 60 s on 2 cores",
            "note": f"{total} samples per estimator and loop; the study is batched over samples",
        }
    ]


def _cli_main() -> None:  # pragma: no cover - convenience for `python -m workbench.study`
    from .scene import load_scene

    scene = load_scene(_shipped_sweep_scene())
    for reading in READINGS:
        res = run_sweep(scene, reading=reading, progress=True)
        print(f"reading {reading}: {res.wall_time_s:.1f} s")
        print(format_table(res.rows))


if __name__ == "__main__":  # pragma: no cover
    _cli_main()
