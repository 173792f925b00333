"""The fused touch+vision estimate (pure numpy) against a known truth.

A scripted motion gives the truth; touch is the truth with a growing slip drift, vision the
truth with noise (and gaps, and an outlier).
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from workbench.fusion import FusedEstimator, FusionParams
from workbench.geometry import axis_angle_to_R, make_T, rot_z, rotation_error_deg


def _truth(t):
    return make_T(rot_z(np.radians(25) * np.sin(0.5 * t)), [0.0, -0.05, 0.15])


def _drift(t):
    """Slip: touch's error grows to 6 deg about the object axis and 4 mm over 10 s."""
    return make_T(rot_z(np.radians(0.6) * t), [0.0004 * t, 0.0, 0.0])


def _noisy(T, rng, sigma_deg=3.0, sigma_m=0.003):
    axis = rng.normal(size=3)
    R = axis_angle_to_R(axis, np.radians(rng.normal(0, sigma_deg)))
    return make_T(R @ T[:3, :3], T[:3, 3] + rng.normal(0, sigma_m, 3))


def _run(vision_until=None, vision_from=0.0, outlier_at=None, seed=0):
    rng = np.random.default_rng(seed)
    f = FusedEstimator(_truth(0.0))
    errs_touch, errs_fused, ts = [], [], []
    for k in range(1, 1001):  # 10 s at 100 Hz, camera every 3rd sample (33 Hz)
        t = 0.01 * k
        T_true = _truth(t)
        T_touch = T_true @ _drift(t)
        if k % 3 == 0 and t >= vision_from and (vision_until is None or t <= vision_until):
            T_v = _noisy(T_true, rng)
            if outlier_at is not None and abs(t - outlier_at) < 0.015:
                T_v = T_true @ make_T(rot_z(np.radians(40)), [0, 0, 0])
            f.vision(t, T_v)
        T_f = f.touch(t, T_touch)
        ts.append(t)
        errs_touch.append(rotation_error_deg(T_touch[:3, :3], T_true[:3, :3]))
        errs_fused.append(rotation_error_deg(T_f[:3, :3], T_true[:3, :3]))
    return np.array(ts), np.array(errs_touch), np.array(errs_fused), f


def test_vision_pulls_out_the_touch_drift():
    ts, e_touch, e_fused, f = _run()
    late = ts > 6.0
    assert e_touch[late].mean() > 4.0  # touch alone has drifted
    assert e_fused[late].mean() < 0.5 * e_touch[late].mean()
    assert e_fused[late].mean() < 2.5  # better than one vision frame (3 deg per axis)
    assert f.accepted > 250 and f.rejected == 0


def test_without_vision_fused_is_touch_exactly():
    f = FusedEstimator(_truth(0.0))
    for k in range(1, 200):
        t = 0.01 * k
        T_touch = _truth(t) @ _drift(t)
        np.testing.assert_allclose(f.touch(t, T_touch), T_touch, atol=1e-12)


def test_touch_carries_the_pose_through_occlusion():
    """Vision until 4 s, then hidden: fused keeps touch's relative motion (its error stays what
    it was at the loss plus the drift since), never jumping."""
    ts, e_touch, e_fused, _ = _run(vision_until=4.0)
    after = ts > 4.0
    # error growth after the loss equals touch's own drift growth (0.6 deg/s), within noise
    growth = e_fused[after][-1] - e_fused[after][0]
    assert growth == pytest.approx(0.6 * (ts[after][-1] - ts[after][0]), abs=0.8)
    assert np.max(np.abs(np.diff(e_fused[after]))) < 0.05  # no jumps, 100 Hz steps


def test_vision_outlier_is_gated():
    _, _, e_fused, f = _run(outlier_at=6.0)
    assert f.rejected == 1
    assert e_fused.max() < 6.0


def test_correction_is_in_the_object_frame():
    """Correcting orientation must not move the object's centre in the palm."""
    T_touch = make_T(rot_z(0.3), [0.02, -0.05, 0.15])
    f = FusedEstimator(T_touch, params=FusionParams(initial_sigma_deg=50.0, initial_sigma_m=1e-9))
    f.touch(0.0, T_touch)
    T_v = T_touch @ make_T(rot_z(np.radians(10)), [0, 0, 0])
    u = f.vision(0.0, T_v)
    assert u.accepted and u.gain_rotation > 0.9
    np.testing.assert_allclose(f.T_palm_object[:3, 3], T_touch[:3, 3], atol=1e-6)


def test_bad_params():
    with pytest.raises(ValueError, match="vision_sigma_deg"):
        FusionParams(vision_sigma_deg=0.0)


def test_fusion_is_pure():
    src = Path(__file__).resolve().parents[1] / "workbench" / "fusion.py"
    mods = set()
    for node in ast.walk(ast.parse(src.read_text())):
        if isinstance(node, ast.Import):
            mods |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            mods.add(node.module.split(".")[0])
    assert mods <= {"__future__", "math", "dataclasses", "numpy"}, mods


def test_touch_error_grows_with_touch_motion():
    """Touch's uncertainty grows with how far touch moves the object (slip is systematic along
    a motion): after a 30 deg turn, a vision pose 6 deg off is taken in with a far larger gain
    than after the same time at rest."""
    T0 = _truth(0.0)
    gains = {}
    for moving in (False, True):
        f = FusedEstimator(T0)
        for k in range(1, 101):  # 1 s at 100 Hz
            ang = np.radians(30.0) * k / 100 if moving else 0.0
            f.touch(0.01 * k, T0 @ make_T(rot_z(ang), [0, 0, 0]))
        T_v = f.T_palm_object @ make_T(rot_z(np.radians(6.0)), [0, 0, 0])
        u = f.vision(1.0, T_v)
        assert u.accepted
        gains[moving] = u.gain_rotation
    # moving: the std is at least 0.5 deg (initial) + 10 % of 30 deg, and at most that plus the
    # 1 s random walk of 0.5 deg/sqrt(s); against 4 deg of vision, K = s^2 / (s^2 + 16)
    lo, hi = 3.5**2 / (3.5**2 + 16.0), 4.0**2 / (4.0**2 + 16.0)
    assert lo <= gains[True] <= hi
    # at rest: P = 0.5^2 + 0.5^2 * 0.99 s (the clock starts at the first event, t = 0.01 s)
    P = 0.25 * 1.99
    assert gains[False] == pytest.approx(P / (P + 16.0), rel=1e-9)


def test_head_on_vision_pose_is_trusted_less_in_rotation():
    """A marker seen head-on fixes its tilt poorly (foreshortening changes with sin of the
    viewing angle): the same vision pose moves the fused rotation far less at 1 deg than at
    30 deg, and its translation just as much."""
    T0 = _truth(0.0)
    T_v = T0 @ make_T(rot_z(np.radians(3.0)), [0.002, 0, 0])
    got = {}
    for view in (1.0, 30.0):
        f = FusedEstimator(T0, params=FusionParams(initial_sigma_deg=4.0, initial_sigma_m=0.005))
        got[view] = f.vision(0.0, T_v, view_angle_deg=view)
    assert got[30.0].gain_rotation == pytest.approx(0.5, abs=1e-9)  # 4 deg vs 4 deg
    ratio = (np.sin(np.radians(20.0)) / np.sin(np.radians(1.0))) ** 2
    assert got[1.0].gain_rotation == pytest.approx(1.0 / (1.0 + ratio), rel=1e-9)
    assert got[1.0].gain_translation == got[30.0].gain_translation


def test_touch_motion_grows_the_variance_about_the_turn_axis_only():
    """Touch's motion term goes about its turn axis (contacts that creep while the object turns
    about z put their error into the turn about z), so after a 30 deg turn about z a vision pose
    6 deg off about z is taken with the scalar gain of that axis, one 6 deg off about x (a tilt
    the contacts' faces pin) with the gain of the random walk alone; ``touch_slip_along_motion =
    False`` keeps the isotropic growth (the same gain on both)."""
    from workbench.geometry import rot_x

    T0 = _truth(0.0)
    gains: dict = {}
    for along in (True, False):
        for axis, rot in (("z", rot_z), ("x", rot_x)):
            f = FusedEstimator(T0, params=FusionParams(touch_slip_along_motion=along))
            for k in range(1, 101):  # 1 s at 100 Hz, 30 deg about the object's z
                f.touch(0.01 * k, T0 @ make_T(rot_z(np.radians(30.0) * k / 100), [0, 0, 0]))
            u = f.vision(1.0, f.T_palm_object @ make_T(rot(np.radians(6.0)), [0, 0, 0]))
            assert u.accepted
            gains[along, axis] = u.gain_rotation
    # the largest gain is reported (about z in both cases when along): compare the gain the x
    # innovation actually got through the correction it made
    P_rw = 0.25 * 1.99  # deg^2: the initial 0.5 deg and 0.99 s of 0.5 deg/sqrt(s)
    lo, hi = 3.5**2 / (3.5**2 + 16.0), 4.0**2 / (4.0**2 + 16.0)
    assert lo <= gains[True, "z"] <= hi
    assert lo <= gains[False, "z"] <= hi and lo <= gains[False, "x"] <= hi
    f = FusedEstimator(T0)
    for k in range(1, 101):
        f.touch(0.01 * k, T0 @ make_T(rot_z(np.radians(30.0) * k / 100), [0, 0, 0]))
    T_before = f.T_palm_object
    f.vision(1.0, T_before @ make_T(rot_x(np.radians(6.0)), [0, 0, 0]))
    moved = rotation_error_deg(f.T_palm_object[:3, :3], T_before[:3, :3])
    assert moved == pytest.approx(6.0 * P_rw / (P_rw + 16.0), rel=1e-6)
