"""ROS 2 bags <-> session folders, through ``rosbags`` (no ROS install needed).

:func:`export_bag` writes a session folder (``workbench.session``) to a ROS 2 bag in sqlite3
or MCAP storage; :func:`import_bag` reads a bag (ours or one recorded on a robot) back into a
session folder. Which topic carries what is a :class:`TopicMap`, configurable from a TOML
file (``[topics]`` and ``[options]`` tables; ``workbench bag topics`` prints the defaults):

=================  ==========================================  ================================
key                default topic                               message
=================  ==========================================  ================================
session            /workbench/session                          std_msgs/String (session.toml
                                                               as JSON: object, initial pose,
                                                               camera, marker, hand, meta)
object_mesh        /workbench/object_mesh                      shape_msgs/Mesh (mesh objects)
robot_description  /robot_description                          std_msgs/String (hand URDF)
contacts           /workbench/contacts/{finger}                geometry_msgs/PointStamped,
                                                               palm frame; messages sharing a
                                                               stamp are one tactile sample
contacts_sensor    /workbench/contacts_sensor/{finger}         geometry_msgs/PointStamped,
                                                               fingertip frame (sx,sy,sz)
contact_normals    /workbench/contact_normals/{finger}         geometry_msgs/Vector3Stamped
contact_forces     /workbench/contact_forces/{finger}          geometry_msgs/Vector3Stamped
wrench             /workbench/wrench/{finger}                  geometry_msgs/WrenchStamped,
                                                               fingertip sensor frame
joint_states       /joint_states                               sensor_msgs/JointState
ground_truth       /workbench/ground_truth                     geometry_msgs/PoseStamped
                                                               (T_palm_object)
image              /camera/image_raw                           sensor_msgs/Image (rgb8)
image_compressed   /camera/image_raw/compressed                sensor_msgs/CompressedImage
camera_info        /camera/camera_info                         sensor_msgs/CameraInfo
tf_static          /tf_static                                  tf2_msgs/TFMessage (palm ->
                                                               camera optical frame)
tf                 /tf                                         tf2_msgs/TFMessage, per tactile
                                                               sample: palm -> fingertip frame
                                                               (Rs_palm_sensor, sqw..sqz)
=================  ==========================================  ================================

``{finger}`` stands for a finger name (``[A-Za-z0-9_]+``); an empty topic turns a stream off.
Message stamps are the session times, quantized to 1 ns (header stamps, and the bag's receive
time). A bag without the session topic (recorded on a robot) needs the object and initial
pose from a session.toml given as ``meta=``; the camera then comes from CameraInfo and
/tf_static when the meta file has no ``[camera]``.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .errors import SessionError
from .geometry import (
    R_to_quat_wxyz,
    T_to_pos_quat,
    check_transform,
    pos_quat_to_T,
)
from .session import (
    CONTACTS_CSV,
    SESSION_TOML,
    WRENCH_CSV,
    SessionFrames,
    SessionWriter,
    _read_wrench,
    load_session_toml,
    read_session,
)

__all__ = ["TopicMap", "export_bag", "import_bag", "default_topics_toml"]

Storage = Literal["sqlite3", "mcap"]

_FINGER_PATTERN = "(?P<finger>[A-Za-z0-9_]+)"
#: Key of the session JSON that carries what session.toml does not (per-frame visibility).
_BAG_EXTRA = "_workbench_bag"


@dataclass(frozen=True)
class TopicMap:
    """Where each session stream goes in a bag (see the module docstring for the defaults).

    Topic keys with ``{finger}`` are templates; ``""`` disables a stream. ``image_format``
    chooses what export writes: ``"compressed"`` (the frame files as they are, PNG/JPEG, in
    CompressedImage) or ``"raw"`` (decoded rgb8 Image). Import reads both.
    ``palm_frame``, ``camera_frame``, ``fingertip_frame`` are the frame_ids written.
    """

    session: str = "/workbench/session"
    object_mesh: str = "/workbench/object_mesh"
    robot_description: str = "/robot_description"
    contacts: str = "/workbench/contacts/{finger}"
    contacts_sensor: str = "/workbench/contacts_sensor/{finger}"
    contact_normals: str = "/workbench/contact_normals/{finger}"
    contact_forces: str = "/workbench/contact_forces/{finger}"
    wrench: str = "/workbench/wrench/{finger}"
    joint_states: str = "/joint_states"
    ground_truth: str = "/workbench/ground_truth"
    image: str = "/camera/image_raw"
    image_compressed: str = "/camera/image_raw/compressed"
    camera_info: str = "/camera/camera_info"
    tf_static: str = "/tf_static"
    tf: str = "/tf"
    image_format: str = "compressed"
    palm_frame: str = "palm"
    camera_frame: str = "camera_optical_frame"
    fingertip_frame: str = "{finger}_tip"

    _TEMPLATES = ("contacts", "contacts_sensor", "contact_normals", "contact_forces", "wrench")
    _OPTIONS = ("image_format", "palm_frame", "camera_frame", "fingertip_frame")

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, str):
                raise ValueError(f"topic map {f.name}: expected a string, got {v!r}")
        for k in self._TEMPLATES:
            v = getattr(self, k)
            if v and v.count("{finger}") != 1:
                raise ValueError(f"topic map {k}: expected one '{{finger}}' in {v!r}")
        if self.image_format not in ("compressed", "raw"):
            raise ValueError(
                f"topic map image_format: expected 'compressed' or 'raw', got {self.image_format!r}"
            )
        topics = [getattr(self, f.name) for f in fields(self) if f.name not in self._OPTIONS]
        used = [t for t in topics if t]
        dup = sorted({t for t in used if used.count(t) > 1})
        if dup:
            raise ValueError(f"topic map: the same topic is used twice: {dup}")

    @classmethod
    def from_toml(cls, path: str | Path) -> TopicMap:
        """Read ``[topics]`` (and optional ``[options]``) tables; unknown keys are an error."""
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{p}: invalid TOML: {e}") from None
        extra = sorted(set(doc) - {"topics", "options"})
        if extra:
            raise ValueError(f"{p}: unknown table(s) {extra}; expected [topics] and [options]")
        names = {f.name for f in fields(cls)}
        kw: dict[str, Any] = {}
        for table, allowed in (
            ("topics", names - set(cls._OPTIONS)),
            ("options", set(cls._OPTIONS)),
        ):
            t = doc.get(table, {})
            bad = sorted(set(t) - allowed)
            if bad:
                raise ValueError(f"{p}: [{table}] unknown key(s) {bad}; expected {sorted(allowed)}")
            kw.update(t)
        try:
            return cls(**kw)
        except ValueError as e:
            raise ValueError(f"{p}: {e}") from None

    def topic(self, key: str, finger: str | None = None) -> str:
        v = getattr(self, key)
        return v.replace("{finger}", finger) if finger is not None else v

    def matcher(self, key: str) -> re.Pattern[str] | None:
        v = getattr(self, key)
        if not v:
            return None
        a, b = v.split("{finger}")
        return re.compile("^" + re.escape(a) + _FINGER_PATTERN + re.escape(b) + "$")


def default_topics_toml() -> str:
    """The default topic mapping as a TOML file to edit."""
    m = TopicMap()
    d = asdict(m)
    lines = ["# workbench bag topic mapping (empty string: stream off)", "[topics]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in d.items() if k not in TopicMap._OPTIONS]
    lines += ["", "[options]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in d.items() if k in TopicMap._OPTIONS]
    return "\n".join(lines) + "\n"


# =========================================================================== helpers


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def _sec(ns: int) -> float:
    return ns / 1e9


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    try:
        return {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    except KeyError:
        raise ValueError(f"storage: expected 'sqlite3' or 'mcap', got {storage!r}") from None


class _Out:
    """Collects messages, then writes them in time order to a bag."""

    def __init__(self, ts: Any) -> None:
        self.ts = ts
        self.conns: dict[str, str] = {}  # topic -> msgtype
        self.msgs: list[tuple[int, int, str, Any]] = []

    def add(self, topic: str, ns: int, msg: Any) -> None:
        if not topic:
            return
        t = msg.__msgtype__
        if self.conns.setdefault(topic, t) != t:
            raise ValueError(f"topic {topic} would carry two message types")
        self.msgs.append((ns, len(self.msgs), topic, msg))

    def write(self, path: Path, storage: str) -> dict[str, int]:
        from rosbags.rosbag2 import Writer

        self.msgs.sort(key=lambda m: (m[0], m[1]))
        counts: dict[str, int] = defaultdict(int)
        with Writer(path, version=9, storage_plugin=_storage_plugin(storage)) as w:
            conns = {
                topic: w.add_connection(topic, mt, typestore=self.ts)
                for topic, mt in self.conns.items()
            }
            for ns, _, topic, msg in self.msgs:
                w.write(conns[topic], ns, self.ts.serialize_cdr(msg, msg.__msgtype__))
                counts[topic] += 1
        return dict(counts)


# =========================================================================== export


def export_bag(
    session_dir: str | Path,
    bag_path: str | Path,
    *,
    storage: Storage = "sqlite3",
    topics: TopicMap | None = None,
) -> dict[str, int]:
    """Write a session folder to a new ROS 2 bag folder ``bag_path``.

    The session is read (and so checked) first. Streams written: the session metadata, the
    mesh (mesh objects), the hand URDF, contacts (with their optional sensor points, normals
    and forces) when the session has contacts.csv, wrench, joints, ground truth, camera
    frames, CameraInfo and the palm -> camera transform. Times must be >= 0.
    Returns ``{topic: message count}``.
    """
    m = topics or TopicMap()
    d = Path(session_dir)
    bag = Path(bag_path)
    if bag.exists():
        raise ValueError(f"{bag} exists already; a bag is never overwritten")
    ep = read_session(d)
    doc = load_session_toml(d)
    notes = ep.meta["session"]
    ts = _typestore()
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    Vec = T["geometry_msgs/msg/Vector3"]
    Point = T["geometry_msgs/msg/Point"]
    Str = T["std_msgs/msg/String"]

    all_t: list[float] = [s.t for s in ep.tactile]
    if ep.gt_t is not None:
        all_t += list(ep.gt_t)
    if ep.joints is not None:
        all_t += list(ep.joints.t)
    if ep.frames is not None:
        all_t += list(ep.frames.times)
    if all_t and min(all_t) < 0:
        raise ValueError(f"{d}: bag export needs times >= 0 s, got {min(all_t)}")
    t_first = _ns(min(all_t)) if all_t else 0

    def header(ns: int, frame: str) -> Any:
        return Header(
            stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame
        )

    out = _Out(ts)
    payload = dict(doc)
    if isinstance(ep.frames, SessionFrames) and np.isfinite(ep.frames.visible_fraction).any():
        vis = ep.frames.visible_fraction
        payload[_BAG_EXTRA] = {
            "frames_visible_fraction": [None if not np.isfinite(v) else float(v) for v in vis]
        }
    out.add(m.session, t_first, Str(data=json.dumps(payload, default=str)))
    if ep.surface.kind == "mesh" and m.object_mesh:
        mesh = ep.surface.to_trimesh()
        Tri = T["shape_msgs/msg/MeshTriangle"]
        out.add(
            m.object_mesh,
            t_first,
            T["shape_msgs/msg/Mesh"](
                triangles=[Tri(vertex_indices=np.asarray(f, dtype=np.uint32)) for f in mesh.faces],
                vertices=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in mesh.vertices],
            ),
        )
    if ep.hand_urdf is not None:
        out.add(m.robot_description, t_first, Str(data=Path(ep.hand_urdf).read_text()))

    if notes.get("contacts_source") == CONTACTS_CSV:
        PS = T["geometry_msgs/msg/PointStamped"]
        V3S = T["geometry_msgs/msg/Vector3Stamped"]
        for s in ep.tactile:
            ns = _ns(s.t)
            for i, f in enumerate(s.fingers):
                x, y, z = map(float, s.ps_palm[i])
                out.add(
                    m.topic("contacts", f),
                    ns,
                    PS(header=header(ns, m.palm_frame), point=Point(x=x, y=y, z=z)),
                )
                tip = m.fingertip_frame.replace("{finger}", f)
                for key, attr, cls, frame in (
                    ("contacts_sensor", "ps_sensor", "point", tip),
                    ("contact_normals", "normals_palm", "vector", m.palm_frame),
                    ("contact_forces", "forces_palm", "vector", m.palm_frame),
                ):
                    v = getattr(s, attr)
                    if v is None or not getattr(m, key):
                        continue
                    x, y, z = map(float, v[i])
                    msg = (
                        PS(header=header(ns, frame), point=Point(x=x, y=y, z=z))
                        if cls == "point"
                        else V3S(header=header(ns, frame), vector=Vec(x=x, y=y, z=z))
                    )
                    out.add(m.topic(key, f), ns, msg)
            if s.Rs_palm_sensor is not None and m.tf:
                out.add(m.tf, ns, _fingertip_tf(s, ns, m, header, T))
    if (d / WRENCH_CSV).is_file() and m.wrench:
        WS = T["geometry_msgs/msg/WrenchStamped"]
        W = T["geometry_msgs/msg/Wrench"]
        readings, _ = _read_wrench(d / WRENCH_CSV)
        for t, wr in readings:
            ns = _ns(t)
            for f, w in wr.items():
                fx, fy, fz, mx, my, mz = map(float, w)
                out.add(
                    m.topic("wrench", f),
                    ns,
                    WS(
                        header=header(ns, m.fingertip_frame.replace("{finger}", f)),
                        wrench=W(force=Vec(x=fx, y=fy, z=fz), torque=Vec(x=mx, y=my, z=mz)),
                    ),
                )
    if ep.joints is not None:
        JS = T["sensor_msgs/msg/JointState"]
        names = list(ep.joints.names)
        for k, t in enumerate(ep.joints.t):
            ns = _ns(t)
            out.add(
                m.joint_states,
                ns,
                JS(
                    header=header(ns, ""),
                    name=names,
                    position=np.asarray(ep.joints.q[k], dtype=np.float64),
                    velocity=np.zeros(0),
                    effort=np.zeros(0),
                ),
            )
    if ep.gt_t is not None:
        Pose = T["geometry_msgs/msg/Pose"]
        Quat = T["geometry_msgs/msg/Quaternion"]
        PoseS = T["geometry_msgs/msg/PoseStamped"]
        assert ep.Ts_palm_object_gt is not None
        ps, qs = T_to_pos_quat(ep.Ts_palm_object_gt)
        for k, t in enumerate(ep.gt_t):
            ns = _ns(t)
            (x, y, z), (qw, qx, qy, qz) = ps[k].tolist(), qs[k].tolist()
            out.add(
                m.ground_truth,
                ns,
                PoseS(
                    header=header(ns, m.palm_frame),
                    pose=Pose(
                        position=Point(x=x, y=y, z=z), orientation=Quat(x=qx, y=qy, z=qz, w=qw)
                    ),
                ),
            )
    if ep.camera is not None:
        cam = ep.camera
        info_t = [t_first] + ([_ns(t) for t in ep.frames.times] if ep.frames is not None else [])
        CI = T["sensor_msgs/msg/CameraInfo"]
        ROI = T["sensor_msgs/msg/RegionOfInterest"]
        P = np.zeros((3, 4))
        P[:, :3] = cam.K
        model = "rational_polynomial" if cam.dist.size > 5 else "plumb_bob"
        for ns in sorted(set(info_t)):
            out.add(
                m.camera_info,
                ns,
                CI(
                    header=header(ns, m.camera_frame),
                    height=cam.height,
                    width=cam.width,
                    distortion_model=model,
                    d=cam.dist.astype(np.float64),
                    k=cam.K.ravel().astype(np.float64),
                    r=np.eye(3).ravel(),
                    p=P.ravel(),
                    binning_x=0,
                    binning_y=0,
                    roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                ),
            )
        if m.tf_static:
            TS = T["geometry_msgs/msg/TransformStamped"]
            Tr = T["geometry_msgs/msg/Transform"]
            Quat = T["geometry_msgs/msg/Quaternion"]
            p, q = T_to_pos_quat(cam.T_palm_camera)
            out.add(
                m.tf_static,
                t_first,
                T["tf2_msgs/msg/TFMessage"](
                    transforms=[
                        TS(
                            header=header(t_first, m.palm_frame),
                            child_frame_id=m.camera_frame,
                            transform=Tr(
                                translation=Vec(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                rotation=Quat(
                                    x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])
                                ),
                            ),
                        )
                    ]
                ),
            )
    if isinstance(ep.frames, SessionFrames):
        _export_frames(out, ep.frames, m, header, T)
    return out.write(bag, storage)


def _fingertip_tf(s: Any, ns: int, m: TopicMap, header: Any, T: Any) -> Any:
    """palm -> fingertip frame of each finger of a sample, as one TFMessage.

    The rotation is ``Rs_palm_sensor``; the translation is the fingertip frame's origin
    ``p_palm - R p_sensor`` when the sensor point is known, else the contact point itself.
    """
    TS = T["geometry_msgs/msg/TransformStamped"]
    Tr = T["geometry_msgs/msg/Transform"]
    Quat = T["geometry_msgs/msg/Quaternion"]
    Vec = T["geometry_msgs/msg/Vector3"]
    qs = R_to_quat_wxyz(s.Rs_palm_sensor)
    transforms = []
    for i, f in enumerate(s.fingers):
        R = s.Rs_palm_sensor[i]
        o = s.ps_palm[i] - (R @ s.ps_sensor[i] if s.ps_sensor is not None else 0.0)
        qw, qx, qy, qz = map(float, qs[i])
        transforms.append(
            TS(
                header=header(ns, m.palm_frame),
                child_frame_id=m.fingertip_frame.replace("{finger}", f),
                transform=Tr(
                    translation=Vec(x=float(o[0]), y=float(o[1]), z=float(o[2])),
                    rotation=Quat(x=qx, y=qy, z=qz, w=qw),
                ),
            )
        )
    return T["tf2_msgs/msg/TFMessage"](transforms=transforms)


def _export_frames(out: _Out, frames: SessionFrames, m: TopicMap, header: Any, T: Any) -> None:
    import cv2

    for i, t in enumerate(frames.times):
        ns = _ns(t)
        path = frames.paths[i]
        if m.image_format == "compressed":
            data = path.read_bytes()
            ext = path.suffix.lower().lstrip(".")
            fmt = {"jpg": "jpeg"}.get(ext, ext)
            out.add(
                m.image_compressed,
                ns,
                T["sensor_msgs/msg/CompressedImage"](
                    header=header(ns, m.camera_frame),
                    format=fmt,
                    data=np.frombuffer(data, dtype=np.uint8),
                ),
            )
        else:
            img: Any = frames.get(i)
            if img is None:
                continue
            h, w = img.shape[:2]
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
            out.add(
                m.image,
                ns,
                T["sensor_msgs/msg/Image"](
                    header=header(ns, m.camera_frame),
                    height=h,
                    width=w,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=w * 3,
                    data=np.ascontiguousarray(img, dtype=np.uint8).ravel(),
                ),
            )


# =========================================================================== import


def _stamp_ns(msg: Any, fallback: int) -> int:
    h = getattr(msg, "header", None)
    if h is None:
        return fallback
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)


def import_bag(
    bag_path: str | Path,
    session_dir: str | Path,
    *,
    topics: TopicMap | None = None,
    meta: str | Path | None = None,
    time_origin: Literal["auto", "zero", "first"] = "auto",
    overwrite: bool = False,
) -> dict[str, int]:
    """Read a ROS 2 bag (sqlite3 or MCAP) into a new session folder.

    Session metadata comes from the session topic, else from ``meta`` (a session.toml with
    at least ``[object]`` and ``[initial]``; relative mesh/URDF paths are taken from its
    folder). ``time_origin``: ``"zero"`` keeps stamps as session times [s]; ``"first"``
    subtracts the earliest stamp; ``"auto"`` is "zero" when the bag has the session topic
    (a bag the workbench wrote) and "first" otherwise. Returns ``{stream: count}``.
    """
    from rosbags.highlevel import AnyReader

    m = topics or TopicMap()
    bag = Path(bag_path)
    if not bag.exists():
        raise FileNotFoundError(f"bag not found: {bag}")
    singles = {
        m.session: "session",
        m.object_mesh: "object_mesh",
        m.robot_description: "robot_description",
        m.joint_states: "joint_states",
        m.ground_truth: "ground_truth",
        m.image: "image",
        m.image_compressed: "image_compressed",
        m.camera_info: "camera_info",
        m.tf_static: "tf_static",
        m.tf: "tf",
    }
    singles.pop("", None)
    matchers = {k: m.matcher(k) for k in TopicMap._TEMPLATES}
    got: dict[str, list[tuple[int, str | None, Any]]] = defaultdict(list)
    bag_topics: dict[str, str] = {}
    try:
        reader_cm = AnyReader([bag])
        with reader_cm as reader:
            bag_topics = {c.topic: c.msgtype for c in reader.connections}
            for conn, bag_ns, raw in reader.messages():
                kind, finger = singles.get(conn.topic), None
                if kind is None:
                    for k, rx in matchers.items():
                        mt = rx.match(conn.topic) if rx is not None else None
                        if mt:
                            kind, finger = k, mt.group("finger")
                            break
                if kind is None:
                    continue
                msg = reader.deserialize(raw, conn.msgtype)
                got[kind].append((_stamp_ns(msg, bag_ns), finger, msg))
    except SessionError:
        raise
    except Exception as e:  # rosbags raises its own error types (and others) for broken bags
        reason = " ".join(str(e).split())  # YAML errors come over several lines
        raise SessionError(f"{bag}: cannot read the bag: {type(e).__name__}: {reason}") from None

    out = Path(session_dir)
    base_dir: Path | None = None
    if not got["contacts"] and not (got["wrench"] and got["joint_states"]):
        raise SessionError(_no_tactile_message(bag, bag_topics, m, got))
    if got["session"]:
        try:
            doc = json.loads(got["session"][0][2].data)
        except json.JSONDecodeError as e:
            raise SessionError(f"{bag}: topic {m.session}: expected session JSON: {e}") from None
        has_session_topic = True
    elif meta is not None:
        meta_p = Path(meta)
        doc = load_session_toml(meta_p.parent) if meta_p.name == SESSION_TOML else None
        if doc is None:
            try:
                doc = tomllib.loads(meta_p.read_text(encoding="utf-8"))
            except tomllib.TOMLDecodeError as e:
                raise SessionError(f"{meta_p}: invalid TOML: {e}") from None
        base_dir = meta_p.parent
        has_session_topic = False
    else:
        raise SessionError(
            f"{bag}: no {m.session or 'session'} topic, so no object and initial pose; for a "
            "bag the workbench did not write give them with --meta SESSION.toml (a session.toml "
            "with [object] and [initial]; import_bag(meta=...) from Python)"
        )
    if not isinstance(doc, dict):
        raise SessionError(f"{bag}: session metadata must be a table, got {type(doc).__name__}")

    origin = time_origin if time_origin != "auto" else ("zero" if has_session_topic else "first")
    stamped = [
        ns
        for k, v in got.items()
        if k not in ("session", "object_mesh", "robot_description", "tf_static", "tf")
        for ns, _, _ in v
    ]
    ns0 = min(stamped) if (origin == "first" and stamped) else 0
    if origin not in ("zero", "first"):
        raise ValueError(f"time_origin: expected auto, zero or first, got {time_origin!r}")

    def sec(ns: int) -> float:
        return _sec(ns - ns0)

    doc = dict(doc)
    extra = doc.pop(_BAG_EXTRA, None) or {}
    vis = list(extra.get("frames_visible_fraction") or [])
    # files the session needs (mesh, URDF) travel with it: from the bag, else the meta folder
    attachments: dict[str, bytes | Path] = {}
    obj = doc.get("object")
    mesh_msg = got["object_mesh"][0][2] if got["object_mesh"] else None
    if isinstance(obj, Mapping) and "mesh" in obj:
        if mesh_msg is not None:
            import trimesh

            v = np.array([[p.x, p.y, p.z] for p in mesh_msg.vertices], dtype=float)
            f = np.array([t.vertex_indices for t in mesh_msg.triangles], dtype=np.int64)
            ply: Any = trimesh.Trimesh(v, f, process=False).export(file_type="ply")
            attachments["object.ply"] = bytes(ply)
            doc["object"] = {"mesh": "object.ply"}
        elif base_dir is not None:
            src = base_dir / str(obj["mesh"])
            name = "object" + src.suffix.lower()
            attachments[name] = src
            doc["object"] = {"mesh": name}
        else:
            raise SessionError(f"{bag}: the object is a mesh but topic {m.object_mesh} is empty")
    hand = doc.get("hand")
    urdf_text = got["robot_description"][0][2].data if got["robot_description"] else None
    if isinstance(hand, Mapping):
        hand = dict(hand)
        if urdf_text is not None:
            attachments["hand.urdf"] = urdf_text.encode()
            hand["urdf"] = "hand.urdf"
        elif base_dir is not None and "urdf" in hand:
            attachments["hand.urdf"] = base_dir / str(hand["urdf"])
            hand["urdf"] = "hand.urdf"
        doc["hand"] = hand
    if "camera" not in doc and got["camera_info"]:
        doc["camera"] = _camera_from_bag(bag, got, m)

    counts: dict[str, int] = {}
    existed = out.exists()
    writer = None
    try:
        writer = SessionWriter(
            out, document=doc, attachments=attachments, overwrite=overwrite, fsync_interval_s=5.0
        )
        _write_bag_events(writer, bag, got, m, vis, sec, counts)
        try:  # the imported session must read back: say so here, not at replay
            read_session(out)
        except SessionError as e:
            raise SessionError(
                f"{bag}: imported into {out}, but it does not read back (removed): {e}"
            ) from None
    except BaseException:
        # No half-written session is left behind: the folder goes when this import made it (or
        # replaced an old session in it); a folder the writer refused to touch stays as it was.
        if out.is_dir() and (writer is not None or not existed):
            import shutil

            shutil.rmtree(out, ignore_errors=True)
        raise
    return counts


def _write_bag_events(
    writer: SessionWriter,
    bag: Path,
    got: Mapping[str, list[tuple[int, str | None, Any]]],
    m: TopicMap,
    vis: list[Any],
    sec: Any,
    counts: dict[str, int],
) -> None:
    """Every stream of the bag into ``writer``, in time order; ``counts`` per stream."""
    with writer:
        # events in time order across streams, contacts grouped by stamp
        events: list[tuple[int, int, str, Any]] = []
        for ns, sample in _group_contacts(bag, got, m).items():
            events.append((ns, 0, "contacts", sample))
        for ns, wr in _group_by_stamp(got["wrench"]).items():
            events.append((ns, 1, "wrench", wr))
        for ns, _, msg in got["joint_states"]:
            events.append((ns, 2, "joints", msg))
        for ns, _, msg in got["ground_truth"]:
            events.append((ns, 3, "gt", msg))
        # a camera driver often publishes both: the compressed stream keeps the bytes as sent
        images = got["image_compressed"] or got["image"]
        for j, (ns, _, msg) in enumerate(sorted(images, key=lambda g: g[0])):
            vf = vis[j] if j < len(vis) else None
            events.append((ns, 4, "image", (msg, vf)))
        events.sort(key=lambda e: (e[0], e[1]))
        joint_names: list[str] | None = None
        for ns, _, kind, payload in events:
            t = sec(ns)
            counts[kind] = counts.get(kind, 0) + 1
            try:
                _write_event(writer, bag, m, kind, t, payload, joint_names)
            except ValueError as e:  # the writer's own checks (times in order, finite values)
                raise SessionError(f"{bag}: {kind} message at t={t} s: {e}") from None
            if kind == "joints" and joint_names is None:
                joint_names = list(payload.name)


def _write_event(
    writer: SessionWriter,
    bag: Path,
    m: TopicMap,
    kind: str,
    t: float,
    payload: Any,
    joint_names: list[str] | None,
) -> None:
    """One event of :func:`_write_bag_events` into ``writer``."""
    if kind == "contacts":
        writer.write_contacts(_sample(t, payload))
    elif kind == "wrench":
        writer.write_wrench(
            t,
            {
                f: (
                    [w.wrench.force.x, w.wrench.force.y, w.wrench.force.z],
                    [w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z],
                )
                for f, w in payload.items()
            },
        )
    elif kind == "joints":
        names = list(payload.name)
        if joint_names is None:
            joint_names = names
        if sorted(names) != sorted(joint_names) or len(payload.position) != len(names):
            raise SessionError(
                f"{bag}: topic {m.joint_states} at t={t}: expected joints "
                f"{joint_names}, got {names} with {len(payload.position)} positions"
            )
        writer.write_joints(t, dict(zip(names, map(float, payload.position), strict=True)))
    elif kind == "gt":
        p, o = payload.pose.position, payload.pose.orientation
        where = f"{bag}: topic {m.ground_truth} at t={t}"
        writer.write_ground_truth(t, _checked_pose(where, p, o))
    else:
        _import_image(writer, t, payload[0], bag, visible_fraction=payload[1])


#: Message types of the topic-map keys a foreign bag most often needs mapped.
_KEY_OF_TYPE = {
    "geometry_msgs/msg/PointStamped": "contacts",
    "geometry_msgs/msg/WrenchStamped": "wrench",
    "sensor_msgs/msg/JointState": "joint_states",
    "geometry_msgs/msg/PoseStamped": "ground_truth",
    "sensor_msgs/msg/Image": "image",
    "sensor_msgs/msg/CompressedImage": "image_compressed",
    "sensor_msgs/msg/CameraInfo": "camera_info",
}


def _template(topics: list[str]) -> str | None:
    """``/hand/{finger}/ft`` from ``/hand/ff/ft``, ``/hand/th/ft``: the one path segment in
    which topics of one message type differ, when there is exactly one."""
    parts = [t.split("/") for t in topics]
    if len(parts) < 2 or len({len(p) for p in parts}) != 1:
        return None
    differ = [i for i in range(len(parts[0])) if len({p[i] for p in parts}) > 1]
    if len(differ) != 1 or not all(re.fullmatch(r"[A-Za-z0-9_]+", p[differ[0]]) for p in parts):
        return None
    out = list(parts[0])
    out[differ[0]] = "{finger}"
    return "/".join(out)


def _no_tactile_message(
    bag: Path, bag_topics: Mapping[str, str], m: TopicMap, got: Mapping[str, Any]
) -> str:
    """Which topics the bag has, and how to map them (``--topics``), when none carries touch."""
    found = sorted(k for k, v in got.items() if v)
    wanted = (
        f"contacts on {m.contacts or '(off)'}, or wrenches on {m.wrench or '(off)'} with joint "
        f"states on {m.joint_states or '(off)'}"
    )
    if not bag_topics:
        listing = "the bag has no topics"
    else:
        shown = [f"{t} ({ty})" for t, ty in sorted(bag_topics.items())][:40]
        more = len(bag_topics) - len(shown)
        listing = "the bag has " + ", ".join(shown) + (f" and {more} more" if more > 0 else "")
    by_key: dict[str, list[str]] = defaultdict(list)
    for t, ty in sorted(bag_topics.items()):
        if ty in _KEY_OF_TYPE:
            by_key[_KEY_OF_TYPE[ty]].append(t)
    lines = []
    for key, ts in by_key.items():
        if key in TopicMap._TEMPLATES:
            tpl = _template(ts) if len(ts) > 1 else None
            if tpl is None and len(ts) == 1:
                continue  # one topic of a per-finger stream: no template to guess
            lines.append(f'{key} = "{tpl or ts[0]}"')
        else:
            lines.append(f'{key} = "{ts[0]}"')
    example = (
        "; for this bag perhaps [topics] " + ", ".join(lines)
        if lines
        else " (keys with {finger} are per-finger templates)"
    )
    return (
        f"{bag}: no tactile data under the topic mapping: expected {wanted}"
        + (f" (matched only: {', '.join(found)})" if found else " (none of the mapped topics)")
        + f"; {listing}. Map the bag's topics with --topics MAPPING.toml (`workbench bag "
        f"topics > MAPPING.toml` prints the defaults to edit){example}"
    )


def _group_by_stamp(items: list[tuple[int, str | None, Any]]) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = defaultdict(dict)
    for ns, finger, msg in items:
        assert finger is not None
        out[ns][finger] = msg
    return out


def _group_contacts(bag: Path, got: Mapping[str, Any], m: TopicMap) -> dict[int, dict[str, Any]]:
    """{stamp: {field: {finger: (3,)}}} for contacts and their optional fields."""
    base = _group_by_stamp(got["contacts"])
    extras = {
        "ps_sensor": _group_by_stamp(got["contacts_sensor"]),
        "normals_palm": _group_by_stamp(got["contact_normals"]),
        "forces_palm": _group_by_stamp(got["contact_forces"]),
    }
    # fingertip orientations from /tf: {stamp: {finger: R}} (a TF tree may hold more frames)
    tip_rx = re.compile(
        "^" + re.escape(m.fingertip_frame).replace(re.escape("{finger}"), _FINGER_PATTERN) + "$"
    )
    tips: dict[int, dict[str, Any]] = defaultdict(dict)
    for _, _, tfm in got["tf"]:
        for tr in tfm.transforms:
            mt = tip_rx.match(tr.child_frame_id)
            if mt and tr.header.frame_id == m.palm_frame:
                q = tr.transform.rotation
                ns = _stamp_ns(tr, 0)
                where = f"{bag}: topic {m.tf}, frame {tr.child_frame_id} at stamp {ns} ns"
                tips[ns][mt.group("finger")] = _checked_pose(where, None, q)[:3, :3]
    out: dict[int, dict[str, Any]] = {}
    for ns, pts in base.items():
        sample: dict[str, Any] = {"ps_palm": {f: _xyz(v.point) for f, v in pts.items()}}
        tip = tips.get(ns, {})
        if tip:
            missing = sorted(set(pts) - set(tip))
            if missing:
                raise SessionError(
                    f"{bag}: at stamp {ns} ns topic {m.tf} has fingertip frames for "
                    f"{sorted(tip)} but not for contact finger(s) {missing}"
                )
            sample["Rs_palm_sensor"] = {f: tip[f] for f in pts}
        for k, grouped in extras.items():
            g = grouped.get(ns)
            if not g:
                continue
            if set(g) != set(pts):
                raise SessionError(
                    f"{bag}: at stamp {ns} ns the {k} messages are for fingers {sorted(g)} but "
                    f"the contacts for {sorted(pts)}; expected the same fingers"
                )
            sample[k] = {
                f: _xyz(v.point if hasattr(v, "point") else v.vector) for f, v in g.items()
            }
        out[ns] = sample
    return out


def _checked_pose(where: str, p: Any, q: Any) -> np.ndarray:
    """A bag's position ``p`` (x, y, z; None: the origin) and orientation ``q`` (w, x, y, z) as a
    4x4 transform, or a SessionError naming ``where`` for a non-finite or degenerate one (a
    quaternion too large to normalise, NaN, zero)."""
    try:
        xyz = [0.0, 0.0, 0.0] if p is None else _xyz(p)
        if not np.all(np.isfinite(xyz)):
            raise ValueError(f"position must be finite, got {xyz}")
        return pos_quat_to_T(xyz, [float(q.w), float(q.x), float(q.y), float(q.z)])
    except (TypeError, ValueError) as e:
        raise SessionError(f"{where}: not a pose: {e}") from None


def _xyz(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _sample(t: float, s: Mapping[str, Mapping[str, list[float]]]) -> Any:
    from .episode import TactileSample

    fingers = tuple(s["ps_palm"])
    kw = {k: np.array([s[k][f] for f in fingers]) for k in s if k != "ps_palm"}
    return TactileSample(t, fingers, np.array([s["ps_palm"][f] for f in fingers]), **kw)


def _camera_from_bag(bag: Path, got: Mapping[str, Any], m: TopicMap) -> dict[str, Any]:
    info = got["camera_info"][0][2]
    T_palm_camera = None
    for _, _, tfm in got["tf_static"]:
        for tr in tfm.transforms:
            if tr.header.frame_id == m.palm_frame and tr.child_frame_id == info.header.frame_id:
                q, p = tr.transform.rotation, tr.transform.translation
                where = f"{bag}: topic {m.tf_static}, {m.palm_frame} -> {tr.child_frame_id}"
                T_palm_camera = _checked_pose(where, p, q)
    if T_palm_camera is None:
        raise SessionError(
            f"{bag}: CameraInfo on {m.camera_info} but no {m.palm_frame} -> "
            f"{info.header.frame_id} transform on {m.tf_static}; give [camera] T_palm_camera "
            "in the meta session.toml"
        )
    check_transform(T_palm_camera, name="palm -> camera from /tf_static")
    return {
        "width": int(info.width),
        "height": int(info.height),
        "K": np.asarray(info.k, dtype=float).reshape(3, 3).tolist(),
        "dist": np.asarray(info.d, dtype=float).tolist() or [0.0] * 5,
        "T_palm_camera": T_palm_camera.tolist(),
    }


def _import_image(
    writer: SessionWriter, t: float, msg: Any, bag: Path, *, visible_fraction: float | None
) -> None:
    import cv2

    if hasattr(msg, "format"):  # CompressedImage
        fmt = msg.format.lower()
        data = bytes(np.asarray(msg.data, dtype=np.uint8))
        if "png" in fmt:
            writer.write_frame(t, data=data, ext="png", visible_fraction=visible_fraction)
        elif "jpeg" in fmt or "jpg" in fmt:
            writer.write_frame(t, data=data, ext="jpg", visible_fraction=visible_fraction)
        else:
            bgr: Any = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise SessionError(f"{bag}: CompressedImage at t={t}: cannot decode {fmt!r}")
            writer.write_frame(
                t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), visible_fraction=visible_fraction
            )
        return
    enc = msg.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}
    if enc not in channels:
        raise SessionError(
            f"{bag}: Image at t={t}: encoding {msg.encoding!r} not supported "
            f"(expected one of {sorted(channels)})"
        )
    c = channels[enc]
    buf = np.asarray(msg.data, dtype=np.uint8)
    img: Any
    rows = buf.reshape(msg.height, msg.step)[:, : msg.width * c]
    img = rows.reshape(msg.height, msg.width, c) if c > 1 else rows.reshape(msg.height, msg.width)
    conv = {
        "bgr8": cv2.COLOR_BGR2RGB,
        "mono8": cv2.COLOR_GRAY2RGB,
        "rgba8": cv2.COLOR_RGBA2RGB,
        "bgra8": cv2.COLOR_BGRA2RGB,
    }
    if enc in conv:
        img = cv2.cvtColor(img, conv[enc])
    writer.write_frame(t, np.ascontiguousarray(img), visible_fraction=visible_fraction)
