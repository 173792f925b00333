"""The online tracker: the two object-frame modes, finger gaiting, slip, rolling."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.episode import TactileSample
from workbench.geometry import inv_T, make_T, rot_x, rot_z, rotation_error_deg, transform_points
from workbench.tactile import Box, Cylinder, MeshSurface, Sphere, Tracker, solve_rigid
from workbench.testing import assert_poses_close

FINGERS = ("th", "ff", "mf", "rf")
CYL = Cylinder(radius=0.03, height=0.12)


def cylinder_contacts() -> np.ndarray:
    ang = np.radians([0.0, 100.0, 180.0, 260.0])
    return np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), [0.02, -0.015, 0.03, -0.01]]


def turn_about_axis(k: int, steps: int, deg: float = 25.0) -> np.ndarray:
    return make_T(rot_x(0.3) @ rot_z(np.radians(deg) * k / steps), [0.01, -0.02, 0.1])


def run(tracker: Tracker, Ts: list[np.ndarray], ps_object: np.ndarray, fingers=FINGERS):
    out = []
    for k, T in enumerate(Ts):
        sample = TactileSample(t=0.01 * k, fingers=fingers, ps_palm=transform_points(T, ps_object))
        out.append(tracker.update(sample))
    return out


@pytest.mark.parametrize("estimator", ["paper", "rigid", "robust"])
def test_anchored_mode_sees_a_cylinder_turn_about_its_axis(estimator):
    Ts = [turn_about_axis(k, 100) for k in range(101)]
    tr = Tracker(CYL, Ts[0], estimator=estimator, mode="anchored")
    ups = run(tr, Ts, cylinder_contacts())
    assert all(u.ok for u in ups)
    for u, T in zip(ups, Ts, strict=True):
        assert_poses_close(u.T_palm_object, T, atol_m=1e-9, atol_rad=1e-9)


def test_reproject_mode_is_blind_to_the_turn():
    """The failure case of the ICP-like mode: motion along a symmetry is invisible."""
    Ts = [turn_about_axis(k, 100) for k in range(101)]
    tr = Tracker(CYL, Ts[0], mode="reproject")
    last = run(tr, Ts, cylinder_contacts())[-1]
    err = rotation_error_deg(last.T_palm_object[:3, :3], Ts[-1][:3, :3])
    assert err > 20.0  # the turn was 25 deg, the tracker saw (almost) none of it


def sliding_fingers(steps: int = 50):
    """Box held still while the fingertips slide 1 cm along its faces."""
    box = Box(extents=(0.05, 0.05, 0.08))
    base = np.array(
        [[0.025, 0.0, 0.0], [-0.025, 0.005, 0.01], [0.0, 0.025, -0.02], [0.0, -0.025, 0.02]]
    )
    slide = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, -1.0]]) * 0.01
    T = make_T(rot_x(0.2), [0.0, 0.0, 0.1])
    samples = [
        TactileSample(
            t=0.01 * k, fingers=FINGERS, ps_palm=transform_points(T, base + slide * k / steps)
        )
        for k in range(steps + 1)
    ]
    return box, T, samples


def test_reproject_mode_tolerates_sliding_fingers():
    box, T, samples = sliding_fingers()
    tr = Tracker(box, T, mode="reproject")
    for s in samples:
        u = tr.update(s)
    assert_poses_close(u.T_palm_object, T, atol_m=1e-9, atol_rad=1e-9)


def test_anchored_mode_is_fooled_by_sliding_fingers():
    """The failure case of the anchored mode: slip (A2 violated) reads as object motion."""
    box, T, samples = sliding_fingers()
    tr = Tracker(box, T, mode="anchored")
    for s in samples:
        u = tr.update(s)
    moved = np.linalg.norm(u.T_palm_object[:3, 3] - T[:3, 3])
    assert moved > 2e-3 or rotation_error_deg(u.T_palm_object[:3, :3], T[:3, :3]) > 5.0


def test_fewer_than_three_contacts_keep_the_prior():
    Ts = [turn_about_axis(k, 10) for k in range(11)]
    tr = Tracker(CYL, Ts[0])
    P = cylinder_contacts()
    run(tr, Ts[:5], P)
    prior = tr.T_palm_object
    u = tr.update(
        TactileSample(t=1.0, fingers=("th", "ff"), ps_palm=transform_points(Ts[8], P[:2]))
    )
    assert u.status == "underdetermined" and u.estimate is None
    assert "3" in u.message
    np.testing.assert_array_equal(u.T_palm_object, prior)
    u = tr.update(TactileSample(t=1.1, fingers=(), ps_palm=np.zeros((0, 3))))
    assert u.status == "underdetermined"


def test_collinear_contacts_are_underdetermined_not_a_guess():
    T = make_T(np.eye(3), [0, 0, 0.1])
    tr = Tracker(CYL, T)
    line = np.array([[0.03, 0, -0.02], [0.03, 0, 0.0], [0.03, 0, 0.02]])
    u = tr.update(TactileSample(t=0.0, fingers=("a", "b", "c"), ps_palm=transform_points(T, line)))
    assert u.status == "underdetermined" and "collinear" in u.message
    np.testing.assert_array_equal(u.T_palm_object, T)


def test_finger_gaiting_keeps_tracking():
    """Fingers lift off and touch down (at new places) while the object turns."""
    steps = 120
    Ts = [turn_about_axis(k, steps, deg=30) for k in range(steps + 1)]
    ang = np.radians([0, 70, 140, 210, 290])
    P = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), [0.02, -0.01, 0.03, -0.02, 0.0]]
    names = ("th", "ff", "mf", "rf", "lf")
    tr = Tracker(CYL, Ts[0])
    for k, T in enumerate(Ts):
        # one finger at a time is off the object, in turn
        off = (k // 20) % 5
        idx = [i for i in range(5) if i != off]
        s = TactileSample(
            t=0.01 * k, fingers=tuple(names[i] for i in idx), ps_palm=transform_points(T, P[idx])
        )
        u = tr.update(s)
        assert u.ok
        if k and k % 20 == 0:
            assert names[off] in u.lifted_off or names[(off - 1) % 5] in u.touched_down
        # a finger that touches down is anchored at the pose fixed by the other fingers in
        # this very update, so gaiting adds no lag error
        assert_poses_close(u.T_palm_object, T, atol_m=1e-9, atol_rad=1e-9)


def test_robust_tracker_drops_and_reanchors_a_slipping_finger():
    steps = 60
    Ts = [turn_about_axis(k, steps) for k in range(steps + 1)]
    ang = np.radians([0, 70, 140, 210, 290])
    P = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), [0.02, -0.01, 0.03, -0.02, 0.0]]
    names = ("th", "ff", "mf", "rf", "lf")
    tr = Tracker(CYL, Ts[0], estimator="robust")
    rigid = Tracker(CYL, Ts[0], estimator="rigid")
    dropped = []
    for k, T in enumerate(Ts):
        Pk = P.copy()
        if k == 30:  # the lf contact jumps 8 mm along the surface (a slip)
            P[4, 2] += 0.008
            Pk = P
        s = TactileSample(t=0.01 * k, fingers=names, ps_palm=transform_points(T, Pk))
        u = tr.update(s)
        rigid.update(s)
        dropped.extend(u.dropped_fingers)
    assert dropped == ["lf"]
    assert rotation_error_deg(u.T_palm_object[:3, :3], Ts[-1][:3, :3]) < 0.05
    # after re-anchoring, the robust tracker is back on the truth; the plain rigid one is not
    e_rigid = np.linalg.norm(rigid.T_palm_object[:3, 3] - Ts[-1][:3, 3])
    e_robust = np.linalg.norm(u.T_palm_object[:3, 3] - Ts[-1][:3, 3])
    assert e_robust < 1e-4 < e_rigid


def test_rolling_moves_anchors_with_the_sensor_contact():
    """A fingertip rolls over a still box: the contact moves on the tip and on the face."""
    box = Box(extents=(0.06, 0.06, 0.06))
    T = make_T(rot_x(0.1), [0, 0, 0.1])
    base = np.array([[0.03, 0.0, 0.0], [-0.03, 0.01, 0.0], [0.0, 0.03, 0.01], [0.0, -0.03, -0.01]])
    # each finger's sensor frame: contact at s = (0, 0, r) initially, rolling moves it along x
    R_palm_sensor = [T[:3, :3] @ rot_z(0.3 * i) for i in range(4)]
    on_face = np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 1.0]])
    with_roll = Tracker(box, T)
    without = Tracker(box, T)
    for k in range(21):
        step = 0.0005 * k
        ps_object = base + on_face * step
        ps_sensor = []
        for i in range(4):
            d_palm = T[:3, :3] @ (on_face[i] * step)
            ps_sensor.append(np.array([0, 0, 0.008]) + R_palm_sensor[i].T @ d_palm)
        s = TactileSample(
            t=0.01 * k,
            fingers=FINGERS,
            ps_palm=transform_points(T, ps_object),
            ps_sensor=np.array(ps_sensor),
            Rs_palm_sensor=np.array(R_palm_sensor),
        )
        u = with_roll.update(s)
        v = without.update(TactileSample(t=s.t, fingers=s.fingers, ps_palm=s.ps_palm))
    assert_poses_close(u.T_palm_object, T, atol_m=1e-9, atol_rad=1e-9)
    assert np.linalg.norm(v.T_palm_object[:3, 3] - T[:3, 3]) > 1e-3


def test_mesh_surface_tracks_like_the_analytic_primitive():
    sphere = Sphere(radius=0.04)
    mesh = MeshSurface(sphere.to_trimesh())
    Ts = [make_T(rot_z(0.01 * k) @ rot_x(0.005 * k), [0, 0, 0.1]) for k in range(40)]
    c = 0.04 / np.sqrt(2.0)
    P = np.array([[0.04, 0, 0], [0, 0.04, 0], [0, 0, 0.04], [-c, -c, 0]])
    a = run(Tracker(sphere, Ts[0]), Ts, P)[-1]
    b = run(Tracker(mesh, Ts[0], mode="anchored"), Ts, P)[-1]
    assert_poses_close(a.T_palm_object, Ts[-1], atol_m=1e-9, atol_rad=1e-9)
    assert_poses_close(b.T_palm_object, Ts[-1], atol_m=1e-3, atol_rad=np.radians(0.5))


def test_time_must_increase_and_inputs_are_checked():
    T = make_T(np.eye(3), [0, 0, 0.1])
    tr = Tracker(CYL, T)
    P = transform_points(T, cylinder_contacts())
    tr.update(TactileSample(t=1.0, fingers=FINGERS, ps_palm=P))
    with pytest.raises(ValueError, match="increase"):
        tr.update(TactileSample(t=1.0, fingers=FINGERS, ps_palm=P))
    with pytest.raises(ValueError, match="estimator"):
        Tracker(CYL, T, estimator="kalman")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="T_palm_object_initial"):
        Tracker(CYL, np.eye(3))
    bad = P.copy()
    bad[0, 0] = np.nan
    from workbench import DegenerateContacts

    with pytest.raises(DegenerateContacts, match="finite"):
        tr.update(TactileSample(t=2.0, fingers=FINGERS, ps_palm=bad))


def test_mapping_input():
    T = make_T(np.eye(3), [0, 0, 0.1])
    tr = Tracker(CYL, T)
    P = transform_points(T, cylinder_contacts())
    u = tr.update(dict(zip(FINGERS, P, strict=True)), t=0.0)
    assert u.ok and u.fingers == FINGERS
    assert_poses_close(u.T_palm_object, T)
    np.testing.assert_allclose(transform_points(inv_T(T), P), u.ps_object, atol=1e-12)


def test_fast_constructors_set_every_field():
    """The hot paths' constructors (no frozen-dataclass setattr) give objects equal, field by
    field, to the validating constructors' on the same values, and still frozen."""
    import dataclasses

    from workbench.tactile import PoseEstimate
    from workbench.tactile.tracker import TrackerUpdate

    ang = np.radians([0.0, 100.0, 180.0, 260.0])
    P = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), [0.02, -0.015, 0.03, -0.01]]
    T0 = make_T(rot_z(0.2), [0.0, 0.0, 0.1])
    tr = Tracker(Cylinder(radius=0.03, height=0.12), T0)
    u = tr.update(
        TactileSample(t=0.01, fingers=("a", "b", "c", "d"), ps_palm=P @ T0[:3, :3].T + T0[:3, 3])
    )
    assert u.ok
    for obj, cls in ((u, TrackerUpdate), (u.estimate, PoseEstimate)):
        names = [f.name for f in dataclasses.fields(cls)]
        assert set(vars(obj)) == set(names)
        ref = cls(**{n: getattr(obj, n) for n in names})
        for n in names:
            a, b = getattr(obj, n), getattr(ref, n)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b)
            else:
                assert a == b or n == "estimate", n
        with pytest.raises(dataclasses.FrozenInstanceError):
            obj.method = "x"  # type: ignore[misc,union-attr]


def _normals_case():
    """A box at a known pose, contacts on three faces, anchors shifted 2 mm along their faces
    (what a wrong rolling reading leaves), exact measured normals and 3 N forces."""
    from scipy.spatial.transform import Rotation

    box = Box((0.04, 0.04, 0.10))
    T = make_T(Rotation.from_rotvec([0.1, -0.2, 0.4]).as_matrix(), np.array([0.01, -0.05, 0.1]))
    P_true = np.array([[0.02, 0.005, 0.03], [-0.02, -0.004, -0.02], [0.006, 0.02, 0.01]])
    n_obj = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0]])
    shift = np.array([[0, 0.002, 0], [0, 0.0, 0.002], [-0.002, 0, 0]])  # along each face
    Q = transform_points(T, P_true)
    n_palm = n_obj @ T[:3, :3].T
    sample = TactileSample(
        t=0.0,
        fingers=("ff", "mf", "th"),
        ps_palm=Q,
        normals_palm=n_palm,
        forces_palm=-3.0 * n_palm,
    )
    return box, T, P_true + shift, Q, sample


def test_rigid_with_normals_recovers_the_rotation_that_anchor_errors_hide():
    box, T, P, Q, sample = _normals_case()
    plain = Tracker(box, np.eye(4))
    plain._sample = sample
    err_plain = rotation_error_deg(plain._solve(P, Q).T_palm_object[:3, :3], T[:3, :3])
    tr = Tracker(box, np.eye(4), normal_sigma_p=0.01, normal_sigma_deg=0.01)
    tr._sample = sample
    est = tr._solve(P, Q)
    err = rotation_error_deg(est.T_palm_object[:3, :3], T[:3, :3])
    assert err_plain > 1.0  # the shifted anchors turn the plain fit
    assert err < 0.1 * err_plain and err < 0.2, (err, err_plain)
    # off (normal_sigma_p = 0), or without measured normals: the plain fit exactly
    tr0 = Tracker(box, np.eye(4), normal_sigma_p=0.0)
    tr0._sample = sample
    ref = solve_rigid(P, Q).T_palm_object
    np.testing.assert_allclose(tr0._solve(P, Q).T_palm_object, ref)
    from dataclasses import replace as dreplace

    tr1 = Tracker(box, np.eye(4))
    tr1._sample = dreplace(sample, normals_palm=None)
    np.testing.assert_allclose(tr1._solve(P, Q).T_palm_object, ref)


def test_rigid_normals_weigh_light_contacts_less():
    """A light contact's normal (here 0.01 N: sigma_n ~ 18 deg at the default force_std) barely
    counts: a 20 deg wrong normal on it moves the pose far less than on a 3 N contact."""
    box, T, P, Q, sample = _normals_case()
    from dataclasses import replace as dreplace

    from scipy.spatial.transform import Rotation

    bad = sample.normals_palm.copy()
    bad[2] = Rotation.from_rotvec([0.35, 0, 0]).apply(bad[2])
    errs = []
    for f in (3.0, 0.01):
        forces = sample.forces_palm.copy()
        forces[2] *= f / 3.0
        tr = Tracker(box, np.eye(4), normal_sigma_p=0.001)
        tr._sample = dreplace(sample, normals_palm=bad, forces_palm=forces)
        errs.append(rotation_error_deg(tr._solve(P, Q).T_palm_object[:3, :3], T[:3, :3]))
    assert errs[1] < 0.5 * errs[0], errs


def _coplanar_slide(slide: float = 0.002, K: int = 60):
    """The foreign box's grasp: four contacts in one plane through the box's axis (two on each
    of the +-x faces) while the box turns 10 deg about that axis and the contacts creep
    ``slide`` along their faces, +y on +x and -y on -x: exactly the turn's own pattern, so the
    anchors (fixed at touch-down, no sensor readings) turn the point fit by atan(slide / 20 mm)
    and the points' residuals stay zero. Measured normals exact, 3 N forces."""
    box = Box((0.04, 0.04, 0.10))
    side = np.array([1.0, 1.0, -1.0, -1.0])
    z = np.array([0.025, -0.025, 0.025, -0.025])
    n_obj = np.c_[side, np.zeros(4), np.zeros(4)]
    seq = []
    for k in range(K + 1):
        u = k / K
        T = make_T(rot_z(np.radians(10.0 * u)), np.array([0.0, -0.06, 0.1]))
        P = np.c_[0.02 * side, side * slide * u, z]
        seq.append((T, _pressed(k, T, P, n_obj @ T[:3, :3].T)))
    return box, seq


def _pressed(k, T, P, normals_palm):
    """Sample ``k`` (100 Hz) of four fingers pressing 3 N along ``normals_palm`` (palm frame) on
    the object-frame points ``P`` at the pose ``T``."""
    return TactileSample(
        t=0.01 * k,
        fingers=("ff", "mf", "th", "rf"),
        ps_palm=transform_points(T, P),
        normals_palm=normals_palm,
        forces_palm=-3.0 * normals_palm,
    )


def _max_rotation_error(surface, seq, **options):
    tr = Tracker(surface, seq[0][0], **options)
    errs = []
    for T, s in seq:
        u = tr.update(s)
        assert u.ok, u.message
        errs.append(rotation_error_deg(u.T_palm_object[:3, :3], T[:3, :3]))
    return max(errs), tr


def test_default_rigid_sees_the_turn_coplanar_contacts_hide():
    box, seq = _coplanar_slide()
    err_plain, _ = _max_rotation_error(box, seq, normal_sigma_p=0.0)
    err, tr = _max_rotation_error(box, seq)  # the default: adaptive normals
    truth = np.degrees(np.arctan(0.002 / 0.02))
    assert err_plain == pytest.approx(truth, abs=0.3), err_plain  # the points alone: fooled
    assert err < 0.4 * err_plain, (err, err_plain)
    # the estimated anchor error is of the size of the real one (2 mm at the end)
    assert 1e-3 < tr.anchor_sigma < 6e-3, tr.anchor_sigma


def _noisy_light_normals(seed: int, K: int = 100, force: float = 0.1):
    """The hand scene's case: exact anchors (0.05 mm palm-contact noise), light contacts
    (0.1 N at 45 deg to the normal on a 10 mm tip) whose Eq 18 normals carry the error the
    Nano17's noise gives there (2.8 deg per axis), three contacts on one face, one on the next;
    the box turns 10 deg."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    box = Box((0.04, 0.04, 0.10))
    P = np.array([[0.02, -0.01, 0.03], [0.02, 0.0, 0.0], [0.02, 0.01, -0.03], [0.0, 0.02, 0.0]])
    n_obj = np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0]])
    c45 = np.cos(np.radians(45.0))
    sigma = np.sqrt((1.5625e-5 / 0.01) ** 2 + 0.003125**2) / (force * c45)
    seq = []
    for k in range(K + 1):
        T = make_T(rot_z(np.radians(10.0 * k / K)), np.array([0.0, -0.06, 0.1]))
        m = n_obj @ T[:3, :3].T
        v = rng.normal(scale=sigma, size=(4, 3))
        v -= np.sum(v * m, axis=1)[:, None] * m
        m_meas = Rotation.from_rotvec(np.cross(m, v)).apply(m)
        t_dir = np.cross(m, [0.0, 0.0, 1.0])
        t_dir /= np.linalg.norm(t_dir, axis=1)[:, None]
        s = TactileSample(
            t=0.01 * k,
            fingers=("ff", "mf", "rf", "th"),
            ps_palm=transform_points(T, P) + rng.normal(scale=5e-5, size=(4, 3)),
            ps_sensor=-0.01 * n_obj,
            Rs_palm_sensor=np.repeat(np.eye(3)[None], 4, axis=0),
            normals_palm=m_meas,
            forces_palm=-force * c45 * (m + t_dir),
        )
        seq.append((T, s))
    return box, seq


@pytest.mark.parametrize("seed", [0, 3])
def test_default_rigid_keeps_to_good_points_when_the_normals_are_noisy(seed):
    box, seq = _noisy_light_normals(seed)
    err_plain, _ = _max_rotation_error(box, seq, normal_sigma_p=0.0)
    err_fixed, _ = _max_rotation_error(box, seq, normal_sigma_p=0.001)
    err, _ = _max_rotation_error(box, seq)
    assert err_plain < 0.6, err_plain
    assert err_fixed > 2.0, err_fixed  # a fixed 1 mm anchor error trusts these normals too much
    assert err < err_plain + 0.2, (err, err_plain)


def test_default_rigid_leaves_out_a_normal_no_rotation_explains():
    """Exact anchors, exact normals but one 45 deg off (a contact on an edge, where the model's
    normal at the anchor is one face's): the gate drops it, the fit stays on the truth, where a
    fixed weight is pulled off."""
    from scipy.spatial.transform import Rotation

    box = Box((0.04, 0.04, 0.10))
    P = np.array([[0.02, -0.01, 0.03], [0.02, 0.01, -0.03], [-0.02, 0.0, 0.0], [0.0, 0.02, 0.01]])
    n_obj = np.array([[1.0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0]])
    seq = []
    for k in range(31):
        T = make_T(rot_z(np.radians(0.3 * k)), np.array([0.0, -0.06, 0.1]))
        m = n_obj @ T[:3, :3].T
        m[3] = Rotation.from_rotvec(np.radians(45.0) * T[:3, 0]).apply(m[3])
        seq.append((T, _pressed(k, T, P, m)))
    err_fixed, _ = _max_rotation_error(box, seq, normal_sigma_p=0.001)
    err, _ = _max_rotation_error(box, seq)
    assert err_fixed > 1.0, err_fixed
    assert err < 1e-6, err


@pytest.mark.parametrize(
    ("opts", "match"),
    [
        ({"normal_sigma_p": -1.0}, "normal_sigma_p"),
        ({"normal_sigma_p": "fixed"}, "normal_sigma_p"),
        ({"normal_sigma_p": True}, "normal_sigma_p"),
        ({"normal_sigma_p": 0.001, "estimator": "paper"}, "rigid"),
        ({"normal_window_s": 0.0}, "normal_window_s"),
        ({"slip_test_sigmas": -1.0}, "slip_test_sigmas"),
        ({"torque_std": float("nan")}, "torque_std"),
    ],
)
def test_rigid_normal_options_checked(opts, match):
    with pytest.raises(ValueError, match=match):
        Tracker(Box((0.04, 0.04, 0.1)), np.eye(4), **opts)
