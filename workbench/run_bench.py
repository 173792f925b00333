"""Speed of ``workbench run`` as a user types it: the whole command, and where its time goes.

For each of the paper's Fig. 5 scenes (``scenes/cylinder_rotate.toml``, ``box_rotate.toml``;
``quick``: the cylinder alone):

- ``workbench run SCENE --out DIR --quiet`` in a fresh interpreter, timed from the shell
  (start-up, scene load, simulation, rendering, vision, estimators, writing), against the
  scenario's own duration: wall / scenario time < 1.0 is faster than real time;
- the same stages in this process, each timed (wall) and set against the scenario's duration:
  the scene load, the simulation (with the camera frames rendering in a thread beside it,
  :mod:`workbench.render.ahead`, and how many were done by its end), the run
  (``run_episode``: the remaining frames rendering while the tactile estimators and vision run),
  inside it the time the pipeline waited for frames, vision's and the estimators' summed
  update latencies, and the outputs (estimates.csv, occlusion.csv, metrics.json, fig5.png).
  Start-up is the shell figure less the in-process total. Rendering's CPU time (the workers'
  summed ``process_time``) is given too: on a 2-core machine the run is faster than real time
  only when it overlaps the other stages.

On a shared machine the wall figures move with the load; the CPU figures less so.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

Row = dict[str, Any]

_SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _shell_run(scene: Path, out: Path) -> float:
    """Wall seconds of ``workbench run`` in a fresh interpreter (raises if it fails)."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "workbench.cli", "run", str(scene), "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)},
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"workbench run {scene.name} failed: {proc.stderr.strip()[-400:]}")
    return wall


def stages(scene_path: Path, out: Path) -> dict[str, float]:
    """Run ``scene_path`` as ``workbench run`` does, timing each stage (seconds)."""
    from .pipeline import run_episode, write_outputs
    from .scene import load_scene

    t: dict[str, float] = {}
    t0 = time.perf_counter()
    scene = load_scene(scene_path)
    t1 = time.perf_counter()
    t["scene load"] = t1 - t0
    from .render import offscreen
    from .render.ahead import quick_handoff, simulate_rendering

    in_process = [0.0]
    render_at = offscreen.RenderedFrameSource.render_at

    def timed(self: Any, i: int, T: Any, link_poses: Any) -> Any:  # any thread of this process
        c0 = time.thread_time()
        try:
            return render_at(self, i, T, link_poses)
        finally:
            in_process[0] += time.thread_time() - c0

    offscreen.RenderedFrameSource.render_at = timed  # type: ignore[method-assign, assignment]
    try:
        with quick_handoff():  # as workbench run: frames render beside the simulation
            episode = simulate_rendering(scene)
            t2 = time.perf_counter()
            t["simulation (frames rendering beside it)"] = t2 - t1
            done = getattr(episode.frames, "_done", None)
            if done is not None:
                t["  frames rendered by then"] = float(len(done))
            result = run_episode(episode, estimators=("paper", "rigid"))
    finally:
        offscreen.RenderedFrameSource.render_at = render_at  # type: ignore[method-assign]
    t3 = time.perf_counter()
    t["run (render + vision + estimators + fusion)"] = t3 - t2
    write_outputs(result, out)
    t4 = time.perf_counter()
    t["writing (csv, json, fig5)"] = t4 - t3
    t["in-process total"] = t4 - t0
    frames = result.episode.frames
    if frames is not None and hasattr(frames, "render_busy_s"):
        t["  waiting for frames"] = float(frames.render_busy_s)
        t["  rendering, workers' CPU"] = float(frames.render_cpu_s)
    elif np.isfinite(cpu := float(getattr(frames, "render_cpu_s", np.nan))):
        t["  rendering, the render process's CPU"] = cpu
    else:
        t["  rendering in this process's threads, CPU"] = in_process[0]
    lat = {
        name: float(np.nansum(tr.latency_s))
        for name, tr in result.tracks.items()
        if tr.latency_s is not None
    }
    t["  vision updates"] = lat.get("vision", 0.0)
    t["  tactile estimator updates"] = sum(v for k, v in lat.items() if k.startswith("tactile_"))
    t["scenario"] = float(episode.duration)
    return t


def bench_run(*, quick: bool = False) -> list[Row]:
    """Rows for ``workbench bench``: see the module docstring."""
    rows: list[Row] = []
    scenes = ("cylinder_rotate",) if quick else ("cylinder_rotate", "box_rotate")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    for name in scenes:
        path = _SCENES / f"{name}.toml"
        with tempfile.TemporaryDirectory(prefix="workbench-bench-run-") as d:
            shell = _shell_run(path, Path(d) / "shell")
            st = stages(path, Path(d) / "stages")
        scen = st.pop("scenario")
        rows.append(
            {
                "name": f"{name}: workbench run, from the shell",
                "value": shell,
                "unit": "s",
                "baseline_name": "scenario",
                "baseline_value": scen,
                "target": "< 1.0x",
                "note": f"{os.cpu_count()} CPUs, load average {load:.1f} at the start",
            }
        )
        rows.append(
            {
                "name": f"{name}: start-up (shell less in-process)",
                "value": max(shell - st["in-process total"], 0.0),
                "unit": "s",
                "baseline_name": "scenario",
                "baseline_value": scen,
            }
        )
        for stage, v in st.items():
            rows.append(
                {
                    "name": f"{name}: {stage}",
                    "value": v,
                    "unit": "frames" if "frames rendered" in stage else "s",
                    "baseline_name": "scenario",
                    "baseline_value": scen,
                }
            )
    return rows


if __name__ == "__main__":  # python -m workbench.run_bench SCENE.toml: the stages alone
    with tempfile.TemporaryDirectory() as d:
        for k, v in stages(Path(sys.argv[1]), Path(d)).items():
            print(f"{k:45s} {v:7.2f}" + ("" if "frames rendered" in k else " s"))
