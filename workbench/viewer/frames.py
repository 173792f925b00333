"""Camera frames for the viewer: fetched lazily, cached, drawn on, shrunk for the browser.

A :class:`FrameCache` wraps any :class:`~workbench.episode.FrameSource` (a renderer, an image
folder, a live camera's ring buffer). One worker thread does every ``source.get`` call (so an
OpenGL renderer keeps its context in one thread) and prefetches the frames just ahead of the
playhead; the playback loop never waits for it: it asks with :meth:`FrameCache.peek`, keeps
showing the last frame it has, and picks the new one up on a later tick.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]

#: Colours drawn on the panel frame (RGB).
CORNER_COLOUR = (0, 220, 0)
LOST_COLOUR = (230, 40, 40)


def shrink(image: Image, max_width: int) -> Image:
    """Downscale an RGB image (H, W, 3) to at most ``max_width`` pixels wide (area filter)."""
    import cv2

    h, w = image.shape[:2]
    if w <= max_width:
        return np.ascontiguousarray(image)
    s = max_width / w
    out = cv2.resize(image, (max_width, max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return np.asarray(out, dtype=np.uint8)


def draw_detection(
    image: Image,
    corners: NDArray[np.float64] | None,
    *,
    marker_id: int | None = None,
    visible_fraction: float = float("nan"),
    lost: bool = False,
    rejected: bool = False,
    reason: str = "",
    scale: float = 1.0,
) -> Image:
    """A copy of ``image`` (H, W, 3) with the detected marker's corners (4, 2) [px] drawn.

    ``corners`` are in the pixels of the original frame; ``scale`` maps them to ``image``
    (a shrunk frame). The outline is green (red when vision rejected the detection) with the
    first corner (the marker's top-left, OpenCV's order) marked; a banner gives the marker's
    visible fraction and "VISION LOST" (with ``reason``) when lost.
    """
    import cv2

    out = np.ascontiguousarray(image).copy()
    h, w = out.shape[:2]
    thick = max(1, w // 320)
    if corners is not None:
        c = np.asarray(corners, dtype=float).reshape(-1, 2) * scale
        if len(c) == 4 and np.all(np.isfinite(c)):
            colour = LOST_COLOUR if rejected else CORNER_COLOUR
            pts = np.round(c).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [pts], True, colour, thick, cv2.LINE_AA)
            cv2.circle(out, tuple(int(v) for v in pts[0, 0]), 2 * thick, (255, 255, 0), -1)
            if marker_id is not None:
                cv2.putText(
                    out, f"id {marker_id}", tuple(int(v) for v in pts[0, 0] + [4, -6]),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35 * thick, colour, thick, cv2.LINE_AA,
                )  # fmt: skip
    parts = []
    if np.isfinite(visible_fraction):
        parts.append(f"marker visible {100 * visible_fraction:.0f}%")
    if lost:
        parts.append("VISION LOST" + (f" ({reason})" if reason else ""))
    if parts:
        text = "  ".join(parts)
        cv2.rectangle(out, (0, 0), (w, 16 * thick), (0, 0, 0), -1)
        colour = LOST_COLOUR if lost else (255, 255, 255)
        cv2.putText(
            out, text, (4, 12 * thick), cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thick, colour, thick,
            cv2.LINE_AA,
        )  # fmt: skip
    return out


@dataclass(frozen=True)
class CachedFrame:
    """One frame, shrunk for the browser: ``image`` (h, w, 3) uint8 and the source index."""

    index: int
    image: Image


class FrameCache:
    """Lazy, bounded cache of shrunk frames with a prefetching worker thread.

    Args:
        source: the frames (``times``, ``__len__``, ``get(i)``).
        max_width: width [px] the frames are shrunk to before caching.
        capacity: frames kept (least recently used dropped first).
        ahead: frames prefetched after the one asked for.
    """

    def __init__(
        self,
        source,
        *,
        max_width: int = 320,
        capacity: int = 256,
        ahead: int = 8,
        on_ready: Callable[[int], None] | None = None,
    ) -> None:
        self.source = source
        self.max_width = max_width
        self.capacity = capacity
        self.ahead = ahead
        self.on_ready = on_ready
        self._cache: OrderedDict[int, CachedFrame | None] = OrderedDict()
        self._lock = threading.Condition()
        self._wanted = -1
        self._stop = False
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._work, name="frame-cache", daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        return len(self.source)

    def peek(self, i: int) -> CachedFrame | None:
        """The frame if cached (never blocks); otherwise asks the worker for it."""
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
            self._wanted = i
            self._lock.notify()
        return None

    def get(self, i: int, *, timeout: float = 30.0) -> CachedFrame | None:
        """The frame, waiting for the worker up to ``timeout`` [s] (None when missing)."""
        with self._lock:
            if i not in self._cache:
                self._wanted = i
                self._lock.notify()
                self._lock.wait_for(lambda: i in self._cache or self._stop, timeout=timeout)
            if i in self._cache:
                self._cache.move_to_end(i)
            return self._cache.get(i)

    def want(self, i: int) -> None:
        """Tell the worker where the playhead is (prefetch from there)."""
        with self._lock:
            self._wanted = i
            self._lock.notify()

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        self._thread.join(timeout=5.0)

    def _next_missing(self) -> int | None:
        if self._wanted < 0:
            return None
        n = len(self.source)
        for i in range(self._wanted, min(n, self._wanted + self.ahead + 1)):
            if i not in self._cache:
                return i
        return None

    def _work(self) -> None:
        while True:
            with self._lock:
                self._lock.wait_for(lambda: self._stop or self._next_missing() is not None)
                if self._stop:
                    return
                i = self._next_missing()
            assert i is not None
            try:
                raw = self.source.get(i)
                item = None if raw is None else CachedFrame(i, shrink(raw, self.max_width))
            except Exception as e:  # a broken frame must not kill playback
                self.errors.append(f"frame {i}: {type(e).__name__}: {e}")
                item = None
            pending = getattr(self.source, "pending", None)
            if item is None and pending is not None and pending(i):
                # not made yet (a run still computing): ask again later, keep nothing
                with self._lock:
                    self._lock.wait(timeout=0.1)
                continue
            with self._lock:
                self._cache[i] = item
                while len(self._cache) > self.capacity:
                    self._cache.popitem(last=False)
                self._lock.notify_all()
            if self.on_ready is not None:
                self.on_ready(i)


class RecordingFrames:
    """Wraps a FrameSource and keeps a shrunk JPEG copy of every frame it hands out.

    Give it to :func:`workbench.pipeline.run_episode` in place of the episode's frames: the
    pipeline renders (or reads) each frame once for vision, and the viewer then plays the
    kept copies instead of rendering them again. ``get(i)`` returns the full frame the first
    time (what vision needs) and the shrunk copy afterwards. Other attributes (the renderer's
    ``visible_fraction``, ``close``) are the wrapped source's.
    """

    def __init__(self, inner, *, max_width: int = 320, jpeg_quality: int = 90) -> None:
        self.inner = inner
        self.times = inner.times
        self.max_width = max_width
        self.jpeg_quality = jpeg_quality
        self._kept: dict[int, bytes] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.inner)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    @property
    def kept(self) -> int:
        """How many frames have a kept copy."""
        return len(self._kept)

    def get(self, i: int) -> Image | None:
        import cv2

        with self._lock:
            data = self._kept.get(i)
        if data is not None:
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)  # type: ignore[arg-type]
        img = self.inner.get(i)
        if img is not None:
            small = shrink(img, self.max_width)
            ok, buf = cv2.imencode(
                ".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality],
            )  # fmt: skip
            if ok:
                with self._lock:
                    self._kept[i] = buf.tobytes()
        return img
