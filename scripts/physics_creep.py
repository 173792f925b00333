"""Creep of the engine's contacts and every tactile estimator's error, per physics scene and per
setting of the engine's contact model (``[physics]`` keys overridden per row).

    python scripts/physics_creep.py [--scenes physics_box,physics_cylinder,...]
        [--noslip 0,20] [--estimators paper,rigid,ekf,pf,slip] [--out creep.json]

Per scene and setting: the engine's ``slip_mm_max`` and ``slip_mm`` per finger (integrated
tangential speed at the contacts), the net creep of each contact over the run (where the
engine's contact is on the object at the end against at t = 0, object frame: ``drift_mm``),
``sink_mm``, and each estimator's max / mean geodesic rotation error and max translation
error, touch only (no vision), scored against the engine's pose.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from workbench.physics.engine import simulate_physics
from workbench.pipeline import compute_metrics, run_episode
from workbench.scene import load_scene

HERE = Path(__file__).resolve().parents[1]


def contact_drift_mm(ep) -> dict[str, float]:
    """Per finger: the engine's contact in the object frame, end against start [mm] (net creep
    of the contact over the object; NaN for a finger not in contact at both ends)."""
    run = ep.meta["physics_run"]
    fingers = [f for f in ep.meta["physics"]["slip_mm"]]
    out = {}
    for i, f in enumerate(fingers):
        ok = np.flatnonzero(run.in_contact[:, i])
        if len(ok) < 2:
            out[f] = float("nan")
            continue
        q = []
        for k in (ok[0], ok[-1]):
            T = run.Ts_palm_object[k]
            q.append(T[:3, :3].T @ (run.ps_palm[k, i] - T[:3, 3]))
        out[f] = float(1000 * np.linalg.norm(q[1] - q[0]))
    return out


def measure(scene_name: str, overrides: dict, estimators: list[str]) -> dict:
    scene = load_scene(HERE / "scenes" / f"{scene_name}.toml")
    ph = scene.physics.replace(**overrides)
    t0 = time.perf_counter()
    ep = simulate_physics(scene, physics=ph)
    wall_sim = time.perf_counter() - t0
    res = run_episode(ep, estimators=estimators, vision=False, fused=False)
    m = compute_metrics(res)
    phm = ep.meta["physics"]
    row = {
        "scene": scene_name,
        "overrides": overrides,
        "slip_mm_max": phm["slip_mm_max"],
        "slip_mm": phm["slip_mm"],
        "drift_mm": contact_drift_mm(ep),
        "sink_mm": phm["sink_mm"],
        "settle_sink_mm": phm["settle_sink_mm"],
        "object_turn_vs_plan_deg_max": phm["object_turn_vs_plan_deg_max"],
        "contacts_min": phm["contacts_min"],
        "wall_engine_s": phm["wall_engine_s"],
        "wall_sim_s": wall_sim,
        "estimators": {},
    }
    for name in estimators:
        s = m["sources"][f"tactile_{name}"]
        row["estimators"][name] = {
            "rot_max": s["rotation_error_deg"]["max"],
            "rot_mean": s["rotation_error_deg"]["mean"],
            "trans_max_mm": s["translation_error_mm"]["max"],
            "fraction_lost": s["fraction_lost"],
        }
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--scenes", default="physics_box,physics_box_lowfriction,physics_cylinder,physics_ycb"
    )
    ap.add_argument("--noslip", default="0,20", help="noslip_iterations values (one row each)")
    ap.add_argument("--estimators", default="paper,rigid,ekf,pf,slip")
    ap.add_argument("--extra", default="", help="more overrides as JSON, applied to every row")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    est = a.estimators.split(",")
    extra = json.loads(a.extra) if a.extra else {}
    rows = []
    for sc in a.scenes.split(","):
        for n in a.noslip.split(","):
            ov = dict(extra, noslip_iterations=int(n))
            r = measure(sc, ov, est)
            rows.append(r)
            ests = "  ".join(
                f"{k} {v['rot_max']:.2f}/{v['rot_mean']:.2f}" for k, v in r["estimators"].items()
            )
            slips = " ".join(f"{f} {v:.2f}" for f, v in r["slip_mm"].items())
            drift = " ".join(f"{f} {v:.2f}" for f, v in r["drift_mm"].items())
            print(
                f"{sc} {ov}: slip_max {r['slip_mm_max']:.2f} mm [{slips}] drift [{drift}] "
                f"sink {r['sink_mm']:.2f} mm turn-vs-plan {r['object_turn_vs_plan_deg_max']:.2f} "
                f"deg engine {r['wall_engine_s']:.1f} s | {ests}",
                flush=True,
            )
            if a.out:
                a.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
