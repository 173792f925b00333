"""The replay viewer: a viser server showing a precomputed run, with playback controls.

One :class:`ReplayViewer` per server. Scene and GUI live on the server (``server.scene``,
``server.gui``), so every browser tab sees the same run, a new tab gets the current state, and
closing a tab changes nothing: the playback thread belongs to the server, not to a client.

The playback thread ticks at ``tick_hz``: while playing it advances the playback time by the
wall-clock time since the last tick times ``speed``, wraps around at the end when looping,
and pushes the step at that time to the scene inside ``server.atomic()`` (one update is the
hand joints, three object poses, the contacts, the camera frame when it changed, the status,
and every few ticks the plots' playhead). All estimates were computed before (a
:class:`~workbench.viewer.playback.Playback`); camera frames come lazily from a
:class:`~workbench.viewer.frames.FrameCache`.
"""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from .frames import FrameCache, draw_detection
from .layers import LAYERS, SceneLayers, hex_colour
from .playback import Moment, Playback
from .plots import PlayheadPlot, SeriesSpec, fit_series, plot_grid, rotation_series

if TYPE_CHECKING:
    import viser

#: Speeds offered by the speed slider (multiples of real time).
SPEED_RANGE = (0.1, 4.0)


def make_server(host: str = "127.0.0.1", port: int = 8080) -> viser.ViserServer:
    """A viser server bound to ``host:port`` (``port=0``: any free port), quiet."""
    import contextlib
    import io

    import viser

    with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; we print the URL
        server = viser.ViserServer(host=host, port=port, verbose=False)
    server.scene.set_up_direction("+z")
    server.gui.configure_theme(control_width="large", show_logo=False, show_share_button=False)
    server.gui.main_panel.dock_right()
    return server


def server_url(server: viser.ViserServer) -> str:
    """The http URL a browser opens for ``server``."""
    host = server.get_host()
    if host in ("0.0.0.0", "::", ""):
        host = "127.0.0.1"
    return f"http://{host}:{server.get_port()}"


def _fmt(v: float, digits: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def status_html(m: Moment, *, estimator: str, n_steps: int, duration: float) -> str:
    """The status panel: time, vision badge, visible fraction, and the current numbers."""
    vis = m.status.get("vision")
    if vis is None or vis == "none":
        badge = '<span style="color:#888">no vision</span>'
    elif m.poses.get("vision") is None:
        badge = (
            '<span style="background:#d03030;color:#fff;padding:1px 7px;border-radius:8px;'
            'font-weight:600">vision lost</span>'
        )
    else:
        badge = (
            '<span style="background:#2a7de1;color:#fff;padding:1px 7px;border-radius:8px">'
            "vision ok</span>"
        )
    frac = m.visible_fraction
    frac_txt = f"marker visible {100 * frac:.0f}%" if np.isfinite(frac) else "marker visibility –"
    rows = []
    for name, nums in m.numbers.items():
        if name == "ground_truth":
            continue
        key = "tactile" if name.startswith("tactile_") else name
        colour = hex_colour(key) if key in ("tactile", "vision", "fused") else "#444"
        mark = " ◀" if name == estimator else ""
        rows.append(
            f'<tr><td style="color:{colour};font-weight:600">{html.escape(name)}{mark}</td>'
            f"<td>{_fmt(nums['axis_err_deg'], 1)}</td><td>{_fmt(nums['rot_err_deg'], 1)}</td>"
            f"<td>{_fmt(nums['trans_err_mm'], 1)}</td>"
            f"<td>{_fmt(nums['fitting_error_mm'])}</td><td>{_fmt(nums['eps'], 3)}</td>"
            f"<td>{_fmt(nums['latency_ms'], 2)}</td></tr>"
        )
    table = (
        '<table style="width:100%;font-size:0.8em;border-collapse:collapse">'
        "<tr style='text-align:left'><th>source</th><th title='signed error of the angle about "
        "the manipulation axis'>axis °</th><th title='geodesic rotation error'>rot °</th>"
        "<th>pos mm</th>"
        "<th>fit mm</th><th>eps</th><th>ms</th></tr>" + "".join(rows) + "</table>"
    )
    return (
        f'<div style="font-size:0.9em" data-step="{m.step}">'
        f"<b>t = {m.t:.2f} s</b> / {duration:.2f} s · step {m.step + 1}/{n_steps}<br>"
        f"{badge} {frac_txt} · contacts {len(m.fingers)}<br>{table}</div>"
    )


class ReplayViewer:
    """Plays a :class:`Playback` on a viser server.

    Args:
        server: from :func:`make_server` (scene and GUI are added to it).
        playback: the precomputed run.
        autoplay: start playing when the first browser connects (``workbench demo``).
        loop: wrap around at the end instead of pausing.
        speed: initial playback speed (multiple of real time).
        tick_hz: playback thread rate [Hz] (scene updates per second while playing).
        estimator: the tactile source shown first (default: ``tactile_rigid``, the workbench's
                default estimator, if present).
        frame_width: width [px] camera frames are shrunk to for the browser.
        plot_every: update the plots' playhead every this many ticks.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        playback: Playback,
        *,
        autoplay: bool = False,
        loop: bool = True,
        speed: float = 1.0,
        tick_hz: float = 30.0,
        estimator: str | None = None,
        frame_width: int = 320,
        plot_every: int = 3,
        start_thread: bool = True,
    ) -> None:
        self.server = server
        self.playback = playback
        self.autoplay = autoplay
        self.loop = loop
        self.speed = float(speed)
        self.tick_hz = float(tick_hz)
        self.plot_every = max(1, int(plot_every))
        ests = playback.estimators
        if estimator is None:
            estimator = "tactile_rigid" if "tactile_rigid" in ests else (ests[0] if ests else "")
        if ests and estimator not in ests:
            raise ValueError(f"estimator must be one of {', '.join(ests)}, got {estimator!r}")
        self.estimator = estimator
        self.t0 = float(playback.t[0])
        self.t1 = float(playback.t[-1])
        self.t = self.t0
        self.playing = False
        self.shown_step = -1
        self.updates = 0
        self._autoplayed = False
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._dirty = True
        self._tick = 0
        self._shown_frame = -2

        ep = playback.episode
        self._camera_width = ep.camera.width if ep.camera is not None else 0
        self.frames: FrameCache | None = None
        if ep.frames is not None and len(ep.frames):
            self.frames = FrameCache(ep.frames, max_width=frame_width)
        size = float(ep.surface.characteristic_size())
        self.layers = SceneLayers(
            server,
            ep.surface.to_trimesh(),
            urdf=ep.hand_urdf,
            joint_names=playback.joint_names,
            camera=ep.camera,
            scale=max(size, 0.02),
        )
        self._aim_camera()
        self._build_gui()
        server.on_client_connect(self._on_connect)
        self._thread: threading.Thread | None = None
        self.render_step(0)
        if start_thread:
            self.start()

    # ----------------------------------------------------------------- setup
    def _aim_camera(self) -> None:
        T = self.playback.episode.T_palm_object_initial
        target = T[:3, 3]
        cam = self.server.initial_camera
        cam.look_at = target
        cam.position = target + np.array([0.16, -0.20, 0.10])
        cam.up = (0.0, 0.0, 1.0)

    def _build_gui(self) -> None:
        gui = self.server.gui
        pb = self.playback
        ep = pb.episode
        gui.add_markdown(f"**{ep.name}** · {ep.duration:.1f} s · {pb.n_steps} steps")
        with gui.add_folder("Playback"):
            self.play_button = gui.add_button("Play", icon=None)
            self.play_button.on_click(lambda _: self.toggle())
            self.step_buttons = gui.add_button_group("Step", ("◀ back", "forward ▶"))
            self.step_buttons.on_click(self._on_step)
            self.speed_slider = gui.add_slider(
                "Speed", min=SPEED_RANGE[0], max=SPEED_RANGE[1], step=0.05,
                initial_value=self.speed,
            )  # fmt: skip
            self.speed_slider.on_update(self._on_speed)
            dt = float(np.median(np.diff(pb.t))) if pb.n_steps > 1 else 0.01
            step = max(0.001, float(f"{dt:.1g}"))
            self.time_slider = gui.add_slider(
                "Time [s]", min=self.t0, max=max(self.t1, self.t0 + step), step=step,
                initial_value=self.t0,
            )  # fmt: skip
            self.time_slider.on_update(self._on_scrub)
            self.loop_checkbox = gui.add_checkbox("Loop", self.loop)
            self.loop_checkbox.on_update(self._on_loop)
            if pb.estimators:
                self.estimator_dropdown = gui.add_dropdown(
                    "Estimator", pb.estimators, initial_value=self.estimator
                )
                self.estimator_dropdown.on_update(self._on_estimator)
        with gui.add_folder("Status"):
            self.status = gui.add_html("")
        self.camera_image = None
        if self.frames is not None:
            with gui.add_folder("Camera"):
                h = ep.camera.height if ep.camera is not None else 240
                w = ep.camera.width if ep.camera is not None else 320
                self.camera_image = gui.add_image(
                    np.full((max(1, 240 * h // w), 240, 3), 200, np.uint8), label="camera"
                )
        self._plots_folder = gui.add_folder("Plots")
        self.plots: list[PlayheadPlot] = []
        self._build_plots()
        with gui.add_folder("Layers", expand_by_default=False):
            self.layer_checkboxes = {}
            for layer in LAYERS:
                cb = gui.add_checkbox(layer, True)
                cb.on_update(self._layer_callback(layer))
                self.layer_checkboxes[layer] = cb

    def _layer_callback(self, layer: str) -> Any:
        def cb(event: Any) -> None:
            self.set_layer(layer, bool(event.target.value))

        return cb

    def _build_plots(self) -> None:
        for p in self.plots:
            p.remove()
        self.plots = []
        pb = self.playback
        idx = plot_grid(pb)
        x = pb.t[idx]
        with self._plots_folder:
            title, rots = rotation_series(pb, self.estimator, idx)
            if rots and any(np.isfinite(s.values).any() for s in rots):
                self.plots.append(PlayheadPlot(self.server.gui, title, x, rots, y_label="deg"))
            fits = fit_series(pb, self.estimator, idx)
            if fits:
                self.plots.append(
                    PlayheadPlot(
                        self.server.gui,
                        f"Fitting error and eps ({self.estimator})",
                        x,
                        fits,
                        y_label="mm" if fits[0].scale == "y" and "fit" in fits[0].label else "",
                        second_axis="eps" if any(s.scale == "eps" for s in fits) else None,
                    )  # fmt: skip
                )
            vis = pb.visible_fraction[idx]
            if np.isfinite(vis).any():
                self.plots.append(
                    PlayheadPlot(
                        self.server.gui,
                        "Marker visible [%]",
                        x,
                        [SeriesSpec("visible", 100 * vis, hex_colour("vision"))],
                        y_label="%",
                        height=110,
                    )  # fmt: skip
                )
        for p in self.plots:
            p.set_playhead(self.t)

    # ----------------------------------------------------------------- callbacks
    def _on_connect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if self.autoplay and not self._autoplayed:
                self._autoplayed = True
                self.t = self.t0
                self._set_playing(True)

    def _on_step(self, event: Any) -> None:
        self.step(-1 if "back" in str(event.target.value) else 1)

    def _on_speed(self, event: Any) -> None:
        if event.client is None:
            return
        with self._lock:
            self.speed = float(event.target.value)

    def _on_scrub(self, event: Any) -> None:
        if event.client is None:  # our own update of the slider while playing
            return
        self.seek(float(event.target.value))

    def _on_loop(self, event: Any) -> None:
        with self._lock:
            self.loop = bool(event.target.value)

    def _on_estimator(self, event: Any) -> None:
        self.set_estimator(str(event.target.value))

    # ----------------------------------------------------------------- controls (thread-safe)
    def _set_playing(self, on: bool) -> None:
        self.playing = on
        self.play_button.label = "Pause" if on else "Play"
        if on and self.t >= self.t1 and not self.loop:
            self.t = self.t0

    def play(self) -> None:
        with self._lock:
            self._set_playing(True)

    def pause(self) -> None:
        with self._lock:
            self._set_playing(False)

    def toggle(self) -> None:
        with self._lock:
            self._set_playing(not self.playing)

    def seek(self, t: float) -> None:
        """Jump to time ``t`` [s] (clamped to the run)."""
        with self._lock:
            self.t = float(np.clip(t, self.t0, self.t1))
            self._dirty = True
            self.render_step(self.playback.step_at(self.t))

    def step(self, delta: int) -> None:
        """Pause and move ``delta`` steps (negative: back)."""
        with self._lock:
            self._set_playing(False)
            k = int(np.clip(self.playback.step_at(self.t) + delta, 0, self.playback.n_steps - 1))
            self.t = float(self.playback.t[k])
            self.render_step(k)

    def set_speed(self, speed: float) -> None:
        with self._lock:
            self.speed = float(np.clip(speed, *SPEED_RANGE))
            self.speed_slider.value = self.speed  # type: ignore[misc]

    def set_estimator(self, estimator: str) -> None:
        if estimator not in self.playback.estimators:
            raise ValueError(
                f"estimator must be one of {', '.join(self.playback.estimators)}, got {estimator!r}"
            )
        with self._lock:
            self.estimator = estimator
            self._build_plots()
            self._dirty = True
            self.render_step(self.playback.step_at(self.t))

    def set_layer(self, layer: str, on: bool) -> None:
        with self._lock:
            self.layers.set_layer(layer, on)

    # ----------------------------------------------------------------- rendering
    def _frame_for(self, fi: int) -> tuple[np.ndarray | None, bool]:
        """The frame to show for frame index ``fi`` and whether it is the wanted one."""
        if self.frames is None or fi < 0:
            return None, True
        cf = self.frames.peek(fi)
        if cf is None:
            return None, False
        return cf.image, True

    def render_step(self, k: int, *, force_plots: bool = False) -> None:
        """Push step ``k`` to every connected browser (one atomic scene update)."""
        with self._lock:
            pb = self.playback
            m = pb.moment(k, estimator=self.estimator)
            fi = m.frame_index
            frame, ready = self._frame_for(fi)
            new_frame = frame is not None and fi != self._shown_frame
            with self.server.atomic():
                self.layers.apply(m, estimator=self.estimator, frame=frame, frame_index=fi)
                if new_frame and self.camera_image is not None:
                    det = pb.frame_detection(fi)
                    lost = "vision" in pb.tracks and not det.ok
                    width = self._camera_width or frame.shape[1]  # type: ignore[union-attr]
                    self.camera_image.image = draw_detection(
                        frame, det.corners, marker_id=det.marker_id,  # type: ignore[arg-type]
                        visible_fraction=pb.frame_visible_fraction(fi), lost=lost,
                        rejected=not det.ok, reason=det.reason,
                        scale=frame.shape[1] / width,  # type: ignore[union-attr]
                    )  # fmt: skip
                if new_frame:
                    self._shown_frame = fi
                self.time_slider.value = float(np.clip(m.t, self.t0, self.t1))  # type: ignore[misc]
                if force_plots or self._tick % self.plot_every == 0 or not self.playing:
                    for p in self.plots:
                        p.set_playhead(m.t)
                # Last, so that a client seeing this step's status has the whole update.
                self.status.content = status_html(
                    m, estimator=self.estimator, n_steps=pb.n_steps, duration=self.t1
                )
            self.shown_step = k
            self._frame_pending = not ready
            self._dirty = False
            self.updates += 1

    def tick(self, dt: float) -> None:
        """Advance by ``dt`` [s] of wall-clock time and push the new step if it changed."""
        with self._lock:
            self._tick += 1
            if self.playing:
                self.t += dt * self.speed
                if self.t > self.t1:
                    if self.loop and self.t1 > self.t0:
                        self.t = self.t0 + (self.t - self.t1) % (self.t1 - self.t0)
                    else:
                        self.t = self.t1
                        self._set_playing(False)
            k = self.playback.step_at(self.t)
            if k != self.shown_step or self._dirty or getattr(self, "_frame_pending", False):
                self.render_step(k)
            if self.frames is not None and self.playing:
                nxt = self.playback.frame_index[k]
                if nxt >= 0:
                    self.frames.want(int(nxt))

    def _run(self) -> None:
        period = 1.0 / self.tick_hz
        last = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            try:
                self.tick(now - last)
            except Exception as e:  # keep serving; report once per kind
                print(f"workbench viewer: playback error: {type(e).__name__}: {e}")
            last = now
            self._stop.wait(max(0.0, period - (time.perf_counter() - now)))

    def start(self) -> None:
        """Start the playback thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="playback", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the playback thread and the frame worker (the server is the caller's)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.frames is not None:
            self.frames.close()

    def snapshot(self) -> dict[str, Any]:
        """Playback state (for tests and logs): t, step, playing, speed, estimator, updates."""
        with self._lock:
            return {
                "t": self.t,
                "step": self.shown_step,
                "playing": self.playing,
                "speed": self.speed,
                "estimator": self.estimator,
                "updates": self.updates,
                "clients": len(self.server.get_clients()),
            }


def serve_forever(server: viser.ViserServer, *, on_exit: Callable[[], None] | None = None) -> None:
    """Block until Ctrl-C, then stop the server."""
    try:
        while True:
            time.sleep(3600)
    finally:
        if on_exit is not None:
            on_exit()
        server.stop()
