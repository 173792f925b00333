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
    """The whole protocol: the grip is at the friction limit, so the box slips in the turns."""
    from workbench.sim import simulate

    s = load_scene(SCENES / "physics_box_lowfriction.toml")
    ep = simulate(_short("physics_box_lowfriction", s.motion.duration))
    m = ep.meta["physics"]
    assert m["slip_mm_max"] >= 2.0, m
    assert m["contact_fraction"] == {"ff": 1.0, "mf": 1.0, "rf": 1.0, "th": 1.0}  # still held
    # sink: the drop along gravity of the engine's pose, measured independently here
    g = np.array(s.physics.gravity)
    drop = (ep.Ts_palm_object_gt[-1, :3, 3] - ep.Ts_palm_object_gt[0, :3, 3]) @ (g / 9.81)
    assert drop > 2e-3
    assert m["sink_mm"] == pytest.approx(1000 * drop, abs=0.2)


def _contact_drift_mm(ep):
    """Per finger: how far the engine's contact moved over the object, end against start (object
    frame, from the engine's raw contacts and object poses)."""
    run = ep.meta["physics_run"]
    out = []
    for i in range(run.in_contact.shape[1]):
        k0, k1 = np.flatnonzero(run.in_contact[:, i])[[0, -1]]
        q = [
            run.Ts_palm_object[k, :3, :3].T @ (run.ps_palm[k, i] - run.Ts_palm_object[k, :3, 3])
            for k in (k0, k1)
        ]
        out.append(1000 * np.linalg.norm(q[1] - q[0]))
    return np.array(out)


def test_noslip_iterations_reach_the_engine_and_stop_the_creep():
    """MuJoCo's soft contacts creep inside the friction cone (noslip_iterations = 0); the noslip
    post-solver (the shipped scenes' 10) holds every contact where it touched down."""
    import mujoco

    from workbench.physics.engine import build_mjcf, simulate_physics

    s = _short("physics_cylinder", 4.0)
    assert s.physics.noslip_iterations == 10
    xml = build_mjcf(s, np.zeros((4, 3)) + [0, 0, 0.5], np.full(4, 0.01))
    assert mujoco.MjModel.from_xml_string(xml).opt.noslip_iterations == 10
    soft = simulate_physics(s, physics=s.physics.replace(noslip_iterations=0))
    hard = simulate_physics(s)
    d_soft, d_hard = _contact_drift_mm(soft), _contact_drift_mm(hard)
    assert d_soft.max() > 0.3, d_soft  # the thumb creeps down the cylinder
    assert d_hard.max() < 0.05, d_hard
    assert hard.meta["physics"]["noslip_iterations"] == 10
    assert hard.meta["physics"]["slip_mm_max"] < 0.5 * soft.meta["physics"]["slip_mm_max"]


@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
def test_slip_speed_from_constraint_rows_matches_body_velocities(cone):
    """The bulk slip speeds (MuJoCo's efc_vel tangent rows, elliptic and pyramidal cones) against
    an independent reference: the two bodies' velocities at the contact point (mj_objectVelocity),
    minus the normal part. Soft contacts (no noslip post-solver), so that they creep."""
    import mujoco

    from workbench.physics.engine import _plan, _setup, _SlipIntegrator

    imp = 10.0 if cone == "elliptic" else 1.0
    s = _short("physics_box", 1.0, cone=cone, impratio=imp, noslip_iterations=0)
    su = _setup(s, s.physics, _plan(s, s.physics))
    model, data = su.model, su.data
    for step in range(1, su.n_settle + 300):  # settle, then into the turn (the tips moving)
        data.ctrl[:] = su.ctrl[step]
        if step <= su.n_settle:
            model.opt.gravity[:] = su.g_settle[step]
        mujoco.mj_step(model, data)
    slipper = _SlipIntegrator(
        su.tip_index, su.obj_geom, len(su.fingers), 1.0, elliptic=s.physics.cone == "elliptic"
    )
    slipper.record(data)
    got, got_max = slipper.result()
    want = np.zeros(len(su.fingers))
    OBJ = mujoco.mjtObj.mjOBJ_BODY
    for ci in range(data.ncon):
        c = data.contact[ci]
        g1, g2 = int(c.geom1), int(c.geom2)
        i = int(su.tip_index[g2 if g1 == su.obj_geom else g1])
        v = []
        for b in (su.obj_body, int(su.tip_body[i])):
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(model, data, OBJ, b, vel, 0)
            v.append(vel[3:] + np.cross(vel[:3], c.pos - data.xipos[b]))
        n = c.frame[:3]
        rel = v[0] - v[1]
        want[i] += np.linalg.norm(rel - (rel @ n) * n)
    assert data.ncon == len(su.fingers)
    assert np.all(want > 1e-7)  # the turn moves the contacts: speeds to compare
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(got_max, want, rtol=1e-6, atol=1e-12)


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


@pytest.mark.parametrize(
    ("key", "value"), [("friction", -1.0), ("noslip_iterations", -1), ("noslip_iterations", 2.5)]
)
def test_bad_physics_key_names_it(key, value):
    d = _data("physics_box")
    d["physics"][key] = value
    with pytest.raises(SceneError, match=rf"x\.toml: \[physics\] {key}"):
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
@pytest.mark.parametrize(
    "name", ["physics_box", "physics_cylinder", "physics_ycb", "physics_hand_box"]
)
def test_full_scene_carried_and_tracked(name):
    from workbench.pipeline import run_episode
    from workbench.sim import simulate

    s = load_scene(SCENES / f"{name}.toml")
    ep = simulate(replace(s, camera=None, marker=None))
    a = _angles(ep)
    assert np.max(np.abs(a - s.motion.angle_deg(ep.gt_t))) < 4.0
    r = run_episode(ep, estimators=("rigid",), vision=False)
    assert r.metrics["sources"]["tactile_rigid"]["rotation_error_deg"]["max"] < 5.0


@pytest.fixture(scope="module")
def hand_episode():
    from workbench.sim import simulate

    s = _short("physics_hand_box", 4.0)
    assert s.physics.tips == "hand"
    return s, simulate(s)


def test_shipped_hand_scene_holds_and_turns_the_box(hand_episode):
    """physics_hand_box: the hand's own IK fingertip paths drive the engine; the box stays in the
    cradle with all four tips on it and turns with the plan into the first hold (+25 deg)."""
    s, ep = hand_episode
    m = ep.meta["physics"]
    assert m["contact_fraction"] == {"ff": 1.0, "mf": 1.0, "rf": 1.0, "th": 1.0}
    a = _angles(ep)
    plan = s.motion.angle_deg(ep.gt_t)
    assert plan.max() > 24.0
    assert np.max(np.abs(a - plan)) < 2.0
    assert m["slip_mm_max"] < 1.0
    assert ep.joints is not None  # the hand is drawn (its joints at the engine's tips)


def test_filters_follow_the_hand_scenes_box(hand_episode):
    """The ekf and pf on the hand scene's contacts (the cradle's light contacts carry Eq 18's
    sensing noise): their prediction carries the object by the fingertips' own frames, so the
    noise does not accumulate; against the engine's pose. (Predicted from the contact points
    themselves, they were 0.91 and 1.74 deg off over these 4 s.)"""
    from workbench.pipeline import run_episode

    _, ep = hand_episode
    r = run_episode(ep, estimators=("ekf", "pf"), vision=False, fused=False)
    err = {
        k: r.metrics["sources"][f"tactile_{k}"]["rotation_error_deg"]["max"] for k in ("ekf", "pf")
    }
    assert err["ekf"] < 0.5 and err["pf"] < 1.0, err


def test_hand_mode_episode_renders_the_hand_at_the_engine_tips():
    """tips = "hand": the kinematic scene's fingertip paths drive the engine and the hand's joints
    are re-solved to the engine's tips; the renderer draws a frame from them."""
    from workbench.physics.engine import simulate_physics
    from workbench.render import RenderedFrameSource

    d = _data("physics_box")
    k = _data("../scenes/box_rotate")  # the kinematic Fig. 5 box: a grasp the hand reaches
    for key in ("initial", "contacts", "hand", "marker", "camera"):
        d[key] = k[key]
    d["physics"].update(tips="hand", gravity=[0.0, 0.0, 0.0], grip_force=0.2, settle=0.1)
    d["motion"]["duration"] = 0.3
    s = scene_from_dict(d, path=SCENES / "hand_mode.toml")
    ep = simulate_physics(s, check_contact=False)
    assert ep.joints is not None and ep.hand_urdf is not None
    hand = ep.meta["hand"]
    run = ep.meta["physics_run"]
    q = ep.joints.at(float(ep.joints.t[0]))
    for i, f in enumerate(s.fingers):  # the drawn fingertip sits on the engine's tip
        c = hand.fk_finger(f, q)[:3, 3]
        assert np.linalg.norm(c - run.tip_centres[0, i]) < 1e-3
    with RenderedFrameSource(ep) as src:
        img = src.get(0)
    assert img.shape == (480, 640, 3) and img.std() > 5
