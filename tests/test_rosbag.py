"""ROS 2 bags: session -> bag -> session round trips (sqlite3, MCAP), foreign bags, mappings."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from test_session import URDF, rich_episode

from workbench.cli import main
from workbench.errors import SessionError
from workbench.geometry import make_T, rot_x
from workbench.rosbag import TopicMap, default_topics_toml, export_bag, import_bag
from workbench.session import SessionWriter, read_session, write_session


def assert_sessions_equal(a, b, *, time_tol: float = 1e-9) -> None:
    """Two episodes read from sessions hold the same data (times to ``time_tol`` s)."""
    assert len(a.tactile) == len(b.tactile)
    for sa, sb in zip(a.tactile, b.tactile, strict=True):
        assert abs(sa.t - sb.t) <= time_tol and sa.fingers == sb.fingers
        for name in ("ps_palm", "ps_sensor", "normals_palm", "forces_palm", "Rs_palm_sensor"):
            va, vb = getattr(sa, name), getattr(sb, name)
            assert (va is None) == (vb is None), name
            if va is not None:
                np.testing.assert_allclose(va, vb, rtol=0, atol=1e-15 if name[0] == "R" else 0)
    for name in ("gt_t",):
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None) == (vb is None)
        if va is not None:
            np.testing.assert_allclose(va, vb, atol=time_tol, rtol=0)
    if a.Ts_palm_object_gt is not None:
        np.testing.assert_allclose(a.Ts_palm_object_gt, b.Ts_palm_object_gt, atol=1e-15)
    np.testing.assert_array_equal(a.T_palm_object_initial, b.T_palm_object_initial)
    assert a.surface.kind == b.surface.kind
    np.testing.assert_allclose(a.surface.to_trimesh().vertices, b.surface.to_trimesh().vertices)
    assert (a.camera is None) == (b.camera is None)
    if a.camera is not None:
        for f in ("K", "dist", "T_palm_camera"):
            np.testing.assert_allclose(getattr(a.camera, f), getattr(b.camera, f), atol=1e-15)
        assert (a.camera.width, a.camera.height) == (b.camera.width, b.camera.height)
    assert (a.marker is None) == (b.marker is None)
    if a.joints is not None:
        assert a.joints.names == b.joints.names
        np.testing.assert_array_equal(a.joints.q, b.joints.q)
    assert (a.frames is None) == (b.frames is None)
    if a.frames is not None:
        assert len(a.frames) == len(b.frames)
        np.testing.assert_allclose(a.frames.times, b.frames.times, atol=time_tol, rtol=0)
        for i in range(len(a.frames)):
            np.testing.assert_array_equal(a.frames.get(i), b.frames.get(i))
        np.testing.assert_array_equal(a.frames.visible_fraction, b.frames.visible_fraction)


@pytest.fixture(scope="module")
def rich_session(tmp_path_factory) -> Path:
    import trimesh

    from workbench.tactile.surfaces import MeshSurface

    d = tmp_path_factory.mktemp("rich") / "session"
    ep = dataclasses.replace(
        rich_episode(),
        surface=MeshSurface(trimesh.creation.box((0.03, 0.03, 0.06))),
        hand_urdf=URDF,
    )
    write_session(ep, d)
    # wrench readings too (the sensor-level streams travel beside the contacts)
    text = "t,finger,fx,fy,fz,mx,my,mz\n" + "".join(
        f"{k * 0.02!r},ff,0.5,0.25,-1.5,0.001,0.0,{k * 1e-4!r}\n" for k in range(5)
    )
    (d / "wrench.csv").write_text(text)
    return d


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("image_format", ["compressed", "raw"])
def test_session_bag_session_round_trip(rich_session, tmp_path, storage, image_format):
    bag = tmp_path / "bag"
    counts = export_bag(
        rich_session, bag, storage=storage, topics=TopicMap(image_format=image_format)
    )
    image_topic = "/camera/image_raw" + ("/compressed" if image_format == "compressed" else "")
    assert counts[image_topic] == 10
    assert counts["/workbench/wrench/ff"] == 5
    assert counts["/tf"] == counts["/workbench/contacts/th"] == 51  # fingertip frames
    out = tmp_path / "back"
    import_bag(bag, out)
    a, b = read_session(rich_session), read_session(out)
    assert_sessions_equal(a, b)
    assert (out / "wrench.csv").read_text() == (rich_session / "wrench.csv").read_text()
    assert (out / "hand.urdf").read_text() == URDF.read_text()
    assert b.meta["seed"] == 3


def test_sqlite3_bag_is_a_standard_rosbag2(rich_session, tmp_path):
    """Read the .db3 with plain sqlite3 (no rosbags): topics, types and counts as documented."""
    bag = tmp_path / "bag"
    export_bag(rich_session, bag, storage="sqlite3")
    (db,) = bag.glob("*.db3")
    assert (bag / "metadata.yaml").is_file()
    con = sqlite3.connect(db)
    topics = dict(con.execute("select name, type from topics").fetchall())
    assert topics["/workbench/contacts/th"] == "geometry_msgs/msg/PointStamped"
    assert topics["/workbench/ground_truth"] == "geometry_msgs/msg/PoseStamped"
    assert topics["/workbench/wrench/ff"] == "geometry_msgs/msg/WrenchStamped"
    assert topics["/joint_states"] == "sensor_msgs/msg/JointState"
    assert topics["/camera/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert topics["/camera/camera_info"] == "sensor_msgs/msg/CameraInfo"
    assert topics["/workbench/session"] == "std_msgs/msg/String"
    assert topics["/workbench/object_mesh"] == "shape_msgs/msg/Mesh"
    n = con.execute(
        "select count(*) from messages m join topics t on m.topic_id = t.id "
        "where t.name = '/workbench/contacts/ff'"
    ).fetchone()[0]
    assert n == len(read_session(rich_session).tactile)


def test_mcap_bag_reads_with_the_mcap_library(rich_session, tmp_path):
    """An independent reader (mcap + mcap-ros2-support) decodes what we wrote."""
    mcap_reader = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_ros2.decoder")
    bag = tmp_path / "bag"
    export_bag(rich_session, bag, storage="mcap")
    (f,) = bag.glob("*.mcap")
    ep = read_session(rich_session)
    got = {}
    with open(f, "rb") as fh:
        r = mcap_reader.make_reader(fh, decoder_factories=[decoder.DecoderFactory()])
        for _, channel, message, msg in r.iter_decoded_messages(
            topics=["/workbench/contacts/mf", "/workbench/session"]
        ):
            if channel.topic == "/workbench/session":
                doc = json.loads(msg.data)
                continue
            got[message.log_time] = [msg.point.x, msg.point.y, msg.point.z]
            assert msg.header.frame_id == "palm"
    assert doc["object"] == {"mesh": "object.ply"}
    assert doc["marker"]["id"] == 7
    for s in ep.tactile:
        i = s.fingers.index("mf")
        np.testing.assert_array_equal(got[round(s.t * 1e9)], s.ps_palm[i])


def _foreign_bag(path: Path, storage: str = "mcap") -> dict:
    """A bag as a robot would record it: its own topic names, epoch stamps, no session topic,
    wrenches + joints (no contacts), a camera with CameraInfo and /tf_static."""
    import cv2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    V = T["geometry_msgs/msg/Vector3"]
    t0 = 1_700_000_000 * 10**9
    info = {"t0": t0, "img": np.full((6, 8, 3), 40, np.uint8)}
    info["img"][2:4, 3:6] = (200, 10, 90)

    def hdr(ns, frame):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with Writer(path, version=8, storage_plugin=plugin) as w:
        cw = {
            f: w.add_connection(f"/hand/{f}/ft", "geometry_msgs/msg/WrenchStamped", typestore=ts)
            for f in ("ff", "th")
        }
        cj = w.add_connection("/hand/joints", "sensor_msgs/msg/JointState", typestore=ts)
        ci = w.add_connection("/cam/info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        cc = w.add_connection(
            "/cam/rgb/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts
        )
        cr = w.add_connection("/cam/rgb", "sensor_msgs/msg/Image", typestore=ts)
        ct = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        ok, png = cv2.imencode(".png", cv2.cvtColor(info["img"], cv2.COLOR_RGB2BGR))
        for k in range(3):
            ns = t0 + k * 10_000_000
            for f, c in cw.items():
                m = T["geometry_msgs/msg/WrenchStamped"](
                    header=hdr(ns, f"{f}_sensor"),
                    wrench=T["geometry_msgs/msg/Wrench"](
                        force=V(x=0.0, y=0.0, z=-1.0 - k), torque=V(x=0.0, y=0.0, z=0.0)
                    ),
                )
                w.write(c, ns, ts.serialize_cdr(m, m.__msgtype__))
            m = T["sensor_msgs/msg/JointState"](
                header=hdr(ns, ""),
                name=["thj0", "ffj0", "ffj1", "ffj2", "ffj3", "thj1", "thj2", "thj3", "thj4"],
                position=np.array([-0.1 * k, 0.1 * k, 0.1, 0.2, 0.0, 0.0, 0.0, 0.3, 0.0]),
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )
            w.write(cj, ns, ts.serialize_cdr(m, m.__msgtype__))
        ns = t0 + 5_000_000
        K = np.array([50.0, 0, 3.5, 0, 50.0, 2.5, 0, 0, 1])
        m = T["sensor_msgs/msg/CameraInfo"](
            header=hdr(ns, "cam_optical"),
            height=6,
            width=8,
            distortion_model="plumb_bob",
            d=np.array([0.1, 0.0, 0.0, 0.0, 0.0]),
            k=K,
            r=np.eye(3).ravel(),
            p=np.zeros(12),
            binning_x=0,
            binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )
        w.write(ci, ns, ts.serialize_cdr(m, m.__msgtype__))
        m = T["sensor_msgs/msg/CompressedImage"](
            header=hdr(ns, "cam_optical"),
            format="rgb8; png compressed bgr8",
            data=np.frombuffer(png.tobytes(), np.uint8),
        )
        w.write(cc, ns, ts.serialize_cdr(m, m.__msgtype__))
        bgr = cv2.cvtColor(info["img"], cv2.COLOR_RGB2BGR)
        m = T["sensor_msgs/msg/Image"](
            header=hdr(ns + 1000, "cam_optical"),
            height=6,
            width=8,
            encoding="bgr8",
            is_bigendian=0,
            step=8 * 3 + 4,  # padded rows, as some drivers send
            data=np.concatenate([np.pad(bgr.reshape(6, 24), ((0, 0), (0, 4)))]).ravel(),
        )
        w.write(cr, ns + 1000, ts.serialize_cdr(m, m.__msgtype__))
        Tpc = make_T(rot_x(np.pi), [0.0, 0.0, 0.3])
        info["T_palm_camera"] = Tpc
        tr = T["geometry_msgs/msg/TransformStamped"](
            header=hdr(t0, "palm"),
            child_frame_id="cam_optical",
            transform=T["geometry_msgs/msg/Transform"](
                translation=V(x=0.0, y=0.0, z=0.3),
                rotation=T["geometry_msgs/msg/Quaternion"](x=1.0, y=0.0, z=0.0, w=0.0),
            ),
        )
        m = T["tf2_msgs/msg/TFMessage"](transforms=[tr])
        w.write(ct, t0, ts.serialize_cdr(m, m.__msgtype__))
    return info


def test_foreign_bag_with_topic_mapping_and_meta(tmp_path):
    bag = tmp_path / "robot_bag"
    info = _foreign_bag(bag)
    mapping = tmp_path / "lab.toml"
    mapping.write_text(
        '[topics]\nwrench = "/hand/{finger}/ft"\njoint_states = "/hand/joints"\n'
        'camera_info = "/cam/info"\nimage_compressed = "/cam/rgb/compressed"\n'
        'image = "/cam/rgb"\ncontacts = ""\n'
    )
    meta = tmp_path / "meta" / "session.toml"
    meta.parent.mkdir()
    meta.write_text(
        'name = "lab"\n[object]\nprimitive = "sphere"\nradius = 0.03\n'
        "[initial]\nT_palm_object = [[1,0,0,0],[0,1,0,0],[0,0,1,0.1],[0,0,0,1]]\n"
        '[marker]\ndictionary = "DICT_4X4_50"\nid = 1\nsize = 0.02\n'
        "T_object_marker = [[1,0,0,0],[0,1,0,0],[0,0,1,0.03],[0,0,0,1]]\n"
        f'[hand]\nurdf = "{URDF}"\n'
    )
    out = tmp_path / "lab_session"
    counts = import_bag(bag, out, topics=TopicMap.from_toml(mapping), meta=meta)
    assert counts == {"wrench": 3, "joints": 3, "image": 1}  # compressed preferred over raw
    # wrench.csv + joints.csv, no contacts: the reader computes them (Eq 17-18)
    assert not (out / "contacts.csv").exists()
    assert (out / "hand.urdf").read_text() == URDF.read_text()  # copied into the session
    rows = (out / "wrench.csv").read_text().splitlines()
    assert rows[0] == "t,finger,fx,fy,fz,mx,my,mz"
    assert rows[1].startswith("0.0,ff,0.0,0.0,-1.0")  # time origin: the first stamp
    assert rows[-1].startswith("0.02,th,0.0,0.0,-3.0")
    joints = (out / "joints.csv").read_text().splitlines()
    assert joints[0] == "t,thj0,ffj0,ffj1,ffj2,ffj3,thj1,thj2,thj3,thj4"
    assert joints[2] == "0.01,-0.1,0.1,0.1,0.2,0.0,0.0,0.0,0.3,0.0"
    ep = read_session(out)
    assert [s.fingers for s in ep.tactile] == [("ff", "th")] * 3
    import tomllib

    doc = tomllib.loads((out / "session.toml").read_text())
    assert doc["name"] == "lab" and doc["marker"]["id"] == 1
    np.testing.assert_allclose(doc["camera"]["K"], [[50, 0, 3.5], [0, 50, 2.5], [0, 0, 1]])
    np.testing.assert_allclose(doc["camera"]["T_palm_camera"], info["T_palm_camera"], atol=1e-12)
    assert doc["camera"]["dist"] == [0.1, 0.0, 0.0, 0.0, 0.0]
    frames = (out / "frames.csv").read_text().splitlines()
    assert len(frames) == 2 and frames[1].startswith("0.005,")
    import cv2

    img = cv2.cvtColor(cv2.imread(str(out / "frames" / "000000.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(img, info["img"])  # the compressed bytes, kept as they were
    # without the compressed topic, the raw bgr8 image (rows padded) is decoded
    raw_only = dataclasses.replace(TopicMap.from_toml(mapping), image_compressed="")
    import_bag(bag, tmp_path / "raw", topics=raw_only, meta=meta)
    frames = (tmp_path / "raw" / "frames.csv").read_text().splitlines()
    assert len(frames) == 2 and frames[1].startswith("0.005001,")
    img = cv2.cvtColor(
        cv2.imread(str(tmp_path / "raw" / "frames" / "000000.png")), cv2.COLOR_BGR2RGB
    )
    np.testing.assert_array_equal(img, info["img"])


def _hand_bag(tmp_path, n, joint_ns, wrench_ns):
    """A robot bag of the shadow-like hand at mid-range joints: joint_states at the stamps
    ``joint_ns`` and the ff fingertip's wrench (a 3 N press along ``-n`` at the tip surface
    point ``radius n``) at ``wrench_ns`` [ns after 5 s], and a meta file with [hand]:
    ``(bag, meta, hand, Ts)``, ``Ts`` the fingertip frames."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from workbench.hand import Hand
    from workbench.tactile.sensing import SphereTip, synthesize_wrench

    hand = Hand.from_urdf(URDF)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    q = dict(zip(hand.joint_names, 0.5 * (hand.lower + hand.upper), strict=True))
    F, M = synthesize_wrench(SphereTip(hand.tips["ff"].radius), hand.tips["ff"].radius * n, -3 * n)
    V = T["geometry_msgs/msg/Vector3"]

    def header(ns):
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=ns), frame_id=""
        )

    bag = tmp_path / "bag"
    with Writer(bag, version=9) as w:
        cw = w.add_connection(
            "/workbench/wrench/ff", "geometry_msgs/msg/WrenchStamped", typestore=ts
        )
        cj = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        for ns in joint_ns:
            m = T["sensor_msgs/msg/JointState"](
                header=header(ns),
                name=list(q),
                position=np.array(list(q.values())),
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )
            w.write(cj, 0, ts.serialize_cdr(m, m.__msgtype__))
        for ns in wrench_ns:
            m = T["geometry_msgs/msg/WrenchStamped"](
                header=header(ns),
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=V(x=F[0], y=F[1], z=F[2]), torque=V(x=M[0], y=M[1], z=M[2])
                ),
            )
            w.write(cw, 0, ts.serialize_cdr(m, m.__msgtype__))
    meta = tmp_path / "m.toml"
    meta.write_text(
        '[object]\nprimitive = "sphere"\nradius = 0.03\n'
        "[initial]\nT_palm_object = [[1,0,0,0],[0,1,0,0],[0,0,1,0.1],[0,0,0,1]]\n"
        f'[hand]\nurdf = "{URDF}"\n'
    )
    return bag, meta, hand, hand.fk(q)


def test_foreign_bag_sensor_chain_with_hand_gives_contacts(tmp_path):
    """A robot bag with only wrenches and joints, plus a [hand]: replayable contacts."""
    n = np.array([0.0, -1.0, 0.2]) / np.linalg.norm([0.0, -1.0, 0.2])
    bag, meta, hand, Ts = _hand_bag(tmp_path, n, [0, 1000], [0, 1000])
    out = tmp_path / "s"
    import_bag(bag, out, meta=meta)
    ep = read_session(out)
    assert [s.t for s in ep.tactile] == [0.0, 1e-6]  # stamps from the headers, from the first
    expected = Ts["ff"][:3, :3] @ (hand.tips["ff"].radius * n) + Ts["ff"][:3, 3]
    np.testing.assert_allclose(ep.tactile[0].ps_palm[0], expected, atol=1e-9)


_LAB_TOPICS = '[topics]\nwrench = "/hand/{finger}/ft"\njoint_states = "/hand/joints"\n'


def test_bag_without_session_topic_needs_meta(tmp_path, capsys):
    bag = tmp_path / "robot_bag"
    _foreign_bag(bag, storage="sqlite3")
    mapping = tmp_path / "lab.toml"
    mapping.write_text(_LAB_TOPICS)
    with pytest.raises(SessionError, match=r"no /workbench/session topic.*--meta SESSION.toml"):
        import_bag(bag, tmp_path / "out", topics=TopicMap.from_toml(mapping))
    assert not (tmp_path / "out").exists()
    # the CLI says the same in one line, naming its flag
    argv = ["bag", "import", str(bag), "--out", str(tmp_path / "o"), "--topics", str(mapping)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--meta" in err[0] and "meta=" not in err[0].split("--meta")[0]
    assert not (tmp_path / "o").exists()


def test_bag_with_none_of_the_mapped_topics_lists_its_topics(tmp_path, capsys):
    """The default mapping on a robot's bag: the error names the bag's topics and types, the
    --topics flag, and a mapping guessed from the message types; no session folder is left."""
    bag = tmp_path / "robot_bag"
    _foreign_bag(bag)
    meta = tmp_path / "session.toml"
    meta.write_text(
        '[object]\nprimitive = "sphere"\nradius = 0.03\n'
        "[initial]\nT_palm_object = [[1,0,0,0],[0,1,0,0],[0,0,1,0.1],[0,0,0,1]]\n"
    )
    out = tmp_path / "out"
    assert main(["bag", "import", str(bag), "--out", str(out), "--meta", str(meta)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    line = err[0]
    assert "no tactile data" in line and "--topics" in line
    for topic, kind in [
        ("/hand/ff/ft", "geometry_msgs/msg/WrenchStamped"),
        ("/hand/joints", "sensor_msgs/msg/JointState"),
        ("/cam/info", "sensor_msgs/msg/CameraInfo"),
    ]:
        assert f"{topic} ({kind})" in line
    assert 'wrench = "/hand/{finger}/ft"' in line and 'joint_states = "/hand/joints"' in line
    assert not out.exists()
    # the guessed mapping is the one that works
    mapping = tmp_path / "lab.toml"
    mapping.write_text(_LAB_TOPICS)
    with pytest.raises(SessionError, match=r"does not read back \(removed\).*\[hand\]"):
        import_bag(bag, out, topics=TopicMap.from_toml(mapping), meta=meta)
    assert not out.exists()  # wrenches without a hand: refused, and nothing half-written


def test_failed_import_leaves_an_existing_folder_alone(tmp_path):
    bag = tmp_path / "robot_bag"
    _foreign_bag(bag)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("not a session")
    mapping = tmp_path / "lab.toml"
    mapping.write_text(_LAB_TOPICS)
    meta = tmp_path / "meta.toml"
    meta.write_text(
        '[object]\nprimitive = "sphere"\nradius = 0.03\n'
        "[initial]\nT_palm_object = [[1,0,0,0],[0,1,0,0],[0,0,1,0.1],[0,0,0,1]]\n"
    )
    with pytest.raises(ValueError, match="not empty"):
        import_bag(bag, out, topics=TopicMap.from_toml(mapping), meta=meta)
    assert (out / "notes.txt").read_text() == "not a session"


def test_topic_map_validation(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text('[topics]\nwrenches = "/x/{finger}"\n')
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['wrenches'\]"):
        TopicMap.from_toml(bad)
    bad.write_text('[topics]\nwrench = "/x/ft"\n')
    with pytest.raises(ValueError, match=r"wrench: expected one '\{finger\}'"):
        TopicMap.from_toml(bad)
    bad.write_text('[topics]\nground_truth = "/joint_states"\n')
    with pytest.raises(ValueError, match="same topic is used twice"):
        TopicMap.from_toml(bad)
    bad.write_text('[options]\nimage_format = "jpeg"\n')
    with pytest.raises(ValueError, match="image_format"):
        TopicMap.from_toml(bad)
    # the printed defaults read back as the defaults
    good = tmp_path / "defaults.toml"
    good.write_text(default_topics_toml())
    assert TopicMap.from_toml(good) == TopicMap()


def test_bag_cli_export_import(rich_session, tmp_path, capsys):
    bag = tmp_path / "bag"
    assert main(["bag", "export", str(rich_session), "--out", str(bag), "--storage", "mcap"]) == 0
    assert "exported" in capsys.readouterr().out
    assert main(["bag", "import", str(bag), "--out", str(tmp_path / "s")]) == 0
    assert_sessions_equal(read_session(rich_session), read_session(tmp_path / "s"))
    # a second export onto the same bag is refused in one line, exit 2
    assert main(["bag", "export", str(rich_session), "--out", str(bag)]) == 2
    err = capsys.readouterr().err.strip()
    assert "exists already" in err and "\n" not in err


def test_export_rejects_negative_times(tmp_path):
    with SessionWriter(
        tmp_path / "s",
        object_spec={"primitive": "sphere", "radius": 0.02},
        T_palm_object_initial=np.eye(4),
    ) as w:
        from workbench.episode import TactileSample

        w.write_contacts(TactileSample(-0.5, ("ff",), [[0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="times >= 0"):
        export_bag(tmp_path / "s", tmp_path / "bag")


@pytest.mark.parametrize(
    "q",
    [
        (-7.5e182, 0.7, -0.02, 0.02),  # finite, but its norm overflows (a fuzzed bag had it)
        (float("nan"), 0.0, 0.0, 1.0),
        (0.0, 0.0, 0.0, 0.0),
    ],
)
def test_a_bags_degenerate_orientation_is_a_session_error_naming_where(q):
    from types import SimpleNamespace

    from workbench.rosbag import _checked_pose

    where = "x.db3: topic /object/pose at t=0.5"
    quat = SimpleNamespace(w=q[0], x=q[1], y=q[2], z=q[3])
    with pytest.raises(SessionError, match="topic /object/pose at t=0.5: not a pose"):
        _checked_pose(where, SimpleNamespace(x=0.0, y=0.0, z=0.1), quat)


def test_a_bags_pose_is_the_transform_of_its_position_and_quaternion():
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from workbench.rosbag import _checked_pose

    r = Rotation.from_rotvec([0.1, -0.2, 0.3])
    x, y, z, w = r.as_quat()
    T = _checked_pose(
        "here", SimpleNamespace(x=0.01, y=0.02, z=0.03), SimpleNamespace(w=w, x=x, y=y, z=z)
    )
    np.testing.assert_allclose(T[:3, :3], r.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.01, 0.02, 0.03])
    with pytest.raises(SessionError, match="position must be finite"):
        _checked_pose(
            "here", SimpleNamespace(x=float("inf"), y=0, z=0), SimpleNamespace(w=1, x=0, y=0, z=0)
        )


def test_a_bag_with_two_joint_states_at_one_stamp_is_one_clear_error(tmp_path):
    """Two joint_states messages with the same header stamp (found by fuzzing: the session
    writer's "time must increase" escaped as a bare ValueError): one SessionError naming
    the bag, the stream and the time, and no half-written session left."""
    from workbench.errors import SessionError

    bag, meta, _, _ = _hand_bag(tmp_path, np.array([0.0, -1.0, 0.0]), [0, 0], [0])
    out = tmp_path / "s"
    with pytest.raises(
        SessionError, match=r"bag: joints message at t=0\.0 s: .*time must increase"
    ):
        import_bag(bag, out, meta=meta)
    assert not out.exists()
