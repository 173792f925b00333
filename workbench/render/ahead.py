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

    def __init__(self) -> None:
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
        self._src = RenderedFrameSource(stub)
        self._src.hand = hand  # the stub has no joints yet: the thread poses the links
        self._hand = hand
        self._names = list(hand.joint_names) if hand is not None else []
        assert stub.gt_t is not None
        ks = np.searchsorted(stub.gt_t, self._src.times - 1e-9)
        ks = np.clip(ks, 0, len(stub.gt_t) - 1)
        if not np.allclose(stub.gt_t[ks], self._src.times, atol=1e-9):
            raise RenderError("camera times are not steps of the simulation's timeline")
        self._cam_of_step = {int(k): i for i, k in enumerate(ks)}
        self._thread = threading.Thread(target=self._run, name="render-ahead", daemon=True)
        self._thread.start()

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
                link_poses = None
                if self._hand is not None:
                    link_poses = self._hand.link_transforms(
                        {n: float(v) for n, v in zip(self._names, q, strict=True)}
                    )
                f = self._src.render_at(i, T, link_poses)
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

    @property
    def times(self) -> NDArray[np.float64]:
        return self._src.times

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
        if self._src is not None:
            self._src.close()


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


def simulate_rendering(scene: Any, **simulate_args: Any) -> Episode:
    """:func:`workbench.sim.simulate` with the camera frames rendered as it goes (see the module
    docstring). Scenes without a hand, a camera or a marker, and MuJoCo scenes, are simulated
    as usual and their frames rendered later by the pipeline."""
    from ..sim import simulate

    if (
        scene.engine == "mujoco"
        or scene.hand is None
        or scene.camera is None
        or scene.marker is None
    ):
        return simulate(scene, **simulate_args)
    frames = AheadFrames()
    try:
        episode = simulate(scene, on_start=frames.start, on_step=frames.step, **simulate_args)
    except BaseException:
        frames.close()
        raise
    frames.finish(episode)
    return dataclasses.replace(episode, frames=frames)
