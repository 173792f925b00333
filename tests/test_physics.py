"""MuJoCo physics scenes: ground truth from the engine, contacts on the object, friction carries,
low friction slips, sink, bad input, foreign sessions. Each episode here is short (2-3 s)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import SceneError
from workbench.scene import load_scene, scene_from_dict

pytest.importorskip("mujoco")

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


def _short(name: str, duration: float = 2.6, **physics):
    s = load_scene(SCENES / f"{name}.toml")
    motion = replace(s.motion, duration=duration, camera_rate=s.motion.camera_rate)
    ph = replace(s.physics, **physics) if physics else s.physics
    return replace(s, motion=motion, physics=ph, camera=None, marker=None)


def _angles(ep):
    from workbench.pipeline import angle_about_axis_deg

    return angle_about_axis_deg(
        ep.Ts_palm_object_gt, ep.T_palm_object_initial, ep.manipulation_axis_object
    )


@pytest.fixture(scope="module")
def box_episode():
    from workbench.sim import simulate

    return simulate(_short("physics_box"))


def test_engine_pose_is_ground_truth_and_contacts_lie_on_the_object(box_episode):
    """Contacts (true, from the engine, through the sensor chain) lie on the box at the engine's
    pose: distance to the box mesh by trimesh, an independent closest-point code."""
    import trimesh

    ep = box_episode
    run = ep.meta["physics_run"]
    assert np.allclose(run.Ts_palm_object, [ep.ground_truth_at(t) for t in run.t], atol=1e-12)
    mesh = trimesh.creation.box(extents=ep.surface.extents)
    d_all = []
    for k in range(0, len(run.t), 10):
        T = run.Ts_palm_object[k]
        ok = run.in_contact[k]
        ps_obj = (run.ps_palm[k, ok] - T[:3, 3]) @ T[:3, :3]
        _, d, _ = trimesh.proximity.closest_point(mesh, ps_obj)
        d_all.append(d)
    d_all = np.concatenate(d_all)
    assert len(d_all) > 50
    # soft contacts: the tip sinks a fraction of a millimetre into the box
    assert d_all.max() < 0.6e-3, d_all.max()
    # the measured (noisy sensor chain) contacts stay within a millimetre of the surface too
    s = ep.tactile[-1]
    T = ep.ground_truth_at(s.t)
    _, d, _ = trimesh.proximity.closest_point(mesh, (s.ps_palm - T[:3, 3]) @ T[:3, :3])
    assert d.max() < 1e-3
    # every optional contact column is filled, with unit normals and compressive forces
    assert s.ps_sensor is not None and s.Rs_palm_sensor is not None
    assert s.normals_palm is not None and s.forces_palm is not None
    assert np.allclose(np.linalg.norm(s.normals_palm, axis=1), 1.0, atol=1e-6)
    assert np.all(np.einsum("ij,ij->i", s.forces_palm, s.normals_palm) < 0)  # tip pushes in


def test_friction_one_carries_the_box_through_the_turn(box_episode):
    ep = box_episode
    a = _angles(ep)
    plan = load_scene(SCENES / "physics_box.toml").motion.angle_deg(ep.gt_t)
    assert plan.max() > 24.0  # the turn to +25 deg is inside the short run
    assert np.max(np.abs(a - plan)) < 3.0
    m = ep.meta["physics"]
    assert m["contact_fraction"] == {"ff": 1.0, "mf": 1.0, "rf": 1.0, "th": 1.0}
    assert m["slip_mm_max"] < 2.0


def test_low_friction_slips_and_sinks():
    from workbench.sim import simulate

    ep = simulate(_short("physics_box_lowfriction", 2.6))
    m = ep.meta["physics"]
    assert m["slip_mm_max"] >= 2.0, m
    # sink: the drop along gravity of the engine's pose, measured independently here
    g = np.array(load_scene(SCENES / "physics_box_lowfriction.toml").physics.gravity)
    drop = (ep.Ts_palm_object_gt[-1, :3, 3] - ep.Ts_palm_object_gt[0, :3, 3]) @ (g / 9.81)
    assert drop > 1e-3
    assert m["sink_mm"] == pytest.approx(1000 * drop, abs=0.2)


def test_run_episode_copies_physics_into_metrics(box_episode):
    from workbench.pipeline import run_episode

    r = run_episode(box_episode, estimators=("rigid",), vision=False)
    assert r.metrics["physics"]["slip_mm_max"] == box_episode.meta["physics"]["slip_mm_max"]
    err = r.metrics["sources"]["tactile_rigid"]["rotation_error_deg"]["max"]
    assert err < 5.0


# --------------------------------------------------------------------------- bad input


def _data(name: str) -> dict:
    import tomllib

    return tomllib.loads((SCENES / f"{name}.toml").read_text())


def test_unknown_engine_names_file_and_key():
    d = _data("physics_box")
    d["engine"] = "bullet"
    with pytest.raises(SceneError, match=r"x\.toml: engine: expected one of"):
        scene_from_dict(d, path=SCENES / "x.toml")


def test_physics_table_needs_the_mujoco_engine():
    d = _data("physics_box")
    del d["engine"]
    with pytest.raises(SceneError, match=r"x\.toml: physics: expected engine"):
        scene_from_dict(d, path=SCENES / "x.toml")


def test_bad_physics_key_names_it():
    d = _data("physics_box")
    d["physics"]["friction"] = -1.0
    with pytest.raises(SceneError, match=r"x\.toml: \[physics\] friction"):
        scene_from_dict(d, path=SCENES / "x.toml")


@pytest.mark.parametrize(("standoff", "what"), [(0.01, "cannot reach"), (-0.008, "start inside")])
def test_tips_that_cannot_reach_or_start_inside_raise(standoff, what):
    from workbench.sim import simulate

    s = _short("physics_box", 0.1, standoff=standoff, settle=0.2)
    with pytest.raises(SceneError, match=rf"physics_box\.toml: \[physics\] standoff.*{what}"):
        simulate(s)


def test_unreachable_hand_contact_names_the_finger(tmp_path):
    from workbench.sim import simulate

    d = _data("physics_box")
    d["physics"]["tips"] = "hand"
    d["hand"]["urdf"] = str(SCENES / "hands" / "shadow_like.urdf")
    d["marker"]["file"] = str(ROOT / "markers" / "markers.toml")
    d["motion"]["duration"] = 0.2
    d["initial"]["position"] = [0.011, -0.3, 0.11]  # 30 cm from the palm: out of reach
    s = scene_from_dict(d, path=tmp_path / "far.toml")
    with pytest.raises(SceneError, match=r"far\.toml: \[contacts\.\w+\]: expected a contact"):
        simulate(s)


def test_mesh_the_engine_cannot_use(tmp_path):
    """A flat mesh (no volume): MuJoCo refuses it; one SceneError naming [object]."""
    import trimesh

    from workbench.sim import simulate

    flat = trimesh.Trimesh(
        vertices=[[-0.03, -0.03, 0], [0.03, -0.03, 0], [0.03, 0.03, 0], [-0.03, 0.03, 0]],
        faces=[[0, 1, 2], [0, 2, 3]],
    )
    flat.export(tmp_path / "flat.stl")
    d = _data("physics_box")
    d["object"] = {"mesh": "flat.stl"}
    d["hand"]["urdf"] = str(SCENES / "hands" / "shadow_like.urdf")
    del d["marker"], d["camera"]
    d["contacts"] = {
        "model": "fixed",
        "ff": {"point": [0.0, 0.0, 0.0]},
        "mf": {"point": [0.01, 0.0, 0.0]},
        "th": {"point": [-0.01, 0.0, 0.0]},
    }
    d["motion"]["duration"] = 0.1
    try:
        s = scene_from_dict(d, path=tmp_path / "flat.toml")
    except SceneError as e:  # the object model itself already refuses it: also one clear error
        assert "flat.toml" in str(e) and "[object]" in str(e)
        return
    with pytest.raises(SceneError, match=r"flat\.toml: \[object\]"):
        simulate(s)


# --------------------------------------------------------------------------- foreign sessions


def test_foreign_session_script_writes_a_session_the_reader_loads(tmp_path):
    from workbench.session import read_session

    out = tmp_path / "foreign"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "foreign_sessions.py"), "--out", str(out),
         "--objects", "box", "--small"],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    ep = read_session(out / "box")
    assert len(ep.tactile) > 20 and ep.gt_t is not None
    s = ep.tactile[len(ep.tactile) // 2]
    assert s.ps_sensor is not None and s.Rs_palm_sensor is not None
    assert s.normals_palm is not None and s.forces_palm is not None
    # the recorded contacts lie on the box at the recorded ground truth (no workbench code
    # made them: the script has its own model)
    T = ep.ground_truth_at(s.t)
    q, _ = ep.surface.closest_points((s.ps_palm - T[:3, 3]) @ T[:3, :3])
    d = np.linalg.norm(q - (s.ps_palm - T[:3, 3]) @ T[:3, :3], axis=1)
    assert d.max() < 1e-3


# --------------------------------------------------------------------------- the slip study


def test_sweep_kind_physics_is_parsed_and_dispatched():
    from workbench.commands.sweep import KINDS

    s = load_scene(SCENES / "physics_sweep.toml")
    assert s.sweep.kind == "physics" and "physics" in KINDS
    assert min(s.sweep.friction) <= 0.2 and max(s.sweep.friction) >= 1.2
    assert s.sweep.estimators == ("paper", "rigid", "robust")
    assert type(load_scene(SCENES / "noise_sweep.toml").sweep).__name__ == "SweepSpec"
    d = _data("physics_sweep")
    d["sweep"]["friction"] = [1.0, 0.5]
    with pytest.raises(SceneError, match=r"\[sweep\] friction"):
        scene_from_dict(d, path=SCENES / "x.toml")
    d["sweep"]["kind"] = "nope"
    with pytest.raises(SceneError, match=r"\[sweep\] kind"):
        scene_from_dict(d, path=SCENES / "x.toml")


def test_physics_sweep_rows_per_estimator_and_cell(tmp_path):
    from workbench.physics.sweep import PhysicsSweepSpec, run_physics_sweep, write_csv

    s = load_scene(SCENES / "physics_sweep.toml")
    spec = PhysicsSweepSpec(friction=(0.3, 1.0), grip_force=(3.0,), estimators=("rigid",),
                            duration=0.6)  # fmt: skip
    rows, _ = run_physics_sweep(s, spec)
    assert [(r["estimator"], r["friction"]) for r in rows] == [("rigid", 0.3), ("rigid", 1.0)]
    assert all(r["rot_err_max_deg"] is not None and r["rot_err_max_deg"] < 5 for r in rows)
    write_csv(rows, tmp_path / "x.csv")
    assert (tmp_path / "x.csv").read_text().splitlines()[0].startswith("estimator,friction")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["physics_box", "physics_cylinder", "physics_ycb"])
def test_full_scene_carried_and_tracked(name):
    from workbench.pipeline import run_episode
    from workbench.sim import simulate

    s = load_scene(SCENES / f"{name}.toml")
    ep = simulate(replace(s, camera=None, marker=None))
    a = _angles(ep)
    assert np.max(np.abs(a - s.motion.angle_deg(ep.gt_t))) < 4.0
    r = run_episode(ep, estimators=("rigid",), vision=False)
    assert r.metrics["sources"]["tactile_rigid"]["rotation_error_deg"]["max"] < 5.0
