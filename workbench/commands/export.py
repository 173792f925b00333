"""``workbench export SESSION_DIR --html OUT.html``: a standalone replay file, no server needed.

Reads the session (or simulates a scene .toml), runs every estimator, and records the viewer's
scene over the run with viser's scene serializer; the HTML file embeds viser's client and the
recording, and opens in any browser (double-click, or serve it), with its own play/pause and
timeline. The GUI panel is not recorded: the status is a label above the object.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..viewer import cli_args as _viewer_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="write a standalone HTML replay of a session (or scene)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("target", type=Path, help="session folder (or scene .toml)")
    p.add_argument("--html", type=Path, required=True, help="output .html file")
    _viewer_args.add_run(p)
    p.add_argument("--fps", type=float, default=30.0, help="scene updates per second (30)")
    p.add_argument(
        "--frame-rate",
        type=float,
        default=10.0,
        help="camera frames per second shown (10; 0: none)",
    )
    p.add_argument("--frame-width", type=int, default=240, help="width of those frames [px]")
    p.add_argument("--estimator", default=None, help="tactile source shown, e.g. tactile_rigid")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..viewer.export import export_html
    from ..viewer.playback import build_playback
    from ..viewer.runs import load_episode, run_for_viewer
    from ..viewer.serve import progress_enabled

    if not args.target.exists():
        raise FileNotFoundError(f"no session folder or scene file at {args.target}")
    if args.html.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"--html must name an .html file, got {args.html}")
    progress = progress_enabled(args.quiet)
    episode = load_episode(args.target, noise=args.noise, seed=args.seed)
    result = run_for_viewer(
        episode,
        estimators=args.estimators,
        mode=args.mode,
        vision=not args.no_vision,
        fused=not args.no_vision,
        progress=progress,
    )
    stats = export_html(
        build_playback(result),
        args.html,
        fps=args.fps,
        estimator=args.estimator,
        frame_rate=args.frame_rate,
        frame_width=args.frame_width,
        progress=progress,
    )
    if not args.quiet:
        print(
            f"wrote {stats.path} ({stats.bytes / 1e6:.1f} MB): {stats.updates} scene updates "
            f"over {stats.duration_s:.1f} s, {stats.frames} camera frames"
        )
    return 0
