"""``workbench view SCENE.toml | SESSION_DIR``: a simulated scene or a recorded session, viewed.

The URL is printed at once; a browser draws the scene as soon as it connects and the run
(simulation or session reading, frames, every estimator) streams in as it is computed (a
scene's finished run is cached; ``--no-cache`` recomputes). Open the printed URL (each tab
has its own time and estimator; closing one stops nothing). Play/pause, speed, step, a
timeline to scrub, the estimator shown, layer toggles, plots with a playhead and the current
numbers are in the panel.

Live input during an experiment (``--live``): the object, its initial pose, the camera and
the marker come from SCENE.toml or the session's session.toml; frames from ``--camera``
(a cv2.VideoCapture device index or URL) and fingertip contacts from a JSON-lines stream on
``--contacts`` (``udp://127.0.0.1:9870`` by default; format in docs/live-stream.md). A
video file given as ``--camera`` plays at its own frame rate. The estimators run as the data
arrives (the same ones, and the same one shown first, as in a replay).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..viewer import cli_args as _viewer_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "view",
        help="view a scene or a session in the browser (or live input with --live)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("target", type=Path, help="scene .toml or session folder")
    _viewer_args.add_server(p)
    _viewer_args.add_run(p)
    _viewer_args.add_playback(p)
    _viewer_args.add_cache(p)
    g = p.add_argument_group("live input")
    g.add_argument("--live", action="store_true", help="show live input instead of a replay")
    g.add_argument("--camera", default=None, help="cv2.VideoCapture device index or URL")
    g.add_argument(
        "--contacts",
        default="udp://127.0.0.1:9870",
        help="where to receive contacts: udp://HOST:PORT or tcp://HOST:PORT",
    )
    p.set_defaults(func=run)


def camera_warning(template, camera: str, *, target) -> str | None:
    """The warning for ``--camera`` given with a scene/session that has no ``[camera]`` or no
    ``[marker]`` (nothing to run vision with), or None."""
    tables = (("[camera]", template.camera), ("[marker]", template.marker))
    missing = [k for k, v in tables if v is None]
    if not missing:
        return None
    return (
        f"workbench view: warning: --camera {camera} is ignored: {target} has no "
        f"{' and no '.join(missing)} table, so there is no vision to run on its frames "
        "(add them to the scene file or session.toml)"
    )


def _run_live(args: argparse.Namespace) -> int:
    import sys
    import time

    from ..live import LiveSession
    from ..viewer.app import make_server, server_url
    from ..viewer.live_app import LiveViewer
    from ..viewer.runs import load_episode

    template = load_episode(args.target, noise=args.noise, seed=args.seed)
    device = None
    if args.camera is not None:
        device = int(args.camera) if str(args.camera).isdigit() else args.camera
        warning = camera_warning(template, args.camera, target=args.target)
        if warning and not args.no_vision:
            print(warning, file=sys.stderr, flush=True)
            device = None
    session = LiveSession(
        template.surface,
        template.T_palm_object_initial,
        estimators=args.estimators,
        mode=args.mode,
        camera=None if args.no_vision else template.camera,
        marker=None if args.no_vision else template.marker,
        contacts=args.contacts,
        camera_device=None if args.no_vision else device,
    )
    server = make_server(args.host, args.port)
    viewer = None
    try:
        viewer = LiveViewer(
            server, session, urdf=template.hand_urdf,
            estimator=args.estimator, manipulation_axis_object=template.manipulation_axis_object,
        )  # fmt: skip
        if not args.quiet:
            print(f"workbench viewer (live): {server_url(server)}  (Ctrl-C stops)")
            print(f"listening for contacts on {session.contacts_address}", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        if viewer is not None:
            viewer.close()
        session.close()
        server.stop()
    return 0


def run(args: argparse.Namespace) -> int:
    if args.live:
        return _run_live(args)
    if args.camera is not None:
        raise ValueError("--camera is for live input: add --live")
    from ..viewer.cli_args import serve_args

    target = args.target
    if not target.exists():
        raise FileNotFoundError(f"no scene file or session folder at {target}")
    return serve_args(target, args)
