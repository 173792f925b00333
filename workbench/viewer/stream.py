"""A run shown while it is computed, and the cache that makes the second start instant.

:class:`RunStream` runs ``make_episode()`` (simulate a scene, read a session) and then
:func:`workbench.pipeline.run_episode` in a background thread, collecting every source's
updates through the pipeline's ``on_update`` hook. :meth:`RunStream.playback` hands out what
exists so far as a :class:`~workbench.viewer.playback.Playback` (every source truncated to the
samples computed, ``available_until`` where results end, ``progress``): the viewer shows the
hand, the object at its initial pose, the camera and the panels from a :func:`skeleton`
before anything is computed, then the timeline grows.

The finished run is kept in the user's cache directory (``$XDG_CACHE_HOME/workbench/runs``,
else ``~/.cache/workbench/runs``; ``WORKBENCH_CACHE_DIR`` overrides), keyed by the scene's
content, the run options and the code version (a hash of the package's source files), so a
second ``workbench demo`` on the same code and scene starts from it.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import Episode, EstimateTrack, RunResult
from .playback import Playback, build_playback

Array = NDArray[np.float64]

#: Bump when the cached file's layout changes.
CACHE_FORMAT = 2


# --------------------------------------------------------------------------- the cache


def cache_dir() -> Path:
    """Where finished runs are kept (see the module docstring)."""
    env = os.environ.get("WORKBENCH_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "workbench" / "runs"


_CODE_VERSION: str | None = None


def code_version() -> str:
    """A hash of the workbench package's source and data files (any edit changes it)."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        import workbench

        root = Path(workbench.__file__).parent
        h = hashlib.sha256(getattr(workbench, "__version__", "").encode())
        for p in sorted(root.rglob("*")):
            if p.is_file() and p.suffix in (".py", ".toml", ".urdf", ".stl", ".obj", ".json"):
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
        _CODE_VERSION = h.hexdigest()[:16]
    return _CODE_VERSION


def cache_key(scene_path: str | Path, options: dict[str, Any]) -> str:
    """Key of a run: the scene file's bytes (and those of files beside it that it may name:
    meshes, hands), the options, the code version."""
    p = Path(scene_path)
    h = hashlib.sha256()
    h.update(p.read_bytes())
    for name, value in sorted(options.items()):
        h.update(f"{name}={value!r};".encode())
    h.update(code_version().encode())
    h.update(f"format={CACHE_FORMAT}".encode())
    return h.hexdigest()[:24]


class StoredFrames:
    """Camera frames kept as JPEG bytes (what a cached run carries): a FrameSource."""

    def __init__(self, times: Array, jpegs: list[bytes | None], visible_fraction: Array) -> None:
        self.times = np.asarray(times, dtype=float)
        self.jpegs = list(jpegs)
        self.visible_fraction = np.asarray(visible_fraction, dtype=float)

    def __len__(self) -> int:
        return len(self.times)

    def get(self, i: int) -> NDArray[np.uint8] | None:
        import cv2

        data = self.jpegs[i]
        if data is None:
            return None
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def storable(result: RunResult) -> RunResult | None:
    """``result`` as the cache holds it: frames as their kept JPEG copies
    (:class:`StoredFrames`), the episode's non-data ``meta["hand"]`` (meshes, a ray index,
    rebuilt from ``hand_urdf`` when needed) left out and the object's drawing arrays added
    (``meta["viewer_geometry"]``, a :class:`~workbench.viewer.layers.ObjectGeometry`) so a
    cached start needs no trimesh; None when its frames have no kept
    copies (they could not be stored without rendering them again)."""
    frames = result.episode.frames
    stored = None
    if frames is not None and len(frames):
        if isinstance(frames, StoredFrames):
            stored = frames
        else:
            kept = getattr(frames, "_kept", None)
            if kept is None:
                return None
            vf = getattr(frames, "visible_fraction", None)
            stored = StoredFrames(
                np.asarray(frames.times, dtype=float),
                [kept.get(i) for i in range(len(frames))],
                np.full(len(frames), np.nan) if vf is None else np.asarray(vf, dtype=float),
            )
    from .layers import object_geometry

    meta = {k: v for k, v in result.episode.meta.items() if k != "hand"}
    if "viewer_geometry" not in meta:  # drawn from these arrays, without trimesh
        meta["viewer_geometry"] = object_geometry(result.episode.surface.to_trimesh())
    ep = replace(result.episode, frames=stored, meta=meta)
    return replace(result, episode=ep)


def save_cached(
    result: RunResult, path: Path, *, stored: bool = False, playback: Playback | None = None
) -> int:
    """Write a finished run (frames as the kept JPEG copies) to ``path``; returns bytes
    (0: not cached, see :func:`storable`). ``stored``: ``result`` is already storable.
    ``playback``: its :func:`build_playback` of the stored result, kept beside it so that a
    cached start lays nothing out again."""
    out = result if stored else storable(result)
    if out is None:
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    data: dict[str, Any] = {"format": CACHE_FORMAT, "result": out}
    if playback is not None:
        data["playback"] = playback
    with open(tmp, "wb") as f:
        pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(path)
    return path.stat().st_size


def _load(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
    except Exception:
        return None
    if not isinstance(data, dict) or data.get("format") != CACHE_FORMAT:
        return None
    if not isinstance(data.get("result"), RunResult):
        return None
    return data


def load_cached(path: Path) -> RunResult | None:
    """The run cached at ``path``, or None (missing, another format, unreadable)."""
    data = _load(path)
    return None if data is None else data["result"]


def load_cached_playback(path: Path) -> Playback | None:
    """The playback of the run cached at ``path`` (laid out when it was cached, else now),
    or None (missing, another format, unreadable)."""
    data = _load(path)
    if data is None:
        return None
    pb = data.get("playback")
    return pb if isinstance(pb, Playback) else build_playback(data["result"])


# --------------------------------------------------------------------------- skeleton


def expected_sources(
    estimators: Sequence[str], *, vision: bool, fused: bool, episode: Any
) -> tuple[str, ...]:
    """The sources a run will have (so the viewer draws them all from the start)."""
    out = ["ground_truth", *(f"tactile_{e}" for e in estimators)]
    has_vision = (
        vision
        and getattr(episode, "camera", None) is not None
        and (getattr(episode, "marker", None) is not None or getattr(episode, "markers", None))
    )
    if has_vision and fused:
        out.append("fused")
    if has_vision:
        out.append("vision")
    return tuple(out)


def _empty_track(name: str) -> EstimateTrack:
    return EstimateTrack(source=name, t=np.zeros(0), Ts_palm_object=np.zeros((0, 4, 4)), status=())


def skeleton_from_scene(scene_path: str | Path, *, scene: Any = None) -> tuple[Episode, Array]:
    """The episode to draw before the simulation: object, initial pose (the only truth known
    yet), camera, marker, hand (at rest), and the scene's tactile time base. ``scene``: the
    file already loaded (:func:`workbench.scene.load_scene`)."""
    from ..scene import load_scene

    sc = scene if scene is not None else load_scene(scene_path)
    try:
        t = np.asarray(sc.motion.tactile_times(), dtype=float)
    except Exception:
        t = np.zeros(0)
    if len(t) == 0:
        t = np.array([0.0])
    ep = Episode(
        name=sc.name,
        surface=sc.surface,
        T_palm_object_initial=sc.T_palm_object,
        tactile=(),
        gt_t=np.array([float(t[0])]),
        Ts_palm_object_gt=sc.T_palm_object[None],
        camera=sc.camera,
        marker=sc.marker,
        hand_urdf=sc.hand.urdf if sc.hand is not None else None,
        manipulation_axis_object=sc.manipulation_axis_object,
    )
    return ep, t


def skeleton_playback(
    episode: Episode, sources: Sequence[str], *, t_base: Array | None = None
) -> Playback:
    """A playback with the episode and no results yet (every source empty)."""
    tracks: dict[str, EstimateTrack] = {}
    for name in sources:
        if name == "ground_truth":
            if episode.gt_t is not None and episode.Ts_palm_object_gt is not None:
                tracks[name] = EstimateTrack(
                    source=name, t=episode.gt_t, Ts_palm_object=episode.Ts_palm_object_gt,
                    status=("ok",) * len(episode.gt_t),
                )  # fmt: skip
            continue
        tracks[name] = _empty_track(name)
    if t_base is None and not episode.tactile:
        t_base = np.array([0.0])
    t0 = float(t_base[0]) if t_base is not None else float(episode.tactile[0].t)
    result = RunResult(episode=episode, tracks=tracks)
    return build_playback(result, until=t0, progress=0.0, t_base=t_base)


# --------------------------------------------------------------------------- streaming


class KeptFrames:
    """The frames a :class:`~workbench.viewer.frames.RecordingFrames` has kept so far, read
    without ever rendering one (the pipeline's thread owns the renderer while it runs):
    ``get(i)`` is None and ``pending(i)`` True for a frame not rendered yet."""

    def __init__(self, recording: Any) -> None:
        self.recording = recording
        self.times = recording.times

    def __len__(self) -> int:
        return len(self.recording)

    @property
    def visible_fraction(self) -> Any:
        return getattr(self.recording, "visible_fraction", None)

    def pending(self, i: int) -> bool:
        return i not in self.recording._kept

    def get(self, i: int) -> NDArray[np.uint8] | None:
        if self.pending(i):
            return None
        return self.recording.get(i)


@dataclass
class _Collected:
    """One source's updates so far (preallocated to its sample count)."""

    t: Array
    T: Array
    status: list[str]
    fit: Array
    eps: Array
    lat: Array
    extra: dict[str, Any] = field(default_factory=dict)
    contacts: list[Array] = field(default_factory=list)
    n: int = 0


def _field(u: Any, name: str, default: Any = None) -> Any:
    if isinstance(u, dict):
        return u.get(name, default)
    return getattr(u, name, default)


class RunStream:
    """Computes a run in a background thread and hands out what exists so far.

    Args:
        make_episode: returns the episode (simulates the scene, reads the session).
        run: computes the run; called as ``run(episode, on_update=...)`` and must return the
            RunResult (e.g. :func:`workbench.viewer.runs.run_for_viewer` with options bound).
        cache_path: where to save the finished run (None: no cache).
    """

    def __init__(
        self,
        make_episode: Callable[[], Episode],
        run: Callable[..., RunResult],
        *,
        cache_path: Path | None = None,
    ) -> None:
        self.make_episode = make_episode
        self.run = run
        self.cache_path = cache_path
        self.state = "starting"
        self.error: BaseException | None = None
        self.episode: Episode | None = None
        self.result: RunResult | None = None
        self.t_until = -np.inf
        self.started = time.perf_counter()
        self.ready_s: float | None = None
        self.episode_s: float | None = None
        self.cache_bytes = 0
        self._lock = threading.Lock()
        self._data: dict[str, _Collected] = {}
        self._events_total = 1
        self._events_done = 0
        self._counted: str | None = None
        self._kept_view: KeptFrames | None = None
        self._version = 0
        self._thread = threading.Thread(target=self._work, name="run-stream", daemon=True)

    def start(self) -> RunStream:
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    @property
    def done(self) -> bool:
        return self.state in ("done", "failed")

    @property
    def version(self) -> int:
        """Changes whenever there is more to show."""
        return self._version

    def _work(self) -> None:
        try:
            self.state = "preparing"
            ep = self.make_episode()
            with self._lock:
                self.episode = ep
                self.episode_s = time.perf_counter() - self.started
                self._version += 1
            self.state = "running"
            result = self.run(ep, on_update=self._on_update)
            ready = time.perf_counter() - self.started
            if self.cache_path is not None:  # written before "done": a quit after it keeps it
                try:
                    self.cache_bytes = save_cached(result, self.cache_path)
                except Exception as e:  # a cache that cannot be written is no error of the run
                    print(f"workbench viewer: could not cache the run: {type(e).__name__}: {e}")
            with self._lock:
                self.result = result
                self.state = "done"
                self.ready_s = ready
                self._version += 1
        except BaseException as e:
            self.error = e
            self.state = "failed"
            self._version += 1

    # ----------------------------------------------------------------- collecting
    def _collector(self, source: str, ep: Episode) -> _Collected:
        if source == "vision":
            frames = ep.frames
            t = np.asarray(frames.times, dtype=float) if frames is not None else np.zeros(0)
        else:
            t = np.array([s.t for s in ep.tactile], dtype=float)
        n = len(t)
        c = _Collected(
            t=t,
            T=np.full((n, 4, 4), np.nan),
            status=["none"] * n,
            fit=np.full(n, np.nan),
            eps=np.full(n, np.nan),
            lat=np.full(n, np.nan),
        )
        if source == "vision":
            c.extra = {"corners_px": np.full((n, 4, 2), np.nan), "reason": [""] * n}
        return c

    def _on_update(self, source: str, index: int, t: float, u: Any) -> None:
        ep = self.episode
        assert ep is not None
        with self._lock:
            if not self._data:
                nf = len(ep.frames) if ep.frames is not None else 0
                self._events_total = max(1, len(ep.tactile) + nf)
            c = self._data.get(source)
            if c is None:
                c = self._data[source] = self._collector(source, ep)
            if not 0 <= index < len(c.t):
                return
            status = str(_field(u, "status", "lost")) if u is not None else "lost"
            T = _field(u, "T_palm_object")
            c.status[index] = status
            if status == "ok" and T is not None:
                c.T[index] = np.asarray(T, dtype=float)
            lat = _field(u, "latency_s")
            if lat is not None:
                c.lat[index] = float(lat)
            est = _field(u, "estimate")
            fit = _field(u, "fitting_error", getattr(est, "fitting_error", None))
            eps = _field(u, "correction", getattr(est, "correction", None))
            if fit is not None:
                c.fit[index] = float(fit)
            if eps is not None:
                c.eps[index] = float(eps)
            ps = _field(u, "ps_object")
            if ps is not None and source.startswith("tactile_"):
                c.contacts.append(np.asarray(ps, dtype=float))
            if source == "vision" and u is not None:
                corners = _field(u, "corners_px")
                if corners is not None:
                    c.extra["corners_px"][index] = np.asarray(corners, dtype=float).reshape(4, 2)
                c.extra["reason"][index] = str(_field(u, "reason", ""))
                cands = _field(u, "T_candidates")
                if cands is not None:
                    arr = np.asarray(cands, dtype=float)
                    if "T_candidates" not in c.extra:
                        c.extra["T_candidates"] = np.full((len(c.t), *arr.shape), np.nan)
                    c.extra["T_candidates"][index] = arr
            c.n = max(c.n, index + 1)
            if self._counted is None and source.startswith("tactile_"):
                self._counted = source
            if source in ("vision", self._counted):
                self._events_done += 1
            self.t_until = max(self.t_until, float(t))
            self._version += 1

    # ----------------------------------------------------------------- output
    @property
    def progress(self) -> float:
        if self.state == "done":
            return 1.0
        return min(0.999, self._events_done / self._events_total)

    def partial_result(self) -> RunResult | None:
        """What is computed so far as a RunResult (None before the episode exists)."""
        with self._lock:
            if self.result is not None:
                return self.result
            ep = self.episode
            if ep is None:
                return None
            tracks: dict[str, EstimateTrack] = {}
            if ep.gt_t is not None and ep.Ts_palm_object_gt is not None:
                tracks["ground_truth"] = EstimateTrack(
                    source="ground_truth", t=ep.gt_t, Ts_palm_object=ep.Ts_palm_object_gt,
                    status=("ok",) * len(ep.gt_t),
                )  # fmt: skip
            contacts: dict[str, Any] = {}
            occ_t = occ = None
            for name, c in self._data.items():
                n = c.n
                extra = {}
                for k, v in c.extra.items():
                    extra[k] = np.array(v[:n], dtype=object) if isinstance(v, list) else v[:n]
                tracks[name] = EstimateTrack(
                    source=name, t=c.t[:n], Ts_palm_object=c.T[:n].copy(),
                    status=tuple(c.status[:n]),
                    fitting_error=c.fit[:n].copy() if name.startswith("tactile_") else None,
                    correction=c.eps[:n].copy() if name.startswith("tactile_") else None,
                    latency_s=c.lat[:n].copy(), extra=extra,
                )  # fmt: skip
                if name.startswith("tactile_"):
                    contacts[name] = list(c.contacts[:n])
                if name == "vision" and ep.frames is not None:
                    occ_t = c.t[:n]
                    vf = getattr(ep.frames, "visible_fraction", None)
                    occ = (
                        np.asarray(vf, dtype=float)[:n].copy()
                        if vf is not None
                        else np.full(n, np.nan)
                    )
            if ep.frames is not None and len(ep.frames) and hasattr(ep.frames, "_kept"):
                if self._kept_view is None:
                    self._kept_view = KeptFrames(ep.frames)
                ep = replace(ep, frames=self._kept_view)
            return RunResult(
                episode=ep,
                tracks=tracks,
                occlusion_t=occ_t,
                marker_visible_fraction=occ,
                contacts_object=contacts,
            )

    def playback(self, sources: Sequence[str] = ()) -> Playback | None:
        """The playback of what exists (complete once done); None before the episode.
        ``sources`` not started yet appear as empty tracks (the viewer draws them all)."""
        r = self.partial_result()
        if r is None:
            return None
        if self.state == "done":
            final = getattr(self, "final_playback", None)
            return final if final is not None else build_playback(r)
        tracks = dict(r.tracks)
        for name in sources:
            if name not in tracks:
                tracks[name] = _empty_track(name)
        ordered = {n: tracks[n] for n in sources if n in tracks}
        ordered.update({n: tr for n, tr in tracks.items() if n not in ordered})
        r = replace(r, tracks=ordered)
        until = (
            self.t_until
            if np.isfinite(self.t_until)
            else float(r.episode.tactile[0].t if r.episode.tactile else 0.0)
        )
        return build_playback(r, until=until, progress=self.progress)


# --------------------------------------------------------------------------- commands


def run_options(
    estimators: Sequence[str],
    *,
    mode: str = "anchored",
    vision: bool = True,
    fused: bool = True,
    noise: float | None = None,
    seed: int | None = None,
) -> dict[str, Any]:
    """The options of a viewer run (what its cache key covers)."""
    return {
        "estimators": tuple(estimators), "mode": mode, "vision": vision, "fused": fused,
        "noise": noise, "seed": seed,
    }  # fmt: skip


def cache_path_for(target: str | Path, options: dict[str, Any]) -> Path | None:
    """Where the finished run of a scene file with ``options`` is cached (None: a session
    folder, not cached)."""
    p = Path(target)
    if not p.is_file():
        return None
    return cache_dir() / f"{p.stem}-{cache_key(p, options)}.pkl"


def first_playback(
    target: str | Path, options: dict[str, Any]
) -> tuple[Playback, tuple[str, ...], Episode | None]:
    """What a tab draws before anything is computed: ``(skeleton playback, sources, the
    session's episode or None)``. A scene file gives the object at its initial pose, the
    hand at rest, the camera (no simulation); a session folder is read (it is the data)."""
    from .runs import load_episode

    p = Path(target)
    if p.is_file():
        skel, t_base = skeleton_from_scene(p)
        session = None
    else:
        session = load_episode(p, noise=options["noise"], seed=options["seed"])
        skel, t_base = session, None
    sources = expected_sources(
        options["estimators"], vision=options["vision"], fused=options["fused"], episode=skel
    )
    return skeleton_playback(skel, sources, t_base=t_base), sources, session


def prepare(
    target: str | Path,
    *,
    estimators: Sequence[str],
    mode: str = "anchored",
    vision: bool = True,
    fused: bool = True,
    noise: float | None = None,
    seed: int | None = None,
    use_cache: bool = True,
    progress: bool = False,
    process: bool = False,
) -> tuple[Playback, RunStream | None, tuple[str, ...], str]:
    """What ``demo``/``view`` serve for ``target`` (a scene .toml or a session folder):
    ``(first playback, stream or None, sources, how)``. From the cache when an identical run
    is there (``stream`` None, the playback complete); else a skeleton at once and a started
    :class:`RunStream` (saving the finished run to the cache of a scene file); ``process``:
    the run in a child process (:class:`~workbench.viewer.worker.ProcessRunStream`), else in a
    thread of this one."""
    from .runs import load_episode, run_for_viewer, with_recorded_frames

    p = Path(target)
    options = run_options(estimators, mode=mode, vision=vision, fused=fused, noise=noise, seed=seed)
    cache_path = cache_path_for(p, options)
    if cache_path is not None and use_cache:
        cached = load_cached_playback(cache_path)
        if cached is not None:
            return cached, None, tuple(cached.tracks), "cache"

    first, sources, session = first_playback(p, options)
    stream: RunStream
    if process:
        from .worker import ProcessRunStream

        stream = ProcessRunStream(
            p, options, cache_path=cache_path,
            fallback_frames=session.frames if session is not None else None,
        ).start()  # fmt: skip
        return first, stream, sources, "computing"

    def make_episode() -> Episode:
        ep = session if session is not None else load_episode(p, noise=noise, seed=seed)
        return with_recorded_frames(ep, vision=vision)  # frames shown as they are made

    def run(episode: Episode, *, on_update: Callable[..., None]) -> RunResult:
        return run_for_viewer(
            episode, estimators=estimators, mode=mode, vision=vision, fused=fused,
            progress=progress, on_update=on_update, recorded=True,
        )  # fmt: skip

    stream = RunStream(make_episode, run, cache_path=cache_path).start()
    return first, stream, sources, "computing"
