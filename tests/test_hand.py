"""The Shadow-like hand: URDF, forward kinematics (Eq 17) against yourdfpy, IK, link geometry."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import yourdfpy
from scipy.spatial.transform import Rotation

from workbench.errors import KinematicsError
from workbench.hand import Hand, TipSurface

REPO = Path(__file__).resolve().parents[1]
URDF = REPO / "scenes" / "hands" / "shadow_like.urdf"
PACKAGE_URDF = REPO / "workbench" / "data" / "hands" / "shadow_like.urdf"
COUPLED = {f"{f}j0": (f"{f}j1", 1.0) for f in ("ff", "mf", "rf", "lf")}


@pytest.fixture(scope="module")
def hand() -> Hand:
    return Hand.from_urdf(URDF)


@pytest.fixture(scope="module")
def coupled() -> Hand:
    return Hand.from_urdf(URDF, couplings=COUPLED)


def test_urdf_copies_agree_and_match_their_generator():
    spec = importlib.util.spec_from_file_location("mk", REPO / "scenes/hands/make_shadow_like.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    assert URDF.read_text() == PACKAGE_URDF.read_text() == mod.urdf_text()


def test_urdf_is_standard_for_yourdfpy():
    u = yourdfpy.URDF.load(str(URDF))
    assert u.validate()
    assert set(u.actuated_joint_names) >= {"ffj3", "ffj2", "ffj1", "ffj0", "thj4", "thj0"}
    for f in ("ff", "mf", "rf", "lf", "th"):
        assert f"{f}tip" in u.link_map and f"{f}distal" in u.link_map


def test_kinematics_table_lengths_and_limits(hand):
    # proximal/middle/distal 45/25/26 mm along z from each finger's knuckle (zero pose)
    T = hand.link_transforms()
    for f in ("ff", "mf", "rf"):
        z = [T[f"{f}{link}"][2, 3] for link in ("proximal", "middle", "distal", "tip")]
        np.testing.assert_allclose(np.diff(z), [0.045, 0.025, 0.026], atol=1e-12)
    np.testing.assert_allclose(T["fftip"][:3, 3], [0.033, 0.0, 0.095 + 0.096], atol=1e-12)
    i = hand.joint_names.index("ffj2")
    assert (hand.lower[i], hand.upper[i]) == (0.0, 1.571)
    i = hand.joint_names.index("thj0")
    assert (hand.lower[i], hand.upper[i]) == (-1.571, 0.0)
    assert hand.fingers == ("ff", "mf", "rf", "lf", "th")
    assert hand.tips["th"].radius == pytest.approx(0.011)


def test_fk_matches_yourdfpy_on_random_postures(hand):
    u = yourdfpy.URDF.load(str(URDF))
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(hand.lower, hand.upper)
        u.update_cfg(dict(zip(hand.joint_names, q, strict=True)))
        for f, T in hand.fk(q).items():
            np.testing.assert_allclose(T, u.get_transform(hand.fingertips[f], "palm"), atol=1e-12)
        links = hand.link_transforms(q)
        for name in ("thmiddle", "lfmetacarpal", "rfproximal"):
            np.testing.assert_allclose(links[name], u.get_transform(name, "palm"), atol=1e-12)


def _random_contact(hand: Hand, finger: str, rng: np.random.Generator):
    """A contact the finger can touch: FK of a random posture, a random point on its tip."""
    q = rng.uniform(hand.lower, hand.upper)
    q = hand.full_q(q)
    T = hand.fk_finger(finger, q)
    m_tip = rng.normal(size=3)
    m_tip /= np.linalg.norm(m_tip)
    p_tip = hand.tips[finger].point_with_normal(m_tip[None])[0]
    n_tip = hand.tips[finger].normals_at(p_tip[None])[0]
    p = T[:3, :3] @ p_tip + T[:3, 3]
    n_obj = -(T[:3, :3] @ n_tip)  # the object's outward normal opposes the tip's
    return q, p, n_obj


@pytest.mark.parametrize("finger", ["ff", "lf", "th"])
def test_ik_reaches_reachable_contacts_exactly(coupled, finger):
    rng = np.random.default_rng({"ff": 1, "lf": 2, "th": 3}[finger])
    solved = 0
    for _ in range(12):
        _q_true, p, n = _random_contact(coupled, finger, rng)
        try:
            res = coupled.ik_finger(finger, p, n, coupled.preferred, tol=1e-10)
        except KinematicsError:
            continue  # a random start can sit in another basin; most must not
        solved += 1
        assert res.residual < 1e-9
        # the tip surface touches p, with the tip normal there opposite n (independent check)
        T = coupled.fk_finger(finger, res.q)
        p_on_tip = T[:3, :3] @ res.p_sensor + T[:3, 3]
        np.testing.assert_allclose(p_on_tip, p, atol=1e-8)
        n_tip = T[:3, :3] @ coupled.tips[finger].normals_at(res.p_sensor[None])[0]
        np.testing.assert_allclose(n_tip, -n, atol=1e-8)
        assert np.all(res.q >= coupled.lower - 1e-12) and np.all(res.q <= coupled.upper + 1e-12)
        for fo, (le, ratio) in COUPLED.items():
            i, j = coupled.joint_names.index(fo), coupled.joint_names.index(le)
            assert res.q[i] == pytest.approx(ratio * res.q[j])
    assert solved >= 8


def test_ik_with_an_ellipsoid_tip():
    tips = {
        f: TipSurface("ellipsoid", [0.008, 0.009, 0.012]) for f in ("ff", "mf", "rf", "lf", "th")
    }
    h = Hand.from_urdf(URDF, tips=tips)
    rng = np.random.default_rng(3)
    q_true, p, n = _random_contact(h, "ff", rng)
    res = h.ik_finger("ff", p, n, q_true + 0.05, tol=1e-10)
    assert h.contact_residual("ff", res.q, p, n) < 1e-8
    assert abs(float(h.tips["ff"].radii.max()) - 0.012) < 1e-15


def test_unreachable_contact_names_finger_and_time(hand):
    with pytest.raises(KinematicsError, match=r"finger 'mf'.*t=1\.250 s"):
        hand.ik_finger("mf", [0.0, -0.3, 0.1], [0.0, 1.0, 0.0], t=1.25)
    with pytest.raises(KinematicsError, match="unknown finger 'xx'"):
        hand.fk_finger("xx")


def test_link_meshes_follow_the_kinematics(hand):
    rng = np.random.default_rng(1)
    q = rng.uniform(hand.lower, hand.upper)
    meshes = hand.link_meshes(q)
    names = [n for n, _, _ in meshes]
    assert "palm" in names and "fftip" in names and len(names) == len(set(names))
    links = hand.link_transforms(q)
    for name, mesh, T in meshes:
        np.testing.assert_allclose(T, links[name])
        assert len(mesh.faces) > 0 and mesh.visual.face_colors.shape[1] == 4
    palm = dict((n, m) for n, m, _ in meshes)["palm"]
    np.testing.assert_allclose(palm.extents, [0.09, 0.024, 0.09], atol=1e-9)
    tip = dict((n, m) for n, m, _ in meshes)["thtip"]  # the tip surface, radius 11 mm
    assert np.linalg.norm(tip.vertices, axis=1).max() == pytest.approx(0.011, rel=1e-6)


def test_tip_surface_geometry():
    tip = TipSurface("ellipsoid", [0.01, 0.02, 0.03])
    m = Rotation.random(50, random_state=2).apply([0.0, 0.0, 1.0])
    p = tip.point_with_normal(m)
    np.testing.assert_allclose(np.sum((p / tip.radii) ** 2, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(tip.normals_at(p), m, atol=1e-12)
    with pytest.raises(ValueError):
        TipSurface("sphere", [0.01, 0.02, 0.01])
    with pytest.raises(ValueError):
        TipSurface("ellipsoid", [0.01, -0.02, 0.01])


def test_bad_urdf_inputs(tmp_path):
    with pytest.raises(FileNotFoundError):
        Hand.from_urdf(tmp_path / "none.urdf")
    with pytest.raises(KinematicsError, match="fingertip link 'nope'"):
        Hand.from_urdf(URDF, fingertips={"ff": "nope"})
    with pytest.raises(KinematicsError, match="not an actuated joint"):
        Hand.from_urdf(URDF, couplings={"ffj0": ("zzz", 1.0)})


def test_position_jacobian_matches_finite_differences(coupled):
    from workbench.hand import _fk_jac_floats

    rng = np.random.default_rng(5)
    q = rng.uniform(coupled.lower, coupled.upper)
    for f in coupled.fingers:
        ch = coupled._chains[f]
        T, J = _fk_jac_floats(ch.consts, q, len(q))
        T_np, J_np = coupled._fk_jac(ch, q)  # the numpy reference path
        np.testing.assert_allclose(T, T_np, atol=1e-14)
        np.testing.assert_allclose(J, J_np, atol=1e-14)
        for j in range(len(q)):
            dq = np.zeros(len(q))
            dq[j] = 1e-6
            fd = (coupled.fk_finger(f, q + dq)[:3, 3] - coupled.fk_finger(f, q - dq)[:3, 3]) / 2e-6
            np.testing.assert_allclose(J[:, j], fd, atol=1e-8)
