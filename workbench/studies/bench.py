"""``workbench bench`` section ``study``: what a study cell costs and what Dask adds to it.

Rows (each beside a baseline measured in the same run):

- the scheduler's overhead per task: an empty task through a LocalCluster of one worker
  process (submit, schedule, run, result back), against the same empty call through a
  ``concurrent.futures.ProcessPoolExecutor`` of one process;
- one contact-level cell (the Fig. 3 scene, 5 s at 20 Hz, three estimators) through the study
  worker function, against the same episode through ``simulate`` + ``run_episode`` directly
  (the study's own cost per cell: scene validation, JSON metrics);
- one hand + camera cell (the Fig. 5 cylinder, shortened to 1.1 s, 34 rendered frames), wall
  and CPU time, the figure the scaling estimate in docs/studies.md starts from.
"""

from __future__ import annotations

import time
import tomllib
from pathlib import Path
from typing import Any

__all__ = ["bench_study"]


def _scenes_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "scenes"


def _empty(x: int) -> int:
    return x


def _scheduler_overhead(n: int) -> tuple[float, float]:
    from concurrent.futures import ProcessPoolExecutor

    from dask.distributed import Client, LocalCluster

    from .worker import noop

    with (
        LocalCluster(
            n_workers=1,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            silence_logs=40,
        ) as cluster,
        Client(cluster) as client,
    ):
        client.submit(noop, -1, pure=False).result()  # warm
        t0 = time.perf_counter()
        futs = [client.submit(noop, i, pure=False) for i in range(n)]
        client.gather(futs)
        dask_s = (time.perf_counter() - t0) / n
    with ProcessPoolExecutor(max_workers=1) as ex:
        ex.submit(_empty, -1).result()
        t0 = time.perf_counter()
        futs2 = [ex.submit(_empty, i) for i in range(n)]
        for f in futs2:
            f.result()
        pool_s = (time.perf_counter() - t0) / n
    return dask_s, pool_s


def _task(scene: str, overrides: dict[str, Any], estimators: tuple[str, ...]) -> dict[str, Any]:
    from .spec import apply_override, code_version

    p = _scenes_dir() / scene
    data = tomllib.loads(p.read_text())
    for k, v in overrides.items():
        apply_override(data, k, v)
    return {
        "cell_id": "bench",
        "scene_path": str(p),
        "scene": data,
        "run": {"estimators": list(estimators), "mode": "anchored", "vision": True, "fused": True},
        "code_version": code_version(),
    }


def bench_study(*, quick: bool = False) -> list[dict[str, Any]]:
    from ..pipeline import run_episode
    from ..scene import scene_from_dict
    from ..sim import simulate
    from .worker import run_cell

    rows: list[dict[str, Any]] = []
    n = 100 if quick else 400
    dask_s, pool_s = _scheduler_overhead(n)
    rows.append(
        {
            "name": f"Dask task round trip, empty task ({n} tasks, 1 worker process)",
            "value": dask_s * 1e3,
            "unit": "ms/task",
            "baseline_name": "ProcessPoolExecutor",
            "baseline_value": pool_s * 1e3,
            "note": "the scheduler's cost per study cell: negligible beside a cell of seconds",
        }
    )
    est = ("paper", "rigid", "robust")
    task = _task("noise_sweep.toml", {"motion.duration": 5.0, "noise.percent": 5.0}, est)
    run_cell(task)  # warm the worker caches (this process)
    reps = 2 if quick else 5
    t_cell = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run_cell(task)
        t_cell.append(time.perf_counter() - t0)
    t_direct = []
    for _ in range(reps):
        t0 = time.perf_counter()
        scene = scene_from_dict(task["scene"], path=task["scene_path"])
        run_episode(simulate(scene), estimators=est, prefetch_frames=False)
        t_direct.append(time.perf_counter() - t0)
    rows.append(
        {
            "name": "study cell, Fig. 3 scene (5 s at 20 Hz, 3 estimators), median",
            "value": sorted(t_cell)[reps // 2],
            "unit": "s",
            "baseline_name": "simulate + run_episode",
            "baseline_value": sorted(t_direct)[reps // 2],
        }
    )
    short = {
        "motion.angles_deg": [20.0],
        "motion.start_pause": 0.2,
        "motion.move_time": 0.6,
        "motion.pause": 0.3,
    }
    task = _task("cylinder_rotate.toml", short, est)
    run_cell(task)
    res = run_cell(task)
    tm = res["timing"]
    rows.append(
        {
            "name": "study cell, Fig. 5 cylinder shortened to 1.1 s (34 frames), wall",
            "value": tm["cell_wall_s"],
            "unit": "s",
            "baseline_name": "its CPU time",
            "baseline_value": tm["cell_cpu_wall_s"],
            "note": "wall/CPU > 1 when other processes share the cores",
        }
    )
    return rows
