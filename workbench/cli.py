"""The ``workbench`` command: one subcommand per module in ``workbench/commands/``.

Each command module defines ``register(subparsers)`` which adds its parser and sets
``func=run`` where ``run(args) -> int``. Command modules import their heavy dependencies
inside ``run`` so that ``workbench --help`` stays fast.

Errors the workbench raises on purpose (:class:`workbench.errors.WorkbenchError`), any
:class:`OSError` (a missing file, a folder where a file was expected, no permission, a full
disk: the line names the path) and bad values end in one line on stderr and exit code 2, never
a traceback (``--traceback`` shows it for debugging).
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
    except (WorkbenchError, OSError, ValueError) as e:
        if args.traceback:
            raise
        print(f"workbench {args.command}: {error_line(e)}", file=sys.stderr)
        return 2


def error_line(e: BaseException) -> str:
    """``Kind: message`` on one line; an OSError as ``Kind: PATH: reason`` (its path named even
    when the message the OS gave does not)."""
    kind = type(e).__name__
    if isinstance(e, OSError) and e.filename is not None:
        path = str(e.filename)
        if e.filename2 is not None:
            path += f" -> {e.filename2}"
        text = f"{path}: {e.strerror or e}"
    else:
        text = str(e) or "(no message)"
    return f"{kind}: {' '.join(text.split())}"


if __name__ == "__main__":
    sys.exit(main())
