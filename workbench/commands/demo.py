"""``workbench demo``: the embedded default scene in the browser viewer.

A cylinder turned in the hand; the fingers hide the marker during the turn, so vision is lost
while touch keeps the pose. Simulates the scene, renders the camera frames, runs the tactile
estimators, vision and fusion, then serves the viewer and prints its URL; the run plays on
its own, in a loop, from the moment a browser connects (``--paused`` to start paused).
"""

from __future__ import annotations

import argparse

from ..viewer import cli_args as _viewer_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the default scene (cylinder, occluded during the turn) in the browser viewer",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _viewer_args.add_server(p)
    _viewer_args.add_run(p)
    _viewer_args.add_playback(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..viewer.runs import default_scene_path, load_episode, run_for_viewer
    from ..viewer.serve import progress_enabled, serve_replay

    scene = default_scene_path()

    def compute():
        episode = load_episode(scene, noise=args.noise, seed=args.seed)
        return run_for_viewer(
            episode,
            estimators=args.estimators,
            mode=args.mode,
            vision=not args.no_vision,
            fused=not args.no_vision,
            progress=progress_enabled(args.quiet),
        )

    serve_replay(
        compute,
        host=args.host,
        port=args.port,
        title=f"the default scene ({scene.stem})",
        autoplay=not args.paused,
        loop=not args.no_loop,
        speed=args.speed,
        estimator=args.estimator,
        quiet=args.quiet,
    )
    return 0
