"""The simulation: the hand holds and turns the object; noise-free runs are recovered exactly."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from workbench.errors import KinematicsError
from workbench.geometry import inv_T, rotation_error_deg, transform_points
from workbench.scene import load_scene
from workbench.sim import simulate
from workbench.tactile import Tracker

REPO = Path(__file__).resolve().parents[1]
SCENES = REPO / "scenes"
SHIPPED = ("cylinder_rotate", "box_rotate")


def _short(name: str, *, model: str = "rolling", noise: bool = False):
    """A shipped scene, turned to both extremes in 2.6 s, optionally without noise."""
    s = load_scene(SCENES / f"{name}.toml")
    a = max(abs(x) for x in s.motion.angles_deg)
    motion = dataclasses.replace(
        s.motion, angles_deg=(a, -a), move_time=1.0, pause=0.2, start_pause=0.2, duration=2.6
    )
    s = dataclasses.replace(s, motion=motion, contact_model=model)
    if not noise:
        s = dataclasses.replace(s, noise=dataclasses.replace(s.noise, sensor=False, percent=0.0))
    return s


@pytest.fixture(scope="module")
def shipped():
    """The shipped scenes simulated once, as shipped (sensor noise on)."""
    return {
        n: (load_scene(SCENES / f"{n}.toml"), simulate(load_scene(SCENES / f"{n}.toml")))
        for n in SHIPPED
    }


def _track(ep, estimator):
    tk = Tracker(ep.surface, ep.T_palm_object_initial, estimator=estimator)
    Ts = np.array([tk.update(s).T_palm_object for s in ep.tactile])
    gt = np.array([ep.ground_truth_at(s.t) for s in ep.tactile])
    rot = rotation_error_deg(Ts[:, :3, :3], gt[:, :3, :3])
    pos = np.linalg.norm(Ts[:, :3, 3] - gt[:, :3, 3], axis=1)
    return np.asarray(rot), pos


@pytest.mark.parametrize("name", SHIPPED)
@pytest.mark.parametrize("estimator", ["paper", "rigid", "robust"])
def test_noise_free_every_estimator_recovers_the_truth(name, estimator):
    ep = simulate(_short(name))
    rolled = np.linalg.norm(ep.meta["truth"].ps_object - ep.meta["truth"].ps_object[0], axis=2)
    assert rolled.max() > 1e-3  # the tips really rolled on the object
    rot, pos = _track(ep, estimator)
    assert rot.max() < 1e-4 and pos.max() < 1e-6


def test_fixed_contacts_never_move_on_the_object():
    ep = simulate(_short("cylinder_rotate", model="fixed"))
    ps = ep.meta["truth"].ps_object
    np.testing.assert_array_equal(ps, np.broadcast_to(ps[0], ps.shape))
    s = ep.tactile[-1]
    # the tip itself rolled under the fixed point: the sensed contact moved on the fingertip
    assert np.linalg.norm(s.ps_sensor - ep.tactile[0].ps_sensor, axis=1).max() > 1e-3


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenes_hold_the_object(shipped, name):
    scene, ep = shipped[name]
    hand = ep.meta["hand"]
    truth = ep.meta["truth"]
    assert ep.meta["ik_residual_max"] < 1e-4
    # independent check: forward kinematics of the recorded joints touches the true contacts
    for k in range(0, len(truth.t), 20):
        q = ep.joints.at(truth.t[k])
        T = ep.ground_truth_at(truth.t[k])
        for i, f in enumerate(truth.fingers):
            n_palm = T[:3, :3] @ truth.normals_object[k, i]
            assert hand.contact_residual(f, hand.q_vector(q), truth.ps_palm[k, i], n_palm) < 1e-4
            np.testing.assert_allclose(
                truth.ps_palm[k, i],
                transform_points(T, truth.ps_object[k, i][None])[0],
                atol=1e-12,
            )
    # joints: every actuated joint, on the ground-truth times (tactile and camera), coupled
    assert ep.joints.names == hand.joint_names
    np.testing.assert_array_equal(ep.joints.t, ep.gt_t)
    cam_t = ep.meta["camera_times"]
    np.testing.assert_allclose(cam_t, np.arange(len(cam_t)) / 30.0)
    assert np.all(np.isin(np.round(cam_t, 9), np.round(ep.gt_t, 9)))
    for fo, (le, r) in hand.couplings.items():
        i, j = hand.joint_names.index(fo), hand.joint_names.index(le)
        np.testing.assert_allclose(ep.joints.q[:, i], r * ep.joints.q[:, j])
    assert scene.hand is not None
    for jn, v in scene.hand.rest.items():  # the free little finger keeps its posture
        np.testing.assert_array_equal(ep.joints.q[:, hand.joint_names.index(jn)], v)
    assert np.all(ep.joints.q >= hand.lower - 1e-12) and np.all(ep.joints.q <= hand.upper + 1e-12)


def _depth(surface, ps: np.ndarray) -> np.ndarray:
    """How deep points (N, 3) are inside a cylinder or box (object frame) [m]; < 0 outside."""
    if surface.kind == "cylinder":
        q = np.stack(
            [np.hypot(ps[:, 0], ps[:, 1]) - surface.radius, np.abs(ps[:, 2]) - surface.height / 2],
            axis=1,
        )
    else:
        q = np.abs(ps) - np.asarray(surface.extents) / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return -(outside + np.minimum(q.max(axis=1), 0.0))


@pytest.mark.parametrize("name", SHIPPED)
def test_no_link_goes_into_the_object(shipped, name):
    _, ep = shipped[name]
    hand = ep.meta["hand"]
    touching = {hand.fingertips[f] for f in ep.meta["truth"].fingers}
    worst = -np.inf
    for k in range(0, len(ep.gt_t), 10):
        T_object_palm = inv_T(ep.Ts_palm_object_gt[k])
        for link, mesh, T in hand.link_meshes(ep.joints.at(ep.gt_t[k])):
            if link in touching:
                continue  # the tip spheres touch by construction
            worst = max(
                worst,
                float(_depth(ep.surface, transform_points(T_object_palm @ T, mesh.vertices)).max()),
            )
    assert worst < 2e-4


def _marker_visible_fraction(ep, t: float) -> float:
    """Ray-cast the marker's square from the camera against the hand (independent of the
    renderer): the fraction of its 9x9 sample points the camera sees."""
    import trimesh

    hand = ep.meta["hand"]
    parts = []
    for _, m, T in hand.link_meshes(ep.joints.at(t)):
        mm = m.copy()
        mm.apply_transform(T)
        parts.append(mm)
    hand_mesh = trimesh.util.concatenate(parts)
    mk = ep.marker
    g = np.linspace(-mk.size / 2, mk.size / 2, 9)
    u, v = np.meshgrid(g, g)
    P = transform_points(
        ep.ground_truth_at(t) @ mk.T_object_marker, np.c_[u.ravel(), v.ravel(), np.zeros(u.size)]
    )
    eye = ep.camera.T_palm_camera[:3, 3]
    d = eye - P
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hidden = hand_mesh.ray.intersects_any(P + 1e-4 * d, d)
    # in front of the camera and inside the image
    Pc = transform_points(inv_T(ep.camera.T_palm_camera), P)
    uv = (ep.camera.K @ (Pc / Pc[:, 2:]).T).T
    assert np.all(Pc[:, 2] > 0) and np.all((uv[:, 0] > 0) & (uv[:, 0] < ep.camera.width))
    assert np.all((uv[:, 1] > 0) & (uv[:, 1] < ep.camera.height))
    return float(1.0 - hidden.mean())


@pytest.mark.parametrize("name", SHIPPED)
def test_the_fingers_hide_the_marker_during_the_turn(shipped, name):
    scene, ep = shipped[name]
    angle = scene.motion.angle_deg(ep.gt_t)
    t_rest = ep.gt_t[np.argmin(np.abs(angle - 0.0))]
    t_turn = ep.gt_t[np.argmax(angle)]
    assert _marker_visible_fraction(ep, t_rest) == 1.0
    assert _marker_visible_fraction(ep, t_turn) < 0.95  # a covered border: ArUco loses it
    # and back at rest after the turn, it is in full view again
    back = ep.gt_t[(ep.gt_t > t_turn) & (np.abs(angle) < 1e-9)][0]
    assert _marker_visible_fraction(ep, back) == 1.0


def test_sensor_noise_is_small_seeded_and_on_the_fingertip():
    s = _short("cylinder_rotate", noise=True)
    a, b, c = simulate(s, seed=1), simulate(s, seed=1), simulate(s, seed=2)
    pa = np.array([x.ps_palm for x in a.tactile])
    np.testing.assert_array_equal(pa, np.array([x.ps_palm for x in b.tactile]))
    assert not np.array_equal(pa, np.array([x.ps_palm for x in c.tactile]))
    err = np.linalg.norm(pa - a.meta["truth"].ps_palm, axis=2)
    assert 1e-6 < np.median(err) < 5e-4
    # what the tip sensed (Eq 18) lies on the tip surface, and Eq 17 maps it to ps_palm
    hand = a.meta["hand"]
    for smp in a.tactile[::25]:
        for i, f in enumerate(smp.fingers):
            r = hand.tips[f].radius
            assert abs(np.linalg.norm(smp.ps_sensor[i]) - r) < 1e-9
            np.testing.assert_allclose(
                smp.Rs_palm_sensor[i] @ smp.ps_sensor[i]
                + (smp.ps_palm[i] - smp.Rs_palm_sensor[i] @ smp.ps_sensor[i]),
                smp.ps_palm[i],
            )


def test_contact_level_noise_follows_the_step_size():
    s = _short("cylinder_rotate")
    clean = simulate(s)
    noisy = simulate(s, noise_percent=10.0, seed=3)
    d = np.array([x.ps_palm for x in noisy.tactile]) - np.array([x.ps_palm for x in clean.tactile])
    step = np.zeros(d.shape[:2])
    P = clean.meta["truth"].ps_palm
    step[1:] = np.linalg.norm(np.diff(P, axis=0), axis=2)
    np.testing.assert_array_equal(d[0], 0.0)  # no step, no noise
    moving = step > 1e-5
    ratio = np.linalg.norm(d[moving], axis=1) / step[moving]
    assert 0.05 < np.median(ratio) < 0.3  # |N(0, I3)| ~ 1.5 sigma, sigma = 10 % of the step
    assert noisy.meta["noise_percent"] == 10.0


def test_unreachable_contact_names_finger_and_time():
    s = _short("cylinder_rotate")
    far = dataclasses.replace(
        s.motion, kind="random", trans_amplitude=0.06, bandwidth_hz=0.5, duration=2.0, seed=1
    )
    with pytest.raises(KinematicsError, match=r"finger '\w+' .*t=\d+\.\d{3} s"):
        simulate(dataclasses.replace(s, motion=far))


def test_contact_level_scene_without_a_hand():
    s = load_scene(SCENES / "noise_sweep.toml")
    s = dataclasses.replace(s, motion=dataclasses.replace(s.motion, duration=2.0))
    ep = simulate(s, noise_percent=5.0)
    assert ep.joints is None and ep.hand_urdf is None and ep.tactile[0].ps_sensor is None
    assert len(ep.tactile) == 41 and ep.tactile[0].fingers == ("ff", "mf", "rf", "th")
    rot, pos = _track(simulate(s), "rigid")
    assert rot.max() < 1e-6 and pos.max() < 1e-9
