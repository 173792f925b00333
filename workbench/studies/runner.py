"""Run a study on Dask distributed and write its outputs, resumably.

:func:`run_study` submits one task per cell that ``DIR/cells/`` does not hold yet to a Dask
cluster (a ``LocalCluster`` of N single-threaded worker processes, or an existing cluster by
its scheduler address), and as cells finish writes:

- ``DIR/cells/<cell>.json``: the cell's axis values, its whole metrics.json and timings
  (written atomically: a killed run leaves whole files or none; this is the cache);
- ``DIR/results.csv``: one row per cell, appended as cells finish and rewritten in the spec's
  cell order at the end: ``cell, grid, scene, replicate, seed``, the axis values, the metric
  columns, ``status`` and the timings (every measured time in a column ending ``_wall_s``, so
  two runs compare equal on every other column);
- ``DIR/study.json``: ``cells_total``, ``cells_computed`` (this invocation), ``cells_cached``,
  ``cells_failed`` and the run's timings;
- ``DIR/summary.png``: :func:`workbench.studies.summary.plot_summary`.

Numbers are written with Python's shortest round-trip repr, so equal floats are equal text.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import StudyError
from .spec import Cell, StudySpec, expand_metric

__all__ = ["StudyResult", "cell_sources", "connect", "result_columns", "run_study"]

TIMING_COLUMNS = (
    "load_wall_s",
    "simulate_wall_s",
    "estimate_wall_s",
    "cell_wall_s",
    "cell_cpu_wall_s",
)


def is_timing(name: str) -> bool:
    """A metrics.json key that holds a measured time or rate (``latency_ms_mean``,
    ``wall_time_s``, the physics table's ``wall_engine_s``, ``sim_seconds_per_wall_second``):
    its column gets a ``_wall_s`` suffix, and it is left out of a table written whole."""
    return "wall" in name or "latency" in name


@dataclass(frozen=True)
class StudyResult:
    out: Path
    cells_total: int
    cells_computed: int
    cells_cached: int
    cells_failed: int
    wall_s: float
    failures: list[dict[str, str]] = field(default_factory=list)


def cell_sources(cell: Cell) -> list[str]:
    """The sources a cell's metrics.json has (when its scene allows): ``tactile_<e>`` per
    estimator, then ``vision`` and ``fused`` when the run asks for them."""
    out = [f"tactile_{e}" for e in cell.run["estimators"]]
    has_camera = "camera" in cell.scene_data and "marker" in cell.scene_data
    if cell.run.get("vision", True) and has_camera:
        out.append("vision")
        if cell.run.get("fused", True):
            out.append("fused")
    return out


def _metric_column(path: str) -> str:
    leaf = path.rsplit(".", 1)[-1]
    return f"{path}_wall_s" if is_timing(leaf) and not leaf.endswith("_wall_s") else path


def _untimed(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _untimed(v) for k, v in d.items() if not is_timing(str(k))}
    return d


def metric_paths(spec: StudySpec) -> list[str]:
    """Every concrete metric path of the study (templates expanded over the cells' sources)."""
    out: dict[str, None] = {}
    for m in spec.metrics:
        for c in spec.cells:
            for p in expand_metric(m, cell_sources(c)):
                out[p] = None
    return list(out)


def result_columns(spec: StudySpec) -> list[str]:
    cols = ["cell", "grid", "scene", "replicate", "seed", *spec.axis_keys]
    cols += [_metric_column(p) for p in metric_paths(spec)]
    return [*cols, "status", *TIMING_COLUMNS]


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int | str):
        return str(v)
    if isinstance(v, tuple):
        v = list(v)
    return json.dumps(v, sort_keys=True)


def _lookup(metrics: dict[str, Any], path: str) -> Any:
    d: Any = metrics
    for part in path.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d if not isinstance(d, dict) else json.dumps(_untimed(d), sort_keys=True)


def _row(
    spec: StudySpec, paths: list[str], cell: Cell, record: dict[str, Any] | None, status: str
) -> list[str]:
    vals: list[Any] = [cell.cell_id, cell.grid, cell.scene_file, cell.replicate, cell.seed]
    vals += [cell.axis_values.get(k) for k in spec.axis_keys]
    metrics = record["metrics"] if record else {}
    vals += [_lookup(metrics, p) if record else None for p in paths]
    timing = record.get("timing", {}) if record else {}
    vals += [status, *(timing.get(k) for k in TIMING_COLUMNS)]
    return [_fmt(v) for v in vals]


# ----------------------------------------------------------------------------- cache


def _cell_file(out: Path, cell: Cell) -> Path:
    return out / "cells" / f"{cell.cell_id}.json"


def _load_cached(out: Path, cell: Cell) -> dict[str, Any] | None:
    p = _cell_file(out, cell)
    if not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # a torn file cannot happen (atomic writes), but never trust one
    if not isinstance(rec, dict) or rec.get("key") != cell.key or "metrics" not in rec:
        return None
    return rec


def _store(out: Path, cell: Cell, result: dict[str, Any]) -> dict[str, Any]:
    rec = {
        "cell": cell.cell_id,
        "key": cell.key,
        "index": cell.index,
        "scene": cell.scene_file,
        "replicate": cell.replicate,
        "seed": cell.seed,
        "axes": {k: list(v) if isinstance(v, tuple) else v for k, v in cell.axis_values.items()},
        "run": {**cell.run, "estimators": list(cell.run["estimators"])},
        "metrics": result["metrics"],
        "timing": result["timing"],
        "worker": result.get("worker", {}),
    }
    p = _cell_file(out, cell)
    tmp = p.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(rec, f, indent=1, allow_nan=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, p)
    return rec


# ----------------------------------------------------------------------------- cluster


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def connect(
    *, workers: int | None = None, scheduler: str | None = None, timeout_s: float = 10.0
) -> tuple[Any, Any, str]:
    """A Dask client: to ``scheduler`` (``tcp://host:port``) or to a new LocalCluster of
    ``workers`` single-threaded processes on 127.0.0.1. Returns (client, cluster or None,
    description). Raises StudyError when the scheduler cannot be reached in ``timeout_s``."""
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        addr = scheduler if "://" in scheduler else f"tcp://{scheduler}"
        try:
            client = Client(addr, timeout=timeout_s)
        except (OSError, TimeoutError) as e:
            raise StudyError(
                f"could not reach the Dask scheduler at {addr} within {timeout_s:g} s "
                f"(expected a running `dask scheduler`): {type(e).__name__}: {e}"
            ) from None
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError:
            client.close()
            raise StudyError(
                f"the Dask scheduler at {addr} has no workers after {timeout_s:g} s "
                f"(expected `dask worker {addr} --nthreads 1` somewhere)"
            ) from None
        n = len(client.scheduler_info().get("workers", {}))
        return client, None, f"scheduler {addr} ({n} workers at start)"
    n = default_workers() if workers is None else workers
    if n < 1:
        raise StudyError(f"--workers: expected a number of worker processes >= 1, got {n}")
    cluster = LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        silence_logs=40,
    )
    client = Client(cluster)
    return client, cluster, f"LocalCluster ({n} worker processes x 1 thread)"


# ----------------------------------------------------------------------------- run


def run_study(
    spec: StudySpec,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    progress: bool = True,
    plot: bool = True,
    connect_timeout_s: float = 10.0,
    on_cell: Callable[[Cell, dict[str, Any]], None] | None = None,
) -> StudyResult:
    """Run every cell of ``spec`` not yet in ``out`` (see the module docstring).

    ``client``: an existing dask Client (tests, notebooks) instead of ``workers``/``scheduler``.
    ``on_cell(cell, record)`` is called in this process as each cell finishes."""
    from tqdm import tqdm

    from .worker import run_cell

    out = Path(out)
    t_start = time.perf_counter()
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    cached: dict[str, dict[str, Any]] = {}
    if (out / "cells").is_dir():
        for c in spec.cells:
            rec = _load_cached(out, c)
            if rec is not None:
                cached[c.cell_id] = rec
    pending = [c for c in spec.cells if c.cell_id not in cached]

    own_client = None
    cluster = None
    where = "no cells to compute"
    if pending:
        if client is None:
            own_client, cluster, where = connect(
                workers=workers, scheduler=scheduler, timeout_s=connect_timeout_s
            )
            client = own_client
        else:
            where = "given client"
    (out / "cells").mkdir(parents=True, exist_ok=True)
    paths = metric_paths(spec)
    columns = result_columns(spec)
    records: dict[str, dict[str, Any]] = dict(cached)
    failures: list[dict[str, str]] = []
    csv_path = out / "results.csv"
    by_id = {c.cell_id: c for c in spec.cells}
    try:
        with open(csv_path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(columns)
            for c in spec.cells:
                if c.cell_id in cached:
                    w.writerow(_row(spec, paths, c, cached[c.cell_id], "ok"))
            f.flush()
            if pending:
                from dask.distributed import as_completed

                # longest first (a shorter makespan on N workers; no result depends on it)
                pending.sort(key=lambda c: (-c.cost, c.index))
                tasks = [c.task(spec.code_version) for c in pending]
                futures = [
                    client.submit(
                        run_cell, t, key=f"cell-{c.cell_id}", priority=len(pending) - i, pure=False
                    )
                    for i, (c, t) in enumerate(zip(pending, tasks, strict=True))
                ]
                bar = tqdm(
                    total=len(spec.cells),
                    initial=len(cached),
                    desc=f"study {spec.name}",
                    unit="cell",
                    disable=not progress,
                    file=sys.stderr,
                    dynamic_ncols=True,
                )
                try:
                    for fut in as_completed(futures):
                        cid = str(fut.key)[len("cell-") :]
                        cell = by_id[cid]
                        if fut.status == "error":
                            err = fut.exception()
                            msg = f"{type(err).__name__}: {err}".replace("\n", " ")
                            failures.append({"cell": cid, "scene": cell.scene_file, "error": msg})
                            w.writerow(_row(spec, paths, cell, None, f"failed: {msg}"))
                            if isinstance(err, StudyError):
                                raise err
                        else:
                            rec = _store(out, cell, fut.result())
                            records[cid] = rec
                            w.writerow(_row(spec, paths, cell, rec, "ok"))
                            if on_cell is not None:
                                on_cell(cell, rec)
                        f.flush()
                        fut.release()
                        bar.update(1)
                finally:
                    bar.close()
    finally:
        if own_client is not None:
            own_client.close()
        if cluster is not None:
            cluster.close()

    # the final table, in the spec's cell order
    failed = {x["cell"]: x for x in failures}
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for c in spec.cells:
            if c.cell_id in records:
                w.writerow(_row(spec, paths, c, records[c.cell_id], "ok"))
            elif c.cell_id in failed:
                w.writerow(_row(spec, paths, c, None, f"failed: {failed[c.cell_id]['error']}"))
    wall = time.perf_counter() - t_start
    computed = [records[c.cell_id] for c in pending if c.cell_id in records]
    cell_walls = [r["timing"]["cell_wall_s"] for r in computed]
    cpus = [r["timing"]["cell_cpu_wall_s"] for r in computed]
    info = {
        "name": spec.name,
        "spec": str(spec.path) if spec.path is not None else None,
        "code_version": spec.code_version,
        "cells_total": len(spec.cells),
        "cells_computed": len(computed),
        "cells_cached": len(cached),
        "cells_failed": len(failures),
        "failures": failures,
        "cluster": where,
        "started": started,
        "wall_s": wall,
        "cell_wall_s_sum": sum(cell_walls),
        "cell_wall_s_mean": sum(cell_walls) / len(cell_walls) if cell_walls else None,
        "cell_cpu_s_sum": sum(cpus),
        "workers_used": sorted(
            {f"{r['worker'].get('host')}:{r['worker'].get('pid')}" for r in computed}
        ),
        "columns": columns,
    }
    (out / "study.json").write_text(json.dumps(info, indent=2) + "\n")
    if plot:
        from .summary import plot_summary

        plot_summary(spec, out / "results.csv", out / "summary.png")
    return StudyResult(
        out=out,
        cells_total=len(spec.cells),
        cells_computed=len(computed),
        cells_cached=len(cached),
        cells_failed=len(failures),
        wall_s=wall,
        failures=failures,
    )
