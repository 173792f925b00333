"""A standalone HTML replay of a run (viser's scene serializer): opens with no server.

The same scene as the live viewer (:class:`~workbench.viewer.layers.SceneLayers`) is built on
a throwaway server bound to a free localhost port; every ``1/fps`` seconds of the run the
scene is placed and ``insert_sleep(1/fps)`` recorded; ``as_html()`` embeds the recording in
viser's client page, whose player has its own play/pause and timeline. viser does not
record GUI panels, so the status (time, "vision lost", visible fraction) is a label in the
scene. Camera frames go onto the frustum at most ``frame_rate`` times a second, shrunk to
``frame_width`` pixels, to bound the file size.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .app import make_server
from .layers import SceneLayers
from .playback import Moment, Playback


@dataclass(frozen=True)
class ExportStats:
    """What :func:`export_html` wrote: path, bytes, recorded updates, frames, duration [s]."""

    path: Path
    bytes: int
    updates: int
    frames: int
    duration_s: float


def hud_text(m: Moment, *, estimator: str) -> str:
    """One-line status for the scene label of an exported replay."""
    parts = [f"t = {m.t:.2f} s"]
    if "vision" in m.status and m.status["vision"] != "none":
        parts.append("vision ok" if m.poses.get("vision") is not None else "VISION LOST")
    if np.isfinite(m.visible_fraction):
        parts.append(f"marker visible {100 * m.visible_fraction:.0f}%")
    err = m.numbers.get(estimator, {}).get("axis_err_deg", float("nan"))
    if np.isfinite(err):
        parts.append(f"{estimator} {err:+.1f} deg")
    return " · ".join(parts)


def export_html(
    playback: Playback,
    out_path: str | Path,
    *,
    fps: float = 30.0,
    estimator: str | None = None,
    frame_rate: float = 10.0,
    frame_width: int = 240,
    progress: bool = False,
    dark_mode: bool = False,
) -> ExportStats:
    """Write a standalone replay of ``playback`` to ``out_path`` (an .html file).

    Args:
        fps: recorded scene updates per second of the run.
        estimator: the tactile source shown (default: ``tactile_rigid`` if present).
        frame_rate: camera frames per second put on the frustum (0: none).
        frame_width: width [px] of those frames.
    """
    from tqdm import tqdm

    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    out = Path(out_path)
    if out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"the output must be an .html file, got {out}")
    ests = playback.estimators
    if estimator is None:
        estimator = "tactile_rigid" if "tactile_rigid" in ests else (ests[0] if ests else "")
    if ests and estimator not in ests:
        raise ValueError(f"estimator must be one of {', '.join(ests)}, got {estimator!r}")
    ep = playback.episode
    server = make_server(port=0)
    frames_written = 0
    updates = 0
    try:
        size = float(ep.surface.characteristic_size())
        layers = SceneLayers(
            server, ep.surface.to_trimesh(), urdf=ep.hand_urdf,
            joint_names=playback.joint_names, camera=ep.camera, scale=max(size, 0.02),
        )  # fmt: skip
        target = ep.T_palm_object_initial[:3, 3]
        server.initial_camera.look_at = target
        server.initial_camera.position = target + np.array([0.16, -0.20, 0.10])
        server.initial_camera.up = (0.0, 0.0, 1.0)
        hud = server.scene.add_label(
            "/hud", "", position=target + np.array([0.0, 0.0, 1.4 * max(size, 0.02)]),
            anchor="bottom-center",
        )  # fmt: skip
        serializer = server.get_scene_serializer()
        t0, t1 = float(playback.t[0]), float(playback.t[-1])
        times = np.arange(t0, t1 + 0.5 / fps, 1.0 / fps)
        shown_frame = -1
        last_frame_t = -np.inf
        bar = tqdm(times, desc=f"export {ep.name}", unit="upd", disable=not progress, leave=False)
        for t in bar:
            k = playback.step_at(float(t))
            m = playback.moment(k, estimator=estimator)
            image = None
            fi = m.frame_index
            if (
                frame_rate > 0
                and ep.frames is not None
                and fi >= 0
                and fi != shown_frame
                and t - last_frame_t >= 1.0 / frame_rate - 1e-9
            ):
                raw = ep.frames.get(fi)
                if raw is not None:
                    from .frames import shrink

                    image = shrink(raw, frame_width)
                    shown_frame, last_frame_t = fi, float(t)
                    frames_written += 1
            layers.apply(m, estimator=estimator, frame=image, frame_index=fi)
            hud.text = hud_text(m, estimator=estimator)
            serializer.insert_sleep(1.0 / fps)
            updates += 1
        html = serializer.as_html(dark_mode=dark_mode)
    finally:
        if ep.frames is not None and hasattr(ep.frames, "close"):
            ep.frames.close()
        server.stop()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html, encoding="utf-8")
    return ExportStats(
        path=out,
        bytes=out.stat().st_size,
        updates=updates,
        frames=frames_written,
        duration_s=float(times[-1] - times[0]) if len(times) else 0.0,
    )
