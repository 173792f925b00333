"""The live viewer: the same scene as a replay, fed by a :class:`workbench.live.LiveSession`.

The session runs the estimators as contacts and frames arrive (its own threads); this viewer's
thread reads the latest state ``tick_hz`` times a second and places the scene. The scene is
drawn at once, before any message: every tracker holds the known initial pose (A5) until
the first contacts arrive. Times are the stream's own (the ``t`` of the messages), not the
viewer's clock; a bridge restarting from t = 0 starts a new run placed after the earlier ones
on the same timeline (the plots keep them). The plots show the last ``window_s`` seconds of
that timeline: the rotation about the manipulation axis of every source since the initial pose
(no ground truth live), the fitting error (Eq 13) and eps of the chosen estimator; they are
created once and updated in place. A source without a pose (underdetermined, lost) is drawn
greyed at its last pose with its state named, and is a gap in the plots. Camera frames show
their age; a camera stream that ended says so instead of keeping its last "vision ok".
"""

from __future__ import annotations

import html
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from ..geometry import transform_points
from .app import STATE_STYLE, default_estimator, legend_html, vision_badge
from .frames import draw_detection
from .layers import SceneLayers, hex_colour
from .playback import Moment
from .plots import PlayheadPlot, SeriesSpec

if TYPE_CHECKING:
    import viser

    from ..live import LiveSession


class LiveViewer:
    """Shows a LiveSession on a viser server.

    Args:
        server: from :func:`workbench.viewer.app.make_server`.
        session: the running live session.
        urdf: the hand URDF (or None); joints come from the stream's ``joints`` messages.
        estimator: the tactile source shown first (default: the same as the replay viewer's).
        window_s: time span of the plots [s] (stream time).
        plot_hz: plot updates per second.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        session: LiveSession,
        *,
        urdf: Any = None,
        estimator: str | None = None,
        tick_hz: float = 30.0,
        window_s: float = 20.0,
        plot_hz: float = 4.0,
        manipulation_axis_object: Any = (0.0, 0.0, 1.0),
        start_thread: bool = True,
    ) -> None:
        self.server = server
        self.session = session
        self.tick_hz = tick_hz
        self.window_s = window_s
        self.plot_every = max(1, round(tick_hz / plot_hz))
        self.axis = np.asarray(manipulation_axis_object, dtype=float)
        self.estimators = tuple(session.trackers)
        if estimator is None:
            estimator = default_estimator(self.estimators)
        if self.estimators and estimator not in self.estimators:
            raise ValueError(
                f"estimator must be one of {', '.join(self.estimators)}, got {estimator!r}"
            )
        self.estimator = estimator
        self.updates = 0
        #: message arrival -> scene update pushed, per update that showed a new message [s]
        self.latencies: deque[float] = deque(maxlen=2000)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._shown_frame = -1
        self._shown_message = 0
        self._tick = 0
        self._last_pose: dict[str, np.ndarray] = {}
        size = float(session.surface.characteristic_size())
        markers = getattr(session, "markers", None) or (
            (session.marker,) if session.marker is not None else ()
        )
        self.layers = SceneLayers(
            server, session.surface.to_trimesh(), urdf=urdf, camera=session.camera,
            scale=max(size, 0.02), sources=tuple(session.sources), markers=markers,
            T_initial=session.T_palm_object_initial,
        )  # fmt: skip
        for name in self.layers.sources:
            if name.startswith("tactile_") and name != self.estimator:
                self.layers.set_layer(name, False)
        self.joint_names = self.layers.actuated_joint_names
        self.layers.set_joint_names(self.joint_names)
        T0 = session.T_palm_object_initial
        server.initial_camera.look_at = T0[:3, 3]
        server.initial_camera.position = T0[:3, 3] + np.array([0.16, -0.20, 0.10])
        server.initial_camera.up = (0.0, 0.0, 1.0)
        self.plots: dict[str, PlayheadPlot] = {}
        self._build_gui()
        self.tick()  # the initial pose, the hand and the camera: before any message
        self._thread: threading.Thread | None = None
        if start_thread:
            self.start()

    def _build_gui(self) -> None:
        gui = self.server.gui
        addr = self.session.contacts_address
        gui.add_markdown(f"**live** · contacts on `{addr}`" if addr else "**live** · no contacts")
        self.dropdown = None
        if self.estimators:
            self.dropdown = gui.add_dropdown(
                "Estimator", self.estimators, initial_value=self.estimator
            )
            self.dropdown.on_update(lambda ev: self.set_estimator(str(ev.target.value)))
        with gui.add_folder("Status"):
            self.status = gui.add_html("")
        self.camera_image = None
        if self.session.camera is not None:
            panel = gui.add_panel()
            with panel.add_tab("Camera"):
                self.camera_image = gui.add_image(np.full((360, 480, 3), 200, np.uint8))
            panel.float(x=12, y=-12, width=480)
        legend = gui.add_panel()
        with legend.add_tab("Legend"):
            gui.add_html(legend_html(self.layers.legend()))
        legend.float(x=12, y=12, width=300)
        self._plots_folder = gui.add_folder("Plots")
        with gui.add_folder("Layers", expand_by_default=False):
            for layer in self.layers.layer_names:
                cb = gui.add_checkbox(layer, self.layers.layer_on[layer])
                cb.on_update(self._layer_callback(layer))

    def _layer_callback(self, layer: str) -> Any:
        def cb(event: Any) -> None:
            with self._lock:
                self.layers.set_layer(layer, bool(event.target.value))

        return cb

    def set_estimator(self, estimator: str) -> None:
        if estimator not in self.estimators:
            raise ValueError(
                f"estimator must be one of {', '.join(self.estimators)}, got {estimator!r}"
            )
        with self._lock:
            if self.estimator != estimator:
                self.layers.set_layer(self.estimator, False)
            self.estimator = estimator
            self.layers.set_layer(estimator, True)
            self._update_plots()

    # ----------------------------------------------------------------- state -> scene
    def moment(self, state: dict[str, Any]) -> Moment:
        """The scene contents for a LiveSession state (see :meth:`LiveSession.state`)."""
        sources = state["sources"]
        poses = {name: s.T_palm_object for name, s in sources.items()}
        status = {name: s.status for name, s in sources.items()}
        last_poses = {}
        for name, T in poses.items():
            if T is not None:
                self._last_pose[name] = T
            else:
                last_poses[name] = self._last_pose.get(name)
        numbers = {
            name: {
                "rot_err_deg": float("nan"),
                "axis_err_deg": float("nan"),
                "trans_err_mm": float("nan"),
                "fitting_error_mm": 1e3 * s.fitting_error_m,
                "eps": s.correction,
                "latency_ms": 1e3 * s.latency_s,
            }
            for name, s in sources.items()
        }
        sample = state["sample"]
        fingers: tuple[str, ...] = ()
        ps_palm = np.zeros((0, 3))
        normals = forces = projected = None
        if sample is not None:
            fingers, ps_palm = sample.fingers, sample.ps_palm
            normals, forces = sample.normals_palm, sample.forces_palm
            est = sources.get(self.estimator)
            if est is not None and est.T_palm_object is not None and est.ps_object is not None:
                projected = transform_points(est.T_palm_object, est.ps_object)
                rows = dict(zip(est.fingers, projected, strict=False))
                if est.fingers != fingers and all(f in rows for f in fingers):
                    projected = np.stack([rows[f] for f in fingers])  # pair with the sample
        joints = None
        if self.joint_names and state["joints"]:
            q = state["joints"]
            joints = np.array([q.get(n, np.nan) for n in self.joint_names])
        return Moment(
            step=int(state["messages"]),
            t=float(state["timeline_t"]),
            poses=poses,
            status=status,
            fingers=tuple(fingers),
            ps_palm=ps_palm,
            normals_palm=normals,
            forces_palm=forces,
            ps_projected_palm=projected,
            joints=joints,
            frame_index=int(state["frame_count"]) - 1,
            visible_fraction=float("nan"),
            numbers=numbers,
            last_poses=last_poses,
        )

    def _status_html(self, state: dict[str, Any], m: Moment) -> str:
        vs = state["sources"].get("vision")
        if vs is None or vs.status == "none":
            badge = vision_badge(None)
        else:
            badge = vision_badge(vs.status == "ok", vs.reason)
        rows = []
        for name, nums in m.numbers.items():
            st = m.status.get(name, "")
            rows.append(
                f'<tr data-source="{html.escape(name)}" data-state="{html.escape(st)}">'
                f'<td style="color:{hex_colour(name)};font-weight:600">{html.escape(name)}</td>'
                f'<td style="{STATE_STYLE.get(st, "")}">{html.escape(st)}</td>'
                f"<td>{nums['fitting_error_mm']:.2f}</td>"
                f"<td>{nums['eps']:.3f}</td><td>{nums['latency_ms']:.2f}</td></tr>"
            )
        err = state["last_error"]
        err_html = f'<br><span style="color:#c00">{html.escape(err[:200])}</span>' if err else ""
        st_t = state["stream_t"]
        t_txt = "waiting for the first message" if st_t is None else f"t = {st_t:.2f} s"
        run = f" · run {state['run']}" if state["run"] > 1 else ""
        frame = ""
        if state["frame_t"] is not None:
            age = state["frame_age_s"]
            frame = (
                f" · frame t = {state['frame_t']:.2f} s, "
                f"<span data-frame-age='{age:.3f}'>age {1e3 * age:.0f} ms</span>"
            )
            if state["frame_ended"]:
                frame += " (camera stream ended)"
        return (
            f'<div style="font-size:0.9em" data-messages="{state["messages"]}" '
            f'data-run="{state["run"]}"><b>{t_txt}</b>{run} · messages {state["messages"]}'
            f" · rejected {state['rejected']} · frames {state['frame_count']}{frame}<br>"
            f"{badge} · contacts {len(m.fingers)}{err_html}"
            '<table style="width:100%;font-size:0.8em"><tr style="text-align:left"><th>source'
            "</th><th>state</th><th>fit mm</th><th>eps</th><th>ms</th></tr>"
            + "".join(rows)
            + "</table></div>"
        )

    def _plot_data(self) -> tuple[np.ndarray, dict[str, list[SeriesSpec]]] | None:
        from ..pipeline import angle_about_axis_deg

        now = self.session.timeline_t()
        hist = self.session.histories(since=now - self.window_s)
        times = sorted({h[0] for hs in hist.values() for h in hs})
        if len(times) < 2:
            return None
        x = np.array(times)
        where = {t: i for i, t in enumerate(times)}
        T0 = self.session.T_palm_object_initial
        angle: list[SeriesSpec] = []
        for name in self.layers.sources:
            if name not in hist:
                continue
            hs = hist[name]
            col = np.full(len(x), np.nan)
            idx = [where[h[0]] for h in hs if h[1] is not None]
            Ts = [h[1] for h in hs if h[1] is not None]
            if Ts:
                col[idx] = angle_about_axis_deg(np.stack(Ts), T0, self.axis)
            angle.append(SeriesSpec(name, col, hex_colour(name), points=name == "vision"))
        f = np.full(len(x), np.nan)
        e = np.full(len(x), np.nan)
        for h in hist.get(self.estimator, []):
            f[where[h[0]]] = 1e3 * h[2]
            e[where[h[0]]] = h[3]
        fit = [
            SeriesSpec("fit err [mm]", f, hex_colour(self.estimator)),
            SeriesSpec("eps", e, "#7a4fbf", scale="eps"),
        ]
        return x, {"angle": angle, "fit": fit}

    def _update_plots(self) -> None:
        """Create the plots once (when there are two samples), then update them in place."""
        got = self._plot_data()
        if got is None:
            return
        x, series = got
        xr = (float(x[-1]) - self.window_s, float(x[-1])) if x[-1] > self.window_s else None
        titles = {
            "angle": "Rotation about the axis since the start [deg]",
            "fit": f"Fitting error and eps ({self.estimator})",
        }
        for key, ss in series.items():
            plot = self.plots.get(key)
            if plot is None:
                with self._plots_folder:
                    self.plots[key] = PlayheadPlot(
                        self.server.gui, titles[key], x, ss,
                        y_label="deg" if key == "angle" else "mm",
                        second_axis="eps" if key == "fit" else None, x_range=xr,
                    )  # fmt: skip
            else:
                plot.x_range = xr
                plot.update(x, ss, title=titles[key])
        for p in self.plots.values():
            p.set_playhead(float(x[-1]))

    def tick(self) -> None:
        """Place the scene for the session's latest state."""
        with self._lock:
            self._tick += 1
            state = self.session.state()
            m = self.moment(state)
            frame = state["frame"]
            new_frame = frame is not None and m.frame_index != self._shown_frame
            with self.server.atomic():
                self.layers.apply(
                    m, estimator=self.estimator, frame=frame if new_frame else None,
                    frame_index=m.frame_index,
                )  # fmt: skip
                if new_frame and self.camera_image is not None:
                    vs = state["sources"].get("vision")
                    self.camera_image.image = draw_detection(
                        frame, state["frame_corners"], scale=state["frame_scale"],
                        marker_id=self.session.marker.id if self.session.marker else None,
                        lost=vs is not None and vs.status != "ok",
                        rejected=vs is not None and vs.status != "ok",
                        reason=vs.reason if vs is not None else "",
                    )  # fmt: skip
                    self._shown_frame = m.frame_index
                self.status.content = self._status_html(state, m)
            if self._tick % self.plot_every == 0:
                self._update_plots()
            arrival = state["last_arrival"]
            if arrival is not None and arrival[1] != self._shown_message:
                self._shown_message = arrival[1]
                self.latencies.append(time.monotonic() - arrival[0])
            self.updates += 1

    def _run(self) -> None:
        period = 1.0 / self.tick_hz
        reported: set[str] = set()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                self.tick()
            except Exception as e:
                kind = type(e).__name__
                if kind not in reported:
                    reported.add(kind)
                    print(f"workbench live viewer: {kind}: {e}")
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="live-viewer", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
