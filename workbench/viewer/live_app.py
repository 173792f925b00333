"""The live viewer: the same scene as a replay, fed by a :class:`workbench.live.LiveSession`.

The session runs the estimators as contacts and frames arrive (its own threads); this viewer's
thread reads the latest state ``tick_hz`` times a second and places the scene. The plots show
the last ``window_s`` seconds: the rotation about the manipulation axis of each source since
the initial pose (no ground truth live), the fitting error (Eq 13) and eps of the chosen
estimator. Like the replay viewer, all state is on the server: tabs come and go freely.
"""

from __future__ import annotations

import html
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..geometry import transform_points
from .frames import draw_detection
from .layers import LAYERS, SceneLayers, hex_colour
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
        estimator: the tactile source shown first.
        window_s: time span of the plots [s].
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
        manipulation_axis_object: Any = (0.0, 0.0, 1.0),
        start_thread: bool = True,
    ) -> None:
        self.server = server
        self.session = session
        self.tick_hz = tick_hz
        self.window_s = window_s
        self.axis = np.asarray(manipulation_axis_object, dtype=float)
        self.estimators = tuple(session.trackers)
        if estimator is None:
            estimator = self.estimators[0] if self.estimators else ""
        self.estimator = estimator
        self.updates = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._shown_frame = -1
        self._tick = 0
        size = float(session.surface.characteristic_size())
        self.layers = SceneLayers(
            server, session.surface.to_trimesh(), urdf=urdf, camera=session.camera,
            scale=max(size, 0.02),
        )  # fmt: skip
        self.joint_names = self.layers.actuated_joint_names
        self.layers.set_joint_names(self.joint_names)
        T0 = session.T_palm_object_initial
        server.initial_camera.look_at = T0[:3, 3]
        server.initial_camera.position = T0[:3, 3] + np.array([0.16, -0.20, 0.10])
        server.initial_camera.up = (0.0, 0.0, 1.0)
        self._build_gui()
        self._thread: threading.Thread | None = None
        if start_thread:
            self.start()

    def _build_gui(self) -> None:
        gui = self.server.gui
        addr = self.session.contacts_address
        gui.add_markdown(f"**live** · contacts on `{addr}`" if addr else "**live** · no contacts")
        if self.estimators:
            dd = gui.add_dropdown("Estimator", self.estimators, initial_value=self.estimator)
            dd.on_update(lambda ev: setattr(self, "estimator", str(ev.target.value)))
        with gui.add_folder("Status"):
            self.status = gui.add_html("")
        self.camera_image = None
        if self.session.camera is not None:
            with gui.add_folder("Camera"):
                self.camera_image = gui.add_image(np.full((180, 240, 3), 200, np.uint8))
        self._plots_folder = gui.add_folder("Plots")
        self.plots: list[PlayheadPlot] = []
        with gui.add_folder("Layers", expand_by_default=False):
            for layer in LAYERS:
                cb = gui.add_checkbox(layer, True)
                cb.on_update(self._layer_callback(layer))

    def _layer_callback(self, layer: str) -> Any:
        def cb(event: Any) -> None:
            self.layers.set_layer(layer, bool(event.target.value))

        return cb

    # ----------------------------------------------------------------- state -> scene
    def moment(self, state: dict[str, Any]) -> Moment:
        """The scene contents for a LiveSession state (see :meth:`LiveSession.state`)."""
        sources = state["sources"]
        poses = {name: s.T_palm_object for name, s in sources.items()}
        status = {name: s.status for name, s in sources.items()}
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
            t=float(state["now"]),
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
        )

    def _status_html(self, state: dict[str, Any], m: Moment) -> str:
        vis = m.status.get("vision")
        if vis is None or vis == "none":
            badge = '<span style="color:#888">no vision</span>'
        elif m.poses.get("vision") is None:
            reason = state["sources"]["vision"].reason
            badge = (
                '<span style="background:#d03030;color:#fff;padding:1px 7px;border-radius:8px;'
                f'font-weight:600">vision lost</span> {html.escape(reason)}'
            )
        else:
            badge = (
                '<span style="background:#2a7de1;color:#fff;padding:1px 7px;'
                'border-radius:8px">vision ok</span>'
            )
        rows = []
        for name, nums in m.numbers.items():
            key = "tactile" if name.startswith("tactile_") else name
            colour = hex_colour(key) if key in ("tactile", "vision", "fused") else "#444"
            st = m.status.get(name, "")
            rows.append(
                f'<tr><td style="color:{colour};font-weight:600">{html.escape(name)}</td>'
                f"<td>{html.escape(st)}</td><td>{nums['fitting_error_mm']:.2f}</td>"
                f"<td>{nums['eps']:.3f}</td><td>{nums['latency_ms']:.2f}</td></tr>"
            )
        err = state["last_error"]
        err_html = f'<br><span style="color:#c00">{html.escape(err[:200])}</span>' if err else ""
        return (
            f'<div style="font-size:0.9em"><b>t = {m.t:.1f} s</b> · messages {state["messages"]}'
            f" · rejected {state['rejected']} · frames {state['frame_count']}<br>{badge} · "
            f"contacts {len(m.fingers)}{err_html}"
            '<table style="width:100%;font-size:0.8em"><tr style="text-align:left"><th>source'
            "</th><th>status</th><th>fit mm</th><th>eps</th><th>ms</th></tr>"
            + "".join(rows)
            + "</table></div>"
        )

    def _update_plots(self) -> None:
        from ..pipeline import angle_about_axis_deg

        now = self.session.now()
        hist = self.session.histories(since=now - self.window_s)
        times = sorted({h[0] for hs in hist.values() for h in hs})
        if len(times) < 2:
            return
        x = np.array(times)
        where = {t: i for i, t in enumerate(times)}
        T0 = self.session.T_palm_object_initial
        angle: list[SeriesSpec] = []
        for name, hs in hist.items():
            col = np.full(len(x), np.nan)
            idx = [where[h[0]] for h in hs if h[1] is not None]
            Ts = [h[1] for h in hs if h[1] is not None]
            if Ts:
                col[idx] = angle_about_axis_deg(np.stack(Ts), T0, self.axis)
            key = "tactile" if name.startswith("tactile_") else name
            if name.startswith("tactile_") and name != self.estimator:
                continue
            angle.append(SeriesSpec(name, col, hex_colour(key), points_only=name == "vision"))
        fit: list[SeriesSpec] = []
        hs = hist.get(self.estimator, [])
        if hs:
            f = np.full(len(x), np.nan)
            e = np.full(len(x), np.nan)
            for h in hs:
                f[where[h[0]]] = 1e3 * h[2]
                e[where[h[0]]] = h[3]
            fit = [
                SeriesSpec("fit err [mm]", f, hex_colour("tactile")),
                SeriesSpec("eps", e, "#7a4fbf", scale="eps"),
            ]
        for p in self.plots:
            p.remove()
        gui = self.server.gui
        with self._plots_folder:
            self.plots = [
                PlayheadPlot(gui, "Rotation about the axis [deg]", x, angle, y_label="deg")
            ]
            if fit:
                self.plots.append(
                    PlayheadPlot(gui, f"Fitting error and eps ({self.estimator})", x, fit,
                                 y_label="mm", second_axis="eps")
                )  # fmt: skip
        for p in self.plots:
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
            if self._tick % max(1, int(self.tick_hz / 2)) == 0:
                self._update_plots()
            self.updates += 1

    def _run(self) -> None:
        period = 1.0 / self.tick_hz
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                self.tick()
            except Exception as e:
                print(f"workbench live viewer: {type(e).__name__}: {e}")
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="live-viewer", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
