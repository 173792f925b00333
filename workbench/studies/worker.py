"""What runs inside a Dask worker: one study cell, one episode.

:func:`run_cell` validates the cell's resolved scene, simulates it, runs the estimators (and
vision and fusion when asked) with :func:`workbench.pipeline.run_episode` and returns the whole
metrics.json of the episode with its timings. Heavy set-up lives once per worker process, not
per task: the hand (URDF parse and link meshes, ``workbench.scene._load_hand``'s cache), the
offscreen renderer (``workbench.render.offscreen``'s pool, one GL context per image size) and
the object meshes (:func:`_cached_surface_from_spec` below) survive from one cell to the next.

A cell uses one core: the frame prefetch thread of run_episode is off, and OpenCV, BLAS and
Mesa's llvmpipe are held to one thread (set before they start), so N workers use N cores and a
cell's CPU time does not depend on how many run beside it.
"""

from __future__ import annotations

import os
import time
from typing import Any

__all__ = ["run_cell", "worker_info"]

_STATE: dict[str, Any] = {}


def _init_process() -> None:
    """Once per worker process: one thread per library, the per-process caches."""
    if _STATE.get("ready"):
        return
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass
    _install_mesh_cache()
    _STATE["ready"] = True
    _STATE["cells"] = 0
    _STATE["started"] = time.time()


def _install_mesh_cache() -> None:
    """Memoize mesh surfaces per process (a YCB scan is parsed once per worker, not per cell).

    Keyed by the mesh file's path, size and mtime and the rest of the [object] table; Surface
    values are frozen, so sharing them between episodes changes no result."""
    import functools
    import json

    from .. import scene as scene_mod
    from ..tactile import surfaces

    original = surfaces.surface_from_spec
    if getattr(original, "_study_cached", False):
        return

    @functools.lru_cache(maxsize=32)
    def cached(key: str, base: str, where: str, stat: tuple[int, int]) -> Any:
        from pathlib import Path

        return original(json.loads(key), base_dir=Path(base), where=where)

    def surface_from_spec(spec: Any, *, base_dir: Any = None, where: str = "") -> Any:
        mesh = spec.get("mesh") if isinstance(spec, dict) else None
        if not isinstance(mesh, str):
            return original(spec, base_dir=base_dir, where=where)
        try:
            st = os.stat(mesh)
            key = json.dumps(spec, sort_keys=True)
        except (OSError, TypeError):
            return original(spec, base_dir=base_dir, where=where)
        return cached(key, str(base_dir), where, (st.st_size, st.st_mtime_ns))

    surface_from_spec._study_cached = True  # type: ignore[attr-defined]
    surfaces.surface_from_spec = surface_from_spec  # type: ignore[assignment]
    # scene.py imports it inside _object, from the module: the patched attribute is found there.
    _ = scene_mod


def worker_info() -> dict[str, Any]:
    """Host, pid, code version and cells run so far in this process."""
    import socket

    from .spec import code_version

    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "code_version": code_version(),
        "cells_run": _STATE.get("cells", 0),
    }


def _simulate(scene: Any) -> Any:
    from ..sim import simulate

    return simulate(scene)


def run_cell(task: dict[str, Any]) -> dict[str, Any]:
    """Run one cell (``Cell.task()``): returns ``{"cell_id", "metrics", "timing", "worker"}``.

    ``metrics`` is the episode's metrics.json (JSON-safe), ``timing`` the wall and CPU seconds
    of its phases (``load_wall_s``, ``simulate_wall_s``, ``estimate_wall_s``, ``cell_wall_s``,
    ``cell_cpu_wall_s``: CPU seconds of this process, named like the other timings because it
    too is measured, not reproducible)."""
    import json

    from ..pipeline import _clean, _json_default, run_episode
    from ..scene import scene_from_dict
    from .spec import code_version

    _init_process()
    c0 = time.process_time()
    t0 = time.perf_counter()
    mine = code_version()
    if task.get("code_version") not in (None, mine):
        from ..errors import StudyError

        raise StudyError(
            f"worker {os.getpid()} runs workbench code {mine}, the study expects "
            f"{task['code_version']}: install the same version on every worker"
        )
    scene = scene_from_dict(task["scene"], path=task["scene_path"])
    t1 = time.perf_counter()
    episode = _simulate(scene)
    t2 = time.perf_counter()
    run = task["run"]
    result = run_episode(
        episode,
        estimators=tuple(run["estimators"]),
        mode=run.get("mode", "anchored"),
        vision=bool(run.get("vision", True)),
        fused=bool(run.get("fused", True)),
        prefetch_frames=False,
    )
    t3 = time.perf_counter()
    metrics = json.loads(
        json.dumps(_clean(dict(result.metrics)), default=_json_default, allow_nan=False)
    )
    # measured, not reproducible: out of the metrics, into the timings
    run_notes = metrics.get("run", {})
    run_notes.pop("wall_time_s", None)
    _STATE["cells"] = _STATE.get("cells", 0) + 1
    timing = {
        "load_wall_s": t1 - t0,
        "simulate_wall_s": t2 - t1,
        "estimate_wall_s": t3 - t2,
        "cell_wall_s": time.perf_counter() - t0,
        "cell_cpu_wall_s": time.process_time() - c0,
    }
    return {
        "cell_id": task["cell_id"],
        "metrics": metrics,
        "timing": timing,
        "worker": worker_info(),
    }


def noop(x: int) -> int:
    """An empty task: what the scheduler costs per task (see ``bench_study``)."""
    return x
