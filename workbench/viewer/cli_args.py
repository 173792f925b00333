"""Arguments shared by the viewer commands: ``workbench demo``, ``view`` and ``export``."""

from __future__ import annotations

import argparse

ESTIMATORS = ("paper", "rigid", "robust")


def estimators(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [n for n in names if n not in ESTIMATORS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated subset of {','.join(ESTIMATORS)}, got {text!r}"
        )
    return names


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
    p.add_argument(
        "--estimators",
        type=estimators,
        default=ESTIMATORS,
        help="tactile estimators, comma-separated subset of paper,rigid,robust (all)",
    )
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
