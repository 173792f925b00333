"""Render an episode's camera frames in worker processes, ahead of the reader.

Rendering is the biggest single cost of ``workbench run`` (Mesa's llvmpipe draws on the CPU),
and in the pipeline's process it competes for the interpreter with the tactile estimators and
vision. :class:`PooledFrameSource` is a :class:`workbench.episode.FrameSource` that hands the
frames of any episode with a camera, a marker and ground truth (simulated, MuJoCo, a recorded
truth) to a pool of worker processes, each holding its own EGL context and one
:class:`workbench.render.RenderedFrameSource` of the episode, in chunks of consecutive frames a
bounded window ahead of the frame being read. Frames, their noise (drawn from the episode's
seed and the frame index alone) and their occlusion are those the in-process source renders.

- :func:`frame_source` picks the pooled source or the in-process one (``workers=0``, a short
  episode, an episode that cannot be pickled); the pipeline gets its frames through it.
- :func:`shared_pool` is one pool per process, started on first use and closed at exit;
  :func:`warm_up` starts it early (``workbench run`` does it before simulating, so the workers
  import pyrender and make their GL context while the simulation runs).
- Workers: ``WORKBENCH_RENDER_WORKERS`` (default: the CPU count less one for the pipeline, at
  least 1, at most 4; 0 renders in the caller's process). Each worker's llvmpipe draws with
  one thread (``LP_NUM_THREADS=1`` unless set): the workers, not the rasterizer's threads,
  share the cores.

Workers are started with ``spawn`` (never ``fork``: a forked process would share the parent's
GL state). An error in a worker (no OpenGL, a frame with no ground truth) is raised again in
the reader, as the same :class:`workbench.errors.RenderError`.
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import pickle
import tempfile
import threading
from collections.abc import Mapping
from concurrent.futures import Future
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import Episode
from ..errors import RenderError

Array = NDArray[np.float64]

__all__ = [
    "PooledFrameSource",
    "RenderPool",
    "default_workers",
    "frame_source",
    "shared_pool",
    "warm_up",
]

#: Episodes with fewer frames than this render in the caller's process (a pool's start-up, about
#: a second of CPU per worker, would cost more than it saves).
MIN_POOLED_FRAMES = 60

#: Episode.meta keys a worker needs to render (the rest, e.g. the simulation's truth, stays home).
_META_FOR_RENDER = (
    "camera_times",
    "seed",
    "camera_noise_std",
    "camera_blur_sigma",
    "camera_realcam",
    "hand",
)


def default_workers() -> int:
    """Render workers: ``WORKBENCH_RENDER_WORKERS`` if set (0: in-process), else one per CPU
    but two (at most 4), and none on 2 cores or fewer: measured on an idle 2-core machine,
    ``workbench run scenes/cylinder_rotate.toml`` took 83 s with one render worker and 54 s
    rendering in-process (Mesa's llvmpipe already spreads a frame over the cores). 0 inside
    a daemonic process (a Dask or multiprocessing worker), which may not start processes of its
    own: there the frames render in-process."""
    import multiprocessing

    if multiprocessing.current_process().daemon:
        return 0
    n = env_count("WORKBENCH_RENDER_WORKERS", minimum=0)
    if n is not None:
        return n
    return max(0, min(4, (os.cpu_count() or 1) - 2))


def env_count(name: str, *, minimum: int) -> int | None:
    """The whole number >= ``minimum`` in environment variable ``name``, None when unset or
    empty; anything else is a RenderError naming the variable."""
    env = os.environ.get(name, "").strip()
    if not env:
        return None
    try:
        n = int(env)
    except ValueError:
        raise RenderError(f"{name}: expected a whole number, got {env!r}") from None
    if n < minimum:
        raise RenderError(f"{name}: expected >= {minimum}, got {n}")
    return n


# --------------------------------------------------------------------------- worker side

_WORKER: dict[str, Any] = {"token": None, "source": None}


def _init_worker() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and shuts us down
    parent = os.getppid()

    def orphaned() -> None:  # a parent killed outright takes its workers with it
        import time

        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=orphaned, name="parent-watch", daemon=True).start()
    os.environ.setdefault("LP_NUM_THREADS", "1")


def _warm() -> int:
    """Import pyrender and make a GL context ahead of the first episode (returns the pid)."""
    from ._gl import import_pyrender

    import_pyrender()
    return os.getpid()


def _worker_source(token: str, path: str) -> Any:
    if _WORKER["token"] != token:
        if _WORKER["source"] is not None:
            _WORKER["source"].close()
            _WORKER["source"] = None
        with open(path, "rb") as f:
            episode, options = pickle.load(f)
        from .offscreen import RenderedFrameSource

        _WORKER["source"] = RenderedFrameSource(episode, **options)
        _WORKER["token"] = token
    return _WORKER["source"]


def _render_chunk(token: str, path: str, start: int, stop: int) -> tuple[list[Any], float]:
    """Frames ``start..stop-1``: ``[(i, rgb, visible_fraction, marker_pixels, corners_px)]``
    and the CPU seconds the worker spent on them."""
    import time

    c0 = time.process_time()
    src = _worker_source(token, path)
    out = []
    for i in range(start, stop):
        f = src.render(i)
        out.append((i, f.rgb, f.visible_fraction, f.marker_pixels, f.corners_px))
    return out, time.process_time() - c0


# --------------------------------------------------------------------------- parent side


class RenderPool:
    """``workers`` processes (spawned) that render frames for :class:`PooledFrameSource`."""

    def __init__(self, workers: int | None = None) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        n = default_workers() if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"a render pool needs at least one worker, got {n}")
        self.workers = n
        self._executor: Any = ProcessPoolExecutor(
            max_workers=n,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
        )
        self._warm: list[Future[int]] = []
        self.warm()  # start the workers from this thread, now

    def warm(self) -> None:
        """Start every worker now and let it import pyrender (returns at once)."""
        if not self._warm:
            self._warm = [self._executor.submit(_warm) for _ in range(self.workers)]

    def submit(self, *args: Any) -> Future[tuple[list[Any], float]]:
        return self._executor.submit(_render_chunk, *args)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


_SHARED: RenderPool | None = None
_SHARED_LOCK = threading.Lock()


def shared_pool(workers: int | None = None) -> RenderPool:
    """The process-wide render pool (started on first use, shut down at exit)."""
    global _SHARED
    with _SHARED_LOCK:
        if _SHARED is None:
            _SHARED = RenderPool(workers)
            atexit.register(_close_shared)
        return _SHARED


def _close_shared() -> None:
    global _SHARED
    if _SHARED is not None:
        _SHARED.close()
        _SHARED = None
    for path in list(_EPISODE_FILES):
        try:
            os.unlink(path)
        except OSError:
            pass
    _EPISODE_FILES.clear()


def _drop_shared(pool: RenderPool | None) -> None:
    """Forget a broken shared pool, so that the next frame source starts a new one."""
    global _SHARED
    with _SHARED_LOCK:
        if pool is not None and pool is _SHARED:
            _SHARED = None
            try:
                pool.close()
            except Exception:
                pass


#: Episode files handed to the workers, removed with their source or at exit.
_EPISODE_FILES: set[str] = set()


def warm_up(workers: int | None = None) -> bool:
    """Start the shared pool's workers in the background; False when rendering in-process."""
    n = default_workers() if workers is None else workers
    if n < 1:
        return False
    shared_pool(n).warm()
    return True


def _slim(episode: Episode) -> Episode:
    """The episode without what rendering does not use (tactile samples, simulation truth)."""
    meta = {k: v for k, v in episode.meta.items() if k in _META_FOR_RENDER}
    return dataclasses.replace(episode, tactile=(), frames=None, meta=meta)


class PooledFrameSource:
    """The frames of ``episode`` rendered by a :class:`RenderPool`, ``ahead`` frames in advance.

    The same frame source as :class:`workbench.render.RenderedFrameSource` (``times``,
    ``get(i)``, ``visible_fraction``, ``marker_pixels``, ``corners_px``, ``close``); frames are
    asked for in increasing order by the pipeline, and any order works (a frame read again is
    rendered again). ``chunk``: consecutive frames per task. ``renderer_options`` go to the
    workers' :class:`RenderedFrameSource` (and so to :class:`SceneRenderer`).
    """

    def __init__(
        self,
        episode: Episode,
        *,
        pool: RenderPool | None = None,
        chunk: int = 4,
        ahead: int = 48,
        times: Array | None = None,
        **renderer_options: Any,
    ) -> None:
        from .offscreen import RenderedFrameSource

        # The in-process source checks the episode and works out the frame times; the workers
        # build the same one from the same episode.
        probe = RenderedFrameSource(episode, hand=_NO_HAND, times=times, **renderer_options)
        self.episode = episode
        self.times = probe.times
        n = len(self.times)
        self.visible_fraction = np.full(n, np.nan)
        self.marker_pixels = np.zeros(n, dtype=int)
        self.corners_px = np.full((n, 4, 2), np.nan)
        if chunk < 1 or ahead < 1:
            raise ValueError(f"chunk and ahead must be >= 1, got {chunk}, {ahead}")
        self._chunk = int(chunk)
        self._ahead_chunks = max(1, -(-int(ahead) // self._chunk))
        self._pool = pool
        options = dict(renderer_options)
        options["times"] = self.times
        blob = pickle.dumps((_slim(episode), options), protocol=pickle.HIGHEST_PROTOCOL)
        fd, self._path = tempfile.mkstemp(prefix="workbench-render-", suffix=".pkl")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        _EPISODE_FILES.add(self._path)
        self._token = f"{os.getpid()}-{id(self)}-{self._path}"
        self._futures: dict[int, Future[tuple[list[Any], float]]] = {}
        self._ready: dict[int, NDArray[np.uint8]] = {}
        self._next = 0  # the first chunk not yet submitted in this pass
        self._last: tuple[int, NDArray[np.uint8]] | None = None
        self.render_busy_s = 0.0  # wall time the reader waited for frames [s]
        self.render_cpu_s = 0.0  # CPU time the workers spent rendering them [s]

    def __len__(self) -> int:
        return len(self.times)

    def _pool_(self) -> RenderPool:
        if self._pool is None:
            self._pool = shared_pool()
        return self._pool

    def _submit(self, c: int) -> None:
        if c in self._futures:
            return
        n = len(self.times)
        start, stop = c * self._chunk, min((c + 1) * self._chunk, n)
        if start >= n:
            return
        try:
            self._futures[c] = self._pool_().submit(self._token, self._path, start, stop)
        except RuntimeError as e:  # BrokenProcessPool (a worker died), or a pool shut down
            _drop_shared(self._pool)
            raise RenderError(
                f"rendering frames of episode {self.episode.name!r}: the render workers are "
                f"gone ({type(e).__name__}: {e}); set WORKBENCH_RENDER_WORKERS=0 to render "
                "in this process"
            ) from e

    def _collect(self, c: int) -> None:
        import time

        fut = self._futures.pop(c)
        t0 = time.perf_counter()
        try:
            rows, cpu = fut.result()
        except RenderError:
            raise
        except Exception as e:  # a worker that died (killed, out of memory)
            _drop_shared(self._pool)
            raise RenderError(
                f"rendering frames of episode {self.episode.name!r} in a worker process "
                f"failed: {type(e).__name__}: {e}"
            ) from e
        self.render_busy_s += time.perf_counter() - t0
        self.render_cpu_s += cpu
        for i, rgb, vf, mpx, corners in rows:
            self.visible_fraction[i] = vf
            self.marker_pixels[i] = mpx
            self.corners_px[i] = corners
            self._ready[i] = rgb

    def get(self, i: int) -> NDArray[np.uint8]:
        """RGB uint8 (H, W, 3) of frame ``i``."""
        n = len(self.times)
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range 0..{n - 1}")
        if self._last is not None and self._last[0] == i:
            return self._last[1]
        c = i // self._chunk
        if i not in self._ready and c not in self._futures and c < self._next:
            self._next = c  # a new pass over frames already read
        self._submit(c)
        self._next = max(self._next, c + 1)
        while self._next <= c + self._ahead_chunks and self._next * self._chunk < n:
            self._submit(self._next)
            self._next += 1
        if i not in self._ready:
            self._collect(c)
        rgb = self._ready.pop(i)
        self._last = (i, rgb)
        return rgb

    def close(self) -> None:
        """Drop the frames rendered ahead and cancel the rest (the pool stays up; reading
        again renders again)."""
        for fut in self._futures.values():
            fut.cancel()
        self._futures.clear()
        self._ready.clear()
        self._last = None
        self._next = 0

    def __del__(self) -> None:
        try:
            self.close()
            _EPISODE_FILES.discard(self._path)
            os.unlink(self._path)
        except Exception:
            pass

    def __enter__(self) -> PooledFrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _NoHand:
    """Stands in for the hand while the parent only works out the frame times."""


_NO_HAND = _NoHand()


def frame_source(
    episode: Episode,
    *,
    workers: int | None = None,
    renderer_options: Mapping[str, Any] | None = None,
) -> Any:
    """The frame source rendering ``episode``'s camera frames: pooled when there are workers
    and enough frames, else :class:`workbench.render.RenderedFrameSource` in this process."""
    from .offscreen import RenderedFrameSource

    opts = dict(renderer_options or {})
    n = default_workers() if workers is None else int(workers)
    times = RenderedFrameSource(episode, hand=_NO_HAND, **opts).times  # checks the episode
    if n >= 1 and len(times) >= MIN_POOLED_FRAMES:
        try:
            return PooledFrameSource(episode, pool=shared_pool(n), times=times, **opts)
        except (pickle.PicklingError, TypeError, AttributeError):
            pass  # an episode holding something that cannot be pickled renders here
    return RenderedFrameSource(episode, times=times, **opts)
