"""The replay viewer: a viser server showing a run, with playback controls, per browser tab.

One :class:`ReplayViewer` per server; one :class:`Tab` per connected browser tab, built with
viser's per-client handles (``client.scene``, ``client.gui``): each tab has its own time,
speed, estimator choice and layers, so a lab can watch two moments at once; closing a tab
changes nothing for the others. The playback thread belongs to the viewer, not to a client.
The run may still be computing: :meth:`ReplayViewer.set_playback` swaps in a longer one
(timelines grow, plots are updated in place, playback waits at the edge of what exists).

The playback thread ticks at ``tick_hz``: while playing it advances the playback time by the
wall-clock time since the last tick times ``speed``, wraps around at the end when looping,
and pushes the step at that time to the scene inside ``server.atomic()`` (one update is the
hand joints, every source's object pose, gap or candidates, the contacts, the camera frame
when it changed, the status, and every few ticks the plots' playhead). Estimates come from a
:class:`~workbench.viewer.playback.Playback`; camera frames lazily from a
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
from .layers import SceneLayers, hex_colour
from .playback import Moment, Playback, episode_markers
from .plots import (
    PlayheadPlot,
    SeriesSpec,
    angle_series,
    fit_series,
    plot_grid,
    rotation_series,
)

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


#: How each status is shown in the status table (any other value is shown as it is).
STATE_STYLE = {
    "ok": "color:#2a7d3a",
    "lost": "color:#c02020;font-weight:600",
    "underdetermined": "color:#b06000;font-weight:600",
    "ambiguous": "color:#8030c0;font-weight:600",
    "none": "color:#888",
}


def vision_badge(ok: bool | None, reason: str = "") -> str:
    """The vision badge: None (no vision), True (ok), False (lost, with the reason)."""
    if ok is None:
        return '<span style="color:#888">no vision</span>'
    if not ok:
        why = f" ({html.escape(reason)})" if reason else ""
        return (
            '<span style="background:#d03030;color:#fff;padding:1px 7px;border-radius:8px;'
            f'font-weight:600">vision lost</span>{why}'
        )
    return (
        '<span style="background:#2a7de1;color:#fff;padding:1px 7px;border-radius:8px">'
        "vision ok</span>"
    )


def status_html(
    m: Moment,
    *,
    estimator: str,
    n_steps: int,
    duration: float,
    frame_ok: bool | None = None,
    frame_reason: str = "",
    frame_fraction: float | None = None,
    progress: float = 1.0,
) -> str:
    """The status panel: time, vision badge, visible fraction, each source's state and numbers.

    ``frame_ok``/``frame_reason``/``frame_fraction``: vision's result and the marker's visible
    fraction on the camera frame shown beside (so badge and image always agree); without
    them, vision's state at this step.
    """
    vis = m.status.get("vision")
    if frame_ok is None:
        ok = None if vis is None or vis == "none" else m.poses.get("vision") is not None
    else:
        ok = frame_ok
    badge = vision_badge(ok, frame_reason)
    frac = m.visible_fraction if frame_fraction is None else frame_fraction
    frac_txt = f"marker visible {100 * frac:.0f}%" if np.isfinite(frac) else "marker visibility –"
    rows = []
    for name, nums in m.numbers.items():
        if name == "ground_truth":
            continue
        mark = " ◀" if name == estimator else ""
        st = m.status.get(name, "none")
        style = STATE_STYLE.get(st, "color:#444")
        rows.append(
            f'<tr data-source="{html.escape(name)}" data-state="{html.escape(st)}">'
            f'<td style="color:{hex_colour(name)};font-weight:600">{html.escape(name)}{mark}</td>'
            f'<td style="{style}">{html.escape(st)}</td>'
            f"<td>{_fmt(nums['axis_err_deg'], 1)}</td><td>{_fmt(nums['rot_err_deg'], 1)}</td>"
            f"<td>{_fmt(nums['trans_err_mm'], 1)}</td>"
            f"<td>{_fmt(nums['fitting_error_mm'])}</td><td>{_fmt(nums['eps'], 3)}</td>"
            f"<td>{_fmt(nums['latency_ms'], 2)}</td></tr>"
        )
    table = (
        '<table style="width:100%;font-size:0.8em;border-collapse:collapse">'
        "<tr style='text-align:left'><th>source</th><th>state</th><th title='signed error of "
        "the angle about the manipulation axis'>axis °</th><th title='geodesic rotation "
        "error'>rot °</th><th>pos mm</th><th>fit mm</th><th>eps</th><th>ms</th></tr>"
        + "".join(rows)
        + "</table>"
    )
    computing = (
        f" · <span data-progress='{progress:.3f}'>computing {100 * progress:.0f}%</span>"
        if progress < 1.0
        else ""
    )
    return (
        f'<div style="font-size:0.9em" data-step="{m.step}" data-t="{m.t:.4f}">'
        f"<b>t = {m.t:.2f} s</b> / {duration:.2f} s · step {m.step + 1}/{n_steps}{computing}<br>"
        f"{badge} {frac_txt} · contacts {len(m.fingers)}<br>{table}</div>"
    )


def legend_html(items: list[tuple[str, str, str]]) -> str:
    """The 3D view's legend: a swatch, the source's name and how it is drawn."""
    rows = []
    for name, colour, how in items:
        if how == "thin outline":
            sw = f"border:2px solid {colour};background:transparent"
        elif how == "translucent":
            sw = f"background:{colour};opacity:0.5"
        else:
            sw = f"background:{colour}"
        rows.append(
            f'<div data-legend="{html.escape(name)}" style="display:flex;align-items:center;'
            f'gap:6px;margin:2px 0"><span style="display:inline-block;width:14px;height:14px;'
            f'border-radius:3px;{sw}"></span><span style="color:{colour};font-weight:600">'
            f"{html.escape(name)}</span><span style='color:#888'>{how}</span></div>"
        )
    rows.append(
        '<div style="display:flex;align-items:center;gap:6px;margin:2px 0"><span style="'
        'display:inline-block;width:14px;height:14px;border:2px dashed #969696"></span>'
        '<span style="color:#777">grey outline + label: a source\'s gap (lost, '
        "underdetermined, ambiguous) at its last pose</span></div>"
    )
    return '<div style="font-size:0.8em" data-legend-box="1">' + "".join(rows) + "</div>"


def default_estimator(estimators: tuple[str, ...]) -> str:
    """The source shown first: ``tactile_rigid`` (the workbench's default) if run, else the
    first tactile source, else the first (same rule in replay, view, export and live)."""
    if "tactile_rigid" in estimators:
        return "tactile_rigid"
    tactile = [e for e in estimators if e.startswith("tactile_")]
    return tactile[0] if tactile else (estimators[0] if estimators else "")


#: Camera panel widths [px] offered by the "Camera size" control.
CAMERA_SIZES = {"small": 320, "medium": 480, "large": 720}


class Tab:
    """One browser tab's view of the run: its own scene, panel, time and estimator.

    Built on ``target``: a tab's ClientHandle (every tab its own time: two tabs can watch two
    moments), or the server (one view all tabs share; tests, export). All methods are called
    with the viewer's lock held or take it.
    """

    def __init__(self, viewer: ReplayViewer, target: Any, *, client_id: int | None) -> None:
        self.viewer = viewer
        self.target = target
        self.client_id = client_id
        pb = viewer.playback
        self.t = float(pb.t[0])
        self.playing = False
        self.speed = viewer.speed
        self.loop = viewer.loop
        self.estimator = viewer.estimator
        self.shown_step = -1
        self.updates = 0
        self._dirty = True
        self._tick = 0
        self._shown_frame = -2
        self._frame_pending = False
        self._plot_grid_n = -1
        ep = pb.episode
        self.layers = SceneLayers(
            target,
            viewer.mesh,
            urdf=viewer.urdf,
            joint_names=pb.joint_names,
            camera=ep.camera,
            scale=viewer.scale,
            sources=viewer.sources,
            markers=viewer.markers,
            T_initial=ep.T_palm_object_initial,
        )
        self._apply_default_layers()
        self._aim_camera()
        self._build_gui()
        self.render_step(0)

    # ----------------------------------------------------------------- setup
    @property
    def playback(self) -> Playback:
        return self.viewer.playback

    @property
    def t0(self) -> float:
        return float(self.viewer.playback.t[0])

    @property
    def t1(self) -> float:
        pb = self.viewer.playback
        return float(min(pb.t[-1], pb.available_until))

    def _apply_default_layers(self) -> None:
        """Every tactile source is drawn only when chosen (the others are a checkbox away)."""
        for name in self.layers.sources:
            if name.startswith("tactile_") and name != self.estimator:
                self.layers.set_layer(name, False)

    def _aim_camera(self) -> None:
        T = self.viewer.playback.episode.T_palm_object_initial
        target = T[:3, 3]
        cam = self.target.initial_camera if self.client_id is None else self.target.camera
        # A tab's camera keeps its orientation when moved: position first, then look at.
        cam.up = (0.0, 0.0, 1.0)
        cam.position = target + np.array([0.16, -0.20, 0.10])
        cam.look_at = target

    def _build_gui(self) -> None:
        gui = self.target.gui
        pb = self.viewer.playback
        ep = pb.episode
        self.title = gui.add_markdown(self._title_text())
        self.progress_bar = gui.add_progress_bar(
            100 * pb.progress, animated=True, visible=not pb.complete
        )
        with gui.add_folder("Playback"):
            self.play_button = gui.add_button("Play", icon=None)
            self.play_button.on_click(lambda _: self.viewer._in_lock(self.toggle))
            self.step_buttons = gui.add_button_group("Step", ("◀ back", "forward ▶"))
            self.step_buttons.on_click(
                lambda ev: self.viewer._in_lock(
                    lambda: self.step(-1 if "back" in str(ev.target.value) else 1)
                )
            )
            self.speed_slider = gui.add_slider(
                "Speed", min=SPEED_RANGE[0], max=SPEED_RANGE[1], step=0.05,
                initial_value=self.speed,
            )  # fmt: skip
            self.speed_slider.on_update(self._on_speed)
            dt = float(np.median(np.diff(pb.t))) if pb.n_steps > 1 else 0.01
            self._time_step = max(0.001, float(f"{dt:.1g}"))
            self.time_slider = gui.add_slider(
                "Time [s]", min=self.t0, max=max(self.t1, self.t0 + self._time_step),
                step=self._time_step, initial_value=self.t0,
            )  # fmt: skip
            self.time_slider.on_update(self._on_scrub)
            self.loop_checkbox = gui.add_checkbox("Loop", self.loop)
            self.loop_checkbox.on_update(self._on_loop)
            self.estimator_dropdown = None
            if pb.estimators:
                self.estimator_dropdown = gui.add_dropdown(
                    "Estimator", pb.estimators, initial_value=self.estimator
                )
                self.estimator_dropdown.on_update(self._on_estimator)
            self.ghost_checkbox = gui.add_checkbox("Side by side", False)
            self.ghost_checkbox.on_update(self._on_ghost)
        with gui.add_folder("Status"):
            self.status = gui.add_html("")
        self.camera_image = None
        self.camera_panel = None
        if self.viewer.frames is not None:
            w = ep.camera.width if ep.camera is not None else 320
            h = ep.camera.height if ep.camera is not None else 240
            self.camera_panel = gui.add_panel()
            with self.camera_panel.add_tab("Camera"):
                self.camera_image = gui.add_image(
                    np.full((max(1, 480 * h // w), 480, 3), 200, np.uint8), label="camera"
                )
                self.camera_size = gui.add_button_group("Camera size", tuple(CAMERA_SIZES))
                self.camera_size.on_click(self._on_camera_size)
            self.camera_panel.float(x=12, y=-12, width=CAMERA_SIZES["medium"])
        self.legend_panel = gui.add_panel()
        with self.legend_panel.add_tab("Legend"):
            self.legend = gui.add_html(legend_html(self.layers.legend()))
        self.legend_panel.float(x=12, y=12, width=300)
        self._plots_folder = gui.add_folder("Plots")
        self.plots: dict[str, PlayheadPlot] = {}
        self._update_plots()
        with gui.add_folder("Layers", expand_by_default=False):
            self.layer_checkboxes = {}
            for layer in self.layers.layer_names:
                cb = gui.add_checkbox(layer, self.layers.layer_on[layer])
                cb.on_update(self._layer_callback(layer))
                self.layer_checkboxes[layer] = cb

    def _title_text(self) -> str:
        pb = self.viewer.playback
        ep = pb.episode
        head = f"**{ep.name}** · {float(pb.t[-1] - pb.t[0]):.1f} s · {pb.n_steps} steps"
        if not pb.complete:
            head += f" · computing {100 * pb.progress:.0f}% (results up to {self.t1:.1f} s)"
        return head

    def _layer_callback(self, layer: str) -> Any:
        def cb(event: Any) -> None:
            with self.viewer._lock:
                self.layers.set_layer(layer, bool(event.target.value))
                self._dirty = True

        return cb

    def _plot_specs(self) -> dict[str, tuple[str, list[SeriesSpec], dict[str, Any]]]:
        pb = self.viewer.playback
        idx = plot_grid(pb)
        specs: dict[str, tuple[str, list[SeriesSpec], dict[str, Any]]] = {}
        specs["angle"] = (
            "Angle about the manipulation axis [deg] (Fig. 5)",
            angle_series(pb, idx),
            {"y_label": "deg", "height": 170},
        )
        title, rots = rotation_series(pb, self.estimator, idx)
        if rots and "ground_truth" in pb.tracks:
            specs["error"] = (f"{title} ({self.estimator})", rots, {"y_label": "deg"})
        fits = fit_series(pb, self.estimator, idx)
        if fits:
            specs["fit"] = (
                f"Fitting error and eps ({self.estimator})",
                fits,
                {
                    "y_label": "mm",
                    "second_axis": "eps" if any(s.scale == "eps" for s in fits) else None,
                },
            )
        vis = pb.visible_fraction[idx]
        if np.isfinite(vis).any() or not pb.complete:
            specs["visible"] = (
                "Marker visible [%]",
                [SeriesSpec("visible", 100 * vis, hex_colour("vision"))],
                {"y_label": "%", "height": 110},
            )
        return specs

    def _update_plots(self) -> None:
        """Create the plots once; afterwards update them in place (never rebuilt)."""
        pb = self.viewer.playback
        idx = plot_grid(pb)
        x = pb.t[idx]
        x_range = (float(pb.t[0]), float(pb.t[-1]) if pb.n_steps > 1 else float(pb.t[0]) + 1)
        for key, (title, series, opts) in self._plot_specs().items():
            plot = self.plots.get(key)
            if plot is not None and plot.labels == tuple(s.label for s in series):
                plot.x_range = x_range
                plot.update(x, series, title=title)
                continue
            if plot is not None:  # another set of series (rare: a source appeared)
                plot.remove()
            with self._plots_folder:
                self.plots[key] = PlayheadPlot(
                    self.target.gui, title, x, series, x_range=x_range, **opts
                )
        for p in self.plots.values():
            p.set_playhead(self.t)

    def playback_changed(self) -> None:
        """The viewer's playback grew (results streaming in) or was completed."""
        pb = self.viewer.playback
        self.title.content = self._title_text()
        self.progress_bar.value = 100 * pb.progress
        self.progress_bar.visible = not pb.complete
        self.time_slider.max = max(self.t1, self.t0 + self._time_step)
        if self.estimator_dropdown is not None and tuple(self.estimator_dropdown.options) != tuple(
            pb.estimators
        ):
            self.estimator_dropdown.options = pb.estimators
        self._update_plots()
        self._dirty = True

    # ----------------------------------------------------------------- callbacks
    def _on_speed(self, event: Any) -> None:
        if event.client is None:
            return
        with self.viewer._lock:
            self.speed = float(event.target.value)

    def _on_scrub(self, event: Any) -> None:
        if event.client is None:  # our own update of the slider while playing
            return
        with self.viewer._lock:
            self.seek(float(event.target.value))

    def _on_loop(self, event: Any) -> None:
        with self.viewer._lock:
            self.loop = bool(event.target.value)

    def _on_estimator(self, event: Any) -> None:
        with self.viewer._lock:
            self.set_estimator(str(event.target.value))

    def _on_ghost(self, event: Any) -> None:
        with self.viewer._lock:
            self.layers.set_ghost(bool(event.target.value))
            self._dirty = True
            self.render_step(self.viewer.playback.step_at(self.t))

    def _on_camera_size(self, event: Any) -> None:
        if self.camera_panel is not None:
            self.camera_panel.set_width(CAMERA_SIZES[str(event.target.value)])

    # ----------------------------------------------------------------- controls
    def _set_playing(self, on: bool) -> None:
        self.playing = on
        self.play_button.label = "Pause" if on else "Play"
        if on and self.t >= self.t1 and not self.loop and self.viewer.playback.complete:
            self.t = self.t0

    def play(self) -> None:
        self._set_playing(True)

    def pause(self) -> None:
        self._set_playing(False)

    def toggle(self) -> None:
        self._set_playing(not self.playing)

    def seek(self, t: float) -> None:
        """Jump to time ``t`` [s] (clamped to what is computed)."""
        self.t = float(np.clip(t, self.t0, self.t1))
        self._dirty = True
        self.render_step(self.viewer.playback.step_at(self.t))

    def step(self, delta: int) -> None:
        """Pause and move ``delta`` steps (negative: back)."""
        pb = self.viewer.playback
        self._set_playing(False)
        k = int(np.clip(pb.step_at(self.t) + delta, 0, pb.last_step))
        self.t = float(pb.t[k])
        self.render_step(k)

    def set_speed(self, speed: float) -> None:
        self.speed = float(np.clip(speed, *SPEED_RANGE))
        self.speed_slider.value = self.speed  # type: ignore[misc]

    def set_estimator(self, estimator: str) -> None:
        pb = self.viewer.playback
        if estimator not in pb.estimators:
            raise ValueError(
                f"estimator must be one of {', '.join(pb.estimators)}, got {estimator!r}"
            )
        old = self.estimator
        self.estimator = estimator
        if old != estimator and old.startswith("tactile_") and old in self.layers.layer_on:
            self.layers.set_layer(old, False)
            if old in self.layer_checkboxes:
                self.layer_checkboxes[old].value = False
        if estimator in self.layers.layer_on:
            self.layers.set_layer(estimator, True)
            if estimator in self.layer_checkboxes:
                self.layer_checkboxes[estimator].value = True
        if self.estimator_dropdown is not None and self.estimator_dropdown.value != estimator:
            self.estimator_dropdown.value = estimator
        self._update_plots()
        self._dirty = True
        self.render_step(pb.step_at(self.t))

    def set_layer(self, layer: str, on: bool) -> None:
        self.layers.set_layer(layer, on)

    # ----------------------------------------------------------------- rendering
    def _frame_for(self, fi: int) -> tuple[np.ndarray | None, bool]:
        frames = self.viewer.frames
        if frames is None or fi < 0:
            return None, True
        cf = frames.peek(fi)
        if cf is None:
            return None, False
        return cf.image, True

    def render_step(self, k: int, *, force_plots: bool = False) -> None:
        """Push step ``k`` to this tab (one atomic scene update)."""
        viewer = self.viewer
        pb = viewer.playback
        m = pb.moment(k, estimator=self.estimator)
        fi = m.frame_index
        frame, ready = self._frame_for(fi)
        new_frame = frame is not None and fi != self._shown_frame
        with self.target.atomic():
            self.layers.apply(m, estimator=self.estimator, frame=frame, frame_index=fi)
            if new_frame and self.camera_image is not None:
                det = pb.frame_detection(fi)
                lost = "vision" in pb.tracks and not det.ok
                width = viewer.camera_width or frame.shape[1]  # type: ignore[union-attr]
                self.camera_image.image = draw_detection(
                    frame, det.corners, marker_id=det.marker_id,  # type: ignore[arg-type]
                    visible_fraction=pb.frame_visible_fraction(fi), lost=lost,
                    rejected=not det.ok, reason=det.reason,
                    scale=frame.shape[1] / width,  # type: ignore[union-attr]
                )  # fmt: skip
            if new_frame:
                self._shown_frame = fi
            self.time_slider.value = float(np.clip(m.t, self.t0, self.t1))  # type: ignore[misc]
            if force_plots or self._tick % viewer.plot_every == 0 or not self.playing:
                for p in self.plots.values():
                    p.set_playhead(m.t)
            # The badge and the visible fraction come from the frame on screen.
            frame_ok = frame_fraction = None
            frame_reason = ""
            sf = self._shown_frame
            if "vision" in pb.tracks and self.camera_image is not None and sf >= 0:
                det = pb.frame_detection(sf)
                frame_ok, frame_reason = det.ok, det.reason
                frame_fraction = pb.frame_visible_fraction(sf)
            # Last, so that a client seeing this step's status has the whole update.
            self.status.content = status_html(
                m, estimator=self.estimator, n_steps=pb.n_steps, duration=float(pb.t[-1]),
                frame_ok=frame_ok, frame_reason=frame_reason, frame_fraction=frame_fraction,
                progress=pb.progress,
            )  # fmt: skip
        self.shown_step = k
        self._frame_pending = not ready
        self._dirty = False
        self.updates += 1

    def tick(self, dt: float) -> None:
        """Advance by ``dt`` [s] of wall-clock time and push the new step if it changed."""
        self._tick += 1
        pb = self.viewer.playback
        if self.playing:
            self.t += dt * self.speed
            t1 = self.t1
            if self.t > t1:
                if not pb.complete:
                    self.t = t1  # wait at the edge of what is computed
                elif self.loop and t1 > self.t0:
                    self.t = self.t0 + (self.t - t1) % (t1 - self.t0)
                else:
                    self.t = t1
                    self._set_playing(False)
        k = pb.step_at(self.t)
        if k != self.shown_step or self._dirty or self._frame_pending:
            self.render_step(k)
        frames = self.viewer.frames
        if frames is not None and self.playing:
            nxt = pb.frame_index[k]
            if nxt >= 0:
                frames.want(int(nxt))

    def snapshot(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "step": self.shown_step,
            "playing": self.playing,
            "speed": self.speed,
            "estimator": self.estimator,
            "updates": self.updates,
            "client_id": self.client_id,
        }


class ReplayViewer:
    """Plays a :class:`Playback` on a viser server, each browser tab on its own.

    Every tab that connects gets its own :class:`Tab` (scene, panel, time, speed, estimator:
    viser's per-client handles), so two tabs can hold two moments; closing one changes
    nothing for the others. One playback thread ticks every tab. The playback can grow while
    shown (:meth:`set_playback`: results streaming in).

    Args:
        server: from :func:`make_server`.
        playback: the run (complete, or the part computed so far).
        autoplay: start playing when a tab connects (``workbench demo``).
        loop: wrap around at the end instead of pausing.
        speed: initial playback speed (multiple of real time).
        tick_hz: playback thread rate [Hz] (scene updates per second while playing).
        estimator: the tactile source shown first (default: :func:`default_estimator`).
        frame_width: width [px] camera frames are shrunk to for the browser.
        plot_every: update the plots' playhead every this many ticks.
        per_tab: one view per tab (True); False: one view on the server all tabs share
            (built at once: tests, benchmarks without a browser).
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
        frame_width: int = 640,
        plot_every: int = 3,
        start_thread: bool = True,
        per_tab: bool = True,
    ) -> None:
        self.server = server
        self.playback = playback
        self.autoplay = autoplay
        self.loop = loop
        self.speed = float(speed)
        self.tick_hz = float(tick_hz)
        self.plot_every = max(1, int(plot_every))
        self.per_tab = per_tab
        ests = playback.estimators
        if estimator is None:
            estimator = default_estimator(ests)
        if ests and estimator not in ests:
            raise ValueError(f"estimator must be one of {', '.join(ests)}, got {estimator!r}")
        self.estimator = estimator
        self._lock = threading.RLock()
        self._stop = threading.Event()
        ep = playback.episode
        self.camera_width = ep.camera.width if ep.camera is not None else 0
        self.frame_width = frame_width
        self.frames: FrameCache | None = None
        if ep.frames is not None and len(ep.frames):
            self.frames = FrameCache(ep.frames, max_width=frame_width)
        size = float(ep.surface.characteristic_size())
        self.scale = max(size, 0.02)
        # the arrays a cached run carries (no trimesh import), else from the surface
        geometry = ep.meta.get("viewer_geometry") if isinstance(ep.meta, dict) else None
        self.mesh = geometry if geometry is not None else ep.surface.to_trimesh()
        self.urdf = _load_urdf(ep.hand_urdf)
        self.sources = tuple(playback.tracks) or ("ground_truth",)
        self.markers = episode_markers(ep)
        self.tabs: dict[int, Tab] = {}
        self._gone: set[int] = set()
        if per_tab:
            server.on_client_connect(self._on_connect)
            server.on_client_disconnect(self._on_disconnect)
            for client in server.get_clients().values():
                self._on_connect(client)
        else:
            with self._lock:
                self.tabs[-1] = Tab(self, server, client_id=None)
        self._thread: threading.Thread | None = None
        if start_thread:
            self.start()

    # ----------------------------------------------------------------- tabs
    def _in_lock(self, fn: Callable[[], Any]) -> Any:
        with self._lock:
            return fn()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            if client.client_id in self.tabs or client.client_id in self._gone:
                return
            tab = Tab(self, client, client_id=client.client_id)
            self.tabs[client.client_id] = tab
            if self.autoplay:
                tab.t = tab.t0
                tab.play()

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._gone.add(client.client_id)
            self.tabs.pop(client.client_id, None)

    def tab(self, client_id: int | None = None) -> Tab:
        """One tab's view (``None``: the first; raises LookupError when there is none)."""
        with self._lock:
            if client_id is not None:
                return self.tabs[client_id]
            if not self.tabs:
                raise LookupError("no tab is connected to the viewer")
            return next(iter(self.tabs.values()))

    def wait_tab(self, client_id: int | None = None, *, timeout: float = 10.0) -> Tab:
        """The tab (see :meth:`tab`) once it exists, waiting up to ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.tab(client_id)
            except (LookupError, KeyError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def _each(self, client_id: int | None) -> list[Tab]:
        if client_id is None:
            return list(self.tabs.values())
        return [self.tabs[client_id]]

    # ----------------------------------------------------------------- streaming
    def set_playback(self, playback: Playback) -> None:
        """Show ``playback`` in place of the current one (the same run, more of it computed):
        timelines grow, plots are updated in place, each tab keeps its time."""
        with self._lock:
            old = self.playback
            self.playback = playback
            ep = playback.episode
            if (
                ep.frames is not None
                and len(ep.frames)
                and (self.frames is None or self.frames.source is not ep.frames)
            ):
                if self.frames is not None:
                    self.frames.close()
                self.frames = FrameCache(ep.frames, max_width=self.frame_width)
            for tab in self.tabs.values():
                if ep.joints is not old.episode.joints:
                    tab.layers.set_joint_names(playback.joint_names)
                tab.playback_changed()

    # ----------------------------------------------------------------- controls
    def play(self, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.play()

    def pause(self, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.pause()

    def toggle(self, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.toggle()

    def seek(self, t: float, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.seek(t)

    def step(self, delta: int, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.step(delta)

    def set_speed(self, speed: float, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.set_speed(speed)

    def set_estimator(self, estimator: str, client_id: int | None = None) -> None:
        with self._lock:
            if estimator not in self.playback.estimators:
                raise ValueError(
                    f"estimator must be one of {', '.join(self.playback.estimators)}, "
                    f"got {estimator!r}"
                )
            for tab in self._each(client_id):
                tab.set_estimator(estimator)

    def set_layer(self, layer: str, on: bool, client_id: int | None = None) -> None:
        with self._lock:
            for tab in self._each(client_id):
                tab.set_layer(layer, on)

    def render_step(self, k: int, *, force_plots: bool = False) -> None:
        with self._lock:
            for tab in list(self.tabs.values()):
                tab.render_step(k, force_plots=force_plots)

    def tick(self, dt: float) -> None:
        with self._lock:
            for tab in list(self.tabs.values()):
                tab.tick(dt)

    def _run(self) -> None:
        period = 1.0 / self.tick_hz
        last = time.perf_counter()
        reported: set[str] = set()
        while not self._stop.is_set():
            now = time.perf_counter()
            try:
                self.tick(now - last)
            except Exception as e:  # keep serving; report once per kind
                kind = type(e).__name__
                if kind not in reported:
                    reported.add(kind)
                    print(f"workbench viewer: playback error: {kind}: {e}")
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

    def snapshot(self, client_id: int | None = None) -> dict[str, Any]:
        """Playback state of one tab (default: the first) plus the viewer's: clients, tabs,
        progress. Without any tab: the viewer's alone."""
        with self._lock:
            out: dict[str, Any] = {
                "clients": len(self.server.get_clients()),
                "tabs": {cid: tab.snapshot() for cid, tab in self.tabs.items()},
                "progress": self.playback.progress,
                "available_until": self.playback.available_until,
            }
            if self.tabs:
                out.update(self.tab(client_id).snapshot())
            return out


def _load_urdf(path: Any) -> Any:
    """The hand URDF loaded once for every tab (:func:`~workbench.viewer.layers.load_hand_urdf`)."""
    if path is None:
        return None
    from .layers import load_hand_urdf

    return load_hand_urdf(path)


def serve_forever(server: viser.ViserServer, *, on_exit: Callable[[], None] | None = None) -> None:
    """Block until Ctrl-C, then stop the server."""
    try:
        while True:
            time.sleep(3600)
    finally:
        if on_exit is not None:
            on_exit()
        server.stop()
