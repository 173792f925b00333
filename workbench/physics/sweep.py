"""The slip study: tactile rotation error against friction coefficient and grip, under MuJoCo.

``workbench sweep scenes/physics_sweep.toml --out DIR`` with a ``[sweep]`` table of
``kind = "physics"``::

    [sweep]
    kind = "physics"
    friction = [0.2, 0.4, 0.7, 1.0, 1.2]     # sliding friction coefficients
    grip_force = [1.5, 3.0]                  # [N] per tip
    estimators = ["paper", "rigid", "robust"] # any estimator run_episode knows (default these)
    duration = 6.0                           # [s] of the scene's [motion] per cell (optional)

Every (friction, grip) cell simulates the scene (:func:`workbench.physics.simulate_physics`,
the scene's other ``[physics]`` keys unchanged), runs every estimator touch-only
(:func:`workbench.pipeline.run_episode`) and records, per estimator, the max and mean geodesic
rotation error against the engine's pose, the max and mean error about the manipulation axis,
the mean translation error, beside the cell's ``slip_mm_max`` and ``sink_mm``. Writes
``DIR/physics_sweep.csv`` and ``DIR/physics_sweep.png`` (max and mean rotation error against
friction, one line per estimator and grip).
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..scene import Scene, _Table

__all__ = ["PhysicsSweepSpec", "physics_sweep_from_table", "run_physics_sweep", "run_cli"]

COLUMNS = (
    "estimator",
    "friction",
    "grip_force_n",
    "rot_err_max_deg",
    "rot_err_mean_deg",
    "axis_err_max_deg",
    "axis_err_mean_deg",
    "trans_err_mean_mm",
    "fraction_lost",
    "slip_mm_max",
    "sink_mm",
)


@dataclass(frozen=True)
class PhysicsSweepSpec:
    """``[sweep] kind = "physics"`` (see the module docstring)."""

    friction: tuple[float, ...]
    grip_force: tuple[float, ...]
    estimators: tuple[str, ...] = ("paper", "rigid", "robust")
    duration: float | None = None
    kind: str = "physics"


def physics_sweep_from_table(t: _Table) -> PhysicsSweepSpec:
    """Validate a ``[sweep]`` table of kind "physics" (SceneError naming the key)."""
    from ..tactile.registry import estimator_names

    t.string("kind", choices=("physics",))
    mu = t.numbers("friction", unit="")
    if np.any(mu <= 0) or np.any(mu > 10) or np.any(np.diff(mu) <= 0):
        t.fail("friction", f"increasing friction coefficients in (0, 10], got {mu.tolist()}")
    grip = t.numbers("grip_force", [3.0], unit="N")
    if np.any(grip <= 0) or np.any(grip > 200):
        t.fail("grip_force", f"grip forces in (0, 200] N, got {grip.tolist()}")
    est = t.strings("estimators", ("paper", "rigid", "robust"))
    for e in est:
        if e not in estimator_names():
            t.fail("estimators", f"registered names {list(estimator_names())}, got {e!r}")
    duration = t.number("duration", lo=0.0, lo_open=True, unit="s") if t.has("duration") else None
    t.finish()
    return PhysicsSweepSpec(
        friction=tuple(float(x) for x in mu),
        grip_force=tuple(float(x) for x in grip),
        estimators=est,
        duration=duration,
    )


def _cell(scene: Scene, mu: float, grip: float, spec: PhysicsSweepSpec) -> list[dict[str, Any]]:
    from ..pipeline import run_episode
    from .engine import simulate_physics

    ph = scene.physics.replace(friction=mu, grip_force=grip)
    sc = scene
    if spec.duration is not None:
        sc = replace(scene, motion=replace(scene.motion, duration=spec.duration))
    sc = replace(sc, camera=None, marker=None)
    ep = simulate_physics(sc, physics=ph, check_contact=False)  # a dropped object is a result
    res = run_episode(ep, estimators=spec.estimators, vision=False, fused=False)
    m = res.metrics
    rows = []
    for e in spec.estimators:
        s = m["sources"][f"tactile_{e}"]
        r = s.get("rotation_error_deg") or {}
        a = s.get("rotation_about_axis_deg") or {}
        tr = s.get("translation_error_mm") or {}
        rows.append(
            {
                "estimator": e,
                "friction": mu,
                "grip_force_n": grip,
                "rot_err_max_deg": r.get("max"),
                "rot_err_mean_deg": r.get("mean"),
                "axis_err_max_deg": None
                if a.get("min") is None
                else max(abs(a["min"]), abs(a["max"])),
                "axis_err_mean_deg": a.get("mean_abs"),
                "trans_err_mean_mm": tr.get("mean"),
                "fraction_lost": s.get("fraction_lost"),
                "slip_mm_max": m["physics"]["slip_mm_max"],
                "sink_mm": m["physics"]["sink_mm"],
            }
        )
    return rows


def run_physics_sweep(
    scene: Scene, spec: PhysicsSweepSpec, *, progress: bool = False
) -> tuple[list[dict[str, Any]], float]:
    """Every (friction, grip) cell, in order; returns (rows, wall time [s])."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    cells = [(mu, g) for g in spec.grip_force for mu in spec.friction]
    rows: list[dict[str, Any]] = []
    for mu, g in tqdm(cells, desc="physics sweep", disable=not progress, leave=False):
        rows += _cell(scene, mu, g, spec)
    return rows, time.perf_counter() - t0


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in COLUMNS})


def plot(rows: list[dict[str, Any]], path: Path, *, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    ests = sorted({r["estimator"] for r in rows}, key=[r["estimator"] for r in rows].index)
    grips = sorted({r["grip_force_n"] for r in rows})
    styles = ["-", "--", ":", "-."]
    for ei, e in enumerate(ests):
        for gi, g in enumerate(grips):
            sel = [r for r in rows if r["estimator"] == e and r["grip_force_n"] == g]
            mu = [r["friction"] for r in sel]
            lab = f"{e}, grip {g:g} N"
            kw = {"color": f"C{ei}", "ls": styles[gi % 4], "marker": "o", "ms": 3}
            axes[0].plot(
                mu,
                [np.nan if r["rot_err_max_deg"] is None else r["rot_err_max_deg"] for r in sel],
                label=lab,
                **kw,
            )  # noqa: E501
            axes[1].plot(
                mu,
                [np.nan if r["rot_err_mean_deg"] is None else r["rot_err_mean_deg"] for r in sel],
                label=lab,
                **kw,
            )  # noqa: E501
    for gi, g in enumerate(grips):
        sel = [r for r in rows if r["estimator"] == ests[0] and r["grip_force_n"] == g]
        axes[2].plot([r["friction"] for r in sel], [r["slip_mm_max"] for r in sel], "k",
                     ls=styles[gi % 4], marker="o", ms=3, label=f"slip, grip {g:g} N")  # fmt: skip
        axes[2].plot([r["friction"] for r in sel], [r["sink_mm"] for r in sel], "r",
                     ls=styles[gi % 4], marker="s", ms=3, label=f"sink, grip {g:g} N")  # fmt: skip
    axes[0].set_ylabel("max rotation error [deg]")
    axes[1].set_ylabel("mean rotation error [deg]")
    axes[2].set_ylabel("engine: largest contact slip / sink [mm]")
    for ax in axes:
        ax.set_xlabel("friction coefficient mu")
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.suptitle(title or "slip study (MuJoCo): tactile rotation error vs friction and grip")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_cli(scene: Scene, out: Path, *, quiet: bool = False) -> int:
    """``workbench sweep`` for ``kind = "physics"``: CSV + plot in ``out``."""
    from ..errors import SceneError

    spec = scene.sweep
    if scene.engine != "mujoco" or scene.physics is None:
        raise SceneError(f"{scene.path}: engine: expected engine = 'mujoco' for a physics sweep")
    out.mkdir(parents=True, exist_ok=True)
    rows, wall = run_physics_sweep(scene, spec, progress=not quiet)
    write_csv(rows, out / "physics_sweep.csv")
    plot(rows, out / "physics_sweep.png", title=f"{scene.name}: slip study (MuJoCo)")
    if not quiet:
        print(f"{len(rows)} rows in {wall:.1f} s -> {out}/physics_sweep.csv, physics_sweep.png")
        for r in rows:
            print(
                f"  {r['estimator']:8s} mu {r['friction']:.2f} grip {r['grip_force_n']:.1f} N: "
                f"rot max {r['rot_err_max_deg'] or float('nan'):.2f} mean "
                f"{r['rot_err_mean_deg'] or float('nan'):.2f} deg, slip {r['slip_mm_max']:.2f} "
                f"mm, sink {r['sink_mm']:.2f} mm"
            )
    return 0
