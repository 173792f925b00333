"""Scene files: the shipped scenes load, values land where they should, bad files say why."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.errors import SceneError
from workbench.scene import (
    MotionSpec,
    default_scene_path,
    load_default_scene,
    load_scene,
    scene_from_dict,
)

REPO = Path(__file__).resolve().parents[1]
SCENES = REPO / "scenes"


def _toml(d: dict[str, Any], indent: str = "") -> str:
    """A tiny TOML writer for the test scenes (tables, arrays, numbers, strings, bools)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        return repr(v)

    lines, tables = [], []
    for k, v in d.items():
        (tables if isinstance(v, dict) else lines).append((k, v))
    out = [f"{k} = {val(v)}" for k, v in lines]
    for k, v in tables:
        out.append(f"[{indent}{k}]")
        out.append(_toml(v, indent=f"{indent}{k}."))
    return "\n".join(out)


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    """cylinder_rotate.toml as a dict, with its relative paths made absolute."""
    d = tomllib.loads((SCENES / "cylinder_rotate.toml").read_text())
    d["hand"]["urdf"] = str(SCENES / "hands" / "shadow_like.urdf")
    d["marker"]["file"] = str(REPO / "markers" / "markers.toml")
    return d


def _write(tmp_path: Path, d: dict[str, Any], name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(_toml(d))
    return p


# ----------------------------------------------------------------------------- shipped scenes


@pytest.mark.parametrize("name", ["cylinder_rotate", "box_rotate", "noise_sweep"])
def test_shipped_scenes_load(name):
    s = load_scene(SCENES / f"{name}.toml")
    assert s.name == name and len(s.contacts) >= 3
    for c in s.contacts.values():  # every contact on the surface, normal outward and unit
        q, n = s.surface.closest_points(c.p_object[None])
        np.testing.assert_allclose(q[0], c.p_object, atol=1e-12)
        np.testing.assert_allclose(n[0], c.n_object, atol=1e-12)
    if name != "noise_sweep":
        assert s.hand is not None and s.camera is not None and s.marker is not None
        assert s.noise.sensor and s.motion.kind == "steps"
    else:
        assert s.sweep is not None and s.motion.kind == "random" and s.hand is None


def test_the_package_default_scene_is_cylinder_rotate():
    p = default_scene_path()
    assert p.is_file() and "data" in p.parts and p.parent.parent.parent.name == "workbench"
    a, b = load_default_scene(), load_scene(SCENES / "cylinder_rotate.toml")
    assert a.hand is not None and b.hand is not None
    assert a.hand.urdf.read_text() == b.hand.urdf.read_text()
    np.testing.assert_array_equal(a.T_palm_object, b.T_palm_object)
    np.testing.assert_array_equal(a.camera.T_palm_camera, b.camera.T_palm_camera)
    np.testing.assert_allclose(a.marker.T_object_marker, b.marker.T_object_marker, atol=1e-15)
    assert (a.marker.dictionary, a.marker.id, a.marker.size) == (
        b.marker.dictionary,
        b.marker.id,
        b.marker.size,
    )
    assert a.motion == b.motion and a.noise == b.noise and a.object_spec == b.object_spec
    for f in a.contacts:
        np.testing.assert_array_equal(a.contacts[f].p_object, b.contacts[f].p_object)
    assert a.hand.rest == b.hand.rest and a.hand.couplings == b.hand.couplings


# ----------------------------------------------------------------------------- values


def test_initial_pose_forms_agree(base, tmp_path):
    R = Rotation.from_euler("xyz", [10.0, -90.0, 30.0], degrees=True)
    pos = [0.01, -0.07, 0.1]
    forms = [
        {"position": pos, "rpy_deg": [10.0, -90.0, 30.0]},
        {"position": pos, "quat_wxyz": list(np.roll(R.as_quat(), 1))},
        {"T_palm_object": np.vstack([np.c_[R.as_matrix(), pos], [0, 0, 0, 1]]).tolist()},
    ]
    Ts = [scene_from_dict({**base, "initial": f}).T_palm_object for f in forms]
    for T in Ts:
        np.testing.assert_allclose(T[:3, :3], R.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], pos)


def test_contacts_on_each_primitive(base):
    d = copy.deepcopy(base)
    s = scene_from_dict(d)
    c = s.contacts["th"]  # angle 130 deg, height -0.03 on r = 0.025
    a = math.radians(130.0)
    np.testing.assert_allclose(c.p_object, [0.025 * math.cos(a), 0.025 * math.sin(a), -0.03])
    np.testing.assert_allclose(c.n_object, [math.cos(a), math.sin(a), 0.0])
    box = {"primitive": "box", "extents": [0.04, 0.06, 0.1]}
    contacts = {
        "ff": {"face": "+y", "uv": [0.5, -1.0]},
        "mf": {"face": "-z", "uv": [0.0, 0.25]},
        "th": {"point": [0.02, 0.0, 0.0]},
    }
    s = scene_from_dict(
        {
            **d,
            "object": box,
            "contacts": contacts,
            "marker": {"dictionary": "DICT_4X4_50", "id": 3, "size": 0.02, "face": "-y"},
        }
    )
    np.testing.assert_allclose(s.contacts["ff"].p_object, [0.01, 0.03, -0.05])
    np.testing.assert_allclose(s.contacts["ff"].n_object, [0, 1, 0])
    np.testing.assert_allclose(s.contacts["mf"].p_object, [0.0, 0.0075, -0.05])
    np.testing.assert_allclose(s.contacts["th"].n_object, [1, 0, 0])
    sph = {"primitive": "sphere", "radius": 0.03}
    s = scene_from_dict(
        {
            **d,
            "object": sph,
            "marker": {"dictionary": "DICT_4X4_50", "id": 3, "size": 0.01, "face": "+z"},
            "contacts": {
                "ff": {"azimuth_deg": 90.0, "elevation_deg": 0.0},
                "mf": {"azimuth_deg": 0.0, "elevation_deg": 90.0},
                "th": {"azimuth_deg": 180.0, "elevation_deg": -30.0},
            },
        }
    )
    np.testing.assert_allclose(s.contacts["ff"].p_object, [0, 0.03, 0], atol=1e-15)
    np.testing.assert_allclose(s.contacts["mf"].n_object, [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(
        s.contacts["th"].p_object,
        0.03 * np.array([-math.cos(math.radians(30)), 0, -0.5]),
        atol=1e-15,
    )


def test_step_protocol_pauses_at_each_target():
    m = MotionSpec(
        kind="steps",
        duration=19.0,
        angles_deg=(25.0, 0.0, -25.0, 0.0),
        move_time=2.0,
        pause=2.5,
        start_pause=1.0,
    )
    t = np.arange(0, 19.0, 0.01)
    a = m.angle_deg(t)
    assert np.all(a[t < 1.0] == 0.0)
    for k, target in enumerate((25.0, 0.0, -25.0, 0.0)):
        t0 = 1.0 + k * 4.5 + 2.0  # end of the move
        plateau = (t >= t0) & (t < t0 + 2.5)
        np.testing.assert_allclose(a[plateau], target, atol=1e-12)
    assert np.all(np.abs(np.diff(a)) < 25.0 * 1.875 * 0.01 + 1e-9)  # min-jerk peak speed
    # the poses turn about the axis through the pivot
    m2 = MotionSpec(
        kind="steps", duration=5.0, axis=(0.0, 0.0, 2.0), pivot=(0.01, 0.0, 0.0), angles_deg=(90.0,)
    )
    T = m2.relative_poses(np.array([4.0]))[0]
    np.testing.assert_allclose(
        T[:3, :3], Rotation.from_euler("z", 90, degrees=True).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(T[:3, :3] @ [0.01, 0, 0] + T[:3, 3], [0.01, 0, 0], atol=1e-15)


def test_random_motion_starts_at_rest_and_keeps_its_bounds():
    m = MotionSpec(
        kind="random",
        duration=20.0,
        tactile_rate=50.0,
        seed=4,
        rot_amplitude_deg=30.0,
        wobble_deg=10.0,
        trans_amplitude=0.005,
        bandwidth_hz=1.0,
    )
    t = m.tactile_times()
    Ts = m.relative_poses(t)
    np.testing.assert_allclose(Ts[0], np.eye(4), atol=1e-15)
    rv = Rotation.from_matrix(Ts[:, :3, :3]).as_rotvec()
    assert np.degrees(np.abs(rv[:, 2])).max() == pytest.approx(30.0, rel=1e-6)
    assert np.degrees(np.abs(rv[:, :2])).max() <= 10.0 + 1e-9
    assert np.abs(Ts[:, :3, 3]).max() <= 0.005 + 1e-12
    other = MotionSpec(**{**m.__dict__, "seed": 5}).relative_poses(t)
    assert not np.allclose(other, Ts)


def test_camera_look_at_puts_the_target_at_the_principal_point(base):
    s = scene_from_dict(base)
    cam = s.camera
    target = np.array(base["camera"]["target"])
    Tc = np.linalg.inv(cam.T_palm_camera)
    pc = Tc[:3, :3] @ target + Tc[:3, 3]
    uv = cam.K @ (pc / pc[2])
    np.testing.assert_allclose(uv[:2], [cam.K[0, 2], cam.K[1, 2]], atol=1e-9)
    up = Tc[:3, :3] @ np.array(base["camera"]["up"])
    assert up[1] < 0  # the scene's up is up in the image (OpenCV: y down)


# ----------------------------------------------------------------------------- bad scenes


def _set(d: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    d = copy.deepcopy(d)
    keys = path.split(".")
    node = d
    for k in keys[:-1]:
        node = node[k]
    if value is _DEL:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return d


_DEL = object()

BAD = [
    ("colour", "blue", r"top level: unknown key\(s\) \['colour'\]"),
    ("object.radius", -0.02, r"\[object\].*radius"),
    ("object.radius", "big", r"\[object\].*radius"),
    ("object.side", 1.0, r"\[object\].*side"),
    ("initial.position", [0.0, 0.0], r"\[initial\] position: expected a list of 3"),
    ("initial.quat_wxyz", [1.0, 0.0, 0.0, 0.0], r"\[initial\].*exactly one of quat_wxyz"),
    ("motion.kind", "wiggle", r"\[motion\] kind: expected one of"),
    ("motion.tactile_rate", 0.0, r"\[motion\] tactile_rate: expected a number > 0"),
    ("motion.pause", -1.0, r"\[motion\] pause: expected a number >= 0"),
    ("motion.angles_deg", [25, "x"], r"\[motion\] angles_deg"),
    ("motion.speed", 3.0, r"\[motion\]: unknown key\(s\) \['speed'\]"),
    ("hand.urdf", "nowhere.urdf", r"\[hand\] urdf: file not found: 'nowhere.urdf'"),
    ("hand.fingers.ff.tip.radius", 0.0, r"\[hand.fingers.ff.tip\] radius"),
    ("hand.fingers.ff.link", "nolink", r"\[hand\].*fingertip link 'nolink'"),
    ("hand.couplings.ffj0", 3, r"\[hand.couplings\] ffj0"),
    ("hand.rest.zzj9", 0.1, r"\[hand.rest\] zzj9: expected a joint"),
    ("contacts.ff.angle_deg", _DEL, r"\[contacts.ff\]: expected exactly one way"),
    ("contacts.ff.height", 0.2, r"\[contacts.ff\] height: expected a number >= -0.05"),
    ("contacts.xx", {"angle_deg": 0.0, "height": 0.0}, r"\[contacts\] xx: expected a finger"),
    ("contacts.ff", {"point": [0.1, 0.0, 0.0]}, r"\[contacts.ff\] point: expected a point on"),
    ("contacts.ff", {"face": "+x", "uv": [0, 0]}, r"\[contacts.ff\] face: .*on a box"),
    ("contacts.model", "sticky", r"\[contacts\] model: expected one of"),
    ("noise.percent", 150.0, r"\[noise\] percent: expected a number >= 0.0 and <= 100"),
    ("noise.reading", "loud", r"\[noise\] reading: expected one of"),
    ("noise.sensor", "yes", r"\[noise\] sensor: expected true or false"),
    ("camera.fps", 60.0, r"\[camera\] fps: expected the same rate"),
    ("camera.eye", [-0.024, -0.075, 0.11], r"\[camera\] target: expected a target different"),
    ("camera.width", 0, r"\[camera\] width: expected an integer >= 1"),
    ("marker.name", "nope", r"\[marker\].*has no marker 'nope'"),
    ("marker.name", ["box_side"], r"\[marker\].*has no marker \['box_side'\]"),  # (fuzzing)
    ("marker.file", "nope.toml", r"\[marker\] file: file not found: 'nope.toml'"),
    ("marker.size", 0.05, r"\[marker\].*overhangs"),
]


@pytest.mark.parametrize(("key", "value", "pattern"), BAD, ids=[b[0] for b in BAD])
def test_bad_scenes_name_file_and_key(base, tmp_path, key, value, pattern):
    p = _write(tmp_path, _set(base, key, value), name="bad_scene.toml")
    with pytest.raises(SceneError, match=pattern) as e:
        load_scene(p)
    assert str(p) in str(e.value)


def test_bad_scene_files(tmp_path, base):
    p = tmp_path / "broken.toml"
    p.write_text("name = [unclosed\n")
    with pytest.raises(SceneError, match=r"broken.toml: not valid TOML"):
        load_scene(p)
    with pytest.raises(FileNotFoundError):
        load_scene(tmp_path / "absent.toml")
    d = _set(base, "object", {"mesh": "missing.stl"})
    p = _write(tmp_path, d, "mesh.toml")
    with pytest.raises(SceneError, match=r"mesh.toml: \[object\] mesh: file not found"):
        load_scene(p)
    two = {k: v for k, v in base["contacts"].items() if k in ("ff", "mf", "model")}
    p = _write(tmp_path, _set(base, "contacts", two), "two.toml")
    with pytest.raises(SceneError, match=r"two.toml: \[contacts\]: expected at least 3"):
        load_scene(p)
    sweep = {"levels": [0, 5, 3]}
    p = _write(tmp_path, _set(base, "sweep", sweep), "sweep.toml")
    with pytest.raises(SceneError, match=r"sweep.toml: \[sweep\] levels: expected increasing"):
        load_scene(p)


def test_mesh_object_relative_to_the_scene(tmp_path, base):
    import trimesh

    trimesh.creation.cylinder(radius=0.025, height=0.1, sections=64).export(tmp_path / "c.stl")
    contacts = {
        f: {"point": base_p}
        for f, base_p in (
            ("ff", [0.025, 0.0, 0.0]),
            ("mf", [0.0, 0.025, 0.01]),
            ("th", [-0.025, 0.0, -0.02]),
        )
    }
    d = _set(base, "object", {"mesh": "c.stl"})
    d = _set(d, "contacts", contacts)
    d = _set(d, "marker", {"dictionary": "DICT_4X4_50", "id": 3, "size": 0.015, "face": "+z"})
    s = load_scene(_write(tmp_path, d, "m.toml"))
    assert s.surface.kind == "mesh" and Path(s.object_spec["mesh"]).is_absolute()
    # the normal of the facet there (64 sections: within half a section of the radial one)
    assert s.contacts["ff"].n_object @ [1.0, 0.0, 0.0] > math.cos(math.radians(3.0))
