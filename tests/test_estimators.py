"""The pose estimators against independent references and ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from workbench import DegenerateContacts, WorkbenchError
from workbench.geometry import make_T, rotation_error_deg
from workbench.tactile import (
    polar_rotation,
    solve_paper,
    solve_rigid,
    solve_rigid_batch,
    solve_robust,
)
from workbench.tactile.rigid import _solve_rigid_svd
from workbench.testing import assert_poses_close

ESTIMATORS = {
    "paper": solve_paper,
    "paper_unrefined": lambda P, Q: solve_paper(P, Q, refine_iterations=0),
    "rigid": solve_rigid,
    "robust": solve_robust,
}


def random_pose(rng: np.random.Generator) -> np.ndarray:
    R = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    return make_T(R, rng.normal(scale=0.1, size=3))


def test_rigid_agrees_with_scipy_align_vectors(rng):
    for _ in range(300):
        n = int(rng.integers(3, 10))
        P = rng.normal(scale=0.03, size=(n, 3))
        T = random_pose(rng)
        Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=2e-3, size=(n, 3))
        w = rng.uniform(0.2, 2.0, size=n)
        est = solve_rigid(P, Q, weights=w)
        wn = w / w.sum()
        # scipy: R minimizing sum w |a - R b|^2 over centred vectors.
        R_ref, _ = Rotation.align_vectors(Q - wn @ Q, P - wn @ P, weights=w)
        assert rotation_error_deg(est.R, R_ref.as_matrix()) < 1e-7
        np.testing.assert_allclose(est.d, wn @ Q - R_ref.as_matrix() @ (wn @ P), atol=1e-10)


def test_small_n_path_agrees_with_svd_path(rng):
    for _ in range(300):
        n = int(rng.integers(3, 12))
        P = rng.normal(scale=0.03, size=(n, 3))
        T = random_pose(rng)
        Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=5e-3, size=(n, 3))
        a = solve_rigid(P, Q)
        b = _solve_rigid_svd(P, Q, None)
        assert_poses_close(a.T_palm_object, b.T_palm_object, atol_m=1e-11, atol_rad=1e-10)
        assert a.fitting_error == pytest.approx(b.fitting_error, abs=1e-13)


@st.composite
def contact_problems(draw):
    """Random pose and contacts, including near-degenerate (flattened) contact sets."""
    seed = draw(st.integers(0, 2**31 - 1))
    n = draw(st.integers(3, 8))
    # squash along one or two axes: 1 = a round cloud, 1e-3 = nearly flat / nearly a line
    squash = draw(st.sampled_from([1.0, 0.3, 1e-2, 1e-3]))
    line_like = draw(st.booleans())
    near_identity = draw(st.booleans())
    rng = np.random.default_rng(seed)
    P = rng.normal(scale=0.03, size=(n, 3))
    P[:, 2] *= squash
    if line_like:
        P[:, 1] *= max(squash, 1e-3)
    if near_identity:
        R = Rotation.from_rotvec(rng.normal(scale=1e-7, size=3)).as_matrix()
    else:
        R = Rotation.random(random_state=seed).as_matrix()
    T = make_T(R, rng.normal(scale=0.1, size=3))
    return P, T


@pytest.mark.parametrize("name", list(ESTIMATORS))
@given(problem=contact_problems())
def test_noise_free_recovery(name, problem):
    P, T = problem
    Q = P @ T[:3, :3].T + T[:3, 3]
    est = ESTIMATORS[name](P, Q)
    assert_poses_close(est.T_palm_object, T, atol_m=1e-9, atol_rad=1e-9)
    assert est.fitting_error < 1e-9


@given(
    scale=st.floats(1e-3, 1e3),
    seed=st.integers(0, 2**31 - 1),
)
def test_scaled_rotation_projects_back_to_itself(scale, seed):
    R = Rotation.random(random_state=seed).as_matrix()
    R_tilde, P = polar_rotation(scale * R)
    np.testing.assert_allclose(R_tilde, R, atol=1e-12)
    np.testing.assert_allclose(P, scale * np.eye(3), atol=1e-12 * scale)


@given(seed=st.integers(0, 2**31 - 1), noise=st.floats(0.0, 2.0))
def test_float_polar_agrees_with_the_svd(seed, noise):
    """The Eq 12 loop's Newton polar on floats against numpy's SVD (the reference form)."""
    from workbench.tactile.paper import _polar_floats

    rng = np.random.default_rng(seed)
    A = Rotation.random(random_state=seed).as_matrix() + noise * rng.normal(size=(3, 3))
    r = _polar_floats(A.ravel().tolist())
    if np.linalg.det(A) <= 0.0:
        assert r is None  # the det fix acts: the SVD takes over
        return
    if r is None:  # a near-singular A is left to the SVD
        assert np.linalg.cond(A) > 1e3
        return
    U, _, Vt = np.linalg.svd(A)
    np.testing.assert_allclose(np.array(r).reshape(3, 3), U @ Vt, atol=1e-11)


def test_polar_fixes_reflections(rng):
    A = Rotation.random(random_state=1).as_matrix() @ np.diag([1.0, 2.0, -0.5])
    R, _ = polar_rotation(A)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_paper_three_contacts_uses_the_eq14_point(rng):
    P = rng.normal(scale=0.03, size=(3, 3))
    T = random_pose(rng)
    Q = P @ T[:3, :3].T + T[:3, 3]
    est = solve_paper(P, Q, lift=0.02)
    n = np.cross(P[1] - P[0], P[2] - P[0])
    p4 = P.mean(axis=0) + 0.02 * n / np.linalg.norm(n)
    np.testing.assert_allclose(est.ps_object[3], p4, atol=1e-15)
    np.testing.assert_allclose(est.ps_palm[3], T[:3, :3] @ p4 + T[:3, 3], atol=1e-12)
    assert est.used == (0, 1, 2, -1)
    assert_poses_close(est.T_palm_object, T)


def test_paper_fitting_error_is_eq13_and_eps_is_the_correction(rng):
    P = rng.normal(scale=0.03, size=(4, 3))
    T = random_pose(rng)
    Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=1e-3, size=(4, 3))
    est = solve_paper(P, Q)
    R, d = est.R, est.d
    resid = Q - (P @ R.T + d)
    assert est.fitting_error == pytest.approx(np.linalg.norm(resid) / 2.0, rel=1e-12)
    # eps from an independent computation of Eq 8-9.
    B = np.hstack([P, np.ones((4, 1))])
    A = np.linalg.solve(B, Q)[:3]
    U, _, Vt = np.linalg.svd(A)
    assert est.correction == pytest.approx(np.linalg.norm(A - U @ Vt), rel=1e-9)
    assert est.iterations >= 1


def test_paper_with_more_than_four_takes_the_best_conditioned_four(rng):
    P = rng.normal(scale=0.03, size=(4, 3))
    # a fifth contact almost on top of another: any 4-set containing both is worse conditioned
    P = np.vstack([P, P[0] + 1e-4])
    T = random_pose(rng)
    Q = P @ T[:3, :3].T + T[:3, 3]
    est = solve_paper(P, Q)
    assert len(est.used) == 4 and -1 not in est.used
    assert not {0, 4} <= set(est.used)
    assert_poses_close(est.T_palm_object, T)


def test_paper_coplanar_four_fall_back_to_eq14(rng):
    ang = np.radians([0, 80, 170, 260])
    P = np.c_[0.03 * np.cos(ang), 0.03 * np.sin(ang), np.zeros(4)]  # one height on a cylinder
    T = random_pose(rng)
    Q = P @ T[:3, :3].T + T[:3, 3]
    est = solve_paper(P, Q)
    assert est.method == "paper-eq14" and est.used[-1] == -1
    assert_poses_close(est.T_palm_object, T)


def _degenerate_inputs():
    rng = np.random.default_rng(0)
    P = rng.normal(scale=0.03, size=(4, 3))
    Q = P + 0.01
    nan = P.copy()
    nan[1, 2] = np.nan
    inf = Q.copy()
    inf[0, 0] = np.inf
    dup = P.copy()
    dup[2] = dup[1]
    line = np.outer(np.arange(4.0), [0.01, 0.02, 0.0])
    return {
        "two contacts": (P[:2], Q[:2]),
        "nan": (nan, Q),
        "inf": (P, inf),
        "duplicate": (dup, Q),
        "duplicate in palm": (P, np.vstack([Q[:3], Q[2:3]])),
        "collinear": (line, line + 0.1),
        "mismatched": (P, Q[:3]),
        "wrong width": (P[:, :2], Q[:, :2]),
        "flat array": (P.ravel(), Q.ravel()),
    }


@pytest.mark.parametrize("name", ["paper", "rigid", "robust"])
@pytest.mark.parametrize("case", list(_degenerate_inputs()))
def test_degenerate_inputs_raise(name, case):
    P, Q = _degenerate_inputs()[case]
    with pytest.raises(DegenerateContacts) as info:
        ESTIMATORS[name](P, Q)
    assert isinstance(info.value, WorkbenchError)
    assert str(info.value)  # says what arrived


def test_weights_need_three_positive():
    P = np.random.default_rng(1).normal(size=(4, 3))
    with pytest.raises(DegenerateContacts, match="positive weight"):
        solve_rigid(P, P, weights=[1.0, 1.0, 0.0, 0.0])
    with pytest.raises(DegenerateContacts, match="shape"):
        solve_rigid(P, P, weights=[1.0, 1.0])


def test_robust_drops_the_slipped_contact(rng):
    hits = 0
    for _ in range(50):
        n = int(rng.integers(4, 7))
        P = rng.normal(scale=0.03, size=(n, 3))
        T = random_pose(rng)
        Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=2e-4, size=(n, 3))
        k = int(rng.integers(n))
        direction = rng.normal(size=3)
        Q[k] += 0.01 * direction / np.linalg.norm(direction)  # 1 cm slip
        est = solve_robust(P, Q)
        hits += est.dropped == (k,)
        if est.dropped == (k,):
            err = rotation_error_deg(est.R, T[:3, :3])
            assert err < 3.0
            assert err < rotation_error_deg(solve_rigid(P, Q).R, T[:3, :3])
            assert est.residuals[k] > 0.005
    assert hits >= 48, f"found the slipped contact in {hits}/50"


def test_robust_keeps_clean_contacts(rng):
    for _ in range(50):
        P = rng.normal(scale=0.03, size=(5, 3))
        T = random_pose(rng)
        Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=2e-4, size=(5, 3))
        assert solve_robust(P, Q).dropped == ()


def test_batch_agrees_with_single_fits(rng):
    B, n = 500, 5
    P = rng.normal(scale=0.03, size=(B, n, 3))
    Rs = Rotation.random(B, random_state=2).as_matrix()
    t = rng.normal(scale=0.1, size=(B, 3))
    Q = np.einsum("bij,bnj->bni", Rs, P) + t[:, None] + rng.normal(scale=3e-3, size=(B, n, 3))
    w = rng.uniform(0.1, 1.0, size=(B, n))
    for weights in (None, w):
        Ts = solve_rigid_batch(P, Q, weights=weights, chunk=128)
        for b in range(0, B, 7):
            ref = solve_rigid(P[b], Q[b], weights=None if weights is None else w[b])
            assert_poses_close(Ts[b], ref.T_palm_object, atol_m=1e-10, atol_rad=1e-9)


def test_batch_noise_free_and_degenerate_member(rng):
    B = 300
    P = rng.normal(scale=0.03, size=(B, 4, 3))
    Rs = Rotation.random(B, random_state=3).as_matrix()
    Q = np.einsum("bij,bnj->bni", Rs, P)
    Ts = solve_rigid_batch(P, Q)
    assert np.max(rotation_error_deg(Ts[:, :3, :3], Rs)) < 1e-7
    P[123] = np.outer(np.arange(4.0), [0.01, 0.0, 0.02])
    Q[123] = P[123] + 0.1
    with pytest.raises(DegenerateContacts, match=r"\[123\]"):
        solve_rigid_batch(P, Q, chunk=64)


def test_rigid_95th_percentile_beats_the_paper():
    """The literature's claim (NOTES.md): least squares beats affine + polar in the tail."""
    from workbench.tactile.accuracy import accuracy_study

    res = accuracy_study(trials=800, seed=7)
    assert res["rigid"]["p95_deg"] < res["paper"]["p95_deg"]
    assert res["rigid"]["p95_deg"] < res["paper_unrefined"]["p95_deg"]
