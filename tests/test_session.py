"""The session folder: writer/reader round trip, hand-written files, malformed input, safety."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.episode import CameraSpec, JointTrajectory, MarkerSpec, TactileSample
from workbench.errors import SessionError
from workbench.geometry import make_T, rot_x, rot_z
from workbench.session import (
    SessionWriter,
    read_session,
    synthetic_episode,
    write_session,
)
from workbench.testing import assert_poses_close

REPO = Path(__file__).resolve().parents[1]
URDF = REPO / "scenes" / "hands" / "shadow_like.urdf"

SESSION_TOML = """\
name = "by hand"
[object]
primitive = "cylinder"
radius = 0.015
height = 0.08
[initial]
T_palm_object = [[1, 0, 0, 0.0], [0, 1, 0, 0.0], [0, 0, 1, 0.1], [0, 0, 0, 1]]
"""

CONTACTS = """\
t,finger,x,y,z
0.0,th,0.015,0,0.1
0.0,ff,0,0.015,0.12
0.0,mf,-0.015,0,0.09
0.1,th,0.015,0,0.1
0.1,ff,0,0.015,0.12
0.1,mf,-0.015,0,0.09
"""


def _write(d: Path, files: dict[str, str]) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (d / name).write_text(text)
    return d


class _Frames:
    """A FrameSource of small random images (what a camera would give)."""

    def __init__(self, n: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.times = np.arange(n) / 10.0
        self.images = [rng.integers(0, 256, (12, 16, 3), dtype=np.uint8) for _ in range(n)]
        self.visible_fraction = np.linspace(0.0, 1.0, n)

    def __len__(self) -> int:
        return len(self.times)

    def get(self, i: int) -> np.ndarray:
        return self.images[i]


def rich_episode():
    """A synthetic episode with every optional stream and contact field filled in."""
    ep = synthetic_episode(duration_s=1.0, rate_hz=50.0)
    rng = np.random.default_rng(1)
    tactile = tuple(
        dataclasses.replace(
            s,
            ps_sensor=rng.normal(0, 0.01, (len(s.fingers), 3)),
            Rs_palm_sensor=Rotation.random(len(s.fingers), random_state=rng).as_matrix(),
            normals_palm=rng.normal(0, 1, (len(s.fingers), 3)),
            forces_palm=rng.normal(0, 2, (len(s.fingers), 3)),
        )
        for s in ep.tactile
    )
    cam = CameraSpec.kinect_like(make_T(rot_x(np.pi), [0.0, 0.0, 0.4]), width=16, height=12, f=20)
    marker = MarkerSpec("DICT_4X4_50", 7, 0.02, make_T(np.eye(3), [0.0, 0.0, 0.04]))
    joints = JointTrajectory(("j0", "j1"), ep.gt_t, np.stack([ep.gt_t, -2 * ep.gt_t], axis=1))
    return dataclasses.replace(
        ep,
        tactile=tactile,
        camera=cam,
        marker=marker,
        frames=_Frames(10),
        joints=joints,
        manipulation_axis_object=np.array([0.0, 1.0, 0.0]),
        meta={"seed": 3, "noise_percent": 2.5, "unserializable": object()},
    )


# ------------------------------------------------------------------ round trip


def test_write_read_roundtrip_is_exact(tmp_path):
    ep = rich_episode()
    write_session(ep, tmp_path / "s")
    back = read_session(tmp_path / "s")
    assert len(back.tactile) == len(ep.tactile)
    for a, b in zip(ep.tactile, back.tactile, strict=True):
        assert a.t == b.t and a.fingers == b.fingers
        for name in ("ps_palm", "ps_sensor", "normals_palm", "forces_palm"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        # orientations travel as quaternions: equal to rounding
        np.testing.assert_allclose(b.Rs_palm_sensor, a.Rs_palm_sensor, atol=1e-15)
    np.testing.assert_array_equal(back.gt_t, ep.gt_t)
    for Ta, Tb in zip(ep.Ts_palm_object_gt, back.Ts_palm_object_gt, strict=True):
        assert_poses_close(Ta, Tb, atol_m=1e-15, atol_rad=1e-7)
    assert back.surface.kind == "cylinder" and back.surface.radius == ep.surface.radius
    np.testing.assert_array_equal(back.T_palm_object_initial, ep.T_palm_object_initial)
    np.testing.assert_array_equal(back.camera.K, ep.camera.K)
    np.testing.assert_array_equal(back.camera.T_palm_camera, ep.camera.T_palm_camera)
    assert (back.camera.width, back.camera.height) == (16, 12)
    m = back.marker
    assert (m.dictionary, m.id, m.size) == ("DICT_4X4_50", 7, 0.02)
    np.testing.assert_array_equal(m.T_object_marker, ep.marker.T_object_marker)
    assert back.joints.names == ("j0", "j1")
    np.testing.assert_array_equal(back.joints.q, ep.joints.q)
    assert len(back.frames) == 10
    for i in range(10):  # PNG is lossless
        np.testing.assert_array_equal(back.frames.get(i), ep.frames.images[i])
    np.testing.assert_allclose(back.frames.visible_fraction, ep.frames.visible_fraction)
    np.testing.assert_array_equal(back.manipulation_axis_object, [0.0, 1.0, 0.0])
    assert back.meta["seed"] == 3 and back.meta["noise_percent"] == 2.5
    assert "unserializable" not in back.meta
    assert back.meta["session"]["truncated_rows"] == {}
    assert back.meta["session"]["frames_missing"] == 0
    # nothing temporary left behind, files readable by others
    leftovers = [p.name for p in (tmp_path / "s").rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    assert oct((tmp_path / "s" / "session.toml").stat().st_mode & 0o777) == "0o644"


def test_mesh_object_is_copied_into_the_session(tmp_path):
    import trimesh

    from workbench.tactile.surfaces import MeshSurface

    src = tmp_path / "part.stl"
    trimesh.creation.box((0.02, 0.03, 0.04)).export(src)
    ep = dataclasses.replace(synthetic_episode(duration_s=0.1), surface=MeshSurface.from_file(src))
    write_session(ep, tmp_path / "s")
    src.unlink()  # the session must not depend on the original file
    back = read_session(tmp_path / "s")
    assert back.surface.kind == "mesh"
    np.testing.assert_allclose(back.surface.to_trimesh().extents, [0.02, 0.03, 0.04])


def test_hand_written_touch_only_session_reads(tmp_path):
    # written by hand, not by the workbench: comments, padding, ints, no final newline
    d = _write(
        tmp_path / "hand",
        {
            "session.toml": SESSION_TOML,
            "contacts.csv": "# recorded on the bench\n t , finger , x , y , z \n"
            + CONTACTS.split("\n", 1)[1].rstrip("\n"),
        },
    )
    ep = read_session(d)
    assert ep.name == "by hand"
    assert [s.t for s in ep.tactile] == [0.0, 0.1]
    assert ep.tactile[1].fingers == ("th", "ff", "mf")
    np.testing.assert_array_equal(ep.tactile[1].ps_palm[2], [-0.015, 0.0, 0.09])
    assert ep.gt_t is None and ep.frames is None and ep.camera is None
    assert ep.meta["session"]["truncated_rows"] == {}  # a complete last row is kept


def test_ground_truth_quaternions_are_wxyz(tmp_path):
    q = np.array([np.cos(0.2), 0.0, 0.0, np.sin(0.2)])  # 0.4 rad about z
    d = _write(
        tmp_path / "s",
        {
            "session.toml": SESSION_TOML,
            "contacts.csv": CONTACTS,
            "ground_truth.csv": "t,x,y,z,qw,qx,qy,qz\n"
            f"0.0,0.01,0.02,0.03,{q[0]},{q[1]},{q[2]},{q[3]}\n",
        },
    )
    T = read_session(d).Ts_palm_object_gt[0]
    assert_poses_close(T, make_T(rot_z(0.4), [0.01, 0.02, 0.03]), atol_rad=1e-12)


def test_missing_frame_file_is_skipped_and_counted(tmp_path):
    ep = rich_episode()
    write_session(ep, tmp_path / "s")
    (tmp_path / "s" / "frames" / "000003.png").unlink()
    back = read_session(tmp_path / "s")
    assert len(back.frames) == 9
    assert back.meta["session"]["frames_missing"] == 1
    assert back.meta["session"]["frames_listed"] == 10
    assert 0.3 not in back.frames.times.tolist()


# ------------------------------------------------------------------ malformed sessions


def _bad(tmp_path: Path, **files: str) -> Path:
    base = {"session.toml": SESSION_TOML, "contacts.csv": CONTACTS}
    base.update({k.replace("_csv", ".csv").replace("_toml", ".toml"): v for k, v in files.items()})
    return _write(tmp_path / "bad", {k: v for k, v in base.items() if v is not None})


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        (  # bad header
            {"contacts_csv": "t,finger,x,y\n0.0,th,0,0\n"},
            r"contacts\.csv, line 1: expected a header starting with t,finger,x,y,z",
        ),
        (  # typo in a column name
            {"contacts_csv": "t,finger,x,y,z,nx,ny,nzz\n"},
            r"contacts\.csv, line 1: unknown column\(s\) \['nzz'\]",
        ),
        (  # NaN in the middle
            {"contacts_csv": CONTACTS.replace("0.1,ff,0,0.015", "0.1,ff,nan,0.015")},
            r"contacts\.csv, line 6: column 'x': expected a finite number, got 'nan'",
        ),
        (  # not a number
            {"contacts_csv": CONTACTS.replace("0.0,mf,-0.015", "0.0,mf,abc")},
            r"contacts\.csv, line 4: column 'x': expected a number, got 'abc'",
        ),
        (  # time going back
            {"contacts_csv": CONTACTS + "0.05,th,0.015,0,0.1\n"},
            r"contacts\.csv, line 8: column 't': time goes back: 0\.05 after 0\.1",
        ),
        (  # a short row in the middle is an error, not a truncation
            {"contacts_csv": CONTACTS.replace("0.1,ff,0,0.015,0.12", "0.1,ff,0")},
            r"contacts\.csv, line 6: expected 5 values",
        ),
        (  # the same finger twice in one sample
            {"contacts_csv": CONTACTS.replace("0.1,mf", "0.1,th")},
            r"contacts\.csv, line 7: finger 'th' appears twice",
        ),
        (  # ground-truth time repeating
            {"ground_truth_csv": "t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0,0,0,0,1,0,0,0\n"},
            r"ground_truth\.csv, line 3: column 't': time goes back or repeats",
        ),
        (  # not a unit quaternion
            {"ground_truth_csv": "t,x,y,z,qw,qx,qy,qz\n0,0,0,0,2,0,0,0\n"},
            r"ground_truth\.csv, line 2: columns qw,qx,qy,qz: expected a unit quaternion",
        ),
        (  # missing session.toml
            {"session_toml": None},
            r"not a session folder: session\.toml not found",
        ),
        (  # missing contacts.csv
            {"contacts_csv": None},
            r"missing contacts\.csv",
        ),
        (  # missing mesh file
            {
                "session_toml": SESSION_TOML.replace(
                    'primitive = "cylinder"\nradius = 0.015\nheight = 0.08', 'mesh = "gone.stl"'
                )
            },
            r"session\.toml: .*gone\.stl",
        ),
        (  # unknown session.toml key
            {"session_toml": SESSION_TOML + "[camra]\nwidth = 3\n"},
            r"session\.toml: \[top level\] unknown key\(s\) \['camra'\]",
        ),
        (  # a pose that is not rigid
            {"session_toml": SESSION_TOML.replace("[1, 0, 0, 0.0]", "[2, 0, 0, 0.0]")},
            r"session\.toml: .*T_palm_object rotation part is not in SO\(3\)",
        ),
        (  # invalid TOML
            {"session_toml": "[object\n"},
            r"session\.toml: invalid TOML",
        ),
        (  # frames.csv naming a file outside frames/
            {"frames_csv": "t,file\n0.0,../x.png\n"},
            r"frames\.csv, line 2: column 'file': expected a name relative to frames/",
        ),
        (  # a quote left open: it must not swallow the lines after it (found by fuzzing)
            {"contacts_csv": CONTACTS.replace("0.0,ff,0,0.015,0.12", '0.0,ff,0,0.015,"0.12\n"')},
            r"contacts\.csv, line 4: expected 5 values \(t,finger,x,y,z\), got 1",
        ),
        (  # a bare carriage return inside a line (found by fuzzing)
            {"contacts_csv": CONTACTS.replace("0.0,ff,0,0.015,0.12", "0.0,ff,0\r,0.015,0.12")},
            r"contacts\.csv, line 3: not a CSV row: new-line character seen",
        ),
        (  # a primitive that is not a string (found by fuzzing)
            {
                "session_toml": SESSION_TOML.replace(
                    'primitive = "cylinder"', 'primitive = ["cylinder"]'
                )
            },
            r"session\.toml: \[object\]\.primitive: expected one of \['box'",
        ),
    ],
    ids=[
        "bad-header",
        "unknown-column",
        "nan",
        "not-a-number",
        "time-back",
        "short-row-middle",
        "duplicate-finger",
        "gt-time-repeat",
        "bad-quaternion",
        "missing-session-toml",
        "missing-contacts",
        "missing-mesh",
        "unknown-toml-key",
        "non-rigid-pose",
        "invalid-toml",
        "frame-outside",
        "open-quote",
        "bare-carriage-return",
        "primitive-not-a-string",
    ],
)
def test_malformed_session_gives_one_clear_error(tmp_path, files, expected):
    d = _bad(tmp_path, **files)
    with pytest.raises(SessionError, match=expected) as info:
        read_session(d)
    assert "\n" not in str(info.value)


def test_cut_short_last_row_is_dropped_with_a_note(tmp_path):
    d = _bad(tmp_path, contacts_csv=CONTACTS + "0.2,th,0.015,0")  # killed mid-row
    ep = read_session(d)
    assert [s.t for s in ep.tactile] == [0.0, 0.1]
    assert ep.meta["session"]["truncated_rows"] == {"contacts.csv": 1}


def test_cut_short_last_number_is_dropped(tmp_path):
    d = _bad(tmp_path, contacts_csv=CONTACTS + "0.2,th,0.015,0,1e")  # '1e' does not parse
    ep = read_session(d)
    assert [s.t for s in ep.tactile] == [0.0, 0.1]
    assert ep.meta["session"]["truncated_rows"] == {"contacts.csv": 1}


def test_bad_last_row_with_newline_is_an_error(tmp_path):
    d = _bad(tmp_path, contacts_csv=CONTACTS + "0.2,th,0.015,0\n")  # complete line: bad data
    with pytest.raises(SessionError, match=r"contacts\.csv, line 8: expected 5 values"):
        read_session(d)


# ------------------------------------------------------------------ writer safety


def test_writer_rejects_bad_samples(tmp_path):
    with SessionWriter(
        tmp_path / "s",
        object_spec={"primitive": "sphere", "radius": 0.02},
        T_palm_object_initial=np.eye(4),
    ) as w:
        w.write_contacts(TactileSample(0.1, ("ff",), [[0.0, 0.0, 0.0]]))
        with pytest.raises(ValueError, match="time must increase"):
            w.write_contacts(TactileSample(0.05, ("ff",), [[0.0, 0.0, 0.0]]))
        with pytest.raises(ValueError, match="finite"):
            w.write_contacts(TactileSample(0.2, ("ff",), [[np.nan, 0.0, 0.0]]))
        with pytest.raises(ValueError, match="finger names"):
            w.write_contacts(TactileSample(0.3, ("f f",), [[0.0, 0.0, 0.0]]))
    assert len(read_session(tmp_path / "s").tactile) == 1


def test_writer_never_clobbers_a_folder_that_is_not_a_session(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "precious.txt").write_text("keep me")
    kw = dict(object_spec={"primitive": "sphere", "radius": 0.02}, T_palm_object_initial=np.eye(4))
    with pytest.raises(ValueError, match="not empty"):
        SessionWriter(tmp_path / "data", **kw)
    with pytest.raises(ValueError, match="holds no session.toml"):
        SessionWriter(tmp_path / "data", overwrite=True, **kw)
    assert (tmp_path / "data" / "precious.txt").read_text() == "keep me"
    SessionWriter(tmp_path / "s", **kw).close()
    SessionWriter(tmp_path / "s", overwrite=True, **kw).close()  # a session may be replaced


_KILL_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from workbench.episode import TactileSample
    from workbench.session import SessionWriter

    def sample(k):  # deterministic, so the reader can check every value it gets back
        ps = np.array([[k, 1.0, 2.0], [k, -1.0, 0.5], [0.25 * k, 3.0, -k]]) * 1e-3
        return TactileSample(k * 0.01, ("th", "ff", "mf"), ps)

    w = SessionWriter(sys.argv[1], object_spec={"primitive": "sphere", "radius": 0.02},
                      T_palm_object_initial=np.eye(4), fsync_interval_s=0.05)
    k = 0
    while True:
        w.write_contacts(sample(k))
        k += 1
        time.sleep(0.001)
    """
)


def test_writer_killed_with_sigkill_reads_back_complete_samples(tmp_path):
    d = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_WRITER, str(d)],
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            f = d / "contacts.csv"
            if f.is_file() and f.stat().st_size > 20_000:
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.02)
        else:
            pytest.fail("the writer did not get going")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    ep = read_session(d)
    assert len(ep.tactile) > 50
    for k, s in enumerate(ep.tactile):  # every sample complete, in order, exact
        assert s.t == k * 0.01 and s.fingers == ("th", "ff", "mf")
        ps = np.array([[k, 1.0, 2.0], [k, -1.0, 0.5], [0.25 * k, 3.0, -k]]) * 1e-3
        np.testing.assert_array_equal(s.ps_palm, ps)


# ------------------------------------------------------------------ sensor-level chain


def _hand_session_writer(path):
    """A session writer for wrench.csv + joints.csv with the test hand (a sphere object)."""
    return SessionWriter(
        path,
        object_spec={"primitive": "sphere", "radius": 0.03},
        T_palm_object_initial=np.eye(4),
        hand={"urdf": str(URDF)},
    )


def _mid_joints(hand, offset: float = 0.0) -> dict[str, float]:
    """The hand's joints at the middle of their ranges, plus ``offset`` [rad]."""
    mid = 0.5 * (hand.lower + hand.upper) + offset
    return {n: float(v) for n, v in zip(hand.joint_names, mid, strict=True)}


def test_contacts_from_wrench_and_joints(tmp_path):
    """wrench.csv + joints.csv + [hand]: contacts through Eq 18 and FK (Eq 17)."""
    from workbench.hand import Hand
    from workbench.tactile.sensing import SphereTip, synthesize_wrench

    hand = Hand.from_urdf(URDF)
    rng = np.random.default_rng(7)
    truth: dict[tuple[int, str], np.ndarray] = {}
    with _hand_session_writer(tmp_path / "s") as w:
        for k in range(4):
            t = 0.01 * k
            q = _mid_joints(hand, 0.05 * k)
            w.write_joints(t, q)
            Ts = hand.fk(q)
            readings = {}
            for f in ("th", "ff", "mf"):
                r = hand.tips[f].radius
                n = rng.normal(size=3)
                n /= np.linalg.norm(n)
                F, M = synthesize_wrench(SphereTip(r), r * n, -2.0 * n, 1e-4)
                readings[f] = (F, M)
                truth[(k, f)] = Ts[f][:3, :3] @ (r * n) + Ts[f][:3, 3]
            readings["rf"] = ([0.0, 0.0, 0.01], [0.0, 0.0, 0.0])  # below threshold: no contact
            w.write_wrench(t, readings)
    ep = read_session(tmp_path / "s")
    assert ep.meta["session"]["contacts_source"] == "wrench.csv+joints.csv"
    assert (tmp_path / "s" / "hand.urdf").is_file()  # the session carries its hand
    assert len(ep.tactile) == 4
    for k, s in enumerate(ep.tactile):
        assert s.fingers == ("th", "ff", "mf")
        for i, f in enumerate(s.fingers):
            np.testing.assert_allclose(s.ps_palm[i], truth[(k, f)], atol=1e-9)
        assert s.ps_sensor is not None and s.normals_palm is not None


def test_a_wrench_whose_contact_overflows_is_one_clear_error(tmp_path):
    """A finite wrench.csv row far out of range (1e300 N, a corrupted file): Eq 18's solve
    overflows; the reader names the file, the finger and the time instead of a bare
    ValueError from the sensing core."""
    from workbench.hand import Hand

    with _hand_session_writer(tmp_path / "s") as w:
        w.write_joints(0.0, _mid_joints(Hand.from_urdf(URDF)))
        w.write_wrench(0.0, {"ff": ([1e300, 1e300, 1e300], [1e300, 0.0, 0.0])})
    with pytest.raises(SessionError, match=r"wrench\.csv: finger 'ff' at t=0\.0"):
        read_session(tmp_path / "s")


def test_wrench_without_hand_is_one_clear_error(tmp_path):
    d = _write(
        tmp_path / "s",
        {
            "session.toml": SESSION_TOML,
            "wrench.csv": "t,finger,fx,fy,fz,mx,my,mz\n0,ff,0,0,1,0,0,0\n",
        },
    )
    with pytest.raises(SessionError, match=r"wrench\.csv without contacts\.csv needs joints\.csv"):
        read_session(d)


def test_synthetic_episode_is_consistent():
    """The benchmark's hand-made episode: contacts are the ground truth applied to fixed points."""
    ep = synthetic_episode(duration_s=2.0, rate_hz=10.0)
    ps0 = (ep.tactile[0].ps_palm - ep.Ts_palm_object_gt[0][:3, 3]) @ ep.Ts_palm_object_gt[0][:3, :3]
    for s, T in zip(ep.tactile, ep.Ts_palm_object_gt, strict=True):
        np.testing.assert_allclose(s.ps_palm, ps0 @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    _, n = ep.surface.closest_points(ps0)
    d = np.linalg.norm(ep.surface.closest_points(ps0)[0] - ps0, axis=1)
    assert np.all(d < 1e-12) and n.shape == (4, 3)


def test_hand_object_in_meta_round_trips_as_a_hand_table(tmp_path):
    """A simulated episode carries its Hand in meta; the session keeps URDF, tips, fingertips."""
    from workbench.hand import Hand, TipSurface

    hand = Hand.from_urdf(
        URDF,
        tips={
            f: TipSurface("ellipsoid", [0.01, 0.011, 0.012]) for f in ("ff", "mf", "rf", "lf", "th")
        },
    )
    ep = dataclasses.replace(
        synthetic_episode(duration_s=0.1), hand_urdf=URDF, meta={"hand": hand, "seed": 1}
    )
    write_session(ep, tmp_path / "s")
    back = read_session(tmp_path / "s")
    h = back.meta["hand"]
    assert isinstance(h, Hand) and h.fingertips == hand.fingertips
    for f in hand.fingers:
        assert h.tips[f].shape == "ellipsoid"
        np.testing.assert_array_equal(h.tips[f].radii, [0.01, 0.011, 0.012])
    assert back.hand_urdf == tmp_path / "s" / "hand.urdf"
    q = {n: 0.2 for n in hand.joint_names}
    for f, T in hand.fk(q).items():
        np.testing.assert_allclose(h.fk(q)[f], T, atol=1e-15)
