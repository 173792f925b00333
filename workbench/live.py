"""Live input during experiments: camera frames and a tactile contact stream on localhost.

A lab's robot bridge sends fingertip contacts (and optionally joint angles) as JSON lines to
a UDP or TCP port the workbench listens on; frames come from ``cv2.VideoCapture`` (a device
index or a URL) through :class:`workbench.vision.LiveCamera`. :class:`LiveSession` runs one
:class:`workbench.tactile.Tracker` per estimator on every contact message and the ArUco
estimator on every frame, as the data arrives, and keeps the latest state and a short
history for the viewer (``workbench view SCENE.toml --live ...``).

The message format is documented in ``docs/live-stream.md``; in short, one JSON object per
line (UTF-8; one or more lines per UDP datagram, a stream of lines over TCP)::

    {"type": "contacts", "t": 12.34,
     "contacts": [{"finger": "ff", "p": [0.01, -0.03, 0.12],
                   "n": [0, 1, 0], "f": [0, -1.2, 0], "s": [0.0, 0.004, 0.01]}]}
    {"type": "joints", "t": 12.34, "q": {"ffj3": 0.1, "ffj2": 0.8}}

``p`` is the palm-frame contact [m] (Eq 17); ``n`` (unit normal), ``f`` (force [N], palm
frame) and ``s`` (contact on the fingertip sensor, sensor frame [m]) are optional. A line that
does not follow the format is rejected (counted, and the latest error kept with the line's
text), never guessed at.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlparse

import numpy as np
from numpy.typing import NDArray

from .episode import CameraSpec, MarkerSpec, TactileSample
from .errors import WorkbenchError

Array = NDArray[np.float64]

#: Largest UDP datagram accepted [bytes].
MAX_DATAGRAM = 65507
#: A contacts message whose time goes back to at most this [s] after a later one starts a new
#: run (the bridge restarted from t = 0): the trackers restart at the initial pose and the
#: viewer keeps the earlier run in its timeline. A smaller step back is rejected.
RESTART_BELOW_S = 1.0
#: The estimators a live session runs by default (the same as ``replay``, ``view``, ``demo``).
DEFAULT_ESTIMATORS = ("paper", "rigid", "robust")


class StreamError(WorkbenchError):
    """A live-stream message (or address) that does not follow docs/live-stream.md."""


# --------------------------------------------------------------------------- addresses


@dataclass(frozen=True)
class StreamAddress:
    """Where the contact stream is received: ``udp://HOST:PORT`` or ``tcp://HOST:PORT``."""

    scheme: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> StreamAddress:
        u = urlparse(text)
        if u.scheme not in ("udp", "tcp") or not u.hostname or u.port is None:
            raise StreamError(
                f"contact stream address must look like udp://127.0.0.1:9870 or "
                f"tcp://127.0.0.1:9870, got {text!r}"
            )
        return cls(u.scheme, u.hostname, int(u.port))

    def __str__(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}"


# --------------------------------------------------------------------------- messages


def _vec3(v: Any, where: str) -> Array:
    a = np.asarray(v, dtype=float) if isinstance(v, list | tuple) else None
    if a is None or a.shape != (3,) or not np.all(np.isfinite(a)):
        raise StreamError(f"{where} must be a list of 3 finite numbers, got {v!r}")
    return a


@dataclass(frozen=True)
class JointsMessage:
    """Joint angles [rad] at time ``t`` [s] (sender's clock)."""

    t: float
    q: dict[str, float]


def parse_message(line: str | bytes) -> TactileSample | JointsMessage:
    """One line of the stream -> a :class:`TactileSample` or a :class:`JointsMessage`.

    Raises StreamError saying what was expected and what arrived.
    """
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as e:
            raise StreamError(f"message is not UTF-8: {e}") from None
    try:
        msg = json.loads(line)
    except json.JSONDecodeError as e:
        raise StreamError(
            f"message is not JSON ({e.msg} at column {e.colno}): {line[:80]!r}"
        ) from None
    if not isinstance(msg, dict):
        raise StreamError(f"message must be a JSON object, got {type(msg).__name__}")
    kind = msg.get("type")
    t = msg.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool) or not np.isfinite(t):
        raise StreamError(f"message {kind!r} needs a finite number 't' [s], got {t!r}")
    if kind == "joints":
        q = msg.get("q")
        if not isinstance(q, dict) or not all(
            isinstance(k, str) and isinstance(v, int | float) and np.isfinite(v)
            for k, v in q.items()
        ):
            raise StreamError(
                f"joints message at t={t} needs 'q': {{name: angle [rad]}}, got {q!r}"
            )
        return JointsMessage(float(t), {k: float(v) for k, v in q.items()})
    if kind != "contacts":
        raise StreamError(f"message type must be 'contacts' or 'joints', got {kind!r}")
    unknown = set(msg) - {"type", "t", "contacts"}
    if unknown:
        raise StreamError(f"contacts message at t={t} has unknown keys {sorted(unknown)}")
    contacts = msg.get("contacts")
    if not isinstance(contacts, list):
        raise StreamError(f"contacts message at t={t} needs a list 'contacts', got {contacts!r}")
    fingers: list[str] = []
    ps: list[Array] = []
    ns: list[Array | None] = []
    fs: list[Array | None] = []
    ss: list[Array | None] = []
    for i, c in enumerate(contacts):
        where = f"contacts[{i}] at t={t}"
        if not isinstance(c, dict) or not isinstance(c.get("finger"), str):
            raise StreamError(f"{where} must be an object with a string 'finger', got {c!r}")
        bad = set(c) - {"finger", "p", "n", "f", "s"}
        if bad:
            raise StreamError(f"{where} has unknown keys {sorted(bad)} (known: finger,p,n,f,s)")
        fingers.append(c["finger"])
        ps.append(_vec3(c.get("p"), f"contacts[{i}].p at t={t}"))
        for key, out in (("n", ns), ("f", fs), ("s", ss)):
            out.append(_vec3(c[key], f"contacts[{i}].{key} at t={t}") if key in c else None)

    def column(vals: list[Array | None], key: str) -> Array | None:
        given = [v is not None for v in vals]
        if not any(given):
            return None
        if not all(given):
            raise StreamError(f"contacts message at t={t}: give '{key}' for every contact or none")
        return np.stack(vals)  # type: ignore[arg-type]

    try:
        return TactileSample(
            t=float(t),
            fingers=tuple(fingers),
            ps_palm=np.stack(ps) if ps else np.zeros((0, 3)),
            ps_sensor=column(ss, "s"),
            normals_palm=column(ns, "n"),
            forces_palm=column(fs, "f"),
        )
    except ValueError as e:
        raise StreamError(f"contacts message at t={t}: {e}") from None


def format_contacts(sample: TactileSample) -> str:
    """The JSON line for a :class:`TactileSample` (what a bridge sends), with a newline."""
    contacts = []
    for i, finger in enumerate(sample.fingers):
        c: dict[str, Any] = {"finger": finger, "p": sample.ps_palm[i].tolist()}
        if sample.normals_palm is not None:
            c["n"] = sample.normals_palm[i].tolist()
        if sample.forces_palm is not None:
            c["f"] = sample.forces_palm[i].tolist()
        if sample.ps_sensor is not None:
            c["s"] = sample.ps_sensor[i].tolist()
        contacts.append(c)
    return json.dumps({"type": "contacts", "t": sample.t, "contacts": contacts}) + "\n"


def format_joints(t: float, q: dict[str, float]) -> str:
    """The JSON line for joint angles [rad] at ``t`` [s], with a newline."""
    return (
        json.dumps({"type": "joints", "t": float(t), "q": {k: float(v) for k, v in q.items()}})
        + "\n"
    )


class StreamSender:
    """Sends JSON lines to a live viewer (for a bridge, a test or a replayed session)."""

    def __init__(self, address: str | StreamAddress) -> None:
        self.address = (
            address if isinstance(address, StreamAddress) else StreamAddress.parse(address)
        )
        a = self.address
        if a.scheme == "udp":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        else:
            self._sock = socket.create_connection((a.host, a.port), timeout=5.0)

    def send_line(self, line: str) -> None:
        data = line.encode("utf-8")
        if self.address.scheme == "udp":
            self._sock.sendto(data, (self.address.host, self.address.port))
        else:
            self._sock.sendall(data)

    def send(self, sample: TactileSample) -> None:
        self.send_line(format_contacts(sample))

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> StreamSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- receiving


class ContactReceiver:
    """Listens on a UDP or TCP address and calls ``on_line(bytes)`` for every line received.

    UDP: every datagram holds one or more lines. TCP: any number of clients, each a stream of
    lines. One background thread (plus one per TCP client). ``port=0`` binds a free port
    (see :attr:`address` for the one bound).
    """

    def __init__(self, address: str | StreamAddress, on_line: Callable[[bytes], None]) -> None:
        a = address if isinstance(address, StreamAddress) else StreamAddress.parse(address)
        self.on_line = on_line
        self._stop = threading.Event()
        kind = socket.SOCK_DGRAM if a.scheme == "udp" else socket.SOCK_STREAM
        self._sock = socket.socket(socket.AF_INET, kind)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((a.host, a.port))
        except OSError as e:
            self._sock.close()
            raise StreamError(f"cannot listen on {a}: {e.strerror}") from None
        self._sock.settimeout(0.2)
        if a.scheme == "tcp":
            self._sock.listen()
        self.address = StreamAddress(a.scheme, a.host, self._sock.getsockname()[1])
        target = self._udp if a.scheme == "udp" else self._tcp
        self._thread = threading.Thread(target=target, name="contact-stream", daemon=True)
        self._thread.start()

    def _emit(self, data: bytes) -> None:
        for line in data.splitlines():
            if line.strip():
                self.on_line(line)

    def _udp(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError:
                return
            self._emit(data)

    def _tcp(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._tcp_client, args=(conn,), daemon=True).start()

    def _tcp_client(self, conn: socket.socket) -> None:
        conn.settimeout(0.2)
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    break
                buf += data
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    if line.strip():
                        self.on_line(line)
        if buf.strip():
            self.on_line(buf)

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        self._thread.join(timeout=2.0)


# --------------------------------------------------------------------------- video files


def paced_video_frames(
    path: str | Any,
    *,
    fps: float | None = None,
    speed: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> Iterable[tuple[float, NDArray[np.uint8]]]:
    """``(t, rgb)`` frames of a video file at the video's own pace (a recorded experiment
    played as a live camera): ``t`` [s] is the frame's timestamp in the file
    (``CAP_PROP_POS_MSEC``; frame index / frame rate where the container gives none), and each
    frame is handed out when that much wall-clock time (divided by ``speed``) has passed since
    the first. ``fps`` overrides the container's rate. Raises StreamError for a file OpenCV
    cannot open.
    """
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise StreamError(f"{path}: OpenCV cannot open this video file")
    rate = float(fps) if fps else float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    if not rate > 0:
        cap.release()
        raise StreamError(f"{path}: the video does not state its frame rate; give one")
    try:
        start = None
        i = 0
        last_t = -np.inf
        while True:
            ok, bgr = cap.read()
            if not ok or bgr is None:
                return
            ms = float(cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
            t = ms / 1e3 if fps is None and ms > 0 else i / rate
            if not t > last_t:  # containers without timestamps repeat 0
                t = i / rate
            last_t = t
            now = clock()
            if start is None:
                start = now - t / speed
            wait = start + t / speed - now
            if wait > 0:
                sleep(wait)
            i += 1
            yield t, np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.uint8)
    finally:
        cap.release()


# --------------------------------------------------------------------------- the session


@dataclass
class SourceState:
    """Latest estimate of one source, and its recent history.

    ``history`` rows: ``(timeline t [s], T or None, fit [m], eps, status)``; the timeline is the
    stream's own time, runs after a restart placed after the earlier ones (see ``run``).
    """

    T_palm_object: Array | None = None
    status: str = "none"
    fitting_error_m: float = float("nan")
    correction: float = float("nan")
    latency_s: float = float("nan")
    ps_object: Array | None = None
    fingers: tuple[str, ...] = ()
    reason: str = ""
    updates: int = 0
    history: deque = field(default_factory=lambda: deque(maxlen=4000))


class LiveSession:
    """Runs the estimators on live data as it arrives; the viewer reads :meth:`state`.

    Args:
        surface: the object model; T_palm_object_initial: (4, 4) its pose at the start (A5).
        estimators: tracker estimators run on every contact message (``tactile_<name>``).
        mode: tracker mode (``anchored`` | ``reproject``).
        camera, marker: for vision on the camera frames (both needed for vision).
        contacts: the address to listen on (``udp://127.0.0.1:PORT``), or None.
        camera_device: a ``cv2.VideoCapture`` device index or URL, or None.
        frame_source: instead of a device, any iterable of ``(t, rgb)`` (tests, a video).
        frame_width: width [px] frames are shrunk to for the viewer.
    """

    def __init__(
        self,
        surface: Any,
        T_palm_object_initial: Array,
        *,
        estimators: Sequence[str] = DEFAULT_ESTIMATORS,
        mode: str = "anchored",
        camera: CameraSpec | None = None,
        marker: MarkerSpec | None = None,
        contacts: str | StreamAddress | None = None,
        camera_device: int | str | None = None,
        frame_source: Iterable[tuple[float, NDArray[np.uint8]]] | None = None,
        frame_width: int = 640,
    ) -> None:
        from .tactile import Tracker

        self._Tracker = Tracker
        self._estimators = tuple(estimators)
        self._mode = mode
        self.surface = surface
        self.T_palm_object_initial = np.asarray(T_palm_object_initial, dtype=float)
        self.camera = camera
        self.marker = marker
        self.frame_width = frame_width
        self.trackers = {
            f"tactile_{e}": Tracker(surface, self.T_palm_object_initial, estimator=e, mode=mode)  # type: ignore[arg-type]
            for e in estimators
        }
        # Before the first message every tracker holds the known initial pose (A5): drawn at once.
        self.sources: dict[str, SourceState] = {
            name: SourceState(T_palm_object=self.T_palm_object_initial.copy(), status="waiting")
            for name in self.trackers
        }
        self._lock = threading.Lock()
        self._t_start = time.monotonic()
        #: runs so far (a bridge restarting from t = 0 starts a new one); ``run_offset`` [s]
        #: places the current run's stream times after the earlier runs on one timeline
        self.run = 1
        self.run_offset = 0.0
        self.runs: list[tuple[int, float]] = [(1, 0.0)]
        self.stream_t: float | None = None
        self.frame_t: float | None = None
        self.frame_arrival: float | None = None
        self.frame_ended = False
        #: per contacts message applied: (arrival [monotonic s], messages count)
        self.arrivals: deque = deque(maxlen=1000)
        self.sample: TactileSample | None = None
        self.joints: dict[str, float] = {}
        self.frame: NDArray[np.uint8] | None = None
        self.frame_count = 0
        self.frame_corners: Array | None = None
        self.messages = 0
        self.rejected = 0
        self.last_error = ""
        self._last_t: float | None = None
        self._stop = threading.Event()

        self.vision = None
        if camera is not None and marker is not None:
            from .vision import ArucoEstimator

            self.vision = ArucoEstimator(camera, marker, prior=self.T_palm_object_initial)
            self.sources["vision"] = SourceState()

        self.receiver: ContactReceiver | None = None
        if contacts is not None:
            self.receiver = ContactReceiver(contacts, self.handle_line)
        self._camera = None
        self._camera_thread: threading.Thread | None = None
        if frame_source is None and camera_device is not None:
            from pathlib import Path

            if isinstance(camera_device, str) and Path(camera_device).is_file():
                # a recorded video: played at its own pace, not as fast as it decodes
                frame_source = paced_video_frames(camera_device)
            else:
                from .vision import LiveCamera

                try:
                    self._camera = LiveCamera(camera_device)
                except BaseException:
                    self.close()
                    raise
                frame_source = iter(self._camera)
        if frame_source is not None:
            self._camera_thread = threading.Thread(
                target=self._frames, args=(frame_source,), name="live-camera", daemon=True
            )
            self._camera_thread.start()

    @property
    def contacts_address(self) -> StreamAddress | None:
        """The address actually listened on (port resolved when 0 was asked)."""
        return self.receiver.address if self.receiver is not None else None

    def now(self) -> float:
        """Seconds since the session started (wall clock; arrival times)."""
        return time.monotonic() - self._t_start

    def timeline_t(self) -> float:
        """The stream's own time on the session's timeline [s]: the latest message's ``t``
        (plus the earlier runs' span after a restart); before any message, 0."""
        with self._lock:
            return self.run_offset + (self.stream_t if self.stream_t is not None else 0.0)

    def _restart(self, t_new: float) -> None:
        """A new run: the trackers start again at the initial pose (lock held)."""
        assert self._last_t is not None
        self.run_offset += self._last_t + max(0.0, -t_new) + 0.5
        self.run += 1
        self.runs.append((self.run, self.run_offset))
        self.trackers = {
            f"tactile_{e}": self._Tracker(
                self.surface, self.T_palm_object_initial, estimator=e, mode=self._mode
            )  # type: ignore[arg-type]
            for e in self._estimators
        }
        for name in self.trackers:
            s = self.sources[name]
            s.T_palm_object = self.T_palm_object_initial.copy()
            s.status = "waiting"
        self._last_t = None

    # ----------------------------------------------------------------- input
    def handle_line(self, line: bytes | str) -> None:
        """Parse and apply one stream line (what the receiver calls)."""
        arrival = time.monotonic()
        try:
            msg = parse_message(line)
            if (
                isinstance(msg, TactileSample)
                and self._last_t is not None
                and msg.t <= self._last_t
            ):
                if msg.t <= RESTART_BELOW_S and self._last_t > RESTART_BELOW_S:
                    with self._lock:
                        self._restart(msg.t)
                else:
                    raise StreamError(
                        f"contacts message time must increase: t={msg.t} after "
                        f"t={self._last_t} (a restart goes back to t <= {RESTART_BELOW_S} s)"
                    )
        except StreamError as e:
            with self._lock:
                self.rejected += 1
                self.last_error = str(e)
            return
        if isinstance(msg, JointsMessage):
            with self._lock:
                self.joints.update(msg.q)
                self.messages += 1
            return
        self.apply_sample(msg, arrival=arrival)

    def apply_sample(self, sample: TactileSample, *, arrival: float | None = None) -> None:
        """Run every tracker on one tactile sample (``arrival``: when it was received,
        monotonic [s], for the latency figures)."""
        with self._lock:
            if self._last_t is not None and sample.t <= self._last_t:
                if sample.t <= RESTART_BELOW_S and self._last_t > RESTART_BELOW_S:
                    self._restart(sample.t)
        results: dict[str, Any] = {}
        for name, tracker in self.trackers.items():
            try:
                results[name] = tracker.update(sample)
            except WorkbenchError as e:  # bad contacts: keep the prior, say why
                with self._lock:
                    self.last_error = f"{name} at t={sample.t}: {e}"
                results[name] = None
        with self._lock:
            self._last_t = sample.t
            self.stream_t = sample.t
            self.sample = sample
            self.messages += 1
            self.arrivals.append((time.monotonic() if arrival is None else arrival, self.messages))
            now = self.run_offset + sample.t
            for name, u in results.items():
                s = self.sources[name]
                if u is None:
                    s.status = "underdetermined"
                    s.T_palm_object = None
                    s.history.append((now, None, float("nan"), float("nan"), s.status))
                    continue
                s.status = u.status
                s.T_palm_object = u.T_palm_object if u.status == "ok" else None
                s.latency_s = u.latency_s
                s.ps_object = np.asarray(u.ps_object, dtype=float)
                s.fingers = tuple(u.fingers)
                est = u.estimate
                s.fitting_error_m = est.fitting_error if est is not None else float("nan")
                s.correction = est.correction if est is not None else float("nan")
                s.updates += 1
                s.history.append((now, s.T_palm_object, s.fitting_error_m, s.correction, s.status))

    def _frames(self, source: Iterable[tuple[float, NDArray[np.uint8]]]) -> None:
        from .viewer.frames import shrink

        try:
            for t, rgb in source:
                if self._stop.is_set():
                    return
                self.apply_frame(t, rgb, shrink=lambda im: shrink(im, self.frame_width))
        except Exception as e:  # a camera that fails must not stop touch
            with self._lock:
                self.last_error = f"camera: {type(e).__name__}: {e}"
        with self._lock:  # no more frames: the last one no longer says "vision ok"
            self.frame_ended = True
            if "vision" in self.sources:
                v = self.sources["vision"]
                v.status, v.reason, v.T_palm_object = "lost", "camera stream ended", None

    def apply_frame(
        self,
        t: float,
        rgb: NDArray[np.uint8],
        *,
        shrink: Callable[[NDArray[np.uint8]], NDArray[np.uint8]] | None = None,
    ) -> None:
        """Run vision on one frame taken at ``t`` [s] and keep it for the viewer."""
        v = self.vision.estimate(rgb, t) if self.vision is not None else None
        small = shrink(rgb) if shrink is not None else rgb
        with self._lock:
            # On the contacts' timeline: the camera has a clock of its own, so a frame is
            # placed at the stream time extrapolated from the last contacts message.
            if self.stream_t is None or not self.arrivals:
                now = self.run_offset + t
            else:
                now = self.run_offset + self.stream_t + (time.monotonic() - self.arrivals[-1][0])
            self.frame = small
            self.frame_t = t
            self.frame_arrival = time.monotonic()
            self.frame_count += 1
            self.frame_scale = small.shape[1] / rgb.shape[1]
            if v is not None:
                s = self.sources["vision"]
                s.status = v.status
                s.reason = "" if v.reason == "ok" else v.reason
                s.T_palm_object = v.T_palm_object if v.status == "ok" else None
                s.latency_s = v.latency_s
                s.updates += 1
                s.history.append((now, s.T_palm_object, float("nan"), float("nan"), s.status))
                self.frame_corners = v.corners_px

    # ----------------------------------------------------------------- output
    def state(self) -> dict[str, Any]:
        """A consistent copy of the latest state (for the viewer)."""
        with self._lock:
            mono = time.monotonic()
            return {
                "now": self.now(),
                "stream_t": self.stream_t,
                "timeline_t": self.run_offset + (self.stream_t or 0.0),
                "run": self.run,
                "runs": list(self.runs),
                "frame_t": self.frame_t,
                "frame_age_s": None if self.frame_arrival is None else mono - self.frame_arrival,
                "frame_ended": self.frame_ended,
                "last_arrival": self.arrivals[-1] if self.arrivals else None,
                "sample": self.sample,
                "joints": dict(self.joints),
                "frame": self.frame,
                "frame_count": self.frame_count,
                "frame_scale": getattr(self, "frame_scale", 1.0),
                "frame_corners": self.frame_corners,
                "messages": self.messages,
                "rejected": self.rejected,
                "last_error": self.last_error,
                "sources": {
                    name: SourceState(
                        T_palm_object=s.T_palm_object,
                        status=s.status,
                        fitting_error_m=s.fitting_error_m,
                        correction=s.correction,
                        latency_s=s.latency_s,
                        ps_object=s.ps_object,
                        fingers=s.fingers,
                        reason=s.reason,
                        updates=s.updates,
                    )  # fmt: skip
                    for name, s in self.sources.items()
                },
            }

    def histories(self, *, since: float = -np.inf) -> dict[str, list[tuple]]:
        """Per source, samples after ``since`` [s] of the timeline:
        ``(timeline t [s], T or None, fit [m], eps, status)``."""
        with self._lock:
            return {
                name: [h for h in s.history if h[0] > since] for name, s in self.sources.items()
            }

    def close(self) -> None:
        self._stop.set()
        if self.receiver is not None:
            self.receiver.close()
        if self._camera is not None:
            self._camera.close()
        if self._camera_thread is not None:
            self._camera_thread.join(timeout=2.0)
