"""The ``workbench`` command: one subcommand per module in ``workbench/commands/``.

Each command module defines ``register(subparsers)`` which adds its parser and sets
``func=run`` where ``run(args) -> int``. Command modules import their heavy dependencies
inside ``run`` so that ``workbench --help`` stays fast.

Errors the workbench raises on purpose (:class:`workbench.errors.WorkbenchError`), missing
files and bad values end in one line on stderr and exit code 2, never a traceback
(``--traceback`` shows it for debugging).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Order is the order shown in --help.
COMMANDS = (
    "demo",
    "view",
    "run",
    "sweep",
    "study",
    "record",
    "replay",
    "bag",
    "export",
    "markers",
    "bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="workbench",
        description=(
            "Localize an object held in a robotic hand from fingertip touch, and compare it "
            "with ArUco vision that fails when fingers hide the marker."
        ),
    )
    parser.add_argument(
        "--traceback", action="store_true", help="show the full traceback on errors"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"workbench.commands.{name}")
        except ModuleNotFoundError as e:  # a command whose module is not there yet
            if e.name != f"workbench.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from .errors import WorkbenchError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (WorkbenchError, FileNotFoundError, NotADirectoryError, ValueError) as e:
        if args.traceback:
            raise
        kind = type(e).__name__
        print(f"workbench {args.command}: {kind}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
