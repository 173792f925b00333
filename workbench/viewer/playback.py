"""What the viewer shows at each moment of a run, precomputed once from a RunResult.

No viser here, and no estimation: the estimates come from :mod:`workbench.pipeline`; this
module only lines them up on one time base (the tactile sample times, the estimator update
instants) so that scrubbing to any step is an index lookup. Each source is held at its
latest sample (zero-order hold: what a live display would show at that instant), so vision
at the camera rate and touch at the tactile rate appear side by side.

Errors against ground truth use :func:`workbench.geometry.rotation_error_deg` (the geodesic
angle, the same measure as the pipeline's metrics); the fitting error is Eq 13,
``e = ||W - B M~||_F / sqrt(N)``, and eps the correction ``||R - R~||_F`` of Eq 9 (Fig. 5c/d),
both as the pipeline reported them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import Episode, EstimateTrack, RunResult
from ..geometry import inv_T, rotation_error_deg, transform_points

Array = NDArray[np.float64]

#: Display order of the sources a RunResult may hold.
SOURCE_ORDER = (
    "ground_truth",
    "tactile_paper",
    "tactile_rigid",
    "tactile_robust",
    "fused",
    "vision",
)


#: Keys of ``EstimateTrack.extra`` (vision) that may hold detected corners (K, 4, 2) [px].
CORNER_KEYS = ("marker_corners", "corners_px", "corners")


def hold_index(t_samples: Array, t_query: Array) -> NDArray[np.int64]:
    """Index of the latest sample at or before each query time; -1 before the first.

    t_samples (K,) [s] increasing, t_query (S,) [s] -> (S,) int.
    """
    t_samples = np.asarray(t_samples, dtype=float)
    if len(t_samples) == 0:
        return np.full(len(t_query), -1, dtype=np.int64)
    # A tolerance so that a sample stamped a rounding error after the query still counts.
    return np.searchsorted(t_samples, np.asarray(t_query) + 1e-9, side="right").astype(np.int64) - 1


@dataclass(frozen=True)
class TrackView:
    """One source resampled onto the playback steps (S of them).

    ``index[k]`` is the source's sample shown at step k (-1: none yet); ``ok[k]`` whether it is
    a valid pose; ``Ts_palm_object`` (S, 4, 4) NaN where not ok. ``angle_deg``: the rotation
    about the manipulation axis since the initial pose (what Fig. 5 plots). Errors against
    ground truth are NaN where unknown: ``rot_err_deg`` (geodesic), ``axis_err_deg`` (signed,
    estimate minus truth, of the angle about the manipulation axis, as in metrics.json),
    ``trans_err_mm``. ``fitting_error_mm`` (Eq 13),
    ``eps`` (Eq 9 correction), ``latency_ms`` (time the update took) are (S,) or None.
    """

    source: str
    index: NDArray[np.int64]
    ok: NDArray[np.bool_]
    status: tuple[str, ...]
    Ts_palm_object: Array
    rot_err_deg: Array
    axis_err_deg: Array
    angle_deg: Array
    trans_err_mm: Array
    fitting_error_mm: Array | None
    eps: Array | None
    latency_ms: Array | None
    last_ok: NDArray[np.int64] | None = None
    candidates: Array | None = None

    def last_pose(self, k: int) -> Array | None:
        """The latest valid pose at or before step ``k`` (where a gap is drawn), or None."""
        if self.last_ok is None:
            return None
        j = int(self.last_ok[k])
        return None if j < 0 else self.Ts_palm_object[j]


@dataclass(frozen=True)
class Detection:
    """Vision's result on one camera frame, for drawing: ``corners`` (4, 2) [px] or None."""

    corners: Array | None
    ok: bool
    reason: str
    marker_id: int | None


@dataclass(frozen=True)
class Moment:
    """Everything the scene shows at one playback step.

    Poses are palm-frame ``T_palm_object`` (4, 4), None where the source has no valid estimate.
    Contacts: ``ps_palm`` (N, 3) [m] measured on the fingertips, ``normals_palm`` and
    ``forces_palm`` (N, 3) when known ([N] for forces). ``ps_projected_palm`` (M, 3) are the
    object-frame contacts the chosen estimator used, placed with its estimate (M == N when
    they correspond row by row). ``joints`` (J,) [rad] in :attr:`Playback.joint_names` order.
    """

    step: int
    t: float
    poses: Mapping[str, Array | None]
    status: Mapping[str, str]
    fingers: tuple[str, ...]
    ps_palm: Array
    normals_palm: Array | None
    forces_palm: Array | None
    ps_projected_palm: Array | None
    joints: Array | None
    frame_index: int
    visible_fraction: float
    numbers: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    #: per source not ok at this step: its last valid pose (drawn greyed, "a gap"), or None
    last_poses: Mapping[str, Array | None] = field(default_factory=dict)
    #: per source with an "ambiguous" status: its candidate poses (C, 4, 4)
    candidates: Mapping[str, Array] = field(default_factory=dict)


def episode_markers(episode: Episode) -> tuple[Any, ...]:
    """Every marker on the episode's object: ``episode.markers`` when the episode has several
    (a marker set), else ``(episode.marker,)``, else ()."""
    many = getattr(episode, "markers", None)
    if many:
        return tuple(many)
    return (episode.marker,) if episode.marker is not None else ()


#: Statuses a source can report besides "ok" that the viewer names (any other is shown as is).
GAP_STATES = ("lost", "underdetermined", "ambiguous", "none")


def _wrap_deg(a: Array) -> Array:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _track_errors(track: EstimateTrack, episode: Episode) -> dict[str, Array]:
    """Per track sample: angle about the axis [deg]; errors vs ground truth (deg, deg, mm)."""
    from ..pipeline import angle_about_axis_deg

    K = len(track.t)
    axis = np.asarray(episode.manipulation_axis_object, dtype=float)
    T0 = episode.T_palm_object_initial
    out = {"angle_deg": angle_about_axis_deg(track.Ts_palm_object, T0, axis)}
    nan = np.full(K, np.nan)
    if episode.gt_t is None or episode.Ts_palm_object_gt is None or len(episode.gt_t) == 0:
        out.update(rot_err_deg=nan, axis_err_deg=nan, trans_err_mm=nan)
        return out
    gt_t = episode.gt_t
    k = np.clip(np.searchsorted(gt_t, track.t), 0, len(gt_t) - 1)
    k_prev = np.clip(k - 1, 0, len(gt_t) - 1)
    nearer_prev = np.abs(gt_t[k_prev] - track.t) < np.abs(gt_t[k] - track.t)
    k = np.where(nearer_prev, k_prev, k)
    Ts_gt = episode.Ts_palm_object_gt[k]
    Ts = track.Ts_palm_object
    ok = track.ok & np.all(np.isfinite(Ts[:, :3, :]), axis=(1, 2))
    rot = nan.copy()
    rot[ok] = rotation_error_deg(Ts[ok, :3, :3], Ts_gt[ok, :3, :3])
    angle_gt = angle_about_axis_deg(Ts_gt, T0, axis)
    axis_err = np.where(ok, _wrap_deg(out["angle_deg"] - angle_gt), np.nan)
    trans = np.where(ok, np.linalg.norm(Ts[:, :3, 3] - Ts_gt[:, :3, 3], axis=1) * 1e3, np.nan)
    out.update(rot_err_deg=rot, axis_err_deg=axis_err, trans_err_mm=trans)
    return out


def _resample(values: Array | None, index: NDArray[np.int64]) -> Array | None:
    if values is None:
        return None
    v = np.asarray(values, dtype=float)
    out = np.full(len(index), np.nan)
    has = index >= 0
    out[has] = v[index[has]]
    return out


@dataclass(frozen=True)
class Playback:
    """A RunResult laid out on playback steps: ``t`` (S,) [s], one :class:`TrackView` per source."""

    result: RunResult
    t: Array
    tracks: Mapping[str, TrackView]
    sample_index: NDArray[np.int64]
    frame_index: NDArray[np.int64]
    visible_fraction: Array
    joint_names: tuple[str, ...]
    joints: Array | None
    #: results exist up to this time [s] (the run is still being computed beyond it)
    available_until: float = float("inf")
    #: fraction of the run computed (1.0 when complete)
    progress: float = 1.0

    @property
    def complete(self) -> bool:
        return self.progress >= 1.0

    @property
    def last_step(self) -> int:
        """The last step with results (``n_steps - 1`` once complete)."""
        return self.step_at(min(self.available_until, float(self.t[-1])))

    @property
    def episode(self) -> Episode:
        return self.result.episode

    @property
    def n_steps(self) -> int:
        return len(self.t)

    @property
    def estimators(self) -> tuple[str, ...]:
        """Sources that can be chosen as "the tactile estimate" (tactile_* and fused)."""
        return tuple(s for s in self.tracks if s.startswith("tactile_") or s == "fused")

    def step_at(self, t: float) -> int:
        """The step shown at time ``t`` [s] (the latest at or before it, clamped)."""
        k = int(np.searchsorted(self.t, t + 1e-9, side="right")) - 1
        return int(np.clip(k, 0, self.n_steps - 1))

    def moment(self, k: int, *, estimator: str | None = None) -> Moment:
        """The state at step ``k``; contact projections use ``estimator`` (default: first)."""
        if not 0 <= k < self.n_steps:
            raise IndexError(f"step must be in [0, {self.n_steps}), got {k}")
        ep = self.episode
        if estimator is None:
            estimator = self.estimators[0] if self.estimators else ""
        poses: dict[str, Array | None] = {}
        status: dict[str, str] = {}
        numbers: dict[str, dict[str, float]] = {}
        last_poses: dict[str, Array | None] = {}
        candidates: dict[str, Array] = {}
        for name, view in self.tracks.items():
            poses[name] = view.Ts_palm_object[k] if view.ok[k] else None
            status[name] = view.status[k]
            if not view.ok[k]:
                last_poses[name] = view.last_pose(k)
            if view.candidates is not None and status[name] == "ambiguous":
                c = view.candidates[k]
                c = c[np.all(np.isfinite(c.reshape(len(c), -1)), axis=1)]
                if len(c):
                    candidates[name] = c
            numbers[name] = {
                "rot_err_deg": float(view.rot_err_deg[k]),
                "axis_err_deg": float(view.axis_err_deg[k]),
                "trans_err_mm": float(view.trans_err_mm[k]),
                "fitting_error_mm": _at(view.fitting_error_mm, k),
                "eps": _at(view.eps, k),
                "latency_ms": _at(view.latency_ms, k),
            }
        if "ground_truth" not in poses:
            gt = ep.ground_truth_at(float(self.t[k]))
            poses["ground_truth"] = gt
            status["ground_truth"] = "ok" if gt is not None else "lost"

        si = int(self.sample_index[k])
        if si >= 0:
            sample = ep.tactile[si]
            fingers, ps_palm = sample.fingers, sample.ps_palm
            normals, forces = sample.normals_palm, sample.forces_palm
        else:
            fingers, ps_palm, normals, forces = (), np.zeros((0, 3)), None, None

        projected = None
        T_est = poses.get(estimator)
        if T_est is not None and len(ps_palm):
            projected = self._projected(estimator, k, T_est, ps_palm)
            if normals is None and projected is not None and len(projected) == len(ps_palm):
                # Unmeasured normals: the model's outward normals at the projections.
                _, ns_object = ep.surface.closest_points(transform_points(inv_T(T_est), projected))
                normals = ns_object @ T_est[:3, :3].T

        joints = self.joints[k] if self.joints is not None else None
        return Moment(
            step=k,
            t=float(self.t[k]),
            poses=poses,
            status=status,
            fingers=tuple(fingers),
            ps_palm=ps_palm,
            normals_palm=normals,
            forces_palm=forces,
            ps_projected_palm=projected,
            joints=joints,
            frame_index=int(self.frame_index[k]),
            visible_fraction=float(self.visible_fraction[k]),
            numbers=numbers,
            last_poses=last_poses,
            candidates=candidates,
        )

    def _projected(self, estimator: str, k: int, T_est: Array, ps_palm: Array) -> Array | None:
        """The estimator's object-frame contacts at step k, placed with its estimate (palm)."""
        per_sample = self.result.contacts_object.get(estimator)
        view = self.tracks[estimator]
        i = int(view.index[k])
        if per_sample is not None and 0 <= i < len(per_sample):
            ps_object = np.asarray(per_sample[i], dtype=float).reshape(-1, 3)
        else:
            # Not reported: the palm contacts' closest points on the model at the estimate
            # (the projection of Fig. 2b).
            ps_object, _ = self.episode.surface.closest_points(
                transform_points(inv_T(T_est), ps_palm)
            )
        ps_object = ps_object[np.all(np.isfinite(ps_object), axis=1)]
        return transform_points(T_est, ps_object)

    def frame_detection(self, fi: int) -> Detection:
        """What vision found in frame ``fi``: corners (4, 2) [px] or None, ok, reason, id.

        Read from the vision track's ``extra`` (the first of :data:`CORNER_KEYS` present, and
        ``reason``) for the vision sample taken at that frame's time. Corners are given also
        for a detection vision rejected (then ``ok`` is False and ``reason`` says why).
        """
        ep = self.episode
        marker_id = ep.marker.id if ep.marker is not None else None
        none = Detection(None, False, "", marker_id)
        vision = self.result.tracks.get("vision")
        if vision is None or ep.frames is None or not 0 <= fi < len(ep.frames):
            return none
        if len(vision.t) == 0:
            return none
        tf = float(ep.frames.times[fi])
        i = int(np.argmin(np.abs(vision.t - tf)))
        fps = ep.camera.fps if ep.camera is not None else 30.0
        if abs(vision.t[i] - tf) > 0.5 / fps:
            return none
        ok = vision.status[i] == "ok"
        reasons = vision.extra.get("reason")
        reason = str(reasons[i]) if reasons is not None and i < len(reasons) else ""
        if reason == "ok":
            reason = ""
        corners = next((vision.extra[k] for k in CORNER_KEYS if k in vision.extra), None)
        c = None
        if corners is not None and i < len(corners):
            c = np.asarray(corners[i], dtype=float).reshape(-1, 2)
            if c.shape != (4, 2) or not np.all(np.isfinite(c)):
                c = None
        return Detection(c, ok, reason, marker_id)

    def frame_visible_fraction(self, fi: int) -> float:
        """The marker's visible fraction in frame ``fi`` (NaN when unknown)."""
        r = self.result
        ep = self.episode
        if r.occlusion_t is None or r.marker_visible_fraction is None or ep.frames is None:
            return float("nan")
        if not 0 <= fi < len(ep.frames) or len(r.occlusion_t) == 0:
            return float("nan")
        i = int(np.argmin(np.abs(np.asarray(r.occlusion_t) - ep.frames.times[fi])))
        return float(r.marker_visible_fraction[i])

    def series(self, source: str, key: str) -> Array | None:
        """A per-step (S,) quantity of one source (e.g. ``"rot_err_deg"``), or None."""
        view = self.tracks.get(source)
        return None if view is None else getattr(view, key)


def _at(a: Array | None, k: int) -> float:
    return float("nan") if a is None else float(a[k])


def _last_ok(ok: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Per step, the latest step at or before it where ``ok`` (-1: none yet)."""
    idx = np.where(ok, np.arange(len(ok)), -1)
    return np.maximum.accumulate(idx) if len(idx) else idx.astype(np.int64)


def build_playback(
    result: RunResult,
    *,
    until: float | None = None,
    progress: float = 1.0,
    t_base: Array | None = None,
) -> Playback:
    """Lay a RunResult out on playback steps (the tactile times, else ground truth, else frames).

    ``until`` [s]: the run is computed up to this time only (a run streaming in): steps after it
    show no source (their sample index is -1) and ``available_until`` says where results end;
    ``progress`` (0..1) is carried along for the viewer's progress bar. ``t_base`` overrides the
    time base (the skeleton of a run not simulated yet).

    Raises ValueError when the result has no time base at all (no tactile samples, no ground
    truth, no frames, no tracks).
    """
    ep = result.episode
    if t_base is not None:
        t = np.asarray(t_base, dtype=float)
    elif ep.tactile:
        t = np.array([s.t for s in ep.tactile])
    elif ep.gt_t is not None and len(ep.gt_t):
        t = np.asarray(ep.gt_t, dtype=float)
    elif ep.frames is not None and len(ep.frames):
        t = np.asarray(ep.frames.times, dtype=float)
    elif result.tracks:
        t = np.unique(np.concatenate([tr.t for tr in result.tracks.values()]))
    else:
        raise ValueError(
            f"episode {ep.name!r} has nothing to play: no tactile samples, ground truth, "
            "frames or estimate tracks"
        )
    if len(t) == 0:
        raise ValueError(f"episode {ep.name!r} has an empty time base")

    order = [s for s in SOURCE_ORDER if s in result.tracks]
    order += [s for s in result.tracks if s not in order]
    tracks: dict[str, TrackView] = {}
    for name in order:
        tr = result.tracks[name]
        index = hold_index(tr.t, t)
        if until is not None:
            index[t > until + 1e-9] = -1
        ok_samples = tr.ok
        ok = np.zeros(len(t), dtype=bool)
        has = index >= 0
        ok[has] = ok_samples[index[has]]
        status = tuple(tr.status[i] if i >= 0 else "none" for i in index)
        Ts = np.full((len(t), 4, 4), np.nan)
        Ts[ok] = tr.Ts_palm_object[index[ok]]
        errs = _track_errors(tr, ep)
        fit = _resample(tr.fitting_error, index)
        lat = _resample(tr.latency_s, index)
        tracks[name] = TrackView(
            source=name,
            index=index,
            ok=ok,
            status=status,
            Ts_palm_object=Ts,
            rot_err_deg=_resample(errs["rot_err_deg"], index),  # type: ignore[arg-type]
            axis_err_deg=_resample(errs["axis_err_deg"], index),  # type: ignore[arg-type]
            angle_deg=_resample(errs["angle_deg"], index),  # type: ignore[arg-type]
            trans_err_mm=_resample(errs["trans_err_mm"], index),  # type: ignore[arg-type]
            fitting_error_mm=None if fit is None else fit * 1e3,
            eps=_resample(tr.correction, index),
            latency_ms=None if lat is None else lat * 1e3,
            last_ok=_last_ok(ok),
            candidates=_candidates(tr, index),
        )

    sample_index = hold_index(np.array([s.t for s in ep.tactile]), t) if ep.tactile else None
    if sample_index is None:
        sample_index = np.full(len(t), -1, dtype=np.int64)
    if ep.frames is not None and len(ep.frames):
        frame_index = hold_index(np.asarray(ep.frames.times, dtype=float), t)
    else:
        frame_index = np.full(len(t), -1, dtype=np.int64)
    visible = np.full(len(t), np.nan)
    if result.occlusion_t is not None and result.marker_visible_fraction is not None:
        oi = hold_index(np.asarray(result.occlusion_t, dtype=float), t)
        frac = np.asarray(result.marker_visible_fraction, dtype=float)
        oi = np.minimum(oi, len(frac) - 1)
        visible[oi >= 0] = frac[oi[oi >= 0]]
    if until is not None:
        later = t > until + 1e-9
        frame_index[later] = -1
        visible[later] = np.nan

    joint_names: tuple[str, ...] = ()
    joints = None
    if ep.joints is not None and len(ep.joints.t):
        joint_names = ep.joints.names
        ji = np.clip(hold_index(ep.joints.t, t), 0, len(ep.joints.t) - 1)
        joints = ep.joints.q[ji]
    return Playback(
        result=result,
        t=t,
        tracks=tracks,
        sample_index=sample_index,
        frame_index=frame_index,
        visible_fraction=visible,
        joint_names=joint_names,
        joints=joints,
        available_until=float(t[-1]) if until is None else float(until),
        progress=float(progress),
    )


#: Key of ``EstimateTrack.extra`` holding a source's candidate poses (K, C, 4, 4) where its
#: status is "ambiguous" (vision: the two IPPE solutions of a planar marker).
CANDIDATES_KEY = "T_candidates"


def _candidates(track: EstimateTrack, index: NDArray[np.int64]) -> Array | None:
    c = track.extra.get(CANDIDATES_KEY)
    if c is None:
        return None
    c = np.asarray(c, dtype=float)
    if c.ndim != 4 or c.shape[0] != len(track.t) or c.shape[2:] != (4, 4):
        return None
    out = np.full((len(index), c.shape[1], 4, 4), np.nan)
    has = index >= 0
    out[has] = c[index[has]]
    return out
