"""``workbench replay DIR --out OUT``: run the estimators over a recorded session.

Reads a session folder (docs/session-format.md; any subset of the optional files, including
a touch-only session written by another tool), runs the tactile estimators, and vision (plus
fusion) when the session has frames, a camera and a marker, and writes ``OUT/estimates.csv``,
``OUT/metrics.json`` and the figures in the same form as ``workbench run``. What the reader
tolerated (a cut-short last row, missing frame files) is under ``"session"`` in metrics.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import add_estimators


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="run the estimators over a recorded session folder",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session", type=Path, help="session folder")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    add_estimators(p, ("paper", "rigid", "robust"))
    p.add_argument(
        "--mode",
        choices=("anchored", "reproject"),
        default="anchored",
        help="how object-frame contacts are carried (default: anchored)",
    )
    p.add_argument("--no-vision", action="store_true", help="skip vision even with frames")
    p.add_argument("--no-fused", action="store_true", help="skip the fused estimate")
    p.add_argument("--save-frames", action="store_true", help="also write annotated frames")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--quiet", action="store_true", help="no summary")
    p.set_defaults(func=run)


def replay_session(
    session: str | Path,
    out: str | Path | None,
    *,
    estimators: tuple[str, ...] = ("paper", "rigid", "robust"),
    mode: str = "anchored",
    vision: bool = True,
    fused: bool = True,
    save_frames: bool = False,
    progress: bool = False,
):  # -> RunResult
    """Read ``session``, run the pipeline, write outputs to ``out`` (unless None); return it."""
    from .. import pipeline
    from ..session import read_session, session_notes

    episode = read_session(session)
    has_vision = (
        vision
        and episode.frames is not None
        and len(episode.frames) > 0
        and episode.camera is not None
        and episode.marker is not None
    )
    result = pipeline.run_episode(
        episode,
        estimators=estimators,
        mode=mode,
        vision=has_vision,
        fused=fused and has_vision,
        progress=progress,
    )
    result.metrics["session"] = session_notes(episode)
    if out is not None:
        pipeline.write_outputs(result, Path(out), save_frames=save_frames)
    return result


def run(args: argparse.Namespace) -> int:
    from . import check_out_dir

    if args.out is not None:
        check_out_dir(args.out)
    result = replay_session(
        args.session,
        args.out,
        estimators=args.estimators,
        mode=args.mode,
        vision=not args.no_vision,
        fused=not args.no_fused,
        save_frames=args.save_frames,
        progress=args.progress,
    )
    notes = result.metrics.get("session", {})
    extra = []
    for name, n in notes.get("truncated_rows", {}).items():
        extra.append(f"dropped a cut-short last row of {name} ({n})")
    if notes.get("frames_missing"):
        extra.append(f"{notes['frames_missing']} frame file(s) missing, skipped")
    if args.quiet:
        return 0
    print(f"replayed {args.session} ({', '.join(sorted(result.tracks))}) -> {args.out}")
    from .run import _summary

    summary = _summary(result)
    if summary:
        print(summary)
    for e in extra:
        print(f"  note: {e}")
    return 0
