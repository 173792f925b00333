"""Benchmark of the viewer: scene updates per second with the full scene.

``bench_viewer()`` starts a viewer on a free localhost port with the synthetic run and the
packaged Shadow-like hand (22 joints, all moving; the object three times, four contacts with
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


def _rate(viewer: Any, client: _DrainingClient, steps: int, *, full: bool) -> float:
    """Updates per second, each pushed, flushed and waited for until the client has it."""
    pb = viewer.playback
    n = pb.n_steps
    layers = viewer.layers
    t0 = time.perf_counter()
    for _ in range(steps):
        k = (viewer.shown_step + 1) % n
        if full:
            viewer._shown_frame = -2  # a new camera frame on every update (worst case)
            layers._last_frame = -2
            layers._last_joints = None
            viewer.render_step(k, force_plots=True)
        else:
            m = pb.moment(k, estimator=viewer.estimator)
            with viewer.server.atomic():
                for key, source in (
                    ("ground_truth", "ground_truth"),
                    ("tactile", viewer.estimator),
                    ("vision", "vision"),
                ):
                    T = m.poses.get(source)
                    if T is not None:
                        layers._place(layers.objects[key], T)
                viewer.status.content = f'<div data-step="{k}"></div>'
            viewer.shown_step = k
        viewer.server.flush()
        token = f'data-step="{k}"'.encode()
        if not client.wait_for(token):
            raise RuntimeError(f"benchmark client never received step {k}")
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


def bench_viewer(*, steps: int = 150, quick: bool = False) -> list[dict[str, Any]]:
    """Scene updates per second, full scene vs poses only; see the module docstring.

    ``quick`` (from ``workbench bench --quick``): a third of the steps.

    Returns ``[{name, value, unit, baseline_name, baseline_value}, ...]``.
    """
    from .app import ReplayViewer, make_server
    from .playback import build_playback
    from .synthetic import synthetic_result

    if quick:
        steps = max(30, steps // 3)
    result = _with_shadow_hand(synthetic_result(duration=4.0, rate=50.0, fps=15.0))
    playback = build_playback(result)
    server = make_server(port=0)
    viewer = ReplayViewer(server, playback, start_thread=False)
    client = _DrainingClient(f"ws://127.0.0.1:{server.get_port()}")
    try:
        # Frames are drawn lazily by the cache's worker: fetch them all before timing.
        if viewer.frames is not None:
            for i in range(len(viewer.frames)):
                viewer.frames.get(i)
        _rate(viewer, client, 20, full=True)  # warm-up
        full = _rate(viewer, client, steps, full=True)
        poses = _rate(viewer, client, steps, full=False)
    finally:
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
    ]


def main() -> None:
    for row in bench_viewer():
        print(
            f"{row['name']}: {row['value']} {row['unit']} "
            f"({row['baseline_name']}: {row['baseline_value']})"
        )


if __name__ == "__main__":
    main()
