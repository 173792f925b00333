"""Arguments shared by the viewer commands: ``workbench demo``, ``view`` and ``export``."""

from __future__ import annotations

import argparse
from pathlib import Path

#: Tactile estimators the viewer commands run by default (the Tracker's three fits).
ESTIMATORS = ("paper", "rigid", "robust")


def port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535 (0: any free), got {p}")
    return p


def add_server(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=port, default=8080, help="port (default 8080; 0: any free)")


def add_run(p: argparse.ArgumentParser) -> None:
    from ..commands import add_estimators

    add_estimators(p, ESTIMATORS)
    p.add_argument("--mode", choices=("anchored", "reproject"), default="anchored")
    p.add_argument("--no-vision", action="store_true", help="touch only: no frames, no vision")
    p.add_argument("--noise", type=float, default=None, help="contact noise [%%] (scene default)")
    p.add_argument("--seed", type=int, default=None, help="random seed (scene default)")


def add_playback(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (x real time)")
    p.add_argument("--paused", action="store_true", help="do not start playing on connect")
    p.add_argument("--no-loop", action="store_true", help="stop at the end instead of looping")
    p.add_argument("--estimator", default=None, help="source shown first, e.g. tactile_rigid")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")


def add_cache(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="recompute the run even when an identical one is in the cache "
        "($XDG_CACHE_HOME/workbench/runs)",
    )


def serve_args(target: Path, args: argparse.Namespace) -> int:
    """Serve ``target`` (a scene file or a session folder) with the viewer arguments above,
    the URL at once and results streaming in as they are computed (``demo`` and ``view``)."""
    from .serve import serve_target

    serve_target(
        target,
        estimators=args.estimators,
        mode=args.mode,
        vision=not args.no_vision,
        fused=not args.no_vision,
        noise=args.noise,
        seed=args.seed,
        use_cache=not args.no_cache,
        host=args.host,
        port=args.port,
        autoplay=not args.paused,
        loop=not args.no_loop,
        speed=args.speed,
        estimator=args.estimator,
        quiet=args.quiet,
    )
    return 0
