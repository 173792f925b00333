"""``workbench bench``: print every speed figure beside its same-run baseline."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "bench",
        help="print every speed figure of the project beside its same-run baseline",
        description=(
            "Measure the estimators, tracker, sweep, replay, vision and viewer on this machine "
            "and print each figure beside a baseline measured in the same run."
        ),
    )
    p.add_argument(
        "--only",
        default="",
        help="comma-separated sections: tactile,sweep,replay,vision,markerset,viewer (default all)",
    )
    p.add_argument("--quick", action="store_true", help="fewer repetitions (rougher figures)")
    p.add_argument("--json", dest="json_out", default=None, help="also write the rows to FILE")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..bench import SECTIONS, main

    only = {s.strip() for s in args.only.split(",") if s.strip()} or None
    known = {s for s, _, _ in SECTIONS}
    if only and not only <= known:
        raise ValueError(f"--only takes sections from {sorted(known)}, got {sorted(only)}")
    return main(only=only, quick=args.quick, json_out=args.json_out)
