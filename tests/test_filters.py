"""The ekf, pf and slip estimators against scripted ground truth (no noise unless said).

References: scripted truth poses, errors measured with scipy's Rotation; the rigid tracker as
the second method where a test says "below rigid's".
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.episode import TactileSample
from workbench.fusion import FusedEstimator
from workbench.geometry import make_T, rot_z, rotation_error_deg, transform_points
from workbench.tactile.registry import make_estimator
from workbench.tactile.surfaces import Box, Cylinder

FINGERS = ("th", "ff", "mf", "rf", "lf", "wr")


def rot_err_deg(Ta, Tb):
    return float(np.degrees(Rotation.from_matrix(Ta[:3, :3].T @ Tb[:3, :3]).magnitude()))


def box_episode(n=150, dt=0.01):
    """A 60 x 40 x 100 mm box turned 20 deg about z; six sticking contacts on five faces."""
    box = Box((0.06, 0.04, 0.1))
    C = np.array(
        [
            [0.03, 0.005, 0.02],
            [-0.03, -0.01, 0.03],
            [0.01, 0.02, -0.02],
            [-0.015, -0.02, 0.0],
            [0.005, 0.0, 0.05],
            [0.02, 0.02, 0.03],
        ]
    )
    T0 = make_T(np.eye(3), [0.0, 0.0, 0.12])
    Ts = [T0 @ make_T(rot_z(np.radians(20.0) * k / n), [0.0, 0.0, 0.0]) for k in range(n + 1)]
    ss = [
        TactileSample(t=k * dt, fingers=FINGERS, ps_palm=transform_points(T, C))
        for k, T in enumerate(Ts)
    ]
    return box, T0, Ts, ss


def perturbed(T0, deg=4.0, mm=4.0):
    R = Rotation.from_rotvec(np.radians(deg) * np.array([0.6, -0.48, 0.64])).as_matrix()
    return make_T(R @ T0[:3, :3], T0[:3, 3] + 1e-3 * mm * np.array([0.8, 0.0, -0.6]))


@pytest.mark.parametrize(
    "name,opts,tol_deg,tol_mm",
    [
        ("ekf", {"initial_sigma_deg": 5.0, "initial_sigma_m": 5e-3}, 0.3, 0.3),
        (
            "pf",
            {"initial_sigma_deg": 5.0, "initial_sigma_m": 5e-3, "particles": 400, "seed": 3},
            1.5,
            1.5,
        ),
    ],
)
def test_filters_converge_from_a_perturbed_pose(name, opts, tol_deg, tol_mm):
    """Surface measurements alone (reproject) pull a 4 deg / 4 mm initial error out on a box."""
    box, T0, Ts, ss = box_episode()
    est = make_estimator(name, box, perturbed(T0), mode="reproject", **opts)
    errs = []
    for T, s in zip(Ts, ss, strict=True):
        u = est.update(s)
        errs.append(
            (rot_err_deg(u.T_palm_object, T), np.linalg.norm(u.T_palm_object[:3, 3] - T[:3, 3]))
        )
    r0 = rot_err_deg(perturbed(T0), T0)
    r_end, t_end = errs[-1][0], 1000 * errs[-1][1]
    assert r0 > 3.9
    assert r_end < tol_deg, f"{name}: {r_end:.2f} deg after {len(ss)} updates"
    assert t_end < tol_mm, f"{name}: {t_end:.2f} mm after {len(ss)} updates"
    assert u.covariance is not None and np.all(np.linalg.eigvalsh(u.covariance) > 0)


def test_pf_reports_particles_and_resamples():
    box, T0, Ts, ss = box_episode(n=40)
    est = make_estimator("pf", box, perturbed(T0, 2.0, 2.0), particles=150, initial_sigma_deg=3.0)
    got = [est.update(s) for s in ss]
    assert all(u.extras["particles"] == 150 for u in got)
    assert any(u.extras["resampled"] for u in got)
    assert all(0 < u.extras["n_eff"] <= 150 for u in got)


def cylinder_slide_episode(*, slide_mm=12.0, n=200, dt=0.01):
    """Cylinder turned 20 deg about its axis; th, ff, mf stick, rf slides along the axis by
    ``slide_mm`` over the run (its object-frame contact moves)."""
    cyl = Cylinder(0.03, 0.12)
    a = np.radians([0.0, 100.0, 190.0, 270.0])
    C = np.c_[0.03 * np.cos(a), 0.03 * np.sin(a), [0.02, -0.02, 0.03, -0.03]]
    T0 = make_T(np.eye(3), [0.0, 0.0, 0.12])
    Ts, ss = [], []
    for k in range(n + 1):
        T = T0 @ make_T(rot_z(np.radians(20.0) * k / n), [0.0, 0.0, 0.0])
        Ck = C.copy()
        Ck[3, 2] += 1e-3 * slide_mm * k / n
        Ts.append(T)
        ss.append(TactileSample(t=k * dt, fingers=FINGERS[:4], ps_palm=transform_points(T, Ck)))
    return cyl, T0, Ts, ss


def test_slip_tracker_detects_the_slipping_finger_and_beats_rigid():
    cyl, T0, Ts, ss = cylinder_slide_episode()
    slip = make_estimator("slip", cyl, T0)
    rigid = make_estimator("rigid", cyl, T0)
    e_slip, e_rigid, flagged = [], [], set()
    for T, s in zip(Ts, ss, strict=True):
        us, ur = slip.update(s), rigid.update(s)
        flagged |= set(us.dropped_fingers)
        e_slip.append(rot_err_deg(us.T_palm_object, T))
        e_rigid.append(rot_err_deg(ur.T_palm_object, T))
    assert flagged == {"rf"}
    assert max(e_rigid) > 1.0  # the slide does bias the anchored fit
    assert max(e_slip) < 0.5 * max(e_rigid)
    assert np.mean(e_slip) < 0.5 * np.mean(e_rigid)


def cylinder_turning_under_sliding_tips(n=300, dt=0.01, mu=0.5):
    """The cylinder turns 20 deg about its axis under tips that stay put in the palm and slide
    over it (tangential force at mu times the normal force): touch cannot see the turn."""
    cyl = Cylinder(0.03, 0.12)
    a = np.radians([0.0, 100.0, 190.0, 270.0])
    C = np.c_[0.03 * np.cos(a), 0.03 * np.sin(a), [0.02, -0.02, 0.03, -0.03]]
    T0 = make_T(np.eye(3), [0.0, 0.0, 0.12])
    Q = transform_points(T0, C)
    n_palm = C * np.array([1, 1, 0]) / 0.03
    t_palm = np.cross([0.0, 0.0, 1.0], n_palm)  # the object's surface moves along +t
    F = -2.0 * n_palm + mu * 2.0 * t_palm
    Ts, ss = [], []
    for k in range(n + 1):
        Ts.append(T0 @ make_T(rot_z(np.radians(20.0) * k / n), [0.0, 0.0, 0.0]))
        ss.append(
            TactileSample(
                t=k * dt, fingers=FINGERS[:4], ps_palm=Q, normals_palm=n_palm, forces_palm=F
            )
        )
    return cyl, T0, Ts, ss


def test_axis_covariance_grows_when_tips_slide_round_a_cylinder_and_fused_follows_vision():
    cyl, T0, Ts, ss = cylinder_turning_under_sliding_tips()
    est = make_estimator("slip", cyl, T0, mu=0.5)
    fused = FusedEstimator(T0)
    rng = np.random.default_rng(0)
    sig_axis, sig_other, e_fused, e_touch = [], [], [], []
    for k, (T, s) in enumerate(zip(Ts, ss, strict=True)):
        u = est.update(s)
        assert u.extras["slipping"] == 4
        R = u.T_palm_object[:3, :3]
        S = R.T @ u.covariance[:3, :3] @ R  # object frame
        sig_axis.append(np.degrees(np.sqrt(S[2, 2])))
        sig_other.append(np.degrees(np.sqrt(max(S[0, 0], S[1, 1]))))
        Tf = fused.touch(s.t, u.T_palm_object, ok=u.ok, covariance=u.covariance)
        if k % 3 == 0:  # vision at ~33 Hz: the truth with 1 deg noise
            noise = Rotation.from_rotvec(np.radians(1.0) * rng.normal(size=3)).as_matrix()
            fused.vision(s.t, make_T(noise @ T[:3, :3], T[:3, 3]))
            Tf = fused.T_palm_object
        e_fused.append(rot_err_deg(Tf, T))
        e_touch.append(rot_err_deg(u.T_palm_object, T))
    # touch alone says the turn is unknown: its axis uncertainty grows, the others do not
    assert sig_axis[-1] > 5 * sig_axis[5] and sig_axis[-1] > 10.0
    assert sig_other[-1] < 0.2 * sig_axis[-1]  # the tilt stays bounded by the surface
    assert sig_other[-1] < 1.05 * sig_other[100]
    assert e_touch[-1] > 15.0  # it cannot see the turn...
    assert max(e_fused[30:]) < 3.0  # ...and fused takes vision's word
    assert np.mean(e_fused[30:]) < 1.5


def test_left_update_and_log_so3_match_scipy():
    """The float paths of the filters' SE(3) helpers against scipy's Rotation."""
    from workbench.tactile._filter import left_update, log_so3, log_so3_rows

    rng = np.random.default_rng(3)
    for scale in (1e-14, 1e-6, 0.3, 2.5):
        T = make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))
        x = np.r_[rng.normal(size=3) * scale, rng.normal(size=3)]
        out = left_update(T, x)
        R_ref = Rotation.from_rotvec(x[:3]).as_matrix() @ T[:3, :3]
        assert np.allclose(out[:3, :3], R_ref, atol=1e-12)
        assert np.allclose(out[:3, 3], T[:3, 3] + x[3:]) and np.array_equal(out[3], [0, 0, 0, 1])
        w = Rotation.from_rotvec(x[:3]).as_matrix()
        for v in (log_so3(w), np.array(log_so3_rows(w.tolist()))):
            assert np.linalg.norm(v) <= np.pi + 1e-12
            assert np.allclose(Rotation.from_rotvec(v).as_matrix(), w, atol=1e-9)
            if np.linalg.norm(x[:3]) < 3.0:
                assert np.allclose(v, x[:3], atol=1e-9)


def test_slip_closed_form_step_equals_the_iterated_map_update():
    """slip's one-step MAP from the fit's pose (point terms only, one linear solve) against the
    general iterated Gauss-Newton of the filters (map_update) on the same terms."""
    from workbench.tactile._filter import map_update
    from workbench.tactile.slip import _fuse_fit

    rng = np.random.default_rng(5)
    cyl = Cylinder(radius=0.03, height=0.12)
    A = cyl.closest_points(rng.normal(size=(4, 3)) * 0.03)[0]
    T_fit = make_T(rot_z(0.2), [0.01, -0.02, 0.1])
    Q = transform_points(T_fit, A)  # the fit's pose is the point terms' optimum
    T_pred = make_T(
        Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix() @ rot_z(0.2), [0.011, -0.019, 0.1]
    )
    L = rng.normal(size=(6, 6)) * 1e-3
    P_pred = L @ L.T + np.diag([1e-4] * 3 + [1e-6] * 3)
    T1, P1 = _fuse_fit(T_fit, A.tolist(), T_pred, P_pred, 5e-4)
    T2, P2, _, _ = map_update(
        cyl, T_pred, P_pred, P_point=A, Q_point=Q, sigma_point=np.full(4, 5e-4),
        Q_plane=np.zeros((0, 3)), sigma_plane=np.zeros(0), iterations=20, tol=1e-14,
    )  # fmt: skip
    # one Gauss-Newton step against the converged optimum: the rotation's nonlinearity leaves
    # well under a micrometre here (offsets of ~1 deg and 1 mm from the fit)
    assert rotation_error_deg(T1[:3, :3], T2[:3, :3]) < 1e-3
    assert np.linalg.norm(T1[:3, 3] - T2[:3, 3]) < 2e-6
    # the information is taken at the fit's pose, the iterations' at theirs: within 2 %
    assert np.linalg.norm(P1 - P2) < 0.02 * np.linalg.norm(P2)


def _random_T(rng, deg, mm):
    R = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
    return make_T(R, 1e-3 * mm * rng.normal(size=3) / np.sqrt(3))


def test_held_motion_from_the_fingertip_frames_is_the_objects_motion_despite_sensing_noise():
    """Four fingertips stuck to an object that moves by M: carried by the fingertips' own
    frames (kinematics, Eq 17), the previous contacts give M exactly, whatever the noise on
    the sensed contact points (Eq 18); the contacts' palm positions alone do not."""
    from workbench.tactile._filter import held_motion

    rng = np.random.default_rng(7)
    fingers = ("th", "ff", "mf", "rf")
    M = _random_T(rng, 2.0, 1.0)
    tips0 = {f: _random_T(rng, 60.0, 0.0) for f in fingers}
    for f in fingers:
        tips0[f][:3, 3] = rng.uniform(-0.05, 0.05, 3)
    tips1 = {f: M @ tips0[f] for f in fingers}  # the tips stick: they move with the object
    s0 = {f: rng.normal(0.0, 0.008, 3) for f in fingers}  # contact on each tip sphere
    q0 = {f: transform_points(tips0[f], s0[f][None])[0] for f in fingers}
    # the sensed contact moved over the tip by noise only (0.5 mm): no rolling, no slip
    Q1 = np.array(
        [transform_points(tips1[f], (s0[f] + rng.normal(0.0, 5e-4, 3))[None])[0] for f in fingers]
    )
    as_frames = {k: {f: (T[:3, :3], T[:3, 3]) for f, T in d.items()} for k, d in
                 (("0", tips0), ("1", tips1))}  # fmt: skip
    held, dT = held_motion(q0, fingers, Q1, as_frames["0"], as_frames["1"])
    assert held == [0, 1, 2, 3]
    assert rot_err_deg(dT, M) < 1e-9
    np.testing.assert_allclose(dT[:3, 3], M[:3, 3], atol=1e-12)
    _, dT_points = held_motion(q0, fingers, Q1)  # without the frames: the noisy points' motion
    assert rot_err_deg(dT_points, M) > 0.2
