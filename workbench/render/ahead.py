"""Render a simulated episode's camera frames while it is being simulated.

``workbench run`` used to simulate a scene, then render its frames while the estimators ran:
on 2 cores the simulation (Python, one core) left the other idle, and the rendering (Mesa's
llvmpipe, on the CPU) then set the pace of the rest. :func:`simulate_rendering` overlaps them:
the simulation hands each camera step's joint angles to a render process (spawned, its own
interpreter and GL context), which renders that frame at once and writes it into shared
memory, where it waits until the pipeline reads it. Scenes the simulation has no per-step hook
for (MuJoCo's) are simulated first and their frames then rendered the same way, beside the
pipeline. :func:`prestart` starts the render processes before the scene is even loaded (their
start-up, about 1.5 s of CPU, then overlaps the loading). The frames, their noise (drawn from
the episode's seed and the frame index alone) and their occlusion are exactly those the
pipeline would render itself (:class:`workbench.render.RenderedFrameSource`; tests compare
them pixel for pixel). A daemonic process (a Dask worker), which may not have children,
renders in a thread instead; frames a render process did not send back before it died are
rendered in-process.

The result is the simulated :class:`workbench.episode.Episode` with ``frames`` set to a
:class:`AheadFrames`, a frame source: ``get(i)`` waits for frame ``i``, hands it over and
forgets it (a frame read again, e.g. by ``--save-frames``, is rendered again on demand).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import Episode
from ..errors import RenderError

__all__ = ["AheadFrames", "ahead_children", "prestart", "quick_handoff", "simulate_rendering"]

#: Most rendered frames held before the pipeline reads them (640x480 RGB: 0.9 MB each); past
#: this, the thread waits (the simulation never does).
MAX_HELD_FRAMES = 1200


def ahead_children() -> int:
    """Most render processes per episode: ``WORKBENCH_RENDER_AHEAD`` (>= 1); by default 1 on
    2 CPUs or fewer, else one less than the CPUs (at most 4). One starts with the episode; the
    others only once the simulation has finished and the reader has waited for frames
    (:data:`EXTRA_AFTER_WAIT_S`). On 2 cores a second process gave no faster ``workbench run``
    and used more CPU (docs/run-speed.md); more cores are untried here."""
    from .pool import env_count

    n = env_count("WORKBENCH_RENDER_AHEAD", minimum=1)
    if n is not None:
        return n
    cpus = os.cpu_count() or 1
    return 1 if cpus <= 2 else min(cpus - 1, 4)


# Render processes started before there is anything to render (:func:`prestart`): they import
# pyrender and make a GL context while the caller loads its scene, then wait for an episode.
_WARM: list[tuple[Any, Any]] = []
_WARM_LOCK = threading.Lock()


def prestart(n: int | None = None) -> None:
    """Start ``n`` (default :func:`ahead_children`) render processes now, for the next
    :class:`AheadFrames` to take: their start-up (a new interpreter, pyrender's import, a GL
    context; about 1.5 s of CPU) then overlaps the caller's scene loading. Does nothing in a
    daemonic process (which may not have children); unused ones end with this process."""
    import multiprocessing

    if multiprocessing.current_process().daemon:
        return
    n = ahead_children() if n is None else n
    with _WARM_LOCK:
        for _ in range(max(0, n - len(_WARM))):
            _WARM.append(_spawn(None))


def _spawn(payload: bytes | None) -> tuple[Any, Any]:
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # never fork a process holding GL state
    parent, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=_worker, args=(child, payload), name="render-ahead", daemon=True)
    proc.start()
    child.close()
    return proc, parent


def _take_warm() -> tuple[Any, Any] | None:
    with _WARM_LOCK:
        while _WARM:
            proc, conn = _WARM.pop(0)
            if proc.is_alive():
                return proc, conn
            conn.close()
    return None


@atexit.register
def _end_warm() -> None:
    with _WARM_LOCK:
        for proc, conn in _WARM:
            with contextlib.suppress(Exception):
                conn.close()
            proc.join(timeout=1.0)
            if proc.is_alive():
                proc.terminate()
        _WARM.clear()


@dataclasses.dataclass
class _Child:
    """One render process and what it has been sent and not yet sent back."""

    proc: Any
    conn: Any
    outstanding: set[int] = dataclasses.field(default_factory=set)
    alive: bool = True
    cpu_s: float = 0.0
    shm: Any = None  # the frames' slots, shared with the process
    ready: bool = True  # a process started later gets frames once it says it is ready
    sent: int = 0  # requests sent: request r's frame comes back in slot r % SLOTS


#: Frames sent to a render process ahead of what it has sent back: enough that it never waits
#: for work, few enough that the frames are shared evenly between the processes (and arrive
#: nearly in order).
PER_CHILD_QUEUE = 3

#: Frame slots in each process's shared memory. A frame comes back through shared memory, not
#: the pipe: reading 0.9 MB from a pipe takes the reader's interpreter lock for every 64 kB,
#: which the simulation holds, and the render process waited on it. Request r uses slot
#: r % SLOTS; at most PER_CHILD_QUEUE are outstanding and each is copied out before the next
#: is counted back, so a slot is never written while its frame is unread.
SLOTS = PER_CHILD_QUEUE + 1

#: Seconds the reader has waited for frames (after the first one, the simulation finished)
#: before another render process is started, and the fewest frames left that make it worth it.
EXTRA_AFTER_WAIT_S = 1.0
EXTRA_MIN_FRAMES = 60


class AheadFrames:
    """A frame source filled by render processes (or a thread) as the simulation reaches each
    frame (``start``/``step``/``finish``), or after it (``start_after``)."""

    def __init__(self, *, process: bool | None = None, children: int | None = None) -> None:
        #: render in child processes (no interpreter lock shared with the simulation) or in
        #: a thread; None: processes unless this one is daemonic (a Dask or pool worker)
        if process is None:
            import multiprocessing

            process = not multiprocessing.current_process().daemon
        self.process = bool(process)
        #: most render processes; with ``children`` None one starts with the episode and the
        #: others when the reader waits (:data:`EXTRA_AFTER_WAIT_S`), else all at once
        self.n_children = ahead_children() if children is None else max(1, int(children))
        self._lazy = children is None
        self._reader_wait_s = 0.0
        self._payload_stub: Episode | None = None
        self._rx: list[threading.Thread] = []
        #: CPU seconds the render processes have used (process mode), for benchmarks
        self.render_cpu_s = float("nan")
        self._children: list[_Child] = []
        self._src: Any = None
        self._cam_of_step: dict[int, int] = {}
        self._todo: deque[tuple[int, NDArray[np.float64]]] = deque()
        self._held: dict[int, NDArray[np.uint8]] = {}
        self._done: set[int] = set()
        self._lost: set[int] = set()  # sent to a process that died: rendered by the reader
        self._cond = threading.Condition()
        self._error: BaseException | None = None
        self._closed = False
        self._finished = False
        self._thread: threading.Thread | None = None
        self._names: list[str] = []
        self._hand: Any = None
        self._stub: Episode | None = None

    @property
    def _proc(self) -> Any:
        """The first render process (None in thread mode)."""
        return self._children[0].proc if self._children else None

    # -------------------------------------------------------------- fed by the simulation
    def start(self, stub: Episode) -> None:
        """``simulate``'s ``on_start``: the timeline, camera and hand, before the first step."""
        self._setup(stub, stub.meta.get("hand"))
        assert stub.gt_t is not None
        ks = np.searchsorted(stub.gt_t, self._src.times - 1e-9)
        ks = np.clip(ks, 0, len(stub.gt_t) - 1)
        if not np.allclose(stub.gt_t[ks], self._src.times, atol=1e-9):
            raise RenderError("camera times are not steps of the simulation's timeline")
        self._cam_of_step = {int(k): i for i, k in enumerate(ks)}
        self._launch(stub)

    def start_after(self, episode: Episode) -> None:
        """Render every frame of an episode already simulated (one with no per-step hook, e.g.
        MuJoCo's), beside whatever reads them."""
        from .pool import _slim

        slim = _slim(episode)
        if slim.joints is None:  # a hand is drawn from its joints: without them, none
            slim = dataclasses.replace(
                slim, meta={k: v for k, v in slim.meta.items() if k != "hand"}
            )
        self._setup(slim, None)
        self._launch(slim)
        hand = self._src.hand
        with self._cond:
            for i, t in enumerate(self._src.times):
                q = (
                    hand.q_vector(episode.joints.at(float(t)))
                    if hand is not None and episode.joints is not None
                    else None  # no hand drawn (a hand needs its joints)
                )
                self._todo.append((i, q))  # type: ignore[arg-type]
            self._cond.notify_all()
        self.finish(episode)

    def _setup(self, stub: Episode, hand: Any) -> None:
        from .offscreen import RenderedFrameSource

        self._stub = stub
        assert stub.camera is not None
        self._shape = (stub.camera.height, stub.camera.width, 3)
        self._src = RenderedFrameSource(stub)
        self.times: NDArray[np.float64] = self._src.times
        if hand is not None:
            self._src.hand = hand  # a stub has no joints yet: the renderer poses the links
        self._hand = self._src.hand
        self._names = list(self._hand.joint_names) if self._hand is not None else []

    def _launch(self, stub: Episode) -> None:
        if self.process:
            try:
                self._start_processes(stub)
            except Exception:  # e.g. an episode that cannot be pickled: render in a thread
                self.process = False
        target = self._feed if self.process else self._run
        self._thread = threading.Thread(target=target, name="render-ahead", daemon=True)
        self._thread.start()

    def _start_processes(self, stub: Episode) -> None:
        self._payload_stub = stub
        for _ in range(1 if self._lazy else self.n_children):
            self._children.append(self._new_child())

    def _new_child(self) -> _Child:
        """A render process (a prestarted one if any) given the episode and its own shared
        memory for the frames."""
        import pickle
        from multiprocessing import shared_memory

        frame_bytes = int(np.prod(self._shape))
        shm = shared_memory.SharedMemory(create=True, size=SLOTS * frame_bytes)
        payload = pickle.dumps((self._payload_stub, shm.name), protocol=pickle.HIGHEST_PROTOCOL)
        warm = _take_warm()
        if warm is None:
            proc, conn = _spawn(payload)
        else:
            proc, conn = warm
            try:
                conn.send_bytes(payload)
            except (EOFError, OSError):
                conn.close()
                proc, conn = _spawn(payload)
        return _Child(proc, conn, shm=shm)

    def _start_rx(self, child: _Child) -> None:
        r = threading.Thread(target=self._take, args=(child,), name="render-ahead-rx", daemon=True)
        self._rx.append(r)
        r.start()

    def _want_another(self) -> bool:
        """(Holding the lock.) Whether to start one more render process now."""
        return (
            self._lazy
            and self._finished
            and len(self._children) < self.n_children
            and self._reader_wait_s >= EXTRA_AFTER_WAIT_S
            and len(self._todo) >= EXTRA_MIN_FRAMES
        )

    def _feed(self) -> None:
        """Process mode: send the queued frames' poses, a few at a time, to whichever render
        process has the fewest outstanding (this thread), while one thread per process takes
        its frames back: one thread doing both deadlocks when each side waits for the other to
        read (a frame is larger than the pipe's buffer)."""
        assert self._stub is not None
        for c in self._children:
            self._start_rx(c)

        def free() -> _Child | None:
            # while the simulation runs it has a core: one process renders beside it, and the
            # others join once it has finished (three busy processes on two cores slowed both)
            pool = self._children if self._finished else self._children[:1]
            alive = [c for c in pool if c.alive and c.ready] or [
                c for c in self._children if c.alive and c.ready
            ]
            if not alive:
                return None
            c = min(alive, key=lambda c: len(c.outstanding))
            return c if len(c.outstanding) < PER_CHILD_QUEUE else None

        try:
            while True:
                with self._cond:
                    while not self._closed:
                        if not any(c.alive for c in self._children):
                            break
                        if self._finished and not self._todo:
                            break
                        if self._want_another():
                            break
                        held = len(self._held) + sum(len(c.outstanding) for c in self._children)
                        if self._todo and held < MAX_HELD_FRAMES and free() is not None:
                            break
                        self._cond.wait(0.2)
                    if self._closed or (self._finished and not self._todo):
                        break
                    another = self._want_another()
                if another:  # the reader is waiting for frames: a second process helps
                    try:
                        c = self._new_child()
                    except Exception:  # cannot start one: go on with those there are
                        self._lazy = False
                        continue
                    c.ready = False
                    with self._cond:
                        self._children.append(c)
                    self._start_rx(c)
                    continue
                with self._cond:
                    child = free()
                    if child is None:  # every process is gone: the reader renders the rest
                        self._lost.update(i for i, _ in self._todo)
                        self._todo.clear()
                        self._cond.notify_all()
                        break
                    i, q = self._todo.popleft()
                    child.outstanding.add(i)
                    slot = child.sent % SLOTS
                    child.sent += 1
                T = self._stub.ground_truth_at(float(self._src.times[i]))
                try:
                    child.conn.send((i, T, q, slot))
                except (EOFError, OSError):  # that process is gone: see _take
                    with self._cond:
                        self._drop(child)
        finally:
            for c in self._children:
                if c.alive and not self._closed:
                    with contextlib.suppress(EOFError, OSError):
                        c.conn.send(None)
            with self._cond:
                self._fed_all = True
                self._cond.notify_all()
        for r in self._rx:
            r.join()

    def _drop(self, child: _Child) -> None:
        """(Holding the lock.) ``child`` is gone: its frames are left to the reader."""
        child.alive = False
        self._lost.update(child.outstanding)
        child.outstanding.clear()
        self._cond.notify_all()

    def _take(self, child: _Child) -> None:
        conn = child.conn
        try:
            while True:
                with self._cond:
                    if self._closed or not child.alive:
                        return
                    if getattr(self, "_fed_all", False) and not child.outstanding:
                        return
                if not conn.poll(0.1):
                    continue
                self._receive(child)
        except (EOFError, OSError):  # the process is gone (killed, out of memory): the frames
            with self._cond:  # it did not send back are rendered by the reader, here
                self._drop(child)
        except BaseException as e:  # handed to the reader
            with self._cond:
                self._error = e
                self._cond.notify_all()

    def _receive(self, child: _Child) -> None:
        conn = child.conn
        msg = conn.recv()
        if msg[0] == "error":
            raise RenderError(f"rendering the frames beside the simulation: {msg[1]}")
        if msg[0] == "ready":
            with self._cond:
                child.ready = True
                self._cond.notify_all()
            return
        i, vis, vis_all, mpx, corners, cpu, slot = msg
        n = int(np.prod(self._shape))
        rgb = np.frombuffer(child.shm.buf, dtype=np.uint8, count=n, offset=slot * n)
        rgb = rgb.reshape(self._shape).copy()
        src = self._src
        src.visible_fraction[i] = vis
        if vis_all is not None:
            src.visible_fractions[i] = vis_all
        src.marker_pixels[i] = mpx
        src.corners_px[i] = corners
        with self._cond:
            child.cpu_s = float(cpu)  # the process's CPU so far (all its threads)
            self.render_cpu_s = sum(c.cpu_s for c in self._children)
            child.outstanding.discard(i)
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
        """RGB (H, W, 3) of frame ``i``: waits for the render processes, or renders it now."""
        with self._cond:
            while True:
                if i in self._held:
                    return self._held.pop(i)
                if self._error is not None:
                    raise self._error
                alive = self._thread is not None and self._thread.is_alive()
                if i in self._done or i in self._lost or not alive:
                    break
                t0 = time.perf_counter()
                self._cond.wait(0.2)
                if self._finished and self._done:  # waiting on rendering, not on start-up
                    self._reader_wait_s += time.perf_counter() - t0
                    if self._want_another():
                        self._cond.notify_all()
        return self._src.get(i)  # read again, or never queued: render it now

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._held.clear()
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        for c in self._children:
            c.proc.join(timeout=2.0)
            if c.proc.is_alive():
                c.proc.terminate()
                c.proc.join(timeout=2.0)
            c.conn.close()
            if c.shm is not None:
                c.shm.close()
                with contextlib.suppress(FileNotFoundError):
                    c.shm.unlink()
        self._children = []
        if self._src is not None:
            self._src.close()


def _link_poses(hand: Any, names: list[str], q: NDArray[np.float64] | None) -> Any:
    """The hand's link poses at joint vector ``q`` (``names`` its joints), None without a hand
    or joints:
    what :meth:`RenderedFrameSource.render` takes from the episode's joints."""
    if hand is None or q is None:
        return None
    return hand.link_transforms({n: float(v) for n, v in zip(names, q, strict=True)})


def _worker(conn: Any, payload: bytes | None) -> None:
    """A render process: render each ``(i, T_palm_object, q, slot)`` received, write its pixels
    into ``slot`` of the parent's shared memory and send the frame's occlusion record; ``None``
    ends it. ``payload``: the pickled ``(episode, shared memory name)``; without it (started by
    :func:`prestart`) it first imports pyrender and makes a GL context, then waits for it."""
    import pickle
    import time

    try:
        from .offscreen import RenderedFrameSource

        if payload is None:
            from .offscreen import _acquire_renderer, _release_renderer, import_pyrender

            _release_renderer(_acquire_renderer(import_pyrender(), 640, 480))
            payload = conn.recv_bytes()
        stub, shm_name = pickle.loads(payload)
        shm = _attach(shm_name)
        src = RenderedFrameSource(stub)
        # a stub from the simulation's start has no joints yet: pose its hand's links here
        hand = src.hand if stub.joints is not None else stub.meta.get("hand")
        src.hand = hand
        names = list(hand.joint_names) if hand is not None else []
        conn.send(("ready",))
        while True:
            msg = conn.recv()
            if msg is None:
                break
            i, T, q, slot = msg
            f = src.render_at(i, T, _link_poses(hand, names, q))
            n = f.rgb.size
            np.frombuffer(shm.buf, dtype=np.uint8, count=n, offset=slot * n)[:] = f.rgb.ravel()
            conn.send(
                (
                    i,
                    f.visible_fraction,
                    f.visible_fractions,
                    f.marker_pixels,
                    f.corners_px,
                    time.process_time(),
                    slot,
                )
            )
        src.close()
        shm.close()
    except (EOFError, OSError):  # the parent went away
        return
    except BaseException as e:
        try:
            conn.send(("error", f"{type(e).__name__}: {e}"))
        except Exception:
            pass


def _attach(name: str) -> Any:
    """The parent's shared memory block ``name``, not registered with this process's resource
    tracker (the parent owns it and unlinks it; a second registration would warn or unlink it
    at this process's exit)."""
    from multiprocessing import resource_tracker, shared_memory

    register = resource_tracker.register
    resource_tracker.register = lambda *a, **k: None  # type: ignore[assignment]
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register  # type: ignore[assignment]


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


def simulate_rendering(
    scene: Any, *, process: bool | None = None, children: int | None = None, **simulate_args: Any
) -> Episode:
    """:func:`workbench.sim.simulate` with the camera frames rendered as it goes (see the module
    docstring), in child processes (``process``; default: unless this one is daemonic;
    ``children``: how many, default :func:`ahead_children`) or a thread. Scenes the
    simulation has no per-step hook for (MuJoCo's, scenes without a hand) have their frames
    rendered the same way once simulated, beside the pipeline that reads them; scenes without a
    camera or a marker are simulated as usual."""
    from ..sim import simulate

    if scene.camera is None or scene.marker is None:
        return simulate(scene, **simulate_args)
    frames = AheadFrames(process=process, children=children)
    try:
        if scene.engine == "mujoco" or scene.hand is None:
            episode = simulate(scene, **simulate_args)
            if episode.camera is None or episode.gt_t is None:
                frames.close()
                return episode
            frames.start_after(episode)
        else:
            episode = simulate(scene, on_start=frames.start, on_step=frames.step, **simulate_args)
            frames.finish(episode)
    except BaseException:
        frames.close()
        raise
    return dataclasses.replace(episode, frames=frames)
