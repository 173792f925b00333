"""The hand drawn from a primitive-only URDF without yourdfpy, against yourdfpy itself.

The packaged Shadow-like hand is parsed by :mod:`workbench.viewer.urdf_light`; its drawn joint
frames, composed along the tree, must put every link where yourdfpy's forward kinematics does
(an independent implementation) for random joint angles.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from workbench.geometry import quat_wxyz_to_R

URDF = Path(str(resources.files("workbench") / "data" / "hands" / "shadow_like.urdf"))


@pytest.fixture
def server():
    from workbench.viewer.app import make_server

    s = make_server(port=0)
    yield s
    s.stop()


def test_primitive_hand_links_sit_where_yourdfpy_puts_them(server, rng):
    import yourdfpy

    from workbench.viewer.urdf_light import PrimitiveUrdfDrawer, parse_primitive_urdf

    urdf = parse_primitive_urdf(URDF)
    ref = yourdfpy.URDF.load(str(URDF), load_meshes=False)
    assert urdf.actuated_joint_names == tuple(ref.actuated_joint_names)
    drawer = PrimitiveUrdfDrawer(server, urdf, root_node_name="/hand")
    assert len(drawer._meshes) == len(urdf.visuals) > 20
    limits = drawer.get_actuated_joint_limits()
    for _ in range(3):
        q = np.array([rng.uniform(lo, hi) for lo, hi in limits.values()])
        drawer.update_cfg(q)
        ref.update_cfg(q)
        world = {urdf.root: np.eye(4)}
        for joint, frame in zip(drawer._joint_map_values, drawer._joint_frames, strict=True):
            T = np.eye(4)
            T[:3, :3] = quat_wxyz_to_R(np.asarray(frame.wxyz))
            T[:3, 3] = frame.position
            world[joint.child] = world[joint.parent] @ T
        for link, T in world.items():
            np.testing.assert_allclose(T, ref.get_transform(link, urdf.root), atol=1e-9)


def test_mesh_urdfs_are_not_primitive(tmp_path):
    from workbench.viewer.urdf_light import NotPrimitive, parse_primitive_urdf

    f = tmp_path / "m.urdf"
    f.write_text(
        '<robot name="r"><link name="a"><visual><geometry><mesh filename="a.stl"/>'
        "</geometry></visual></link></robot>"
    )
    with pytest.raises(NotPrimitive, match="mesh"):
        parse_primitive_urdf(f)
    f.write_text("<robot name='r'><link name='a'/><link name='b'/></robot>")
    with pytest.raises(ValueError, match="one root link"):
        parse_primitive_urdf(f)


def _volume(V, F):
    """Signed volume of a closed mesh (positive: faces wound outward, drawn front side)."""
    a, b, c = (V[F[:, k]].astype(float) for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_primitive_meshes_have_the_urdf_sizes():
    from workbench.viewer.urdf_light import Visual, visual_mesh

    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.045]
    V, F = visual_mesh(Visual("palm", "box", (0.09, 0.024, 0.09), T))
    np.testing.assert_allclose(V.max(0) - V.min(0), [0.09, 0.024, 0.09], atol=1e-7)
    np.testing.assert_allclose(0.5 * (V.max(0) + V.min(0)), [0, 0, 0.045], atol=1e-7)
    assert _volume(V, F) == pytest.approx(0.09 * 0.024 * 0.09, rel=1e-5)
    V, F = visual_mesh(Visual("l", "cylinder", (0.01, 0.045), np.eye(4)))
    assert np.ptp(V[:, 2]) == pytest.approx(0.045)
    np.testing.assert_allclose(np.linalg.norm(V[:, :2], axis=1).max(), 0.01, rtol=1e-6)
    assert _volume(V, F) == pytest.approx(np.pi * 0.01**2 * 0.045, rel=0.03)
    V, F = visual_mesh(Visual("s", "sphere", (0.009,), np.eye(4)))
    np.testing.assert_allclose(np.linalg.norm(V, axis=1), 0.009, rtol=1e-6)
    assert F.max() < len(V)
    assert _volume(V, F) == pytest.approx(4 / 3 * np.pi * 0.009**3, rel=0.1)


def test_viewer_quaternions_match_scipy(rng):
    """The viewer's numpy conversions against scipy's (workbench.geometry), including
    rotations near 180 deg where another branch of Shepperd's method is taken."""
    from scipy.spatial.transform import Rotation

    from workbench.geometry import R_to_quat_wxyz as ref
    from workbench.viewer.layers import R_to_quat_wxyz, quat_wxyz_to_R

    Rs = list(Rotation.random(200, random_state=1).as_matrix())
    for axis in np.eye(3):
        Rs.append(Rotation.from_rotvec(np.pi * axis).as_matrix())
        Rs.append(Rotation.from_rotvec((np.pi - 1e-9) * axis).as_matrix())
    Rs.append(np.eye(3))
    for R in Rs:
        q = R_to_quat_wxyz(R)
        q_ref = ref(R)
        assert abs(abs(float(np.dot(q, q_ref))) - 1.0) < 1e-12
        assert q[0] >= 0
        np.testing.assert_allclose(quat_wxyz_to_R(q), R, atol=1e-12)
