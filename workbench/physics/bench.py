"""``workbench bench`` section ``physics``: MuJoCo scene speed beside same-run baselines.

- the engine on ``scenes/physics_box.toml`` (13 s of scenario; ``quick``: its first 4 s):
  simulated seconds per wall second (target: > 1, faster than real time), beside a bare
  ``mj_step`` loop of the same model for the same number of steps (the Python cost of contacts,
  slip and the sensor chain is the difference);
- ``workbench run`` on it (simulate + render the camera + every estimator + vision + fused +
  outputs): wall time beside the scenario time (target: ratio < 1.0).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

_SCENE = Path(__file__).resolve().parents[2] / "scenes" / "physics_box.toml"


def bench_physics(*, quick: bool = False) -> list[dict[str, Any]]:
    import mujoco
    import numpy as np

    from ..pipeline import run_episode, write_outputs
    from ..scene import load_scene
    from .engine import build_mjcf, simulate_physics

    scene = load_scene(_SCENE)
    if quick:
        scene = replace(scene, motion=replace(scene.motion, duration=4.0))
    T = scene.motion.duration + scene.physics.settle
    ep = simulate_physics(replace(scene, camera=None, marker=None))
    m = ep.meta["physics"]
    # bare mj_step loop of the same model, the same number of steps
    hand = scene.hand.load()
    radii = np.array([float(hand.tips[f].radii[0]) for f in scene.fingers])
    cs = np.array(
        [
            scene.T_palm_object[:3, :3] @ (c.p_object + r * c.n_object) + scene.T_palm_object[:3, 3]
            for c, r in zip(scene.contacts.values(), radii, strict=True)
        ]
    )
    model = mujoco.MjModel.from_xml_string(build_mjcf(scene, cs, radii))
    data = mujoco.MjData(model)
    t0 = time.perf_counter()
    for _ in range(int(m["steps"])):
        mujoco.mj_step(model, data)
    bare = time.perf_counter() - t0
    rows: list[dict[str, Any]] = [
        {
            "name": f"physics engine, {scene.name} ({T:.1f} s simulated)",
            "value": T / m["wall_engine_s"],
            "unit": "sim s / wall s",
            "baseline_name": "bare mj_step loop",
            "baseline_value": T / bare,
            "target": "> 1 (faster than real time)",
        },
        {
            "name": f"physics simulate total (plan + engine + sensor chain), {scene.name}",
            "value": T / m["wall_total_s"],
            "unit": "sim s / wall s",
            "target": "> 1",
        },
    ]
    t0 = time.perf_counter()
    ep = simulate_physics(scene)
    res = run_episode(ep, estimators=("paper", "rigid", "robust"))
    with tempfile.TemporaryDirectory() as d:
        write_outputs(res, d)
    wall = time.perf_counter() - t0
    rows.append(
        {
            "name": f"workbench run {scene.name} (render + vision + 3 estimators + fused)",
            "value": wall,
            "unit": "s wall",
            "baseline_name": "scenario time",
            "baseline_value": scene.motion.duration,
            "target": "ratio < 1.0",
        }
    )
    return rows
