"""``workbench demo``: the embedded default scene in the browser viewer.

A cylinder turned in the hand; the fingers hide the marker during the turn, so vision is lost
while touch keeps the pose. The viewer's URL is printed at once and a browser draws the hand,
the object at its initial pose, the camera and the panels as soon as it connects; the run
(simulation, camera frames, the tactile estimators, vision, fusion) streams in as it is
computed, and plays on its own, in a loop, over what exists (``--paused`` to start paused).
The finished run is cached (``$XDG_CACHE_HOME/workbench/runs``, keyed by the scene, the
options and the code version): a second ``workbench demo`` starts from it (``--no-cache``).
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
    _viewer_args.add_cache(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..viewer.cli_args import serve_args
    from ..viewer.runs import default_scene_path

    scene = default_scene_path()
    return serve_args(scene, args)
