"""Intrinsic contact sensing (Eq 18): known contacts are recovered from their wrench."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from workbench.tactile.sensing import (
    ContactReading,
    EllipsoidTip,
    SphereTip,
    accuracy_study,
    sense_contact,
    synthesize_wrench,
)

TIPS = {
    "sphere_centred": SphereTip(0.01),
    "sphere_offset": SphereTip(0.01, (0.001, -0.002, 0.012)),
    "ellipsoid": EllipsoidTip((0.008, 0.01, 0.014), (0.001, -0.002, 0.012)),
    "ellipsoid_rotated": EllipsoidTip(
        (0.007, 0.009, 0.015),
        (0.0, 0.003, 0.01),
        R_sensor_tip=Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix(),
    ),
}


def _random_contact(tip, rng, *, tangential_max=0.9, sigma_std=1e-3):
    """A point on the tip, a compressive force (any angle up to tangential_max), a sigma."""
    p = tip.points_from_directions(rng.normal(size=3))[0]
    n = tip.normals(p)[0]
    t = rng.normal(size=3)
    t -= (t @ n) * n
    t /= np.linalg.norm(t)
    angle = rng.uniform(0, tangential_max) * np.pi / 2  # from the inward normal
    F = rng.uniform(0.2, 5.0) * (-np.cos(angle) * n + np.sin(angle) * t)
    return p, n, F, rng.normal(0.0, sigma_std)


@pytest.mark.parametrize("name", sorted(TIPS))
def test_known_contacts_are_recovered(name):
    tip = TIPS[name]
    rng = np.random.default_rng(0)
    for _ in range(300):
        p, n, F, sigma = _random_contact(tip, rng)
        F_m, M_m = synthesize_wrench(tip, p, F, sigma)
        r = sense_contact(tip, F_m, M_m)
        assert r.in_contact
        np.testing.assert_allclose(r.point, p, atol=1e-12)  # [m]: 1e-9 of a 1 mm scale
        np.testing.assert_allclose(r.normal, n, atol=1e-9)
        assert r.local_torque == pytest.approx(sigma, abs=1e-12)
        assert r.moment_residual < 1e-12
        np.testing.assert_array_equal(r.force, F_m)


@settings(max_examples=150, deadline=None)
@given(
    name=st.sampled_from(sorted(TIPS)),
    w=st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(
        lambda v: np.linalg.norm(v) > 1e-3
    ),
    magnitude=st.floats(0.06, 20.0),
    tangential=st.floats(0.0, 0.999),  # 0.999: almost grazing
    sigma=st.one_of(st.just(0.0), st.floats(-5e-3, 5e-3)),
)
def test_hypothesis_recovery_including_near_degenerate(name, w, magnitude, tangential, sigma):
    tip = TIPS[name]
    p = tip.points_from_directions(np.array(w))[0]
    n = tip.normals(p)[0]
    t = np.cross(n, [0.3, -0.2, 0.9])
    t /= np.linalg.norm(t)
    angle = tangential * np.pi / 2
    F = magnitude * (-np.cos(angle) * n + np.sin(angle) * t)
    F_m, M_m = synthesize_wrench(tip, p, F, sigma)
    r = sense_contact(tip, F_m, M_m)
    # conditioning degrades as the force turns tangential: ~1 / cos(angle)
    tol = 1e-12 / max(np.cos(angle), 1e-3)
    np.testing.assert_allclose(r.point, p, atol=tol)
    assert r.local_torque == pytest.approx(sigma, abs=1e-11 / max(np.cos(angle), 1e-3))


def _line_sphere_entry(c, R, F, M):
    """Independent reference for sigma = 0 on a sphere: the line of action
    p0 + lambda F (p0 = F x M / |F|^2) meets the sphere; the contact is where F enters."""
    p0 = np.cross(F, M) / (F @ F)
    d = F / np.linalg.norm(F)
    oc = p0 - c
    bq = oc @ d
    disc = bq * bq - (oc @ oc - R * R)
    lam = np.array([-bq - np.sqrt(disc), -bq + np.sqrt(disc)])
    pts = p0 + lam[:, None] * d
    return pts[0], pts[1]  # entry (outward normal opposes F) and exit


def test_sphere_without_torsion_matches_line_of_action_entry():
    tip = SphereTip(0.01, (0.0, 0.001, 0.012))
    rng = np.random.default_rng(1)
    c = np.array(tip.center)
    for _ in range(100):
        p, n, F, _ = _random_contact(tip, rng)
        F_m, M_m = synthesize_wrench(tip, p, F, 0.0)
        entry, _exit = _line_sphere_entry(c, tip.radius, F_m, M_m)
        r = sense_contact(tip, F_m, M_m)
        np.testing.assert_allclose(r.point, entry, atol=1e-12)
        assert float(F_m @ r.normal) < 0  # compressive


def test_points_on_the_tip_and_compressive():
    tip = TIPS["ellipsoid_rotated"]
    rng = np.random.default_rng(2)
    for _ in range(100):
        p, n, F, sigma = _random_contact(tip, rng)
        r = sense_contact(tip, *synthesize_wrench(tip, p, F, sigma))
        assert abs(tip.surface_value(r.point)[0]) < 1e-12
        assert float(r.force @ r.normal) < 0
        np.testing.assert_allclose(np.linalg.norm(r.normal), 1.0, atol=1e-15)


def test_below_threshold_is_no_contact():
    tip = SphereTip(0.01)
    r = sense_contact(tip, [0.01, 0.0, -0.02], [1e-5, 0.0, 0.0], force_threshold=0.05)
    assert not r.in_contact
    assert r.point is None and r.normal is None and r.local_torque is None
    np.testing.assert_array_equal(r.force, [0.01, 0.0, -0.02])
    assert not sense_contact(tip, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], force_threshold=0.0).in_contact
    # just above the threshold it is a contact
    p = np.array([0.0, 0.0, 0.01])
    F, M = synthesize_wrench(tip, p, [0.0, 0.0, -0.06])
    r = sense_contact(tip, F, M, force_threshold=0.05)
    assert r.in_contact
    np.testing.assert_allclose(r.point, p, atol=1e-15)


@pytest.mark.parametrize(
    ("force", "moment", "pattern"),
    [
        ([np.nan, 0, 1], [0, 0, 0], "force: expected finite"),
        ([0, 0, 1], [0, np.inf, 0], "moment: expected finite"),
        ([0, 1], [0, 0, 0], r"force: expected shape \(3,\)"),
        ([0, 0, 1], [[0, 0, 0]], r"moment: expected shape \(3,\)"),
    ],
)
def test_bad_readings_raise(force, moment, pattern):
    with pytest.raises(ValueError, match=pattern):
        sense_contact(SphereTip(0.01), force, moment)


def test_bad_threshold_raises():
    with pytest.raises(ValueError, match="force_threshold"):
        sense_contact(SphereTip(0.01), [0, 0, 1], [0, 0, 0], force_threshold=float("nan"))


def test_synthesize_wrench_checks_its_contact():
    tip = SphereTip(0.01)
    with pytest.raises(ValueError, match="on the tip"):
        synthesize_wrench(tip, [0.0, 0.0, 0.011], [0.0, 0.0, -1.0])
    with pytest.raises(ValueError, match="compressive"):
        synthesize_wrench(tip, [0.0, 0.0, 0.01], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="local_torque"):
        synthesize_wrench(tip, [0.0, 0.0, 0.01], [0.0, 0.0, -1.0], float("nan"))
    F, M = synthesize_wrench(tip, [0.0, 0.0, 0.01], [0.5, 0.0, -1.0], 2e-3)
    np.testing.assert_allclose(M, np.cross([0, 0, 0.01], [0.5, 0, -1.0]) + [0, 0, 2e-3])


def test_tip_and_reading_validation():
    with pytest.raises(ValueError, match="radius"):
        SphereTip(-0.01)
    with pytest.raises(ValueError, match="radius"):
        SphereTip("small")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="semi-axes"):
        EllipsoidTip((0.01, 0.0, 0.01))
    with pytest.raises(ValueError, match="center"):
        EllipsoidTip((0.01, 0.01, 0.01), (0.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="rotation"):
        EllipsoidTip((0.01, 0.01, 0.01), R_sensor_tip=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="needs point"):
        ContactReading(in_contact=True, force=np.zeros(3), moment=np.zeros(3))
    with pytest.raises(ValueError, match="None"):
        ContactReading(in_contact=False, force=np.zeros(3), moment=np.zeros(3), point=np.zeros(3))
    assert SphereTip(0.01) == SphereTip(0.01, [0, 0, 0])
    hash(TIPS["ellipsoid_rotated"])  # frozen values are hashable


def test_accuracy_study_is_exact_without_noise_and_scales_with_noise():
    tip = SphereTip(0.01, (0.0, 0.0, 0.012))
    exact = accuracy_study(tip, n_trials=500, force_noise_std=0.0, torque_noise_std=0.0)
    assert exact.max_error < 1e-12
    base = accuracy_study(tip, n_trials=3000, seed=3)
    double = accuracy_study(
        tip,
        n_trials=3000,
        seed=3,
        force_noise_std=2 * base.force_noise_std,
        torque_noise_std=2 * base.torque_noise_std,
    )
    # small noise: the error is linear in it
    assert 1.8 < double.median_error / base.median_error < 2.2
    assert base.median_error <= base.p95_error <= base.max_error
