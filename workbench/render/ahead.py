"""Render a simulated episode's camera frames while it is being simulated.

``workbench run`` used to simulate a scene, then render its frames while the estimators ran:
on 2 cores the simulation (Python, one core) left the other idle, and the rendering (Mesa's
llvmpipe, on the CPU) then set the pace of the rest. :func:`simulate_rendering` overlaps them:
the simulation hands each camera step's joint angles to a background thread, which renders
that frame at once (the GL work runs outside the interpreter lock, beside the simulation) and
keeps it until the pipeline reads it. The frames, their noise (drawn from the episode's seed
and the frame index alone) and their occlusion are exactly those the pipeline would render
itself (:class:`workbench.render.RenderedFrameSource`, the same instance; a test compares them).

The result is the simulated :class:`workbench.episode.Episode` with ``frames`` set to a
:class:`AheadFrames`, a frame source: ``get(i)`` waits for frame ``i``, hands it over and
forgets it (a frame read again, e.g. by ``--save-frames``, is rendered again on demand).
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import Episode
from ..errors import RenderError

__all__ = ["AheadFrames", "quick_handoff", "simulate_rendering"]

#: Most rendered frames held before the pipeline reads them (640x480 RGB: 0.9 MB each); past
#: this, the thread waits (the simulation never does).
MAX_HELD_FRAMES = 1200


class AheadFrames:
    """A frame source filled by a background thread as the simulation reaches each frame."""

    def __init__(self, *, process: bool | None = None) -> None:
        #: render in a child process (no interpreter lock shared with the simulation) or in
        #: a thread; None: a process unless this one is daemonic (a Dask or pool worker)
        if process is None:
            import multiprocessing

            process = not multiprocessing.current_process().daemon
        self.process = bool(process)
        #: CPU seconds the render process has used (process mode), for benchmarks
        self.render_cpu_s = float("nan")
        self._proc: Any = None
        self._conn: Any = None
        self._src: Any = None
        self._cam_of_step: dict[int, int] = {}
        self._todo: deque[tuple[int, NDArray[np.float64]]] = deque()
        self._held: dict[int, NDArray[np.uint8]] = {}
        self._done: set[int] = set()
        self._cond = threading.Condition()
        self._error: BaseException | None = None
        self._closed = False
        self._finished = False
        self._thread: threading.Thread | None = None
        self._names: list[str] = []
        self._hand: Any = None
        self._stub: Episode | None = None

    # -------------------------------------------------------------- fed by the simulation
    def start(self, stub: Episode) -> None:
        """``simulate``'s ``on_start``: the timeline, camera and hand, before the first step."""
        from .offscreen import RenderedFrameSource

        hand = stub.meta.get("hand")
        self._stub = stub
        assert stub.camera is not None
        self._shape = (stub.camera.height, stub.camera.width, 3)
        self._src = RenderedFrameSource(stub)
        self.times: NDArray[np.float64] = self._src.times
        self._src.hand = hand  # the stub has no joints yet: the thread poses the links
        self._hand = hand
        self._names = list(hand.joint_names) if hand is not None else []
        assert stub.gt_t is not None
        ks = np.searchsorted(stub.gt_t, self._src.times - 1e-9)
        ks = np.clip(ks, 0, len(stub.gt_t) - 1)
        if not np.allclose(stub.gt_t[ks], self._src.times, atol=1e-9):
            raise RenderError("camera times are not steps of the simulation's timeline")
        self._cam_of_step = {int(k): i for i, k in enumerate(ks)}
        if self.process:
            try:
                self._start_process(stub)
            except Exception:  # e.g. an episode that cannot be pickled: render in a thread
                self.process = False
        target = self._feed if self.process else self._run
        self._thread = threading.Thread(target=target, name="render-ahead", daemon=True)
        self._thread.start()

    def _start_process(self, stub: Episode) -> None:
        import multiprocessing
        import pickle

        payload = pickle.dumps(stub, protocol=pickle.HIGHEST_PROTOCOL)
        ctx = multiprocessing.get_context("spawn")  # never fork a process holding GL state
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker, args=(child, payload), name="render-ahead", daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent

    def _feed(self) -> None:
        """Process mode: send the queued frames' poses to the child (this thread) while a
        second thread takes its frames back: one thread doing both deadlocks when each side
        waits for the other to read (a frame is larger than the pipe's buffer)."""
        conn = self._conn
        assert self._stub is not None
        self._sent = 0
        self._got = 0
        self._fed_all = False
        rx = threading.Thread(target=self._take, name="render-ahead-rx", daemon=True)
        rx.start()
        try:
            while True:
                with self._cond:
                    while not (self._closed or self._todo or self._finished):
                        self._cond.wait(0.2)
                    while (
                        not self._closed
                        and len(self._held) + self._sent - self._got >= MAX_HELD_FRAMES
                    ):
                        self._cond.wait(0.2)
                    if self._closed or (self._finished and not self._todo):
                        break
                    batch = list(self._todo)
                    self._todo.clear()
                for i, q in batch:
                    conn.send((i, self._stub.ground_truth_at(float(self._src.times[i])), q))
                    with self._cond:
                        self._sent += 1
            if not self._closed:
                conn.send(None)
        except (EOFError, OSError):  # the child is gone: see _take
            pass
        finally:
            with self._cond:
                self._fed_all = True
        rx.join()

    def _take(self) -> None:
        conn = self._conn
        try:
            while True:
                with self._cond:
                    if self._closed or (self._fed_all and self._got >= self._sent):
                        return
                if not conn.poll(0.1):
                    continue
                self._receive(conn)
                with self._cond:
                    self._got += 1
        except (EOFError, OSError):  # the child is gone (killed, out of memory): the frames
            return  # not yet received are rendered by the reader, in this process
        except BaseException as e:  # handed to the reader
            with self._cond:
                self._error = e
                self._cond.notify_all()

    def _receive(self, conn: Any) -> None:
        msg = conn.recv()
        if msg[0] == "error":
            raise RenderError(f"rendering the frames beside the simulation: {msg[1]}")
        i, vis, vis_all, mpx, corners, cpu = msg
        self.render_cpu_s = float(cpu)  # the child's CPU so far (all its threads)
        rgb = np.frombuffer(conn.recv_bytes(), dtype=np.uint8).reshape(self._shape)
        src = self._src
        src.visible_fraction[i] = vis
        if vis_all is not None:
            src.visible_fractions[i] = vis_all
        src.marker_pixels[i] = mpx
        src.corners_px[i] = corners
        with self._cond:
            self._held[i] = rgb
            self._done.add(i)
            self._cond.notify_all()

    def step(self, k: int, q: NDArray[np.float64]) -> None:
        """``simulate``'s ``on_step``: the joints at step ``k``; a camera step's frame is queued."""
        i = self._cam_of_step.get(k)
        if i is None:
            return
        with self._cond:
            self._todo.append((i, np.array(q, dtype=float)))
            self._cond.notify_all()

    def finish(self, episode: Episode) -> None:
        """The simulated episode (with its joints): frames rendered on demand from now on use it."""
        with self._cond:
            self._finished = True
            self._cond.notify_all()
        if self._src is not None:
            self._src.episode = episode

    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    while not self._closed and (
                        not self._todo or len(self._held) >= MAX_HELD_FRAMES
                    ):
                        if self._finished and not self._todo:
                            return
                        self._cond.wait(0.2)
                    if self._closed:
                        return
                    i, q = self._todo.popleft()
                assert self._stub is not None and self._stub.Ts_palm_object_gt is not None
                T = self._stub.ground_truth_at(float(self._src.times[i]))
                f = self._src.render_at(i, T, _link_poses(self._hand, self._names, q))
                with self._cond:
                    self._held[i] = f.rgb
                    self._done.add(i)
                    self._cond.notify_all()
        except BaseException as e:  # handed to the reader
            with self._cond:
                self._error = e
                self._cond.notify_all()

    # -------------------------------------------------------------- read by the pipeline
    def __len__(self) -> int:
        return 0 if self._src is None else len(self._src)

    def __getattr__(self, name: str) -> Any:
        # occlusion records (visible_fraction, corners_px, ...) are the renderer's
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._src, name)

    def get(self, i: int) -> NDArray[np.uint8]:
        """RGB (H, W, 3) of frame ``i``: waits for the thread, or renders it now."""
        with self._cond:
            while True:
                if i in self._held:
                    return self._held.pop(i)
                if self._error is not None:
                    raise self._error
                alive = self._thread is not None and self._thread.is_alive()
                if i in self._done or not alive:
                    break
                self._cond.wait(0.2)
        return self._src.get(i)  # read again, or never queued: render it now

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._held.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        if self._proc is not None:
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=2.0)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._src is not None:
            self._src.close()


def _link_poses(hand: Any, names: list[str], q: NDArray[np.float64]) -> Any:
    """The hand's link poses at joint vector ``q`` (``names`` its joints), None without a hand:
    what :meth:`RenderedFrameSource.render` takes from the episode's joints."""
    if hand is None:
        return None
    return hand.link_transforms({n: float(v) for n, v in zip(names, q, strict=True)})


def _worker(conn: Any, payload: bytes) -> None:
    """The child process: render each ``(i, T_palm_object, q)`` received, send the frame's
    occlusion record and then its pixels; ``None`` ends it."""
    import pickle
    import time

    try:
        from .offscreen import RenderedFrameSource

        stub = pickle.loads(payload)
        hand = stub.meta.get("hand")
        names = list(hand.joint_names) if hand is not None else []
        src = RenderedFrameSource(stub)
        src.hand = hand
        while True:
            msg = conn.recv()
            if msg is None:
                break
            i, T, q = msg
            f = src.render_at(i, T, _link_poses(hand, names, q))
            conn.send(
                (
                    i,
                    f.visible_fraction,
                    f.visible_fractions,
                    f.marker_pixels,
                    f.corners_px,
                    time.process_time(),
                )
            )
            conn.send_bytes(np.ascontiguousarray(f.rgb).tobytes())
        src.close()
    except EOFError:  # the parent went away
        return
    except BaseException as e:
        try:
            conn.send(("error", f"{type(e).__name__}: {e}"))
        except Exception:
            pass


@contextlib.contextmanager
def quick_handoff(interval_s: float = 1e-4) -> Iterator[None]:
    """Let a thread waiting for the interpreter lock get it sooner (``sys.setswitchinterval``,
    5 ms by default) while rendering runs beside Python work: each of the renderer's many GL
    calls gives the lock up and then waits for it back, and with the default a render thread
    beside the simulation drew 130 of 571 frames in 17 s; with 0.1 ms, 171 frames in 11.5 s
    and the whole run 28 s instead of 40 s (cylinder_rotate, idle 2-core machine)."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def simulate_rendering(scene: Any, *, process: bool | None = None, **simulate_args: Any) -> Episode:
    """:func:`workbench.sim.simulate` with the camera frames rendered as it goes (see the module
    docstring), in a child process (``process``; default: unless this one is daemonic) or a
    thread. Scenes without a hand, a camera or a marker, and MuJoCo scenes, are simulated as
    usual and their frames rendered later by the pipeline."""
    from ..sim import simulate

    if (
        scene.engine == "mujoco"
        or scene.hand is None
        or scene.camera is None
        or scene.marker is None
    ):
        return simulate(scene, **simulate_args)
    frames = AheadFrames(process=process)
    try:
        episode = simulate(scene, on_start=frames.start, on_step=frames.step, **simulate_args)
    except BaseException:
        frames.close()
        raise
    frames.finish(episode)
    return dataclasses.replace(episode, frames=frames)
