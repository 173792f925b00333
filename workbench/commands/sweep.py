"""``workbench sweep SCENE.toml --out DIR``: the noise study of the paper's Fig. 3.

Writes ``DIR/sweep.csv`` (columns ``estimator,noise_percent,rot_err_mean_deg,rot_err_lo_deg,
rot_err_hi_deg,trans_err_mean_cm,trans_err_lo_cm,trans_err_hi_cm``; lo/hi: the 95 % range over
all samples), ``DIR/sweep.png`` (Fig. 3: orientation and translation panels, mean line and band
per estimator, the reading of "noise %" in the title) and ``DIR/sweep_ablation.csv`` (every
estimator in the paper's loop and in the workbench tracker). ``--reading both`` also writes
``DIR/sweep_<other>.csv`` and ``.png`` for the other reading. See :mod:`workbench.study`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sweep",
        help="the noise study of the paper's Fig. 3 (sweep.csv, sweep.png)",
        description=(
            "Simulate ten random in-hand trajectories per noise level and report the pose error "
            "of the paper's estimator and of the workbench tracker (paper Sec. IV, Fig. 3)."
        ),
    )
    p.add_argument(
        "scene",
        type=Path,
        help="scene with a [sweep] table (scenes/noise_sweep.toml; kind = 'physics': "
        "scenes/physics_sweep.toml, the slip study under MuJoCo)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--reading",
        choices=("step", "size", "both"),
        default=None,
        help="reading of 'noise %%': percent of each reading's step size (the scene's default), "
        "of the object size, or both",
    )
    p.add_argument("--trajectories", type=int, default=None, help="per level (scene default)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")
    p.set_defaults(func=run)


def _run_physics(scene, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    from ..physics.sweep import run_cli

    return run_cli(scene, args.out, quiet=args.quiet)


#: ``[sweep] kind`` -> the function running that study (default kind: the noise study).
KINDS = {"physics": _run_physics}


def run(args: argparse.Namespace) -> int:
    from ..scene import load_scene

    scene = load_scene(args.scene)
    if scene.sweep is None:
        raise ValueError(f"{args.scene}: no [sweep] table: nothing to sweep")
    kind = getattr(scene.sweep, "kind", "noise")
    if kind in KINDS:
        return KINDS[kind](scene, args)
    return _run_noise(scene, args)


def _run_noise(scene, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    from ..study import READINGS, format_table, plot_sweep, run_sweep, write_sweep_csv

    if args.trajectories is not None and args.trajectories < 1:
        raise ValueError(f"--trajectories must be >= 1, got {args.trajectories}")
    main = scene.sweep.reading if args.reading in (None, "both") else args.reading
    readings = [main]
    if args.reading == "both":
        readings += [r for r in READINGS if r != main]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for i, reading in enumerate(readings):
        res = run_sweep(
            scene, reading=reading, trajectories=args.trajectories, progress=not args.quiet
        )
        suffix = "" if i == 0 else f"_{reading}"
        write_sweep_csv(res.rows, out / f"sweep{suffix}.csv")
        write_sweep_csv(res.ablation, out / f"sweep_ablation{suffix}.csv")
        plot_sweep(res.rows, out / f"sweep{suffix}.png", reading=reading)
        if not args.quiet:
            print(f"reading {reading!r}: {res.wall_time_s:.1f} s")
            print(format_table(res.rows))
    if not args.quiet:
        print(f"wrote {out}/sweep.csv, sweep.png, sweep_ablation.csv")
    return 0
