"""Run every estimator over an episode on one timeline, score them, write the outputs.

:func:`run_episode` plays an :class:`workbench.episode.Episode` in time order: each tactile
sample goes to each requested estimator registered in :mod:`workbench.tactile.registry`
(sources ``tactile_<name>``: ``tactile_paper``, ``tactile_rigid``, ``tactile_ekf``, ...; the
pipeline knows them only through :mod:`workbench.tactile.protocol`), each camera frame (30 fps
for the shipped scenes) to the :class:`workbench.vision.ArucoEstimator` (source ``vision``),
and both to the
:class:`workbench.fusion.FusedEstimator` (source ``fused``, at the tactile samples). The
estimators thus see the same moments. Frames come from ``episode.frames`` (a recorded folder,
a video) or, for a simulated episode with a camera and a marker but no frames, are rendered
offscreen (:class:`workbench.render.RenderedFrameSource`, in worker processes ahead of the
pipeline: :func:`workbench.render.pool.frame_source`). Episodes without a camera (a
touch-only session) run the tactile sources alone.

:func:`write_outputs` writes, for ``workbench run`` and ``workbench replay`` alike:

- ``estimates.csv``: ``t,source,x,y,z,qw,qx,qy,qz,status`` (T_palm_object, metres,
  quaternion wxyz; pose columns empty when the status is not ``ok``; vision's status is
  ``ok``, ``lost`` or ``ambiguous``: the two IPPE poses near-equally good and no prior decided,
  both kept in the vision track's ``extra["T_candidates"]`` (F, 2, 4, 4), NaN where none);
- ``occlusion.csv``: ``t,marker_visible_fraction`` per camera frame (empty when unknown);
- ``metrics.json``: :func:`compute_metrics`;
- ``fig5.png``: the paper's Fig. 5 (:func:`workbench.figures.fig5`);
- with ``save_frames``: ``frames/NNNNNN.png`` with the detected corners drawn.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .episode import Episode, EstimateTrack, RunResult
from .geometry import T_to_pos_quat, angle_about_axis, rotation_error_deg

Array = NDArray[np.float64]

__all__ = [
    "PAPER_REFERENCE",
    "angle_about_axis_deg",
    "compute_metrics",
    "run_episode",
    "write_estimates_csv",
    "write_frames",
    "write_occlusion_csv",
    "write_outputs",
]

#: Figures the paper reports, printed beside ours in metrics.json.
PAPER_REFERENCE: dict[str, Any] = {
    "vision_mean_error_deg": {"cylinder": 5.0, "box": 4.0},
    "vision_lost_at_rotation_deg": 25.0,
    "tactile_error_range_deg": [-3.5, 1.4],
    "tactile_mean_error_deg": {"cylinder": 3.0, "box": 2.5},
    "tactile_update_ms": 13.2,
}

#: A frame counts as occluded (shaded in fig5) when less than this share of the marker shows.
OCCLUDED_BELOW = 0.99


def _nan_T(n: int) -> Array:
    return np.full((n, 4, 4), np.nan)


def angle_about_axis_deg(Ts_palm_object: Array, T_reference: Array, axis_object: Array) -> Array:
    """Rotation [deg] of each pose (K, 4, 4) relative to ``T_reference`` about the object-frame
    ``axis_object`` (swing-twist): what Fig. 5 plots. NaN where the pose is NaN."""
    Ts = np.asarray(Ts_palm_object, dtype=float).reshape(-1, 4, 4)
    out = np.full(len(Ts), np.nan)
    ok = np.all(np.isfinite(Ts[:, :3, :3]), axis=(1, 2))
    if ok.any():
        R_rel = np.swapaxes(T_reference[:3, :3], 0, 1)[None] @ Ts[ok, :3, :3]
        out[ok] = np.degrees(angle_about_axis(R_rel, axis_object))
    return out


def _wrap_deg(a: Array) -> Array:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------- run


class _Prefetcher:
    """Calls ``frames.get(0), get(1), ...`` in one background thread, a few frames ahead.

    ``get(i)`` must be asked in increasing order (the pipeline's timeline is); an exception in
    the thread is raised again in the caller.
    """

    def __init__(self, frames: Any, *, depth: int = 4) -> None:
        import queue
        import threading

        self._frames = frames
        self._q: Any = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import queue

        try:
            for i in range(len(self._frames)):
                if self._stop.is_set():
                    return
                item: tuple[int, Any, BaseException | None] = (i, self._frames.get(i), None)
                while not self._stop.is_set():
                    try:
                        self._q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # handed to the consumer
            self._q.put((-1, None, e))

    def get(self, i: int) -> Any:
        while True:
            k, img, err = self._q.get()
            if err is not None:
                raise err
            if k == i:
                return img
            if k > i:
                raise RuntimeError(f"frame prefetch out of order: wanted {i}, got {k}")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def _vision_source(episode: Episode, vision: bool) -> tuple[Any, str]:
    """The frame source to run vision on (or None) and a note saying why not."""
    if not vision:
        return None, "vision off"
    if episode.camera is None or episode.marker is None:
        return None, "no camera or no marker"
    if episode.frames is not None:
        return (episode.frames, "") if len(episode.frames) else (None, "no frames")
    if episode.gt_t is None:
        return None, "no frames and no ground truth to render them from"
    from .render.pool import frame_source

    return frame_source(episode), ""  # rendered in worker processes when worth it


class _SourceLog:
    """One tactile source's timeline while the run goes: what each update said, per sample."""

    def __init__(self, K: int) -> None:
        self.T = _nan_T(K)
        self.status = ["underdetermined"] * K
        self.fit = np.full(K, np.nan)
        self.eps = np.full(K, np.nan)
        self.lat = np.full(K, np.nan)
        self.cov: Array | None = None
        self.contacts: list[Array] = []
        self.extras: dict[str, Array] = {}
        self.K = K

    def add(self, idx: int, u: Any) -> None:
        if u.T_palm_object is not None:
            self.T[idx] = u.T_palm_object
        self.status[idx] = u.status
        self.lat[idx] = u.latency_s
        self.fit[idx] = u.fitting_error
        self.eps[idx] = u.correction
        self.contacts.append(np.asarray(u.ps_object, dtype=float))
        if u.covariance is not None:
            if self.cov is None:
                self.cov = np.full((self.K, 6, 6), np.nan)
            self.cov[idx] = u.covariance
        for key, v in u.extras.items():
            if isinstance(v, bool | int | float | np.integer | np.floating):
                col = self.extras.get(key)
                if col is None:
                    col = self.extras[key] = np.full(self.K, np.nan)
                col[idx] = float(v)

    def track(self, source: str, tt: Array) -> EstimateTrack:
        T = self.T.copy()
        T[[s != "ok" for s in self.status]] = np.nan
        extra: dict[str, Array] = dict(self.extras)
        if self.cov is not None:
            extra["covariance"] = self.cov
        return EstimateTrack(
            source=source,
            t=tt,
            Ts_palm_object=T,
            status=tuple(self.status),
            fitting_error=self.fit,
            correction=self.eps,
            latency_s=self.lat,
            extra=extra,
        )


def run_episode(
    episode: Episode,
    *,
    estimators: Sequence[str] = ("paper", "rigid"),
    mode: str = "anchored",
    vision: bool = True,
    fused: bool = True,
    progress: bool = False,
    fused_from: str | None = None,
    vision_options: dict[str, Any] | None = None,
    fusion_params: Any = None,
    prefetch_frames: bool = True,
    estimator_options: dict[str, dict[str, Any]] | None = None,
    on_update: Callable[[str, int, float, Any], None] | None = None,
) -> RunResult:
    """Run the tactile estimators, vision and fusion over ``episode`` on one timeline; score them.

    ``estimators``: names registered in :mod:`workbench.tactile.registry` (any of
    :func:`~workbench.tactile.registry.estimator_names`), one source ``tactile_<name>`` each,
    built with ``make_estimator(name, surface, T_palm_object_initial, mode=mode,
    **estimator_options.get(name, {}))``; ``mode``: how contacts are carried (``anchored`` |
    ``reproject``). ``vision``: run ArUco on the camera frames when the episode has a camera and
    a marker (rendering them when it has none but ground truth). ``fused``: the touch+vision
    estimate, from the ``fused_from`` estimator (default: the registry's default estimator when
    run, else the first); when that estimator reports a covariance, fusion weighs touch by it.
    ``vision_options`` go to ArucoEstimator; ``fusion_params`` is a
    :class:`workbench.fusion.FusionParams`. ``progress``: a tqdm bar. ``prefetch_frames``: get
    (render, read) the frames in a background thread, in order, while the tactile estimators
    run (the frame source is used from that one thread only).

    ``on_update(source, index, t, update)`` is called after each source's update, in timeline
    order: ``source`` is ``"tactile_<name>"`` (``update`` its
    :class:`~workbench.tactile.protocol.SourceUpdate`, ``index`` the tactile sample),
    ``"vision"`` (the :class:`~workbench.vision.VisionEstimate`, or None for a missing frame;
    ``index`` the frame) or ``"fused"`` (a SourceUpdate; ``index`` the tactile sample).

    Each source's timeline is kept as it comes; the result's tracks are their merge (covariance,
    when a source gives one, in ``track.extra["covariance"]`` (K, 6, 6), NaN where none).
    Returns a RunResult whose ``episode.frames`` is the frame source used (the rendered one for
    a simulated episode), with ``occlusion_t`` / ``marker_visible_fraction`` per frame.
    """
    from tqdm import tqdm

    from .tactile.protocol import SourceUpdate
    from .tactile.registry import DEFAULT_ESTIMATOR, check_estimator_names, make_estimator

    estimators = check_estimator_names(estimators)
    if not estimators:
        raise ValueError("run_episode needs at least one tactile estimator")
    frames, vision_note = _vision_source(episode, vision)
    notes: dict[str, Any] = {}
    if vision and frames is None:
        notes["vision_skipped"] = vision_note
    opts = estimator_options or {}
    sources = {
        e: make_estimator(
            e, episode.surface, episode.T_palm_object_initial, mode=mode, **opts.get(e, {})
        )
        for e in estimators
    }
    K = len(episode.tactile)
    tt = np.array([s.t for s in episode.tactile], dtype=float)
    tac = {e: _SourceLog(K) for e in estimators}
    estimator = single = None
    F = 0
    if frames is not None:
        from .vision.markerset import VisionRecorder, make_vision_estimators

        F = len(frames)
        # a marker set: vision from every marker, and vision_single from the paper's one
        estimator, single = make_vision_estimators(episode, options=vision_options)
        rec_set = VisionRecorder("vision", F)
        rec_single = VisionRecorder("vision_single", F) if single is not None else None
    ft = np.asarray(frames.times, dtype=float) if frames is not None else np.zeros(0)
    vis: dict[str, Any] = {
        "T": _nan_T(F),
        "status": ["lost"] * F,
        "reason": [""] * F,
        "reproj": np.full(F, np.nan),
        "ratio": np.full(F, np.nan),
        "contrast": np.full(F, np.nan),
        "lat": np.full(F, np.nan),
        "corners": np.full((F, 4, 2), np.nan),
        "cands": np.full((F, 2, 4, 4), np.nan),
        "missing": 0,
    }
    src_fused = None
    if fused and estimator is not None:
        from .fusion import FusedEstimator

        default = DEFAULT_ESTIMATOR if DEFAULT_ESTIMATOR in estimators else estimators[0]
        src_fused = fused_from or default
        if src_fused not in estimators:
            raise ValueError(f"fused_from={src_fused!r} is not among estimators {estimators}")
        fusion = FusedEstimator(episode.T_palm_object_initial, params=fusion_params)
        fus_T = _nan_T(K)
        fus_status = ["underdetermined"] * K
        fus_gain = np.full(F, np.nan)
        last_vision_ok_t = -math.inf
    # One timeline: frames before tactile samples at equal times (vision at t is then used by
    # the fused estimate at t).
    events = [(float(t), 0, i) for i, t in enumerate(ft)] + [
        (float(t), 1, k) for k, t in enumerate(tt)
    ]
    events.sort()
    bar = tqdm(
        total=len(events),
        desc=f"run {episode.name}",
        unit="ev",
        disable=not progress,
        leave=False,
        mininterval=0.25,
    )
    t_wall = time.perf_counter()
    prefetch = _Prefetcher(frames) if frames is not None and prefetch_frames else None
    fetch = prefetch.get if prefetch is not None else (frames.get if frames is not None else None)
    try:
        for t, kind, idx in events:
            if kind == 1:
                sample = episode.tactile[idx]
                for e, src in sources.items():
                    u = src.update(sample)
                    tac[e].add(idx, u)
                    if on_update is not None:
                        on_update(f"tactile_{e}", idx, t, u)
                if src_fused is not None:
                    d = tac[src_fused]
                    ok = d.status[idx] == "ok"
                    cov = d.cov[idx] if d.cov is not None else None
                    fus_T[idx] = fusion.touch(
                        t,
                        d.T[idx],
                        ok=ok,
                        covariance=cov if cov is not None and np.isfinite(cov).all() else None,
                    )
                    fus_status[idx] = (
                        "ok" if (ok or t - last_vision_ok_t < 0.5) else "underdetermined"
                    )
                    if on_update is not None:
                        on_update(
                            "fused",
                            idx,
                            t,
                            SourceUpdate._construct(
                                t=t,
                                T_palm_object=fus_T[idx].copy(),
                                status=fus_status[idx],
                                covariance=None,
                                latency_s=math.nan,
                                fitting_error=math.nan,
                                correction=math.nan,
                                fingers=(),
                                ps_object=np.zeros((0, 3)),
                                dropped_fingers=(),
                                message="",
                                extras={},
                            ),
                        )
            else:
                img = fetch(idx)  # type: ignore[misc]  # (frames exist when there are frame events)
                v = None
                if img is None:
                    vis["missing"] += 1
                    vis["reason"][idx] = "missing"
                    if rec_single is not None:
                        rec_single.missing(idx)
                else:
                    v = estimator.estimate(img, t)  # type: ignore[union-attr]
                    rec_set.add(idx, v)
                    if rec_single is not None:
                        rec_single.add(idx, single.estimate(img, t))  # type: ignore[union-attr]
                    vis["status"][idx] = v.status
                    vis["reason"][idx] = v.reason
                    vis["reproj"][idx] = v.reprojection_error_px
                    vis["ratio"][idx] = v.ambiguity_ratio
                    vis["contrast"][idx] = v.edge_contrast
                    vis["lat"][idx] = v.latency_s
                    if v.corners_px is not None:
                        vis["corners"][idx] = v.corners_px
                    if v.status == "ok" and v.T_palm_object is not None:
                        vis["T"][idx] = v.T_palm_object
                        if src_fused is not None:
                            fu = fusion.vision(
                                t,
                                v.T_palm_object,
                                ambiguity_ratio=v.ambiguity_ratio,
                                view_angle_deg=v.view_angle_deg,
                            )
                            fus_gain[idx] = fu.gain_rotation if fu.accepted else 0.0
                            if fu.accepted:
                                last_vision_ok_t = t
                    elif v.status == "ambiguous" and v.Ts_palm_object_candidates is not None:
                        cands = v.Ts_palm_object_candidates[:2]
                        vis["cands"][idx, : len(cands)] = cands
                        if src_fused is not None:
                            fu, _ = fusion.vision_candidates(
                                t, cands, view_angle_deg=v.view_angle_deg
                            )
                            fus_gain[idx] = fu.gain_rotation if fu.accepted else 0.0
                            if fu.accepted:
                                last_vision_ok_t = t
                if on_update is not None:
                    on_update("vision", idx, t, v)
            bar.update(1)
    finally:
        bar.close()
        if prefetch is not None:
            prefetch.stop()
        if frames is not None and hasattr(frames, "close"):
            frames.close()  # a rendered source re-opens on demand (e.g. --save-frames)
    notes["wall_time_s"] = time.perf_counter() - t_wall

    tracks: dict[str, EstimateTrack] = {}
    if episode.gt_t is not None and episode.Ts_palm_object_gt is not None:
        tracks["ground_truth"] = EstimateTrack(
            source="ground_truth",
            t=episode.gt_t,
            Ts_palm_object=episode.Ts_palm_object_gt,
            status=("ok",) * len(episode.gt_t),
        )
    if estimator is not None:
        tracks["vision"] = EstimateTrack(
            source="vision",
            t=ft,
            Ts_palm_object=vis["T"],
            status=tuple(vis["status"]),
            latency_s=vis["lat"],
            extra={
                "reprojection_error_px": vis["reproj"],
                "ambiguity_ratio": vis["ratio"],
                "edge_contrast": vis["contrast"],
                "corners_px": vis["corners"],
                "reason": np.array(vis["reason"], dtype=object),
                "T_candidates": vis["cands"],
                **(rec_set.set_extra() if single is not None else {}),
            },
        )
        if rec_single is not None:
            tracks["vision_single"] = rec_single.track(ft)
            notes["vision_markers"] = len(episode.markers)
        notes["frames_missing"] = vis["missing"]
    contacts: dict[str, Sequence[Array]] = {}
    for e in estimators:
        tracks[f"tactile_{e}"] = tac[e].track(f"tactile_{e}", tt)
        contacts[f"tactile_{e}"] = tac[e].contacts
    if src_fused is not None:
        T = fus_T.copy()
        T[[s != "ok" for s in fus_status]] = np.nan
        tracks["fused"] = EstimateTrack(
            source="fused",
            t=tt,
            Ts_palm_object=T,
            status=tuple(fus_status),
            extra={},
        )
        notes["fused_from"] = f"tactile_{src_fused}"
        notes["fusion_vision_accepted"] = fusion.accepted
        notes["fusion_vision_rejected"] = fusion.rejected
        tracks["vision"].extra["fusion_gain_rotation"] = fus_gain
    occ_t = occ = None
    if frames is not None:
        occ_t = ft
        vf = getattr(frames, "visible_fraction", None)
        occ = np.asarray(vf, dtype=float) if vf is not None else np.full(F, np.nan)
    ep_out = dataclasses.replace(episode, frames=frames) if frames is not None else episode
    result = RunResult(
        episode=ep_out,
        tracks=tracks,
        occlusion_t=occ_t,
        marker_visible_fraction=occ,
        contacts_object=contacts,
    )
    metrics = compute_metrics(result)
    metrics["run"] = {
        "estimators": list(estimators),
        "mode": mode,
        "camera_frames": F,
        "tactile_samples": K,
        **notes,
    }
    result.metrics.update(metrics)
    return result


# --------------------------------------------------------------------------- metrics


def _stats(x: Array) -> dict[str, float | None]:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": None, "mean_abs": None, "min": None, "max": None, "rms": None, "n": 0}
    return {
        "mean": float(x.mean()),
        "mean_abs": float(np.abs(x).mean()),
        "min": float(x.min()),
        "max": float(x.max()),
        "rms": float(np.sqrt(np.mean(x**2))),
        "n": len(x),
    }


def _gt_at(episode: Episode, ts: Array) -> Array | None:
    if episode.gt_t is None or episode.Ts_palm_object_gt is None or len(episode.gt_t) == 0:
        return None
    gt_t = episode.gt_t
    idx = (
        np.clip(np.searchsorted(gt_t, ts), 1, len(gt_t) - 1)
        if len(gt_t) > 1
        else np.zeros(len(ts), dtype=int)
    )
    if len(gt_t) > 1:
        left = gt_t[idx - 1]
        right = gt_t[idx]
        idx = np.where(np.abs(ts - left) <= np.abs(right - ts), idx - 1, idx)
    return episode.Ts_palm_object_gt[idx]


def _at_times(track: EstimateTrack, ts: Array) -> tuple[Array, NDArray[np.bool_]]:
    """The track's latest sample at or before each time (pose, ok)."""
    k = np.searchsorted(track.t, ts + 1e-9, side="right") - 1
    valid = k >= 0
    k = np.clip(k, 0, max(len(track.t) - 1, 0))
    if len(track.t) == 0:
        return _nan_T(len(ts)), np.zeros(len(ts), dtype=bool)
    T = track.Ts_palm_object[k]
    ok = track.ok[k] & valid
    return T, ok


def compute_metrics(result: RunResult) -> dict[str, Any]:
    """Per-source errors against ground truth and vision's losses (what metrics.json holds).

    For every source: ``rotation_about_axis_deg`` (signed error of the angle about the
    manipulation axis, estimate minus truth: mean, mean_abs, min, max, rms) over its ``ok``
    samples; ``rotation_error_deg`` (geodesic); ``translation_error_mm``; ``fraction_lost``
    (samples not ok); ``at_camera_frames`` (the same errors, and the fraction lost, at the
    camera frames' moments, each source taken at its latest sample: both estimators on the same
    moments). Vision also gets ``lost_reasons`` and the ground-truth angle at its first loss.
    """
    ep = result.episode
    axis = np.asarray(ep.manipulation_axis_object, dtype=float)
    T0 = ep.T_palm_object_initial
    out: dict[str, Any] = {"paper_reference": PAPER_REFERENCE, "sources": {}}
    if "physics" in ep.meta:  # a physics episode: the engine's slip, sink, contacts
        out["physics"] = dict(ep.meta["physics"])
    ft = result.occlusion_t
    for name, tr in result.tracks.items():
        m: dict[str, Any] = {"samples": len(tr.t), "ok": int(tr.ok.sum())}
        m["fraction_lost"] = float(1.0 - tr.ok.mean()) if len(tr.t) else None
        gt = _gt_at(ep, tr.t)
        if gt is not None and name != "ground_truth":
            ok = tr.ok & np.all(np.isfinite(tr.Ts_palm_object[:, :3, 3]), axis=1)
            a_est = angle_about_axis_deg(tr.Ts_palm_object[ok], T0, axis)
            a_gt = angle_about_axis_deg(gt[ok], T0, axis)
            m["rotation_about_axis_deg"] = _stats(_wrap_deg(a_est - a_gt))
            m["rotation_error_deg"] = _stats(
                np.asarray(rotation_error_deg(tr.Ts_palm_object[ok, :3, :3], gt[ok, :3, :3]))
            )
            m["translation_error_mm"] = _stats(
                1000 * np.linalg.norm(tr.Ts_palm_object[ok, :3, 3] - gt[ok, :3, 3], axis=1)
            )
            if ft is not None and len(ft):
                T_at, ok_at = _at_times(tr, ft)
                gt_f = _gt_at(ep, ft)
                a1 = angle_about_axis_deg(T_at[ok_at], T0, axis)
                a2 = angle_about_axis_deg(gt_f[ok_at], T0, axis)  # type: ignore[index]
                m["at_camera_frames"] = {
                    "frames": len(ft),
                    "fraction_lost": float(1.0 - ok_at.mean()),
                    "rotation_about_axis_deg": _stats(_wrap_deg(a1 - a2)),
                    "translation_error_mm": _stats(
                        1000 * np.linalg.norm(T_at[ok_at, :3, 3] - gt_f[ok_at, :3, 3], axis=1)  # type: ignore[index]
                    ),
                }
        if tr.latency_s is not None and np.isfinite(tr.latency_s).any():
            m["latency_ms_mean"] = float(np.nanmean(tr.latency_s) * 1000)
        if tr.correction is not None and np.isfinite(tr.correction).any():
            m["correction_eps"] = _stats(tr.correction)
        if tr.fitting_error is not None and np.isfinite(tr.fitting_error).any():
            m["fitting_error_mm"] = _stats(1000 * tr.fitting_error)
        if name in ("vision", "vision_single"):
            reasons = [str(r) for r in tr.extra.get("reason", [])]
            m["lost_reasons"] = {
                r: reasons.count(r) for r in sorted(set(reasons)) if r and r != "ok"
            }
            m["reprojection_error_px"] = _stats(tr.extra.get("reprojection_error_px", np.zeros(0)))
            lost = ~tr.ok
            seen = np.flatnonzero(tr.ok)
            if len(seen) and lost[seen[0] :].any():
                k = seen[0] + int(np.argmax(lost[seen[0] :]))
                m["first_lost_t"] = float(tr.t[k])
                if gt is not None:
                    m["first_lost_at_gt_angle_deg"] = float(
                        angle_about_axis_deg(gt[k : k + 1], T0, axis)[0]
                    )
            if gt is not None:
                a_gt_all = angle_about_axis_deg(gt, T0, axis)
                m["gt_angle_range_deg"] = [float(np.nanmin(a_gt_all)), float(np.nanmax(a_gt_all))]
        out["sources"][name] = m
    if "vision_single" in result.tracks:
        from .vision.markerset import comparison

        out["marker_set_comparison"] = comparison(result, occluded_below=OCCLUDED_BELOW)
    if result.marker_visible_fraction is not None:
        v = np.asarray(result.marker_visible_fraction, dtype=float)
        known = np.isfinite(v)
        out["occlusion"] = {
            "frames": len(v),
            "frames_known": int(known.sum()),
            "visible_fraction_min": float(v[known].min()) if known.any() else None,
            "frames_occluded": int(np.sum(v[known] < OCCLUDED_BELOW)),
            "occluded_below": OCCLUDED_BELOW,
        }
        vt = result.tracks.get("vision")
        if vt is not None and known.any():
            out["occlusion"]["vision_pose_while_partly_hidden"] = int(
                np.sum(vt.ok & known & (v < 0.95))
            )
            out["occlusion"]["vision_pose_while_half_hidden"] = int(
                np.sum(vt.ok & known & (v < 0.5))
            )
            lost = ~vt.ok & known
            out["occlusion"]["vision_lost_while_occluded"] = (
                float(np.sum(lost & (v < OCCLUDED_BELOW)) / np.sum(lost)) if lost.any() else None
            )
    return out


# --------------------------------------------------------------------------- outputs


def _fmt(x: float) -> str:
    return f"{x:.9g}"


def write_estimates_csv(result: RunResult, path: Path) -> None:
    """``t,source,x,y,z,qw,qx,qy,qz,status`` for every track, rows in time order."""
    rows: list[tuple[float, int, list[str]]] = []
    for order, (name, tr) in enumerate(result.tracks.items()):
        ok = tr.ok & np.all(np.isfinite(tr.Ts_palm_object.reshape(len(tr.t), 16)), axis=1)
        pos = np.full((len(tr.t), 3), np.nan)
        quat = np.full((len(tr.t), 4), np.nan)
        if ok.any():
            pos[ok], quat[ok] = T_to_pos_quat(tr.Ts_palm_object[ok])
        for k, t in enumerate(tr.t):
            status = tr.status[k]
            if ok[k]:
                vals = [_fmt(v) for v in (*pos[k], *quat[k])]
            else:
                vals = [""] * 7
                status = status if status != "ok" else "lost"
            rows.append((float(t), order, [f"{t:.6f}", name, *vals, status]))
    rows.sort(key=lambda r: (r[0], r[1]))
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "source", "x", "y", "z", "qw", "qx", "qy", "qz", "status"])
        for _, _, r in rows:
            w.writerow(r)


def write_occlusion_csv(result: RunResult, path: Path) -> None:
    """``t,marker_visible_fraction`` per camera frame (empty fraction where unknown)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "marker_visible_fraction"])
        if result.occlusion_t is None:
            return
        v = result.marker_visible_fraction
        for i, t in enumerate(result.occlusion_t):
            x = np.nan if v is None else float(v[i])
            w.writerow([f"{t:.6f}", "" if not np.isfinite(x) else f"{x:.4f}"])


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _clean(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def write_frames(result: RunResult, out_dir: Path, *, progress: bool = False) -> int:
    """Write every camera frame with the detected marker outline (green: ok, red: rejected,
    with the reason) to ``out_dir/frames/NNNNNN.png``; returns the number written."""
    import cv2
    from tqdm import tqdm

    frames = result.episode.frames
    vt = result.tracks.get("vision")
    if frames is None or vt is None:
        return 0
    d = out_dir / "frames"
    d.mkdir(parents=True, exist_ok=True)
    corners = vt.extra.get("corners_px")
    reasons = vt.extra.get("reason")
    vf = result.marker_visible_fraction
    n = 0
    try:
        for i in tqdm(range(len(frames)), desc="frames", disable=not progress, leave=False):
            img = frames.get(i)
            if img is None:
                continue
            bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            ok = vt.status[i] == "ok"
            color = (0, 200, 0) if ok else (0, 0, 255)
            if corners is not None and np.all(np.isfinite(corners[i])):
                pts = np.round(corners[i]).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(bgr, [pts], True, color, 1, cv2.LINE_AA)
                for j, p in enumerate(corners[i]):
                    cv2.circle(bgr, (int(round(p[0])), int(round(p[1]))), 3 if j else 4, color, 1)
            label = f"t={vt.t[i]:.2f}s vision {vt.status[i]}"
            if not ok and reasons is not None:
                label += f" ({reasons[i]})"
            if vf is not None and np.isfinite(vf[i]):
                label += f"  marker visible {100 * vf[i]:.0f}%"
            cv2.putText(bgr, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
            cv2.imwrite(str(d / f"{i:06d}.png"), bgr)
            n += 1
    finally:
        if hasattr(frames, "close"):
            frames.close()
    return n


def write_outputs(
    result: RunResult, out_dir: str | Path, *, save_frames: bool = False, progress: bool = False
) -> None:
    """Write estimates.csv, occlusion.csv, metrics.json and fig5.png to ``out_dir`` (created).

    ``save_frames`` also writes the camera frames with the detected corners drawn.
    """
    from .figures import fig5

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_estimates_csv(result, out / "estimates.csv")
    write_occlusion_csv(result, out / "occlusion.csv")
    metrics = dict(result.metrics) if result.metrics else compute_metrics(result)
    with open(out / "metrics.json", "w") as f:
        json.dump(_clean(metrics), f, indent=2, default=_json_default, allow_nan=False)
        f.write("\n")
    fig5(result, out / "fig5.png")
    if save_frames:
        write_frames(result, out, progress=progress)
