"""``workbench study SPEC.toml --out DIR``: a grid of episodes on Dask, resumable.

The spec (see docs/studies.md and scenes/study_smoke.toml) names scene files, the axes to vary
(any dotted scene key: ``noise.percent``, ``camera.noise_std``, ``motion.seed``, ...; and
``run.estimators``, ``run.mode``), the replicates and the metrics. Every cell is one episode,
one Dask task: on a LocalCluster of ``--workers`` single-threaded processes (default: the
machine's cores) or on an existing cluster (``--scheduler tcp://HOST:PORT``, started with
``dask scheduler`` / ``dask worker`` or dask-jobqueue).

Writes ``DIR/results.csv`` (one row per cell, as cells finish), ``DIR/study.json``
(cells_total, cells_computed, cells_cached), ``DIR/summary.png`` and ``DIR/cells/`` (the cache:
run again with the same ``--out`` and only missing or changed cells are computed).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of workers >= 1, got {text!r}"
        ) from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a number of workers >= 1, got {n}")
    return n


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "study",
        help="a grid of episodes (scenes x axes x seeds) on Dask, resumable (results.csv)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("spec", type=Path, help="study spec TOML (e.g. scenes/study_smoke.toml)")
    p.add_argument("--out", type=Path, required=True, help="output folder (also the cache)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--workers", type=_positive, default=None, help="local worker processes (default: cores)"
    )
    g.add_argument(
        "--scheduler", default=None, help="address of a running Dask scheduler (tcp://HOST:PORT)"
    )
    p.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for --scheduler (10)"
    )
    p.add_argument("--dry-run", action="store_true", help="validate, list the cells, run none")
    p.add_argument("--no-plot", action="store_true", help="no summary.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..studies import load_study, run_study

    spec = load_study(args.spec)
    if args.dry_run:
        print(f"{spec.name}: {len(spec.cells)} cells, code {spec.code_version}")
        for c in spec.cells:
            axes = ", ".join(f"{k}={v!r}" for k, v in c.axis_values.items())
            print(f"  {c.cell_id}  {c.scene_file}  replicate {c.replicate}  seed {c.seed}  {axes}")
        return 0
    res = run_study(
        spec,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        progress=not args.quiet,
        plot=not args.no_plot,
        connect_timeout_s=args.timeout,
    )
    if not args.quiet:
        print(
            f"{spec.name}: {res.cells_total} cells, {res.cells_computed} computed, "
            f"{res.cells_cached} cached, {res.cells_failed} failed in {res.wall_s:.1f} s "
            f"-> {args.out}/results.csv"
        )
    for f in res.failures[:5]:
        print(f"  cell {f['cell']} ({f['scene']}) failed: {f['error']}", file=sys.stderr)
    return 1 if res.cells_failed else 0
