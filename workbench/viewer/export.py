"""A standalone HTML replay of a run: opens with no server (double-click, or serve it).

The 3D scene is the viewer's (:class:`~workbench.viewer.layers.SceneLayers`), recorded with
viser's scene serializer on a throwaway server bound to a free localhost port: every ``1/fps``
seconds of the run the scene is placed and ``insert_sleep(1/fps)`` recorded. viser's player
(its client page, embedded) plays it with its own play/pause and timeline.

viser records no GUI panel, so the file carries a panel of its own beside the scene, driven by
the player's time: the estimator switch, the status (time, vision badge from the frame shown,
marker visible fraction, every source's state and errors), the camera frame with the
detection drawn, the angle-about-the-axis plot (Fig. 5, every source, occlusion shaded) and the
error plot of the chosen estimator, both with a playhead. One scene recording is kept per
tactile estimator; the switch reloads the page with the chosen one (``?estimator=NAME``), so
the 3D object, plots and table always show the same estimator. A status label stays in the 3D
view too, placed from the object's size so that it is inside the initial view.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .app import default_estimator, make_server
from .frames import draw_detection, shrink
from .layers import SceneLayers, hex_colour
from .playback import Moment, Playback, episode_markers
from .plots import plot_grid


@dataclass(frozen=True)
class ExportStats:
    """What :func:`export_html` wrote: path, bytes, recorded updates (per estimator), camera
    frames in the panel, duration [s], estimators recorded."""

    path: Path
    bytes: int
    updates: int
    frames: int
    duration_s: float
    estimators: tuple[str, ...] = ()


def hud_text(m: Moment, *, estimator: str) -> str:
    """One-line status for the scene label of an exported replay."""
    parts = [f"t = {m.t:.2f} s"]
    if "vision" in m.status and m.status["vision"] != "none":
        parts.append("vision ok" if m.poses.get("vision") is not None else "VISION LOST")
    if np.isfinite(m.visible_fraction):
        parts.append(f"marker visible {100 * m.visible_fraction:.0f}%")
    st = m.status.get(estimator, "")
    if st and st != "ok":
        parts.append(f"{estimator} {st.upper()}")
    err = m.numbers.get(estimator, {}).get("axis_err_deg", float("nan"))
    if np.isfinite(err):
        parts.append(f"{estimator} {err:+.1f} deg")
    return " · ".join(parts)


def _num(v: float, digits: int = 3) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


def _panel_data(
    playback: Playback,
    estimators: tuple[str, ...],
    frame_times: list[float],
    frame_uris: list[str],
    frame_ok: list[bool | None],
    frame_vis: list[float | None],
) -> dict[str, Any]:
    """Everything the panel's script shows, sampled on the plot grid (JSON-ready)."""
    from ..pipeline import OCCLUDED_BELOW

    idx = plot_grid(playback)
    t = playback.t[idx]
    sources = {}
    for name, view in playback.tracks.items():
        sources[name] = {
            "colour": hex_colour(name),
            "angle": [_num(v) for v in view.angle_deg[idx]],
            "axis_err": [_num(v) for v in view.axis_err_deg[idx]],
            "rot_err": [_num(v) for v in view.rot_err_deg[idx]],
            "trans_err": [_num(v) for v in view.trans_err_mm[idx]],
            "status": [view.status[k] for k in idx],
        }
    vis = playback.visible_fraction[idx]
    return {
        "t": [round(float(x), 4) for x in t],
        "sources": sources,
        "estimators": list(estimators),
        "has_truth": "ground_truth" in playback.tracks,
        "occluded": [bool(np.isfinite(v) and v < OCCLUDED_BELOW) for v in vis],
        "visible": [_num(v) for v in vis],
        "frames": {"t": frame_times, "src": frame_uris, "ok": frame_ok, "visible": frame_vis},
        "duration": float(playback.t[-1] - playback.t[0]),
        "name": playback.episode.name,
    }


def _jpeg_uri(rgb: np.ndarray, quality: int = 80) -> str:
    import cv2

    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError("could not encode a camera frame as JPEG")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def export_html(
    playback: Playback,
    out_path: str | Path,
    *,
    fps: float = 30.0,
    estimator: str | None = None,
    frame_rate: float = 10.0,
    frame_width: int = 320,
    progress: bool = False,
    dark_mode: bool = False,
    estimators: tuple[str, ...] | None = None,
) -> ExportStats:
    """Write a standalone replay of ``playback`` to ``out_path`` (an .html file).

    Args:
        fps: recorded scene updates per second of the run.
        estimator: the estimator the page opens with (default: :func:`default_estimator`).
        frame_rate: camera frames per second in the panel (0: none).
        frame_width: width [px] of those frames.
        estimators: the estimators the switch offers (one scene recording each; default: all).
    """
    from tqdm import tqdm

    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    out = Path(out_path)
    if out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"the output must be an .html file, got {out}")
    ests = playback.estimators
    if estimator is None:
        estimator = default_estimator(ests)
    if ests and estimator not in ests:
        raise ValueError(f"estimator must be one of {', '.join(ests)}, got {estimator!r}")
    tactile = tuple(e for e in ests if e.startswith("tactile_")) or ests
    chosen = tuple(estimators) if estimators is not None else tactile
    bad = [e for e in chosen if e not in ests]
    if bad:
        raise ValueError(f"estimators must be among {', '.join(ests)}, got {', '.join(bad)}")
    if estimator and estimator not in chosen:
        chosen = (estimator, *chosen)
    ep = playback.episode
    t0, t1 = float(playback.t[0]), float(playback.t[-1])
    times = np.arange(t0, t1 + 0.5 / fps, 1.0 / fps)

    # Camera frames for the panel, with the detection drawn (the badge comes from the same
    # frame: the panel shows this frame's vision result and visible fraction).
    frame_times: list[float] = []
    frame_uris: list[str] = []
    frame_ok: list[bool | None] = []
    frame_vis: list[float | None] = []
    if frame_rate > 0 and ep.frames is not None and len(ep.frames):
        ft = np.asarray(ep.frames.times, dtype=float)
        last = -np.inf
        width = ep.camera.width if ep.camera is not None else None
        for fi, tf in enumerate(ft):
            if tf - last < 1.0 / frame_rate - 1e-9:
                continue
            raw = ep.frames.get(fi)
            if raw is None:
                continue
            small = shrink(raw, frame_width)
            det = playback.frame_detection(fi)
            has_vision = "vision" in playback.tracks
            small = draw_detection(
                small, det.corners, marker_id=det.marker_id,
                visible_fraction=playback.frame_visible_fraction(fi),
                lost=has_vision and not det.ok, rejected=not det.ok, reason=det.reason,
                scale=small.shape[1] / (width or raw.shape[1]),
            )  # fmt: skip
            frame_times.append(round(float(tf), 4))
            frame_uris.append(_jpeg_uri(small))
            frame_ok.append(det.ok if has_vision else None)
            frame_vis.append(_num(playback.frame_visible_fraction(fi)))
            last = tf

    server = make_server(port=0)
    recordings: dict[str, str] = {}
    updates = 0
    try:
        size = float(ep.surface.characteristic_size())
        layers = SceneLayers(
            server, ep.surface.to_trimesh(), urdf=ep.hand_urdf,
            joint_names=playback.joint_names, camera=ep.camera, scale=max(size, 0.02),
            sources=tuple(playback.tracks), markers=episode_markers(ep),
            T_initial=ep.T_palm_object_initial,
        )  # fmt: skip
        V = np.asarray(ep.surface.to_trimesh().vertices)
        extent = float(np.max(V.max(axis=0) - V.min(axis=0))) if len(V) else 0.06
        target = ep.T_palm_object_initial[:3, 3]
        view = np.array([0.16, -0.20, 0.10])
        dist = max(1.0, 2.2 * extent / 0.08)
        server.initial_camera.look_at = target
        server.initial_camera.position = target + dist * view
        server.initial_camera.up = (0.0, 0.0, 1.0)
        # Above the object by a bit more than its half-size: inside the initial view.
        hud = server.scene.add_label(
            "/hud", "", position=target + np.array([0.0, 0.0, 0.6 * extent + 0.01]),
            anchor="bottom-center",
        )  # fmt: skip
        for est in chosen or ("",):
            for name in layers.sources:
                if name.startswith("tactile_"):
                    layers.set_layer(name, name == est)
            layers.apply(playback.moment(0, estimator=est), estimator=est)
            serializer = server.get_scene_serializer()
            bar = tqdm(
                times, desc=f"export {ep.name} ({est})", unit="upd", disable=not progress,
                leave=False,
            )  # fmt: skip
            for t in bar:
                k = playback.step_at(float(t))
                m = playback.moment(k, estimator=est)
                layers.apply(m, estimator=est)
                hud.text = hud_text(m, estimator=est)
                serializer.insert_sleep(1.0 / fps)
                updates += 1
            recordings[est] = base64.b64encode(serializer.serialize()).decode("ascii")
    finally:
        if ep.frames is not None and hasattr(ep.frames, "close"):
            ep.frames.close()
        server.stop()

    data = _panel_data(playback, chosen, frame_times, frame_uris, frame_ok, frame_vis)
    page = _page(recordings, data, default=estimator, dark_mode=dark_mode)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return ExportStats(
        path=out,
        bytes=out.stat().st_size,
        updates=updates // max(1, len(recordings)),
        frames=len(frame_uris),
        duration_s=float(times[-1] - times[0]) if len(times) else 0.0,
        estimators=tuple(recordings),
    )


def _page(
    recordings: dict[str, str], data: dict[str, Any], *, default: str, dark_mode: bool
) -> str:
    """viser's client page with the recordings, the chooser and the panel injected."""
    client = (
        Path(__import__("viser").__file__).parent / "client" / "build" / "index.html"
    ).read_text()
    choose = (
        "<script>window.__WB_RECS="
        + json.dumps(recordings)
        + ";(function(){var q=new URLSearchParams(location.search).get('estimator');"
        + f"var d={json.dumps(default)};var e=(q&&window.__WB_RECS[q])?q:d;"
        + "window.__WB_ESTIMATOR=e;window.__VISER_EMBED_DATA__=window.__WB_RECS[e];"
        + f"window.__VISER_EMBED_CONFIG__={{darkMode:{'true' if dark_mode else 'false'}}};"
        + "})();</script>"
    )
    head_end = client.index("</head>")
    client = client[:head_end] + choose + client[head_end:]
    from importlib import resources

    panel = (resources.files("workbench") / "data" / "viewer" / "export_panel.html").read_text()
    panel = panel.replace("__DATA__", json.dumps(data, separators=(",", ":")))
    panel = panel.replace("__TITLE__", html.escape(str(data["name"])))
    body_end = client.rindex("</body>")
    return client[:body_end] + panel + client[body_end:]
