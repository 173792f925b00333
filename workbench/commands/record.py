"""``workbench record SCENE.toml --out DIR``: simulate a scene and write it as a session folder.

The session is written sample by sample in time order (contacts, ground truth, joints and,
when the scene has a camera and a marker, rendered frames), each sample flushed to the file as
it is written, so the folder can be replayed even if the recording is killed mid-run.
``--realtime 1`` paces the writes at the episode's own rate, like a live recording.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "record",
        help="simulate a scene and write a session folder (docs/session-format.md)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", type=Path, help="scene file (TOML)")
    p.add_argument("--out", type=Path, required=True, help="session folder to create")
    p.add_argument(
        "--noise",
        type=float,
        default=None,
        metavar="PERCENT",
        help="noise level in percent (default: the scene's)",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the scene's)")
    p.add_argument(
        "--no-frames",
        action="store_true",
        help="do not render camera frames (a touch-only session)",
    )
    p.add_argument(
        "--realtime",
        type=float,
        default=None,
        metavar="SPEED",
        help="pace the writes: 1 = the episode's own rate, 2 = twice as fast",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace DIR if it is already a session folder"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..scene import load_scene
    from ..session import write_session
    from ..sim import simulate

    scene = load_scene(args.scene)
    episode = simulate(scene, noise_percent=args.noise, seed=args.seed)
    frames = not args.no_frames
    source = None
    if (
        frames
        and episode.frames is None
        and episode.camera is not None
        and episode.marker is not None
    ):
        from ..render.pool import frame_source

        source = frame_source(episode)  # rendered in worker processes when worth it
        episode = dataclasses.replace(episode, frames=source)
    try:
        out = write_session(
            episode,
            args.out,
            frames=frames,
            overwrite=args.overwrite,
            realtime=args.realtime,
            progress=not args.quiet and sys.stderr.isatty(),
        )
    finally:
        if source is not None:
            source.close()
    n = len(episode.tactile)
    extra = f", {len(episode.frames)} frames" if frames and episode.frames is not None else ""
    print(f"recorded {episode.name}: {n} tactile samples{extra} -> {out}")
    return 0
