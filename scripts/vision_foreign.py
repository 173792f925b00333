"""The workbench's vision and bare OpenCV on frames another engine rendered: prints the table.

    python scripts/vision_foreign.py DIR [DIR ...]      # corpora of scripts/foreign_frames.py
    python scripts/vision_foreign.py --make DIR [--small] [-- foreign_frames options]

``--make`` first renders a corpus into DIR with ``scripts/foreign_frames.py`` (MuJoCo's own
renderer, in a child process: no workbench code draws those frames). See
:mod:`workbench.vision.foreign` for what is run and how it is scored.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dirs", nargs="*", type=Path)
    ap.add_argument("--make", type=Path, help="render a corpus into this folder first")
    ap.add_argument("--small", action="store_true", help="with --make: the 3.8 s protocol")
    args, extra = ap.parse_known_args(argv)
    dirs = list(args.dirs)
    if args.make is not None:
        cmd = [sys.executable, str(HERE / "foreign_frames.py"), "--out", str(args.make)]
        cmd += ["--small"] if args.small else []
        cmd += [a for a in extra if a != "--"]
        rc = subprocess.call(cmd)
        if rc:
            return rc
        dirs.append(args.make)
    if not dirs:
        ap.error("give corpus folders, or --make DIR")
    from workbench.vision.foreign import evaluate_foreign_frames, format_table

    for d in dirs:
        corpus, scores = evaluate_foreign_frames(d)
        print(format_table(corpus, scores))
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
