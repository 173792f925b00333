"""Benchmark of the viewer: scene updates per second with the full scene.

``bench_viewer()`` starts a viewer on a free localhost port with the synthetic run and the
packaged Shadow-like hand at the demo's size (19 s, 100 Hz touch, 30 Hz frames; 22 joints, all
moving; the object three times, four contacts with
projections, normals and force arrows, the camera frustum with a new frame on every update,
the status panel and three plots with their playhead), connects one websocket client that
reads and decodes everything the server sends (as a browser tab would), and times updates
closed-loop: each step is pushed, flushed, and waited for until the client has received it.
The baseline, measured in the same run, is the same loop with only the three object poses
changing (the least a scene update can be); the issue's target is 30 updates/s.

Run it with ``python -m workbench.viewer.bench`` or through ``workbench bench``.
"""

from __future__ import annotations

import asyncio
import collections
import threading
import time
from pathlib import Path
from typing import Any

#: Scene updates per second the viewer must sustain with the full scene (issue 5).
TARGET_UPDATES_PER_S = 30.0


class _DrainingClient:
    """A websocket client in its own thread that reads (and drops) every server message."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.bytes = 0
        self.recent: collections.deque[bytes] = collections.deque(maxlen=16)
        #: every message's (arrival time, decoded metadata) when ``record`` is set
        self.record = False
        self.log: list[tuple[float, bytes]] = []
        self.seen = threading.Condition()
        self.connected = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="bench-client")
        self._thread.start()
        if not self.connected.wait(10.0):
            raise RuntimeError(f"benchmark client could not connect to {url}")

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        import websockets
        import zstandard

        self._zstd = zstandard.ZstdDecompressor()
        async with websockets.connect(
            self.url,
            max_size=None,
            subprotocols=["viser-v" + _viser_version()],  # type: ignore[list-item]
        ) as ws:
            # viser counts a client as connected (and runs on_client_connect, where the
            # viewer builds the tab's view) once it has reported its camera, as a page does.
            await ws.send(_camera_message())
            self.connected.set()
            while not self._stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=0.2)
                except TimeoutError:
                    continue
                data = msg if isinstance(msg, bytes) else msg.encode()
                # viser's wire format: 8-byte sizes, zstd msgpack, then raw binary buffers.
                n = int.from_bytes(data[8:16], "little")
                meta = self._zstd.decompress(data[16 : 16 + n])
                with self.seen:
                    self.bytes += len(data)
                    self.recent.append(meta)
                    if self.record:
                        self.log.append((time.perf_counter(), meta))
                    self.seen.notify_all()

    def wait_for(self, token: bytes, timeout: float = 5.0) -> bool:
        """Wait until a message containing ``token`` arrives."""
        with self.seen:
            return self.seen.wait_for(lambda: any(token in m for m in self.recent), timeout=timeout)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def _camera_message() -> bytes:
    import msgspec
    from viser._messages import ViewerCameraMessage

    msg = ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.3, -0.3, 0.3), fov=1.0, near=0.01, far=100.0,
        image_height=480, image_width=640, look_at=(0.0, 0.0, 0.1), up_direction=(0.0, 0.0, 1.0),
    )  # fmt: skip
    return msgspec.msgpack.encode(msg.as_serializable_dict())


def _viser_version() -> str:
    import viser

    return viser.__version__


def _rate(tab: Any, client: _DrainingClient, steps: int, *, full: bool) -> float:
    """Updates per second, each pushed, flushed and waited for until the client has it."""
    viewer = tab.viewer
    n = viewer.playback.n_steps
    layers = tab.layers
    t0 = time.perf_counter()
    for _ in range(steps):
        with viewer._lock:
            pb = viewer.playback
            k = (tab.shown_step + 1) % max(1, pb.last_step + 1) if pb.n_steps else 0
            if full:
                tab._shown_frame = -2  # a new camera frame on every update (worst case)
                layers._last_frame = -2
                layers._last_joints = None
                tab.render_step(k, force_plots=True)
            else:
                m = pb.moment(k, estimator=tab.estimator)
                with tab.target.atomic():
                    for source in ("ground_truth", tab.estimator, "vision"):
                        T = m.poses.get(source)
                        if T is not None and source in layers.objects:
                            layers._place(layers.objects[source], T)
                    tab.status.content = f'<div data-step="{k}"></div>'
                tab.shown_step = k
        viewer.server.flush()
        token = f'data-step="{k}"'.encode()
        if not client.wait_for(token):
            raise RuntimeError(f"benchmark client never received step {k} (of {n})")
    return steps / (time.perf_counter() - t0)


def _with_shadow_hand(result: Any) -> Any:
    """The synthetic run with the packaged Shadow-like hand (22 joints, all moving), if any."""
    import dataclasses
    from importlib import resources

    import numpy as np
    import yourdfpy

    from ..episode import JointTrajectory

    urdf = Path(str(resources.files("workbench") / "data" / "hands" / "shadow_like.urdf"))
    if not urdf.is_file():
        return result
    names = tuple(yourdfpy.URDF.load(str(urdf), load_meshes=False).actuated_joint_names)
    ep = result.episode
    t = np.array([s.t for s in ep.tactile])
    q = 0.3 + 0.25 * np.sin(2 * np.pi * t[:, None] / 4.0 + np.arange(len(names))[None, :])
    joints = JointTrajectory(names=names, t=t, q=q)
    ep = dataclasses.replace(ep, hand_urdf=urdf, joints=joints)
    return dataclasses.replace(result, episode=ep)


def _streaming(result: Any, viewer: Any, stop: threading.Event, period: float) -> None:
    """Feed ``viewer`` growing partial playbacks of ``result`` (what a RunStream does while a
    run computes) every ``period`` seconds until ``stop``."""
    import dataclasses

    import numpy as np

    from .playback import build_playback

    ep = result.episode
    t = np.array([s.t for s in ep.tactile])
    k = 10
    while not stop.is_set():
        until = float(t[min(k, len(t) - 1)])
        tracks = {
            name: dataclasses.replace(
                tr,
                t=tr.t[tr.t <= until],
                Ts_palm_object=tr.Ts_palm_object[tr.t <= until],
                status=tuple(s for s, x in zip(tr.status, tr.t, strict=True) if x <= until),
                fitting_error=None if tr.fitting_error is None else tr.fitting_error[tr.t <= until],
                correction=None if tr.correction is None else tr.correction[tr.t <= until],
                latency_s=None if tr.latency_s is None else tr.latency_s[tr.t <= until],
                extra={n: v[tr.t <= until] for n, v in tr.extra.items()},
            )
            for name, tr in result.tracks.items()
        }
        partial = dataclasses.replace(result, tracks=tracks)
        viewer.set_playback(build_playback(partial, until=until, progress=k / len(t)))
        k = k + 10 if k + 10 < len(t) else 10
        stop.wait(period)


def bench_viewer(*, steps: int = 150, quick: bool = False) -> list[dict[str, Any]]:
    """Scene updates per second, full scene vs poses only, and full scene while results
    stream in (a new partial playback swapped in every 0.5 s); see the module docstring.

    ``quick`` (from ``workbench bench --quick``): a third of the steps.

    Returns ``[{name, value, unit, baseline_name, baseline_value}, ...]``.
    """
    from .app import ReplayViewer, make_server
    from .playback import build_playback
    from .synthetic import synthetic_result

    if quick:
        steps = max(30, steps // 3)
    # the demo's size (19 s of 100 Hz touch and 30 Hz frames): the plots' data, resent as
    # the results stream in, grows with it
    result = _with_shadow_hand(synthetic_result(duration=19.0, rate=100.0, fps=30.0))
    playback = build_playback(result)
    server = make_server(port=0)
    viewer = ReplayViewer(server, playback, start_thread=False)
    t_connect = time.perf_counter()
    client = _DrainingClient(f"ws://127.0.0.1:{server.get_port()}")
    stop = threading.Event()
    try:
        tab = viewer.wait_tab()
        client.wait_for(b'data-step="0"', timeout=10.0)
        tab_s = time.perf_counter() - t_connect
        # Frames are drawn lazily by the cache's worker: fetch them all before timing.
        if viewer.frames is not None:
            for i in range(len(viewer.frames)):
                viewer.frames.get(i)
        _rate(tab, client, 20, full=True)  # warm-up
        full = _rate(tab, client, steps, full=True)
        poses = _rate(tab, client, steps, full=False)
        feeder = threading.Thread(target=_streaming, args=(result, viewer, stop, 0.5), daemon=True)
        feeder.start()
        streaming = _rate(tab, client, steps, full=True)
        stop.set()
        feeder.join(5.0)
    finally:
        stop.set()
        client.close()
        viewer.close()
        server.stop()
    return [
        {
            "name": "viewer scene updates (full scene, new frame each update)",
            "value": round(full, 1),
            "unit": "updates/s",
            "baseline_name": "required (issue 5)",
            "baseline_value": TARGET_UPDATES_PER_S,
            "target": f">= {TARGET_UPDATES_PER_S:.0f} updates/s",
        },
        {
            "name": "viewer scene updates (full scene)",
            "value": round(full, 1),
            "unit": "updates/s",
            "baseline_name": "object poses only, same run",
            "baseline_value": round(poses, 1),
        },
        {
            "name": "viewer scene updates while results stream in (full scene)",
            "value": round(streaming, 1),
            "unit": "updates/s",
            "baseline_name": "full scene, complete run, same run",
            "baseline_value": round(full, 1),
            "target": f">= {TARGET_UPDATES_PER_S:.0f} updates/s",
        },
        {
            "name": "tab connect -> its scene and first status received (synthetic scene)",
            "value": round(tab_s, 3),
            "unit": "s",
            "baseline_name": "target (issue 12)",
            "baseline_value": 2.0,
        },
    ]


def bench_live_latency(
    *, messages: int = 200, rate_hz: float = 100.0, quick: bool = False
) -> list[dict[str, Any]]:
    """Live latency: a contacts message sent over UDP -> the live viewer's scene update that
    shows it received by a websocket client (as a browser tab). Messages are sent at
    ``rate_hz`` (the demo's tactile rate); each send time is matched with the first update
    whose status counts that many messages. Reports the median and the 95th percentile."""
    import numpy as np

    from ..live import LiveSession, StreamSender
    from .app import make_server
    from .live_app import LiveViewer
    from .synthetic import synthetic_result

    if quick:
        messages = min(messages, 100)
    result = synthetic_result(duration=max(2.0, messages / 50.0), rate=50.0, fps=15.0)
    ep = result.episode
    session = LiveSession(ep.surface, ep.T_palm_object_initial, contacts="udp://127.0.0.1:0")
    server = make_server(port=0)
    viewer = LiveViewer(server, session, urdf=ep.hand_urdf)
    client = _DrainingClient(f"ws://127.0.0.1:{server.get_port()}")
    seen: dict[int, float] = {}
    lat: list[float] = []
    try:
        time.sleep(1.0)
        sent: list[float] = []
        client.record = True  # arrival times stamped by the client's thread, every message
        with StreamSender(session.contacts_address) as tx:
            for k in range(min(messages, len(ep.tactile))):
                sent.append(time.perf_counter())
                tx.send(ep.tactile[k])
                time.sleep(1.0 / rate_hz)
        deadline = time.time() + 5.0
        n = len(sent)
        pat = __import__("re").compile(rb'data-messages="(\d+)"')
        while time.time() < deadline and (not seen or max(seen) < n):
            with client.seen:
                log = list(client.log)
            for t_arrival, meta in log:
                for mm in pat.finditer(meta):
                    seen.setdefault(int(mm.group(1)), t_arrival)
            time.sleep(0.01)
        for c, t_recv in seen.items():
            if 1 <= c <= n:
                lat.append(t_recv - sent[c - 1])
    finally:
        client.close()
        viewer.close()
        session.close()
        server.stop()
    server_side = np.array(viewer.latencies) if viewer.latencies else np.array([np.nan])
    a = np.array(lat) if lat else np.array([np.nan])
    return [
        {
            "name": "live latency, message -> drawn update received (median)",
            "value": round(1e3 * float(np.median(a)), 1),
            "unit": "ms",
            "baseline_name": "one tick of the 30 Hz viewer",
            "baseline_value": round(1e3 / 30.0, 1),
        },
        {
            "name": "live latency, message -> drawn update received (95th percentile)",
            "value": round(1e3 * float(np.percentile(a, 95)), 1),
            "unit": "ms",
            "baseline_name": "issue 13: backlog observed before",
            "baseline_value": "150-280",
        },
        {
            "name": "live latency, message -> update pushed by the server (median)",
            "value": round(1e3 * float(np.nanmedian(server_side)), 1),
            "unit": "ms",
            "baseline_name": "updates matched",
            "baseline_value": len(lat),
        },
    ]


def main() -> None:
    for row in bench_viewer() + bench_live_latency():
        print(
            f"{row['name']}: {row['value']} {row['unit']} "
            f"({row['baseline_name']}: {row['baseline_value']})"
        )


if __name__ == "__main__":
    main()


def bench_demo_start(*, quick: bool = False, cache_dir: str | None = None) -> list[dict[str, Any]]:
    """``workbench demo`` as a user starts it, twice, as subprocesses on a fresh cache:

    1. cold: launch -> URL printed; a websocket client (a tab) connects at once: connect ->
       its scene and first status received (the skeleton: hand, object, camera, panels),
       while the run computes; launch -> run ready.
    2. second start on the same code and scene: launch -> run ready (from the cache).

    Long (the cold run computes the whole demo); not in ``--quick``.
    """
    import os
    import re
    import subprocess
    import sys
    import tempfile

    if quick:
        return []
    tmp = cache_dir or tempfile.mkdtemp(prefix="workbench-cache-")
    env = dict(os.environ, WORKBENCH_CACHE_DIR=tmp, PYTHONUNBUFFERED="1")
    rows: list[dict[str, Any]] = []

    def launch(label: str) -> dict[str, float]:
        import queue

        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-m", "workbench.cli", "demo", "--port", "0", "--paused"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        )  # fmt: skip
        lines: queue.Queue[tuple[float, str]] = queue.Queue()

        def read() -> None:  # each line stamped when it arrives, whatever the client does
            assert proc.stdout is not None
            for line in proc.stdout:
                lines.put((time.perf_counter() - t0, line))
            lines.put((time.perf_counter() - t0, ""))

        threading.Thread(target=read, daemon=True).start()
        out: dict[str, float] = {}
        client = None
        try:
            while True:
                now, line = lines.get(timeout=1800)
                if not line:
                    break
                m = re.search(r"http://127\.0\.0\.1:(\d+)", line)
                if m and "url" not in out:
                    out["url"] = now
                    c0 = time.perf_counter()
                    client = _DrainingClient(f"ws://127.0.0.1:{m.group(1)}")
                    if client.wait_for(b"data-step=", timeout=60.0):
                        out["connect_to_drawn"] = time.perf_counter() - c0
                if line.startswith("ready:"):
                    out["ready"] = now
                    break
        finally:
            if client is not None:
                client.close()
            proc.terminate()
            proc.wait(10)
        return out

    cold = launch("cold")
    warm = launch("cached")
    rows.append(
        {
            "name": "demo cold: page connect -> scene drawn (skeleton, run computing)",
            "value": round(cold.get("connect_to_drawn", float("nan")), 2),
            "unit": "s",
            "baseline_name": "target (issue 12)",
            "baseline_value": 2.0,
        }
    )
    rows.append(
        {
            "name": "demo cold: launch -> run ready (computed, results streamed meanwhile)",
            "value": round(cold.get("ready", float("nan")), 1),
            "unit": "s",
            "baseline_name": "launch -> URL printed",
            "baseline_value": round(cold.get("url", float("nan")), 2),
        }
    )
    rows.append(
        {
            "name": "demo second start: launch -> run ready (from the cache)",
            "value": round(warm.get("ready", float("nan")), 2),
            "unit": "s",
            "baseline_name": "target (issue 12)",
            "baseline_value": 3.0,
        }
    )
    rows.append(
        {
            "name": "demo cached: page connect -> scene drawn",
            "value": round(warm.get("connect_to_drawn", float("nan")), 2),
            "unit": "s",
            "baseline_name": "target (issue 12)",
            "baseline_value": 2.0,
        }
    )
    return rows
