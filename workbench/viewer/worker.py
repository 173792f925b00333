"""The run computed in a child process, its results streamed back through a pipe.

Simulating a scene, rendering its camera frames and running the estimators is Python work
that holds the GIL: in a thread of the viewer's process it starves the viser server (a tab
that connects waits seconds for its scene). :class:`ProcessRunStream` runs it in a child
process (``multiprocessing`` *spawn*, so nothing of the parent's threads or OpenGL state is
inherited) and the parent only receives:

- ``("skeleton", Playback, sources)`` for a scene file, before anything is simulated: the
  first picture (hand at rest, object at its initial pose, camera, every source listed),
  laid out in the child so that the viewer's process imports nothing heavy to draw it;
- ``("episode", Episode)`` once the scene is simulated (or the session read), its frames
  replaced by a :class:`ReceivedFrames` placeholder (times only);
- ``("updates", [(source, index, t, fields), ...])`` batches of the pipeline's ``on_update``
  calls, each update reduced to the plain fields the viewer shows (:func:`slim_update`);
- ``("frame", i, jpeg, visible_fraction)`` for every camera frame rendered (the shrunk JPEG
  copy :class:`~workbench.viewer.frames.RecordingFrames` keeps);
- ``("done", RunResult, bytes cached, Playback)`` (frames as
  :class:`~workbench.viewer.stream.StoredFrames`, what the cache holds; the child writes the
  cache file and lays out the playback itself) or ``("failed", error)``.

The parent collects these exactly as the in-process :class:`~workbench.viewer.stream.RunStream`
collects its ``on_update`` calls, so the viewer sees the same partial playbacks.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import WorkbenchError
from .stream import RunStream

#: Flush a batch of updates at this many, or this often [s], whichever comes first.
BATCH_UPDATES = 200
BATCH_SECONDS = 0.1

#: The fields of an update the viewer shows (see RunStream._on_update).
_FIELDS = ("status", "T_palm_object", "latency_s", "fitting_error", "correction", "ps_object")
_VISION_FIELDS = ("corners_px", "reason")


class RunProcessError(WorkbenchError):
    """The run's child process failed or ended without a result."""


class ReceivedFrames:
    """Camera frames as they arrive from the child (shrunk JPEG copies): a FrameSource with
    ``_kept`` (what :class:`~workbench.viewer.stream.KeptFrames` reads), ``times`` and the
    marker's ``visible_fraction`` per frame (NaN until received)."""

    def __init__(self, times: NDArray[np.float64]) -> None:
        self.times = np.asarray(times, dtype=float)
        self._kept: dict[int, bytes] = {}
        self.visible_fraction = np.full(len(self.times), np.nan)

    def __len__(self) -> int:
        return len(self.times)

    def put(self, i: int, jpeg: bytes, visible_fraction: float) -> None:
        self._kept[i] = jpeg
        self.visible_fraction[i] = visible_fraction

    def get(self, i: int) -> NDArray[np.uint8] | None:
        import cv2

        data = self._kept.get(i)
        if data is None:
            return None
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:  # not a JPEG after all: no frame rather than a crash
            return None
        return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def slim_update(source: str, u: Any) -> dict[str, Any] | None:
    """The fields of a pipeline update the viewer shows, as plain values (picklable, small):
    status, pose, latency, fitting error and eps (Eq 13, Eq 9), the object-frame contacts;
    for vision the detected corners, the reason and the candidate poses."""
    if u is None:
        return None
    out: dict[str, Any] = {}
    # Arrays are copied: the update is sent later, in a batch, and an estimator may keep
    # working in the array it handed out.
    for name in _FIELDS:
        v = getattr(u, name, None)
        if v is not None:
            out[name] = np.array(v, dtype=float) if isinstance(v, np.ndarray) else v
    if source == "vision":
        for name in _VISION_FIELDS:
            v = getattr(u, name, None)
            if v is not None:
                out[name] = np.array(v, dtype=float) if isinstance(v, np.ndarray) else v
        cands = getattr(u, "Ts_palm_object_candidates", None)
        if cands is None:
            cands = getattr(u, "T_candidates", None)
        if cands is not None:
            out["T_candidates"] = np.asarray(cands, dtype=float)
    return out


def _exit_with_parent(period_s: float = 0.5) -> None:
    """End this process as soon as its parent is gone (it is re-parented: the pid changes)."""
    import os

    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(period_s)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _child(conn: Any, target: str, options: dict[str, Any], cache_path: str | None) -> None:
    """The child process: simulate (or read), run, stream everything back, cache the result.

    It runs at the viewer's priority: it makes the first picture too, and a lower one
    (tried: ``nice`` +5) starved it behind other work on a busy machine (a 13 s test run
    took 106 s) while the viewer's process, which only serves, needs little CPU. It ends
    when the viewer's process does (however that ends: Ctrl-C, a kill), not at its next
    message: a watchdog thread compares the parent's pid."""
    _exit_with_parent()
    try:
        from .frames import RecordingFrames
        from .runs import load_episode, run_for_viewer, with_recorded_frames
        from .stream import save_cached, storable

        p = Path(target)
        if p.is_file() and p.suffix.lower() == ".toml":
            # The first picture from the scene file alone, before anything is simulated,
            # laid out here so that the viewer's process imports nothing heavy for it.
            from ..scene import load_scene
            from ..sim import simulate
            from .layers import object_geometry
            from .stream import expected_sources, skeleton_from_scene, skeleton_playback

            sc = load_scene(p)
            skel, t_base = skeleton_from_scene(p, scene=sc)
            geometry = object_geometry(skel.surface.to_trimesh())
            skel = replace(skel, meta={"viewer_geometry": geometry})
            sources = expected_sources(
                options["estimators"], vision=options["vision"], fused=options["fused"],
                episode=skel,
            )  # fmt: skip
            conn.send(("skeleton", skeleton_playback(skel, sources, t_base=t_base), sources))
            if options["vision"]:  # the camera frames render beside the simulation
                from ..render.ahead import simulate_rendering

                ep = simulate_rendering(sc, noise_percent=options["noise"], seed=options["seed"])
            else:
                ep = simulate(sc, noise_percent=options["noise"], seed=options["seed"])
            ep = replace(ep, meta={**ep.meta, "viewer_geometry": geometry})
        else:
            ep = load_episode(target, noise=options["noise"], seed=options["seed"])
        ep = with_recorded_frames(ep, vision=options["vision"])
        rec = ep.frames if isinstance(ep.frames, RecordingFrames) else None
        shown = replace(ep, frames=ReceivedFrames(rec.times) if rec is not None else None)
        shown = replace(shown, meta={k: v for k, v in ep.meta.items() if k != "hand"})
        conn.send(("episode", shown))
        batch: list[tuple[str, int, float, Any]] = []
        last = time.perf_counter()
        sent = 0

        def flush() -> None:
            nonlocal last
            if batch:
                conn.send(("updates", list(batch)))
                batch.clear()
            last = time.perf_counter()

        def on_update(source: str, index: int, t: float, u: Any) -> None:
            nonlocal sent
            if rec is not None and len(rec._kept) > sent:
                with rec._lock:
                    new = list(rec._kept.items())[sent:]
                vf = getattr(rec.inner, "visible_fraction", None)
                for i, jpeg in new:
                    f = float(vf[i]) if vf is not None and i < len(vf) else float("nan")
                    conn.send(("frame", i, jpeg, f))
                sent += len(new)
            # A batch ends only between two instants, so that the parent never sees a step
            # where some sources have reported and others not yet.
            due = len(batch) >= BATCH_UPDATES or time.perf_counter() - last > BATCH_SECONDS
            if due and batch and batch[-1][2] != t:
                flush()
            batch.append((source, index, t, slim_update(source, u)))

        result = run_for_viewer(
            ep, estimators=options["estimators"], mode=options["mode"],
            vision=options["vision"], fused=options["fused"], on_update=on_update,
            recorded=True,
        )  # fmt: skip
        flush()
        from .playback import build_playback

        out = storable(result)
        final = out if out is not None else result
        playback = build_playback(final)  # laid out here, not in the viewer's process
        size = 0
        if cache_path is not None and out is not None:
            try:
                size = save_cached(out, Path(cache_path), stored=True, playback=playback)
            except Exception as e:  # a cache that cannot be written is no error of the run
                print(f"workbench viewer: could not cache the run: {type(e).__name__}: {e}")
        conn.send(("done", final, size, playback))
    except BaseException as e:
        try:
            conn.send(("failed", e))
        except Exception:
            conn.send(("failed", RunProcessError(f"{type(e).__name__}: {e}")))
    finally:
        conn.close()


class ProcessRunStream(RunStream):
    """A :class:`RunStream` whose work runs in a child process (see the module docstring).

    Args:
        target: a scene .toml or a session folder.
        options: ``estimators``, ``mode``, ``vision``, ``fused``, ``noise``, ``seed``.
        cache_path: where the child saves the finished run (None: no cache).
        fallback_frames: frames to show when the child records none (a session's images
            with vision off).
    """

    def __init__(
        self,
        target: str | Path,
        options: dict[str, Any],
        *,
        cache_path: Path | None = None,
        fallback_frames: Any = None,
    ) -> None:
        super().__init__(lambda: None, lambda *a, **k: None, cache_path=cache_path)  # type: ignore[arg-type,return-value]
        self.target = str(target)
        self.options = dict(options)
        self.fallback_frames = fallback_frames
        self._proc: Any = None
        self._conn: Any = None
        #: ``(Playback, sources)`` of the scene file alone, once the child has sent it
        self.skeleton: tuple[Any, tuple[str, ...]] | None = None
        self._skeleton_event = threading.Event()

    def wait_skeleton(self, timeout: float | None = None) -> tuple[Any, tuple[str, ...]]:
        """The skeleton playback and sources the child makes from the scene file first;
        raises the child's error when it failed before (a bad scene file)."""
        self._skeleton_event.wait(timeout)
        if self.skeleton is not None:
            return self.skeleton
        if self.error is not None:
            raise self.error
        raise RunProcessError(f"no first picture of {self.target} after {timeout} s")

    def start(self) -> ProcessRunStream:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        cache = str(self.cache_path) if self.cache_path is not None else None
        # Not a daemon: the run may start processes of its own (a render pool), which a
        # daemonic process may not. It ends with this process all the same: close() at exit
        # (atexit, Ctrl-C), else its watchdog (a kill).
        self._proc = ctx.Process(
            target=_child, args=(child, self.target, self.options, cache),
            name="workbench-run", daemon=False,
        )  # fmt: skip
        self.state = "preparing"
        self._proc.start()
        import atexit

        atexit.register(self.close)
        child.close()
        self._conn = parent
        self._thread = threading.Thread(target=self._receive, name="run-receiver", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the child (the viewer quits before the run is done)."""
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)

    def _receive(self) -> None:
        conn = self._conn
        try:
            while True:
                try:
                    msg = conn.recv()
                except EOFError:
                    break
                kind = msg[0]
                if kind == "skeleton":
                    self.skeleton = (msg[1], tuple(msg[2]))
                    self._skeleton_event.set()
                elif kind == "episode":
                    ep = msg[1]
                    if ep.frames is None and self.fallback_frames is not None:
                        ep = replace(ep, frames=self.fallback_frames)
                    with self._lock:
                        self.episode = ep
                        self.episode_s = time.perf_counter() - self.started
                        self._version += 1
                    self.state = "running"
                elif kind == "updates":
                    for source, index, t, u in msg[1]:
                        self._on_update(source, index, t, u)
                elif kind == "frame":
                    frames = self.episode.frames if self.episode is not None else None
                    if isinstance(frames, ReceivedFrames):
                        with self._lock:
                            frames.put(msg[1], msg[2], msg[3])
                            self._version += 1
                elif kind == "done":
                    with self._lock:
                        self.result = msg[1]
                        self.cache_bytes = int(msg[2])
                        self.final_playback = msg[3]
                        self.ready_s = time.perf_counter() - self.started
                        self.state = "done"
                        self._version += 1
                    return
                elif kind == "failed":
                    err = msg[1]
                    self.error = err if isinstance(err, BaseException) else RunProcessError(err)
                    self.state = "failed"
                    self._version += 1
                    return
        except BaseException as e:
            self.error = e
            self.state = "failed"
            self._version += 1
            return
        finally:
            conn.close()
            self._skeleton_event.set()  # nobody waits for a skeleton that cannot come
        if self._proc is not None:
            self._proc.join(5.0)
        code = None if self._proc is None else self._proc.exitcode
        self.error = RunProcessError(
            f"the run's process ended without a result (exit code {code}) for {self.target}"
        )
        self.state = "failed"
        self._version += 1
