"""Recorded sessions: the native session folder, its writer and its reader.

A session is a folder a lab can write with any tool (the format is documented in
``docs/session-format.md``)::

    session.toml        object model, initial pose (A5), optional camera/marker/hand; written first
    contacts.csv        t,finger,x,y,z[,sx,sy,sz][,nx,ny,nz][,fx,fy,fz]   palm frame (Eq 17)
    ground_truth.csv    t,x,y,z,qw,qx,qy,qz                               T_palm_object
    frames.csv          t,file           with the images under frames/
    wrench.csv          t,finger,fx,fy,fz,mx,my,mz                        fingertip sensor frame
    joints.csv          t,<joint names>                                   [rad]

Only ``session.toml`` and either ``contacts.csv`` or ``wrench.csv`` + ``joints.csv`` + a
``[hand]`` table are required. With the sensor-level files alone, the reader computes the
contacts itself: the contact on each fingertip from its wrench (Eq 18, intrinsic contact
sensing) and its palm-frame position through the hand's forward kinematics (Eq 17).

Safety. :class:`SessionWriter` writes ``session.toml`` atomically (temp file + rename) before
anything else, creates each CSV with its header atomically, and appends each sample with a
single ``write`` system call, so a recording killed at any moment (even SIGKILL) leaves complete
samples only; files are fsync'ed every ``fsync_interval_s`` and at close. :func:`read_session`
checks headers, column types, finite values and time order and raises one
:class:`~workbench.errors.SessionError` naming the file and line of the first bad row. A last
line without its newline that does not parse (a write cut short) is dropped and counted in
``episode.meta["session"]["truncated_rows"]``; a missing frame file is skipped and counted in
``frames_missing``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import tempfile
import time
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .episode import CameraSpec, Episode, JointTrajectory, MarkerSpec, TactileSample
from .errors import SceneError, SessionError, WorkbenchError
from .geometry import R_to_quat_wxyz, T_to_pos_quat, check_transform, quat_wxyz_to_R

if TYPE_CHECKING:
    from .tactile.surfaces import Surface

Array = NDArray[np.float64]

__all__ = [
    "CONTACT_COLUMNS",
    "CONTACT_OPTIONAL",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "FRAMES_COLUMNS",
    "GROUND_TRUTH_COLUMNS",
    "WRENCH_COLUMNS",
    "SessionFrames",
    "SessionWriter",
    "bench_replay",
    "read_session",
    "session_notes",
    "surface_to_spec",
    "write_session",
]

FORMAT_NAME = "workbench-session"
FORMAT_VERSION = 1

SESSION_TOML = "session.toml"
CONTACTS_CSV = "contacts.csv"
GROUND_TRUTH_CSV = "ground_truth.csv"
FRAMES_CSV = "frames.csv"
FRAMES_DIR = "frames"
WRENCH_CSV = "wrench.csv"
JOINTS_CSV = "joints.csv"

CONTACT_COLUMNS = ("t", "finger", "x", "y", "z")
#: Optional column groups of contacts.csv (TactileSample fields): all columns of a group or none.
#: ``sx,sy,sz``: the contact on the fingertip sensor, fingertip frame [m] (``ps_sensor``);
#: ``sqw,sqx,sqy,sqz``: orientation of that frame in the palm, a unit quaternion
#: (``Rs_palm_sensor``); ``n*``: unit contact normal, palm frame; ``f*``: contact force, palm
#: frame [N].
CONTACT_OPTIONAL = {
    "ps_sensor": ("sx", "sy", "sz"),
    "Rs_palm_sensor": ("sqw", "sqx", "sqy", "sqz"),
    "normals_palm": ("nx", "ny", "nz"),
    "forces_palm": ("fx", "fy", "fz"),
}
GROUND_TRUTH_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz")
FRAMES_COLUMNS = ("t", "file")
#: Optional frames.csv column: the fraction of the marker visible in the frame (0..1), when known
#: (a rendered frame knows it); the pipeline uses it for its occlusion figures.
FRAMES_OPTIONAL = ("visible_fraction",)
WRENCH_COLUMNS = ("t", "finger", "fx", "fy", "fz", "mx", "my", "mz")

#: Quaternions in ground_truth.csv must have a norm within this of 1 (then they are normalized).
QUAT_NORM_TOL = 1e-3
#: Default force [N] below which a fingertip wrench counts as "not in contact".
DEFAULT_FORCE_THRESHOLD = 0.05

_FINGER_RE = re.compile(r"^[A-Za-z0-9_]+$")
_RESERVED = {
    "session.toml",
    "contacts.csv",
    "ground_truth.csv",
    "frames.csv",
    "frames",
    "wrench.csv",
    "joints.csv",
}
_TOP_KEYS = {
    "format",
    "version",
    "name",
    "manipulation_axis",
    "object",
    "initial",
    "camera",
    "marker",
    "markers",
    "hand",
    "tactile",
    "meta",
}


# =========================================================================== TOML


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{where}: TOML cannot hold a non-finite number, got {v}")
        return repr(v)
    if isinstance(v, str | Path):
        return json.dumps(str(v), ensure_ascii=False)  # JSON escapes are valid TOML basic strings
    if isinstance(v, list | tuple):
        items = [_toml_value(x, where) for x in v]
        if v and all(isinstance(x, list | tuple | np.ndarray) for x in v):
            return "[\n    " + ",\n    ".join(items) + ",\n]"
        return "[" + ", ".join(items) + "]"
    raise ValueError(f"{where}: cannot write a {type(v).__name__} to TOML")


def _toml_dumps(data: Mapping[str, Any]) -> str:
    """Write a small TOML document (scalars, strings, arrays, nested tables), checked by tomllib."""
    out: list[str] = []

    def table(d: Mapping[str, Any], prefix: str) -> None:
        subs = []
        for k, v in d.items():
            if isinstance(v, Mapping) or (
                isinstance(v, list | tuple) and v and all(isinstance(x, Mapping) for x in v)
            ):
                subs.append((k, v))
            else:
                out.append(f"{_toml_key(k)} = {_toml_value(v, prefix + k)}")
        for k, v in subs:
            name = prefix + _toml_key(k)
            for item in [v] if isinstance(v, Mapping) else v:  # a table, or an array of them
                out.append("")
                out.append(f"[{name}]" if isinstance(v, Mapping) else f"[[{name}]]")
                table(item, name + ".")

    table(data, "")
    text = "\n".join(out).lstrip("\n") + "\n"
    tomllib.loads(text)  # never write a file we could not read back
    return text


# =========================================================================== objects


def surface_to_spec(surface: Surface, session_dir: Path | None = None) -> dict[str, Any]:
    """The ``[object]`` table for a surface; a mesh is copied/exported into ``session_dir``."""
    srf: Any = surface
    kind = getattr(srf, "kind", None)
    if kind == "cylinder":
        return {
            "primitive": "cylinder",
            "radius": float(srf.radius),
            "height": float(srf.height),
        }
    if kind == "box":
        ext = np.asarray(srf.extents, dtype=float)
        return {"primitive": "box", "extents": ext.tolist()}
    if kind == "sphere":
        return {"primitive": "sphere", "radius": float(srf.radius)}
    if kind == "mesh":
        if session_dir is None:
            raise ValueError("a mesh object needs the session folder to hold its file")
        source = getattr(surface, "source", None)
        if (
            source
            and Path(source).is_file()
            and Path(source).suffix.lower()
            in (
                ".stl",
                ".obj",
                ".ply",
            )
        ):
            name = "object" + Path(source).suffix.lower()
            shutil.copyfile(source, session_dir / name)
        else:
            name = "object.ply"
            surface.to_trimesh().export(session_dir / name)
        return {"mesh": name}
    raise ValueError(f"cannot describe a surface of kind {kind!r} in session.toml")


# =========================================================================== writer


def _fmt(x: float) -> str:
    """Shortest text that reads back as the same float64 (exact round trip)."""
    return repr(float(x))


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; a session is data to share
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with _suppress():
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


class _suppress:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> bool:
        return True


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class _Stream:
    """One append-only CSV: header created atomically, then one ``os.write`` per sample."""

    def __init__(self, path: Path, header: Sequence[str]) -> None:
        self.path = path
        self.header = tuple(header)
        _atomic_write(path, (",".join(header) + "\n").encode())
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        self.last_t = -math.inf
        self.rows = 0

    def write(self, text: str) -> None:
        data = memoryview(text.encode())
        while data:  # os.write on a regular file writes everything in practice; loop anyway
            n = os.write(self.fd, data)
            data = data[n:]

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.fsync(self.fd)
            os.close(self.fd)
            self.fd = -1


class SessionWriter:
    """Write a session folder sample by sample, safe against being killed at any moment.

    ``session.toml`` is written (atomically) by the constructor; each CSV is created with its
    header on the first sample of its kind, so only the streams you write exist. Every
    ``write_*`` call appends one whole sample with a single ``write`` system call (complete
    rows or nothing reach the file when the process dies), and files are fsync'ed at most
    every ``fsync_interval_s`` [s] of wall time (0: after every sample) and at :meth:`close`.
    Times must increase within each stream (ValueError otherwise).

    Args:
        path: the session folder; created. It must not exist, be empty, or (with
            ``overwrite=True``) already be a session (it is then replaced).
        surface / object_spec: the object, as a Surface or an ``[object]`` table.
        T_palm_object_initial: (4, 4) the initial pose (A5).
        camera, marker: optional CameraSpec / MarkerSpec.
        markers: optional marker set (MarkerSpecs, the paper's single marker first), written
            as ``[[markers]]`` when it holds more than one (else as ``[marker]``).
        hand: optional ``[hand]`` table, e.g. ``{"urdf": path, "fingertips": {...}}``; an
            existing URDF file is copied into the session as ``hand.urdf``.
        manipulation_axis: (3,) object-frame axis the hand turns the object about.
        tactile: optional ``[tactile]`` table (e.g. ``force_threshold`` [N]).
        document: instead of the above, the whole ``session.toml`` content (as a dict).
        attachments: ``{file name: bytes or source path}`` written into the folder before
            ``session.toml`` (a mesh or URDF it names).
        meta: free-form ``[meta]`` table (TOML-representable scalars and short lists only;
            other values are not written).
        joint_names: column names of joints.csv (else taken from the first write_joints).
        contact_fields: optional contact column groups to write (names of
            :data:`CONTACT_OPTIONAL`); by default those present in the first sample.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        surface: Surface | None = None,
        object_spec: Mapping[str, Any] | None = None,
        T_palm_object_initial: ArrayLike | None = None,
        document: Mapping[str, Any] | None = None,
        attachments: Mapping[str, bytes | str | Path] | None = None,
        name: str | None = None,
        camera: CameraSpec | None = None,
        marker: MarkerSpec | None = None,
        markers: Sequence[MarkerSpec] = (),
        hand: Mapping[str, Any] | None = None,
        manipulation_axis: ArrayLike = (0.0, 0.0, 1.0),
        tactile: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
        joint_names: Sequence[str] | None = None,
        contact_fields: Sequence[str] | None = None,
        overwrite: bool = False,
        fsync_interval_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        if document is None:
            if (surface is None) == (object_spec is None):
                raise ValueError("give exactly one of surface= or object_spec=")
            if T_palm_object_initial is None:
                raise ValueError("T_palm_object_initial is required")
            T0 = check_transform(T_palm_object_initial, name="T_palm_object_initial")
        elif surface is not None or object_spec is not None or T_palm_object_initial is not None:
            raise ValueError("document= is the whole session.toml: give no surface/object/pose")
        _prepare_dir(self.path, overwrite=overwrite)
        for fname, src in (attachments or {}).items():  # files session.toml names come first
            if Path(fname).name != fname or fname in _RESERVED:
                raise ValueError(f"attachment name must be a plain new file name, got {fname!r}")
            try:
                data = src if isinstance(src, bytes) else Path(src).read_bytes()
            except FileNotFoundError:
                raise FileNotFoundError(f"attachment {fname}: file not found: {src!r}") from None
            _atomic_write(self.path / fname, data)
        self.fsync_interval_s = float(fsync_interval_s)
        self._last_fsync = time.monotonic()
        self._streams: dict[str, _Stream] = {}
        self._joint_names = tuple(joint_names) if joint_names is not None else None
        if contact_fields is not None:
            bad = sorted(set(contact_fields) - set(CONTACT_OPTIONAL))
            if bad:
                raise ValueError(
                    f"contact_fields: unknown {bad}, expected some of {list(CONTACT_OPTIONAL)}"
                )
        self._contact_fields = tuple(contact_fields) if contact_fields is not None else None
        self._frame_count = 0
        self._closed = False

        if document is not None:
            doc = {"format": FORMAT_NAME, "version": FORMAT_VERSION, **document}
            _atomic_write(self.path / SESSION_TOML, _toml_dumps(doc).encode())
            return
        doc = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "name": name or self.path.name,
            "manipulation_axis": [float(v) for v in np.asarray(manipulation_axis).ravel()],
        }
        doc["object"] = (
            dict(object_spec) if object_spec is not None else surface_to_spec(surface, self.path)  # type: ignore[arg-type]
        )
        doc["initial"] = {"T_palm_object": T0.tolist()}
        if camera is not None:
            doc["camera"] = {
                "width": int(camera.width),
                "height": int(camera.height),
                "fps": float(camera.fps),
                "K": camera.K.tolist(),
                "dist": camera.dist.tolist(),
                "T_palm_camera": camera.T_palm_camera.tolist(),
            }
        from .episode import marker_set

        def marker_table(m: MarkerSpec) -> dict[str, Any]:
            return {
                "dictionary": m.dictionary,
                "id": int(m.id),
                "size": float(m.size),
                "T_object_marker": m.T_object_marker.tolist(),
            }

        ms = marker_set(marker, markers)
        if len(ms) == 1:
            doc["marker"] = marker_table(ms[0])
        elif ms:
            doc["markers"] = [marker_table(m) for m in ms]
        if hand is not None:
            h = dict(hand)
            urdf = h.get("urdf")
            if urdf is not None and Path(urdf).is_file():
                _atomic_write(self.path / "hand.urdf", Path(urdf).read_bytes())
                h["urdf"] = "hand.urdf"
            doc["hand"] = h
        if tactile:
            doc["tactile"] = dict(tactile)
        if meta:
            doc["meta"] = _toml_safe(meta)
        _atomic_write(self.path / SESSION_TOML, _toml_dumps(doc).encode())

    # ------------------------------------------------------------------ streams

    def _stream(self, key: str, header: Sequence[str]) -> _Stream:
        s = self._streams.get(key)
        if s is None:
            if self._closed:
                raise ValueError(f"session writer for {self.path} is closed")
            s = _Stream(self.path / key, header)
            self._streams[key] = s
        return s

    def _append(self, s: _Stream, t: float, text: str, *, same_t_ok: bool = False) -> None:
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"{s.path.name}: time must be finite, got {t}")
        if t < s.last_t or (t == s.last_t and not same_t_ok):
            raise ValueError(f"{s.path.name}: time must increase, got t={t!r} after {s.last_t!r}")
        s.write(text)
        s.last_t = t
        s.rows += 1
        if time.monotonic() - self._last_fsync >= self.fsync_interval_s:
            self.fsync()

    def fsync(self) -> None:
        """Force everything written so far to disk."""
        for s in self._streams.values():
            if s.fd >= 0:
                s.fsync()
        self._last_fsync = time.monotonic()

    def write_contacts(self, sample: TactileSample) -> None:
        """Append one tactile sample: one contacts.csv row per finger (nothing when empty)."""
        if self._contact_fields is None:
            self._contact_fields = tuple(
                k for k in CONTACT_OPTIONAL if getattr(sample, k) is not None
            )
        fields = self._contact_fields
        header = list(CONTACT_COLUMNS)
        for k in fields:
            header += CONTACT_OPTIONAL[k]
        s = self._stream(CONTACTS_CSV, header)
        if not sample.fingers:
            return
        extra = [k for k in CONTACT_OPTIONAL if getattr(sample, k) is not None and k not in fields]
        if extra:
            raise ValueError(
                f"contacts.csv was started without {extra}; pass contact_fields= to keep them"
            )
        lines = []
        tt = _fmt(sample.t)
        values = {k: getattr(sample, k) for k in fields}
        if values.get("Rs_palm_sensor") is not None:
            values["Rs_palm_sensor"] = R_to_quat_wxyz(values["Rs_palm_sensor"])
        for i, finger in enumerate(sample.fingers):
            _check_finger(finger)
            cells = [tt, finger, *map(_fmt, sample.ps_palm[i])]
            for k in fields:
                v = values[k]
                cells += [""] * len(CONTACT_OPTIONAL[k]) if v is None else list(map(_fmt, v[i]))
            if not all(math.isfinite(float(c)) for c in cells[2:] if c):
                raise ValueError(f"contacts at t={sample.t}: values must be finite, got {cells}")
            lines.append(",".join(cells))
        self._append(s, sample.t, "\n".join(lines) + "\n")

    def write_ground_truth(self, t: float, T_palm_object: ArrayLike) -> None:
        """Append one ground-truth pose T_palm_object (4, 4) at time ``t`` [s]."""
        T = check_transform(T_palm_object, name=f"ground truth at t={t}")
        p, q = T_to_pos_quat(T)
        self._write_gt_row(t, p, q)

    def _write_gt_row(self, t: float, p: Array, q: Array) -> None:
        s = self._stream(GROUND_TRUTH_CSV, GROUND_TRUTH_COLUMNS)
        self._append(s, t, ",".join([_fmt(t), *map(_fmt, p), *map(_fmt, q)]) + "\n")

    def write_frame(
        self,
        t: float,
        rgb: NDArray[np.uint8] | None = None,
        *,
        data: bytes | None = None,
        ext: str = "png",
        visible_fraction: float | None = None,
    ) -> str:
        """Append one camera frame: an RGB uint8 (H, W, 3) image, or already encoded ``data``.

        The image file is written (temp + rename) before its frames.csv row, so every row
        names a complete file. ``visible_fraction`` (0..1) is the marker's visible fraction
        when known; the column exists when the first frame gives it.
        Returns the file name (relative to ``frames/``).
        """
        if (rgb is None) == (data is None):
            raise ValueError("give exactly one of rgb or data")
        ext = ext.lower().lstrip(".")
        vf = None if visible_fraction is None else float(visible_fraction)
        if vf is not None and not math.isfinite(vf):
            vf = None
        header = FRAMES_COLUMNS + (FRAMES_OPTIONAL if vf is not None else ())
        s = self._streams.get(FRAMES_CSV) or self._stream(FRAMES_CSV, header)
        if float(t) <= s.last_t:
            raise ValueError(f"frames.csv: time must increase, got t={t!r} after {s.last_t!r}")
        fdir = self.path / FRAMES_DIR
        fdir.mkdir(exist_ok=True)
        name = f"{self._frame_count:06d}.{ext}"
        if data is None:
            import cv2

            img = np.asarray(rgb)
            if img.dtype != np.uint8 or img.ndim not in (2, 3):
                raise ValueError(f"frame at t={t}: expected uint8 (H, W[, 3]), got {img.dtype}")
            bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
            ok, buf = cv2.imencode("." + ext, bgr)
            if not ok:
                raise ValueError(f"frame at t={t}: OpenCV could not encode .{ext}")
            data = buf.tobytes()
        tmp = fdir / ("." + name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, fdir / name)
        self._frame_count += 1
        row = f"{_fmt(t)},{name}"
        if len(s.header) > len(FRAMES_COLUMNS):
            row += "," + ("" if vf is None else _fmt(vf))
        self._append(s, t, row + "\n")
        return name

    def write_wrench(self, t: float, wrenches: Mapping[str, tuple[ArrayLike, ArrayLike]]) -> None:
        """Append one reading of the fingertip sensors: ``{finger: (force (3,) [N], moment (3,)
        [N m])}`` in each fingertip's sensor frame."""
        s = self._stream(WRENCH_CSV, WRENCH_COLUMNS)
        lines = []
        for finger, (F, M) in wrenches.items():
            _check_finger(finger)
            vals = np.concatenate([np.asarray(F, float).ravel(), np.asarray(M, float).ravel()])
            if vals.shape != (6,) or not np.all(np.isfinite(vals)):
                raise ValueError(f"wrench of {finger} at t={t}: expected 6 finite values")
            lines.append(",".join([_fmt(t), finger, *map(_fmt, vals)]))
        if lines:
            self._append(s, t, "\n".join(lines) + "\n")

    def write_joints(self, t: float, q: Mapping[str, float] | ArrayLike) -> None:
        """Append one joint reading: ``{name: angle [rad]}`` or values in ``joint_names`` order."""
        if isinstance(q, Mapping):
            if self._joint_names is None:
                self._joint_names = tuple(q)
            missing = [n for n in self._joint_names if n not in q]
            if missing or len(q) != len(self._joint_names):
                raise ValueError(f"joints at t={t}: expected {self._joint_names}, got {list(q)}")
            vals = [float(q[n]) for n in self._joint_names]
        else:
            if self._joint_names is None:
                raise ValueError("write_joints with an array needs joint_names= in the writer")
            vals = [float(v) for v in np.asarray(q, dtype=float).ravel()]
            if len(vals) != len(self._joint_names):
                raise ValueError(
                    f"joints at t={t}: expected {len(self._joint_names)} values, got {len(vals)}"
                )
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"joints at t={t}: values must be finite, got {vals}")
        s = self._stream(JOINTS_CSV, ("t", *self._joint_names))
        self._append(s, t, ",".join([_fmt(t), *map(_fmt, vals)]) + "\n")

    def close(self) -> None:
        """fsync and close every file (idempotent)."""
        for s in self._streams.values():
            s.close()
        _fsync_dir(self.path)
        self._closed = True

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_finger(finger: str) -> None:
    if not isinstance(finger, str) or not _FINGER_RE.match(finger):
        raise ValueError(f"finger names must match [A-Za-z0-9_]+, got {finger!r}")


#: [meta] keeps scalars, strings and lists up to this many values (not bulk arrays).
META_MAX_VALUES = 64


def _toml_safe(d: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out[str(k)] = _toml_safe(v)
            continue
        n = v.size if isinstance(v, np.ndarray) else len(v) if isinstance(v, list | tuple) else 1
        if n > META_MAX_VALUES:
            continue  # bulk data does not belong in session.toml
        try:
            _toml_value(v, str(k))
        except ValueError:
            continue  # free-form metadata that TOML cannot hold is not written
        out[str(k)] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


def _prepare_dir(path: Path, *, overwrite: bool) -> None:
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"session folder {path} exists and is not a folder")
        if any(path.iterdir()):
            if not overwrite:
                raise ValueError(f"session folder {path} is not empty (use overwrite to replace)")
            if not (path / SESSION_TOML).is_file():
                raise ValueError(
                    f"refusing to overwrite {path}: it is not empty and holds no {SESSION_TOML}"
                )
            shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)


def _episode_hand_table(episode: Episode) -> dict[str, Any] | None:
    """The ``[hand]`` table of an episode: its URDF and, from a Hand object in
    ``meta["hand"]`` (as the simulator leaves it) or a table there, fingertips and tips."""
    hand = episode.meta.get("hand") if isinstance(episode.meta, Mapping) else None
    if isinstance(hand, Mapping):
        table = dict(hand)
    elif hand is not None and hasattr(hand, "fingertips"):
        table = {"fingertips": dict(hand.fingertips)}
        tips = getattr(hand, "tips", {})
        table["tips"] = {
            f: {"shape": str(tip.shape), "radii": np.asarray(tip.radii, float).tolist()}
            for f, tip in tips.items()
        }
        source = getattr(hand, "source", None)
        if source is not None:
            table["urdf"] = str(source)
    else:
        table = {}
    if episode.hand_urdf is not None:
        table["urdf"] = str(episode.hand_urdf)
    return table if "urdf" in table else None


def _hand_from_table(table: Mapping[str, Any], urdf: Path, path: Path) -> Any:
    """Build a :class:`workbench.hand.Hand` from a session's ``[hand]`` table."""
    from .hand import Hand, TipSurface

    _check_keys(table, {"urdf", "fingertips", "tips"}, "hand", path)
    fingertips = table.get("fingertips")
    if fingertips is not None and not (
        isinstance(fingertips, Mapping) and all(isinstance(v, str) for v in fingertips.values())
    ):
        raise SessionError(f"{path}: [hand] fingertips: expected {{finger = link name}}")
    tips = None
    if "tips" in table:
        if not isinstance(table["tips"], Mapping):
            raise SessionError(f"{path}: [hand] tips: expected {{finger = {{shape, radii}}}}")
        tips = {}
        for f, spec in table["tips"].items():
            where = f"hand.tips.{f}"
            _check_keys(spec, {"shape", "radii"}, where, path)
            try:
                tips[f] = TipSurface(
                    _toml_get(spec, "shape", str, where, path=path),
                    np.asarray(_toml_get(spec, "radii", (list, float), where, path=path), float),
                )
            except ValueError as e:
                raise SessionError(f"{path}: [{where}] {e}") from None
    try:
        return Hand.from_urdf(urdf, fingertips=fingertips, tips=tips)
    except (WorkbenchError, FileNotFoundError) as e:
        raise SessionError(f"{path}: [hand] {e}") from None


def write_session(
    episode: Episode,
    out_dir: str | Path,
    *,
    frames: bool = True,
    overwrite: bool = False,
    realtime: float | None = None,
    fsync_interval_s: float = 1.0,
    progress: bool = False,
) -> Path:
    """Write an episode as a session folder, streams interleaved in time order.

    Writes contacts, ground truth, joints and (when ``frames`` and the episode has them)
    camera frames. With ``realtime`` = speed factor (1.0: the episode's own pace) the writer
    sleeps so samples land as they would during a live recording.
    Returns the folder.
    """
    out = Path(out_dir)
    meta = {k: v for k, v in (episode.meta or {}).items() if k not in ("hand", "session")}
    joint_names = episode.joints.names if episode.joints is not None else None
    w = SessionWriter(
        out,
        surface=episode.surface,
        T_palm_object_initial=episode.T_palm_object_initial,
        name=episode.name,
        camera=episode.camera,
        marker=episode.marker,
        markers=episode.markers,
        hand=_episode_hand_table(episode),
        manipulation_axis=episode.manipulation_axis_object,
        meta=meta,
        joint_names=joint_names,
        contact_fields=_contact_fields_of(episode.tactile),
        overwrite=overwrite,
        fsync_interval_s=fsync_interval_s,
    )
    # (t, order, kind, index): merge every stream by time
    events: list[tuple[float, int, str, int]] = []
    events += [(s.t, 0, "contacts", i) for i, s in enumerate(episode.tactile)]
    if episode.gt_t is not None:
        events += [(float(t), 1, "gt", i) for i, t in enumerate(episode.gt_t)]
    if episode.joints is not None:
        events += [(float(t), 2, "joints", i) for i, t in enumerate(episode.joints.t)]
    if frames and episode.frames is not None:
        events += [(float(t), 3, "frame", i) for i, t in enumerate(episode.frames.times)]
    events.sort()
    if episode.Ts_palm_object_gt is not None:  # one batched conversion, not one per sample
        gt_p, gt_q = T_to_pos_quat(episode.Ts_palm_object_gt)
        for k, T in enumerate(episode.Ts_palm_object_gt):
            check_transform(T, name=f"ground truth at t={float(episode.gt_t[k])}")  # type: ignore[index]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(events), desc=f"record {out.name}", unit="sample")
    start = time.monotonic()
    t0 = events[0][0] if events else 0.0
    with w:
        for t, _, kind, i in events:
            if realtime:
                delay = (t - t0) / realtime - (time.monotonic() - start)
                if delay > 0:
                    time.sleep(delay)
            if kind == "contacts":
                w.write_contacts(episode.tactile[i])
            elif kind == "gt":
                w._write_gt_row(t, gt_p[i], gt_q[i])
            elif kind == "joints":
                w.write_joints(t, episode.joints.q[i])  # type: ignore[union-attr]
            else:
                img = episode.frames.get(i)  # type: ignore[union-attr]
                vis = getattr(episode.frames, "visible_fraction", None)
                if img is not None:
                    w.write_frame(t, img, visible_fraction=None if vis is None else vis[i])
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return out


def _contact_fields_of(samples: Sequence[TactileSample]) -> tuple[str, ...]:
    return tuple(k for k in CONTACT_OPTIONAL if any(getattr(s, k) is not None for s in samples))


# =========================================================================== reader


@dataclass
class _Table:
    """Parsed CSV: header, rows as cell lists, 1-based file line of each row."""

    path: Path
    header: tuple[str, ...]
    rows: list[list[str]]
    lines: list[int]
    truncated: int = 0

    def col(self, name: str) -> int:
        return self.header.index(name)


def _csv_cells(path: Path, n: int, line: str) -> list[str]:
    """The cells of one CSV line; a line the csv module cannot parse (a bare carriage return
    inside it) is one SessionError naming the file and line."""
    try:
        return next(csv.reader([line]), [])
    except csv.Error as e:
        raise SessionError(f"{path}, line {n}: not a CSV row: {e}") from None


def _read_csv(
    path: Path,
    *,
    required: Sequence[str],
    optional: Iterable[Sequence[str]] = (),
    free_columns: bool = False,
) -> _Table:
    """Read a session CSV, checking its header; tolerate a cut-short last line.

    Lines starting with ``#`` are comments; blank lines are allowed at the end only.
    """
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"{path}: file not found") from None
    except OSError as e:  # a folder where the file should be, no permission, ...
        raise SessionError(f"{path}: cannot read the file: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise SessionError(
            f"{path}, line {line}: expected UTF-8 text, got byte {raw[e.start]:#x}"
        ) from None
    ends_nl = text.endswith("\n")
    lines = text.split("\n")
    if ends_nl:
        lines.pop()
    numbered = [(i + 1, ln.rstrip("\r")) for i, ln in enumerate(lines)]
    # trailing blank lines are fine
    while numbered and not numbered[-1][1].strip():
        numbered.pop()
        ends_nl = True
    body = [(n, ln) for n, ln in numbered if not ln.lstrip().startswith("#")]
    if not body:
        raise SessionError(f"{path}: expected a header line {','.join(required)}, file is empty")
    hline, htext = body[0]
    header = tuple(c.strip() for c in _csv_cells(path, hline, htext))
    _check_header(path, hline, header, required, optional, free_columns)
    rows: list[list[str]] = []
    nums: list[int] = []
    last_partial = not ends_nl and len(body) > 1
    for idx, (n, ln) in enumerate(body[1:]):
        if not ln.strip():
            raise SessionError(
                f"{path}, line {n}: expected a row of {len(header)} values, got a blank line"
            )
        # one line a row (a quote left open must not swallow the next lines)
        cells = [c.strip() for c in _csv_cells(path, n, ln)]
        if len(cells) != len(header):
            if last_partial and idx == len(body) - 2:
                return _Table(path, header, rows, nums, truncated=1)
            raise SessionError(
                f"{path}, line {n}: expected {len(header)} values ({','.join(header)}), "
                f"got {len(cells)}"
            )
        rows.append(cells)
        nums.append(n)
    table = _Table(path, header, rows, nums)
    table.truncated = -1 if last_partial else 0  # -1: "last row unterminated, check it parses"
    return table


def _check_header(
    path: Path,
    line: int,
    header: tuple[str, ...],
    required: Sequence[str],
    optional: Iterable[Sequence[str]],
    free_columns: bool,
) -> None:
    want = ",".join(required)
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise SessionError(f"{path}, line {line}: duplicate column(s) {dup} in header")
    if tuple(header[: len(required)]) != tuple(required):
        raise SessionError(
            f"{path}, line {line}: expected a header starting with {want}, got {','.join(header)}"
        )
    rest = list(header[len(required) :])
    if free_columns:
        empty = [i for i, c in enumerate(rest) if not c]
        if empty:
            raise SessionError(f"{path}, line {line}: empty column name in header")
        return
    known = {c: g for g in optional for c in g}
    unknown = [c for c in rest if c not in known]
    if unknown:
        groups = " / ".join(",".join(g) for g in optional) or "none"
        raise SessionError(
            f"{path}, line {line}: unknown column(s) {unknown}; expected {want} "
            f"then optional groups {groups}"
        )
    for g in {tuple(g) for g in known.values()}:
        have = [c for c in g if c in rest]
        if have and len(have) != len(g):
            raise SessionError(
                f"{path}, line {line}: column group {','.join(g)} is incomplete, got {have}"
            )


class _Parser:
    """Typed access to a table's cells with file/line errors; handles the cut-short last row."""

    def __init__(self, table: _Table) -> None:
        self.t = table

    def floats(self, names: Sequence[str], *, allow_empty: bool = False) -> Array:
        """(R, len(names)) floats; NaN where empty (only with allow_empty)."""
        t = self.t
        idx = [t.col(n) for n in names]
        try:  # fast path: numpy parses whole columns; any problem -> locate it row by row
            out = np.array([[cells[c] for c in idx] for cells in t.rows], dtype=float)
            if out.size == 0:
                return out.reshape(len(t.rows), len(idx))
            if np.isfinite(out).all():
                return out
        except ValueError:
            pass
        out = np.empty((len(t.rows), len(idx)))
        for r, cells in enumerate(t.rows):
            for j, c in enumerate(idx):
                cell = cells[c]
                if cell == "" and allow_empty:
                    out[r, j] = np.nan
                    continue
                try:
                    v = float(cell)
                except ValueError:
                    self._fail(r, f"column '{names[j]}': expected a number, got {cell!r}")
                if not math.isfinite(v):
                    self._fail(r, f"column '{names[j]}': expected a finite number, got {cell!r}")
                out[r, j] = v
        return out

    def strings(self, name: str, pattern: re.Pattern[str] | None = None) -> list[str]:
        c = self.t.col(name)
        vals = [cells[c] for cells in self.t.rows]
        for r, v in enumerate(vals):
            if not v or (pattern is not None and not pattern.match(v)):
                what = f"matching {pattern.pattern}" if pattern is not None else "a value"
                self._fail(r, f"column '{name}': expected {what}, got {v!r}")
        return vals

    def _fail(self, r: int, msg: str) -> None:
        t = self.t
        if t.truncated == -1 and r == len(t.rows) - 1:
            raise _Truncated()
        raise SessionError(f"{t.path}, line {t.lines[r]}: {msg}")

    def fail(self, r: int, msg: str) -> None:
        raise SessionError(f"{self.t.path}, line {self.t.lines[r]}: {msg}")


class _Truncated(Exception):
    """The unterminated last row does not parse: a write cut short."""


def _parse(table: _Table, fn: Any) -> Any:
    """Run ``fn(parser)``; on a cut-short last row drop it, note it and parse again."""
    try:
        return fn(_Parser(table))
    except _Truncated:
        table.rows.pop()
        table.lines.pop()
        table.truncated = 1
        return fn(_Parser(table))


def _check_time(p: _Parser, t: Array, *, strict: bool) -> None:
    if len(t) < 2:
        return
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0 if strict else d < 0)
    if len(bad):
        r = int(bad[0]) + 1
        what = "goes back or repeats" if strict else "goes back"
        rule = "strictly increasing" if strict else "non-decreasing (rows sharing t are one sample)"
        p.fail(
            r,
            f"column 't': time {what}: {float(t[r])!r} after {float(t[r - 1])!r}; expected {rule}",
        )


def _groups(t: Array) -> list[tuple[int, int]]:
    """(start, stop) row ranges of equal t (t non-decreasing)."""
    if len(t) == 0:
        return []
    cuts = np.flatnonzero(np.diff(t) != 0) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [len(t)]])
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def _read_contacts(path: Path) -> tuple[tuple[TactileSample, ...], int]:
    table = _read_csv(path, required=CONTACT_COLUMNS, optional=CONTACT_OPTIONAL.values())

    def parse(p: _Parser) -> tuple[TactileSample, ...]:
        t = p.floats(["t"])[:, 0]
        fingers = p.strings("finger", _FINGER_RE)
        ps = p.floats(["x", "y", "z"])
        extras = {
            k: p.floats(cols, allow_empty=True)
            for k, cols in CONTACT_OPTIONAL.items()
            if cols[0] in table.header
        }
        _check_time(p, t, strict=False)
        for k, v in extras.items():
            part = np.isnan(v).any(axis=1) & ~np.isnan(v).all(axis=1)
            if part.any():
                r = int(np.flatnonzero(part)[0])
                cols = ",".join(CONTACT_OPTIONAL[k])
                p.fail(r, f"columns {cols}: expected all {v.shape[1]} values or none, got some")
        if "Rs_palm_sensor" in extras:
            q = extras["Rs_palm_sensor"]
            nq = np.linalg.norm(q, axis=1)
            bad = np.flatnonzero(np.abs(nq - 1.0) > QUAT_NORM_TOL)  # NaN rows compare False
            if len(bad):
                r = int(bad[0])
                p.fail(
                    r, f"columns sqw,sqx,sqy,sqz: expected a unit quaternion, got norm {nq[r]:.6g}"
                )
        samples = []
        for a, b in _groups(t):
            fs = tuple(fingers[a:b])
            if len(set(fs)) != len(fs):
                dup = next(f for f in fs if fs.count(f) > 1)
                r = a + [i for i, f in enumerate(fs) if f == dup][1]
                p.fail(r, f"finger {dup!r} appears twice in the sample at t={float(t[a])!r}")
            kw: dict[str, Array | None] = {}
            for k, v in extras.items():
                block = v[a:b]
                empty = np.isnan(block).all(axis=1)
                if empty.all():
                    kw[k] = None
                elif empty.any():
                    r = a + int(np.flatnonzero(empty)[0])
                    p.fail(
                        r,
                        f"columns {','.join(CONTACT_OPTIONAL[k])}: empty in one row of the "
                        f"sample at t={float(t[a])!r} but given in another",
                    )
                elif k == "Rs_palm_sensor":
                    kw[k] = quat_wxyz_to_R(block / np.linalg.norm(block, axis=1, keepdims=True))
                else:
                    kw[k] = block
            samples.append(TactileSample(float(t[a]), fs, ps[a:b], **kw))
        return tuple(samples)

    samples = _parse(table, parse)
    return samples, table.truncated


def _read_ground_truth(path: Path) -> tuple[Array, Array, int]:
    table = _read_csv(path, required=GROUND_TRUTH_COLUMNS)

    def parse(p: _Parser) -> tuple[Array, Array]:
        v = p.floats(GROUND_TRUTH_COLUMNS)
        t = v[:, 0]
        q = v[:, 4:8]
        n = np.linalg.norm(q, axis=1)
        bad = np.flatnonzero(np.abs(n - 1.0) > QUAT_NORM_TOL)
        if len(bad):
            r = int(bad[0])
            p.fail(r, f"columns qw,qx,qy,qz: expected a unit quaternion, got norm {n[r]:.6g}")
        _check_time(p, t, strict=True)
        Ts = np.zeros((len(t), 4, 4))
        Ts[:, 3, 3] = 1.0
        if len(t):
            Ts[:, :3, :3] = quat_wxyz_to_R(q / n[:, None])
        Ts[:, :3, 3] = v[:, 1:4]
        return t, Ts

    t, Ts = _parse(table, parse)
    return t, Ts, table.truncated


def _read_joints(path: Path) -> tuple[JointTrajectory, int]:
    table = _read_csv(path, required=("t",), free_columns=True)
    names = table.header[1:]
    if not names:
        raise SessionError(f"{path}, line 1: expected joint-name columns after 't'")

    def parse(p: _Parser) -> JointTrajectory:
        v = p.floats(table.header)
        if len(v) == 0:
            raise SessionError(f"{path}: expected at least one row of joint angles, got none")
        _check_time(p, v[:, 0], strict=True)
        return JointTrajectory(names=tuple(names), t=v[:, 0], q=v[:, 1:])

    return _parse(table, parse), table.truncated


def _read_wrench(path: Path) -> tuple[list[tuple[float, dict[str, Array]]], int]:
    table = _read_csv(path, required=WRENCH_COLUMNS)

    def parse(p: _Parser) -> list[tuple[float, dict[str, Array]]]:
        t = p.floats(["t"])[:, 0]
        fingers = p.strings("finger", _FINGER_RE)
        w = p.floats(WRENCH_COLUMNS[2:])
        _check_time(p, t, strict=False)
        out = []
        for a, b in _groups(t):
            d: dict[str, Array] = {}
            for r in range(a, b):
                if fingers[r] in d:
                    p.fail(r, f"finger {fingers[r]!r} appears twice at t={float(t[a])!r}")
                d[fingers[r]] = w[r]
            out.append((float(t[a]), d))
        return out

    return _parse(table, parse), table.truncated


class SessionFrames:
    """Camera frames of a session folder (a :class:`~workbench.episode.FrameSource`).

    ``times`` (F,) [s], ``paths`` the image files; ``get(i)`` reads RGB uint8 (H, W, 3), or
    returns None (and counts it in ``unreadable``) when the file cannot be decoded.
    ``visible_fraction`` (F,) is the recorded marker visibility (NaN where unknown).
    """

    def __init__(
        self,
        times: ArrayLike,
        paths: Sequence[Path],
        visible_fraction: ArrayLike | None = None,
    ) -> None:
        self.times = np.asarray(times, dtype=float).ravel()
        self.paths = list(paths)
        if len(self.paths) != len(self.times):
            raise ValueError("SessionFrames: one path per time")
        self.visible_fraction = (
            np.full(len(self.times), np.nan)
            if visible_fraction is None
            else np.asarray(visible_fraction, dtype=float).ravel()
        )
        self.unreadable: set[int] = set()

    def __len__(self) -> int:
        return len(self.times)

    def get(self, i: int) -> NDArray[np.uint8] | None:
        import cv2

        img = cv2.imread(str(self.paths[i]), cv2.IMREAD_COLOR)
        if img is None:
            self.unreadable.add(i)
            return None
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def _read_frames(path: Path, fdir: Path) -> tuple[SessionFrames, int, int, int]:
    table = _read_csv(path, required=FRAMES_COLUMNS, optional=[FRAMES_OPTIONAL])

    def parse(p: _Parser) -> tuple[Array, list[str], Array]:
        t = p.floats(["t"])[:, 0]
        files = p.strings("file")
        if FRAMES_OPTIONAL[0] in table.header:
            vis = p.floats(FRAMES_OPTIONAL, allow_empty=True)[:, 0]
            bad = np.flatnonzero((vis < 0) | (vis > 1))
            if len(bad):
                r = int(bad[0])
                p.fail(r, f"column 'visible_fraction': expected 0..1, got {float(vis[r])}")
        else:
            vis = np.full(len(t), np.nan)
        _check_time(p, t, strict=True)
        for r, f in enumerate(files):
            pf = Path(f)
            if pf.is_absolute() or ".." in pf.parts:
                p.fail(r, f"column 'file': expected a name relative to {FRAMES_DIR}/, got {f!r}")
        return t, files, vis

    t, files, vis = _parse(table, parse)
    keep = [i for i, f in enumerate(files) if (fdir / f).is_file()]
    frames = SessionFrames(t[keep], [fdir / files[i] for i in keep], vis[keep])
    return frames, len(files), len(files) - len(keep), table.truncated


# ------------------------------------------------------------------ session.toml


def _toml_get(
    table: Mapping[str, Any],
    key: str,
    kind: type | tuple[type, ...],
    where: str,
    *,
    default: Any = ...,
    path: Path,
) -> Any:
    if key not in table:
        if default is ...:
            raise SessionError(f"{path}: [{where}] needs key '{key}'")
        return default
    v = table[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (isinstance(v, bool) and kind is not bool):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise SessionError(f"{path}: [{where}] {key}: expected {names}, got {v!r}")
    return v


def _matrix(v: Any, shape: tuple[int, ...], where: str, path: Path) -> Array:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise SessionError(
            f"{path}: {where}: expected a {shape} array of numbers, got {v!r}"
        ) from None
    if a.shape != shape:
        raise SessionError(f"{path}: {where}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SessionError(f"{path}: {where}: expected finite numbers, got {v!r}")
    return a


def _transform(v: Any, where: str, path: Path) -> Array:
    T = _matrix(v, (4, 4), where, path)
    try:
        return check_transform(T, name=where)
    except ValueError as e:
        raise SessionError(f"{path}: {e}") from None


def _check_keys(table: Any, allowed: set[str], where: str, path: Path) -> None:
    if not isinstance(table, Mapping):
        raise SessionError(f"{path}: [{where}] must be a table, got {table!r}")
    extra = sorted(set(table) - allowed)
    if extra:
        raise SessionError(
            f"{path}: [{where}] unknown key(s) {extra}; expected some of {sorted(allowed)}"
        )


def load_session_toml(session_dir: str | Path) -> dict[str, Any]:
    """Parse ``session.toml`` (raises SessionError with a clear message when missing/bad)."""
    d = Path(session_dir)
    path = d / SESSION_TOML
    if not d.is_dir():
        raise SessionError(f"{d}: expected a session folder, not found or not a folder")
    if not path.is_file():
        raise SessionError(
            f"{d}: not a session folder: {SESSION_TOML} not found (every session needs one; "
            "see docs/session-format.md)"
        )
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SessionError(f"{path}: invalid TOML: {e}") from None
    except UnicodeDecodeError:
        raise SessionError(f"{path}: expected UTF-8 text") from None
    return doc


def _session_marker(m: Any, key: str, path: Path) -> MarkerSpec:
    """One ``[marker]`` / ``[[markers]]`` entry: dictionary, id, size, T_object_marker."""
    if not isinstance(m, Mapping):
        raise SessionError(f"{path}: [{key}]: expected a table, got {type(m).__name__}")
    _check_keys(m, {"dictionary", "id", "size", "T_object_marker"}, key, path)
    try:
        spec = MarkerSpec(
            dictionary=_toml_get(m, "dictionary", str, key, path=path),
            id=_toml_get(m, "id", int, key, path=path),
            size=_toml_get(m, "size", float, key, path=path),
            T_object_marker=_transform(
                _toml_get(m, "T_object_marker", list, key, path=path),
                f"[{key}] T_object_marker",
                path,
            ),
        )
    except ValueError as e:
        raise SessionError(f"{path}: [{key}] {e}") from None
    from .errors import VisionError
    from .markers import aruco_dictionary

    try:
        aruco_dictionary(spec.dictionary)
    except VisionError as e:
        raise SessionError(f"{path}: [{key}] dictionary: {e}") from None
    return spec


def _parse_session_toml(d: Path, doc: Mapping[str, Any]) -> dict[str, Any]:
    path = d / SESSION_TOML
    _check_keys(doc, _TOP_KEYS, "top level", path)
    fmt = doc.get("format", FORMAT_NAME)
    if fmt != FORMAT_NAME:
        raise SessionError(f"{path}: format: expected {FORMAT_NAME!r}, got {fmt!r}")
    version = _toml_get(doc, "version", int, "top level", default=FORMAT_VERSION, path=path)
    if version > FORMAT_VERSION or version < 1:
        raise SessionError(
            f"{path}: version: this workbench reads versions 1..{FORMAT_VERSION}, got {version}"
        )
    out: dict[str, Any] = {}
    out["name"] = _toml_get(doc, "name", str, "top level", default=d.resolve().name, path=path)
    axis = _matrix(doc.get("manipulation_axis", [0.0, 0.0, 1.0]), (3,), "manipulation_axis", path)
    if np.linalg.norm(axis) < 1e-9:
        raise SessionError(f"{path}: manipulation_axis: expected a non-zero vector, got {axis}")
    out["axis"] = axis / np.linalg.norm(axis)

    if "object" not in doc:
        raise SessionError(f"{path}: needs an [object] table (primitive = ... or mesh = ...)")
    from .tactile.surfaces import surface_from_spec

    try:
        out["surface"] = surface_from_spec(doc["object"], base_dir=d, where="[object]")
    except SceneError as e:
        raise SessionError(f"{path}: {e}") from None
    except FileNotFoundError as e:
        raise SessionError(f"{path}: [object] mesh file not found: {e.filename or e}") from None

    init = doc.get("initial")
    if init is None:
        raise SessionError(f"{path}: needs an [initial] table with T_palm_object (4x4, metres)")
    _check_keys(init, {"T_palm_object"}, "initial", path)
    if "T_palm_object" not in init:
        raise SessionError(f"{path}: [initial] needs key 'T_palm_object' (4x4, metres)")
    out["T0"] = _transform(init["T_palm_object"], "[initial] T_palm_object", path)

    out["camera"] = None
    if "camera" in doc:
        c = doc["camera"]
        _check_keys(c, {"width", "height", "K", "dist", "T_palm_camera", "fps"}, "camera", path)
        kw = dict(
            width=_toml_get(c, "width", int, "camera", path=path),
            height=_toml_get(c, "height", int, "camera", path=path),
            K=_matrix(_toml_get(c, "K", list, "camera", path=path), (3, 3), "[camera] K", path),
            T_palm_camera=_transform(
                _toml_get(c, "T_palm_camera", list, "camera", path=path),
                "[camera] T_palm_camera",
                path,
            ),
            fps=_toml_get(c, "fps", float, "camera", default=30.0, path=path),
        )
        dist = np.asarray(_toml_get(c, "dist", list, "camera", default=[0.0] * 5, path=path))
        kw["dist"] = _matrix(dist.tolist(), (dist.size,), "[camera] dist", path)
        try:
            out["camera"] = CameraSpec(**kw)
        except ValueError as e:
            raise SessionError(f"{path}: [camera] {e}") from None

    out["marker"] = None
    out["markers"] = ()
    if "marker" in doc and "markers" in doc:
        raise SessionError(
            f"{path}: markers: expected either one [marker] table or a [[markers]] list, not both"
        )
    if "marker" in doc:
        out["marker"] = _session_marker(doc["marker"], "marker", path)
    if "markers" in doc:
        raw = doc["markers"]
        if not isinstance(raw, list) or not raw:
            raise SessionError(f"{path}: [[markers]]: expected a non-empty list of tables")
        ms = [_session_marker(m, f"markers #{k + 1}", path) for k, m in enumerate(raw)]
        seen: dict[tuple[str, int], int] = {}
        for k, m in enumerate(ms):
            if (m.dictionary, m.id) in seen:
                raise SessionError(
                    f"{path}: [[markers]] #{k + 1} id: {m.dictionary} id {m.id} is already "
                    f"marker #{seen[(m.dictionary, m.id)]}; expected distinct ids"
                )
            seen[(m.dictionary, m.id)] = k + 1
        out["markers"] = tuple(ms)

    out["hand"] = None
    if "hand" in doc:
        h = doc["hand"]
        if not isinstance(h, Mapping):
            raise SessionError(f"{path}: [hand] must be a table")
        urdf = _toml_get(h, "urdf", str, "hand", path=path)
        p = Path(urdf)
        if not p.is_absolute():
            p = d / p
        if not p.is_file():
            raise SessionError(f"{path}: [hand] urdf: file not found: {p}")
        out["hand"] = dict(h)
        out["hand_urdf"] = p
        out["hand_model"] = _hand_from_table(h, p, path)
    tac = doc.get("tactile", {})
    _check_keys(tac, {"force_threshold", "rate_hz"}, "tactile", path)
    out["force_threshold"] = _toml_get(
        tac, "force_threshold", float, "tactile", default=DEFAULT_FORCE_THRESHOLD, path=path
    )
    meta = doc.get("meta", {})
    if not isinstance(meta, Mapping):
        raise SessionError(f"{path}: [meta] must be a table")
    out["meta"] = dict(meta)
    return out


def read_session(session_dir: str | Path) -> Episode:
    """Read a session folder into an :class:`~workbench.episode.Episode`.

    Raises SessionError naming the file (and line) of the first problem: a missing
    ``session.toml``, a bad header, a non-number, NaN/inf, time going back, a duplicate finger
    in a sample, an unknown ``session.toml`` key, a missing mesh or URDF. Notes on what was
    tolerated (a cut-short last row, missing frame files) are in ``episode.meta["session"]``.
    """
    d = Path(session_dir)
    info = _parse_session_toml(d, load_session_toml(d))
    notes: dict[str, Any] = {"path": str(d), "truncated_rows": {}, "files": [SESSION_TOML]}

    def note_trunc(name: str, n: int) -> None:
        if n > 0:
            notes["truncated_rows"][name] = n

    gt_t = Ts = None
    if (d / GROUND_TRUTH_CSV).is_file():
        gt_t, Ts, n = _read_ground_truth(d / GROUND_TRUTH_CSV)
        note_trunc(GROUND_TRUTH_CSV, n)
        notes["files"].append(GROUND_TRUTH_CSV)
    joints = None
    if (d / JOINTS_CSV).is_file():
        joints, n = _read_joints(d / JOINTS_CSV)
        note_trunc(JOINTS_CSV, n)
        notes["files"].append(JOINTS_CSV)
    frames = None
    if (d / FRAMES_CSV).is_file():
        frames, listed, missing, n = _read_frames(d / FRAMES_CSV, d / FRAMES_DIR)
        note_trunc(FRAMES_CSV, n)
        notes["files"].append(FRAMES_CSV)
        notes["frames_listed"] = listed
        notes["frames_missing"] = missing

    if (d / CONTACTS_CSV).is_file():
        tactile, n = _read_contacts(d / CONTACTS_CSV)
        note_trunc(CONTACTS_CSV, n)
        notes["files"].append(CONTACTS_CSV)
        notes["contacts_source"] = CONTACTS_CSV
    elif (d / WRENCH_CSV).is_file():
        if joints is None or info["hand"] is None:
            raise SessionError(
                f"{d}: {WRENCH_CSV} without {CONTACTS_CSV} needs {JOINTS_CSV} and a [hand] table "
                f"with a urdf in {SESSION_TOML} (to compute contacts, Eq 17-18)"
            )
        readings, n = _read_wrench(d / WRENCH_CSV)
        if not readings:
            raise SessionError(f"{d / WRENCH_CSV}: expected at least one reading, got none")
        note_trunc(WRENCH_CSV, n)
        notes["files"].append(WRENCH_CSV)
        tactile = _contacts_from_wrench(
            d, readings, joints, info["hand_model"], info["force_threshold"]
        )
        notes["contacts_source"] = f"{WRENCH_CSV}+{JOINTS_CSV}"
    else:
        raise SessionError(
            f"{d}: missing {CONTACTS_CSV}: a session needs {CONTACTS_CSV} "
            f"(or {WRENCH_CSV} + {JOINTS_CSV} with a [hand] urdf)"
        )
    if not tactile:
        src = notes["contacts_source"]
        why = (
            "no rows after the header"
            if src == CONTACTS_CSV
            else "no fingertip force above the [tactile] force_threshold"
        )
        raise SessionError(f"{d / src.split('+')[0]}: expected at least one contact, got {why}")
    notes["samples"] = len(tactile)
    notes["contact_rows"] = int(sum(len(s.fingers) for s in tactile))
    meta = dict(info["meta"])
    if info["hand"] is not None:
        meta["hand"] = info["hand_model"]  # a workbench.hand.Hand, as simulated episodes have
        notes["hand"] = info["hand"]
    meta["session"] = notes
    try:
        return Episode(
            name=info["name"],
            surface=info["surface"],
            T_palm_object_initial=info["T0"],
            tactile=tactile,
            gt_t=gt_t,
            Ts_palm_object_gt=Ts,
            camera=info["camera"],
            marker=info["marker"],
            markers=info["markers"],
            frames=frames,
            joints=joints,
            hand_urdf=info.get("hand_urdf"),
            manipulation_axis_object=info["axis"],
            meta=meta,
        )
    except ValueError as e:
        raise SessionError(f"{d}: {e}") from None


def session_notes(episode: Episode) -> dict[str, Any]:
    """What the reader tolerated, for metrics.json: truncated rows, missing frames, sources."""
    notes = dict(episode.meta.get("session", {}))
    if isinstance(episode.frames, SessionFrames):
        notes["frames_unreadable"] = len(episode.frames.unreadable)
    return notes


# ------------------------------------------------------------------ sensor-level chain


def _contacts_from_wrench(
    d: Path,
    readings: Sequence[tuple[float, Mapping[str, Array]]],
    joints: JointTrajectory,
    hand: Any,
    force_threshold: float,
) -> tuple[TactileSample, ...]:
    """Contacts from fingertip wrenches (Eq 18) and joint angles through FK (Eq 17).

    For each reading at time t, each finger whose force magnitude is at least
    ``force_threshold`` [N] is in contact; its contact on the tip (fingertip frame) solves
    ``p x F + m = M`` on the tip surface with m along the normal (Eq 18,
    :mod:`workbench.tactile.sensing`), and ``p_palm = T_palm_fingertip(q(t)) p`` (Eq 17) with
    q the joint sample at or just before t.
    """
    solve = _wrench_solver(d)
    unknown = [n for n in joints.names if n not in hand.joint_names]
    if unknown:
        raise SessionError(
            f"{d / JOINTS_CSV}, line 1: joint(s) {unknown} are not actuated joints of the hand "
            f"in {hand.source} (expected some of {list(hand.joint_names)})"
        )
    for finger in sorted({f for _, wr in readings for f in wr}):
        if finger not in hand.fingers:
            raise SessionError(
                f"{d / WRENCH_CSV}: finger {finger!r} is not a fingertip of the hand "
                f"(expected one of {list(hand.fingers)})"
            )
        missing = [n for n in hand.finger_joints(finger) if n not in joints.names]
        if missing:
            raise SessionError(
                f"{d / JOINTS_CSV}, line 1: finger {finger!r} has wrench readings but joints.csv "
                f"lacks its joint(s) {missing}"
            )
    samples = []
    for t, wr in readings:
        Ts = hand.fk(joints.at(t))
        fingers, ps_palm, ps_sensor, normals, forces, Rs = [], [], [], [], [], []
        for finger, w in wr.items():
            F, M = w[:3], w[3:]
            try:
                found = solve(F, M, hand.tips[finger], force_threshold)
            except ValueError as e:  # finite readings whose Eq 18 solve overflows (1e300 N)
                raise SessionError(
                    f"{d / WRENCH_CSV}: finger {finger!r} at t={t!r}: the wrench "
                    f"{w.tolist()} gives no contact (Eq 18): {e}"
                ) from None
            if found is None:
                continue
            p, n = found
            T = Ts[finger]
            fingers.append(finger)
            Rs.append(T[:3, :3])
            ps_sensor.append(p)
            ps_palm.append(T[:3, :3] @ p + T[:3, 3])
            normals.append(T[:3, :3] @ n)
            forces.append(T[:3, :3] @ F)
        if fingers:
            samples.append(
                TactileSample(
                    t,
                    tuple(fingers),
                    np.array(ps_palm),
                    ps_sensor=np.array(ps_sensor),
                    Rs_palm_sensor=np.array(Rs),
                    normals_palm=np.array(normals),
                    forces_palm=np.array(forces),
                )
            )
    return tuple(samples)


def _wrench_solver(d: Path) -> Any:
    """``solve(F, M, tip, threshold) -> (p_tip (3,), n_tip (3,)) | None`` through the core's
    contact sensing (Eq 18, :func:`workbench.tactile.sensing.sense_contact`); ``tip`` is the
    hand's :class:`~workbench.hand.TipSurface`, centred at the fingertip-frame origin."""
    from .tactile import sensing

    cache: dict[int, Any] = {}

    def solve(F: Array, M: Array, tip: Any, threshold: float) -> tuple[Array, Array] | None:
        st = cache.get(id(tip))
        if st is None:
            radii = np.asarray(tip.radii, dtype=float)
            st = (
                sensing.SphereTip(float(radii[0]))
                if tip.shape == "sphere"
                else sensing.EllipsoidTip(tuple(radii.tolist()))
            )
            cache[id(tip)] = st
        c = sensing.sense_contact(st, F, M, force_threshold=threshold)
        if not c.in_contact:
            return None
        return np.asarray(c.point, float), np.asarray(c.normal, float)

    return solve


# =========================================================================== benchmark


def synthetic_episode(
    *, duration_s: float = 20.0, rate_hz: float = 100.0, amplitude_deg: float = 25.0
) -> Episode:
    """A touch-only episode built by hand (no simulator): a 3 cm cylinder turned about its
    axis by ``amplitude_deg`` sin(2 pi t / 10 s), four fingers fixed on it (A2, no slip).

    Used by the replay benchmark and tests; the contacts are exact, so every estimator
    should recover the ground truth.
    """
    from .geometry import make_T, rot_x, rot_z
    from .tactile.surfaces import Cylinder

    surface = Cylinder(0.015, 0.08)
    angles = np.radians([0.0, 80.0, 180.0, 260.0])
    heights = np.array([0.0, 0.02, -0.015, 0.01])
    ps_obj = np.stack([0.015 * np.cos(angles), 0.015 * np.sin(angles), heights], axis=1)
    fingers = ("th", "ff", "mf", "rf")
    T_base = make_T(rot_x(np.pi / 2), [0.02, -0.05, 0.11])
    t = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    ang = np.radians(amplitude_deg) * np.sin(2 * np.pi * t / 10.0)
    Ts = np.array([T_base @ make_T(rot_z(a), [0.0, 0.0, 0.0]) for a in ang])
    samples = tuple(
        TactileSample(float(t[k]), fingers, ps_obj @ Ts[k, :3, :3].T + Ts[k, :3, 3])
        for k in range(len(t))
    )
    return Episode(
        name="synthetic",
        surface=surface,
        T_palm_object_initial=Ts[0],
        tactile=samples,
        gt_t=t,
        Ts_palm_object_gt=Ts,
    )


def bench_replay(
    *,
    quick: bool = False,
    duration_s: float = 20.0,
    rate_hz: float = 100.0,
    estimators: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Replay speed of a touch-only session (no frames): figures for ``workbench bench``.

    A ``duration_s`` session at ``rate_hz`` with four contacts (:func:`synthetic_episode`)
    is written to a temporary folder, then measured in the same run:

    - reading it with :func:`read_session` (all checks), beside ``numpy.loadtxt`` of the same
      contacts.csv (a bare parse, no checks);
    - replaying it per estimator (``pipeline.run_episode`` with that estimator alone, vision
      and fusion off, outputs not written), beside the bare estimator called on the same
      contacts in a plain loop (no tracker, no projection): the replay's overhead;
    - writing it with :func:`write_session`, beside the session's duration (real time).

    ``quick`` skips the robust estimator. Returns
    ``[{name, value, unit, baseline_name, baseline_value, target, note}]``.
    """
    from . import pipeline
    from .geometry import inv_T
    from .tactile import solve_paper, solve_rigid, solve_robust

    solvers: dict[str, Any] = {"paper": solve_paper, "rigid": solve_rigid, "robust": solve_robust}
    ests = tuple(estimators or (("paper", "rigid") if quick else ("paper", "rigid", "robust")))
    ep = synthetic_episode(duration_s=duration_s, rate_hz=rate_hz)
    label = f"{duration_s:g} s touch-only session at {rate_hz:g} Hz"
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        sdir = Path(tmp) / "session"
        t0 = time.perf_counter()
        write_session(ep, sdir, fsync_interval_s=3600.0)
        t_write = time.perf_counter() - t0

        t0 = time.perf_counter()
        np.loadtxt(sdir / CONTACTS_CSV, delimiter=",", skiprows=1, usecols=(0, 2, 3, 4))
        t_loadtxt = time.perf_counter() - t0
        t0 = time.perf_counter()
        ep2 = read_session(sdir)
        t_read = time.perf_counter() - t0
        n_rows = sum(len(s.fingers) for s in ep2.tactile)
        n = len(ep2.tactile)
        rows.append(
            dict(
                name=f"read_session, {label} ({n_rows} contact rows + ground truth, checked)",
                value=t_read,
                unit="s",
                baseline_name="numpy.loadtxt of contacts.csv alone",
                baseline_value=t_loadtxt,
                target="",
                note="",
            )
        )
        T_inv = inv_T(ep2.Ts_palm_object_gt)  # type: ignore[arg-type]
        ps_obj = [
            s.ps_palm @ Ti[:3, :3].T + Ti[:3, 3] for s, Ti in zip(ep2.tactile, T_inv, strict=True)
        ]
        for est in ests:
            t0 = time.perf_counter()
            res = pipeline.run_episode(ep2, estimators=(est,), vision=False, fused=False)
            t_replay = time.perf_counter() - t0
            ok = res.tracks[f"tactile_{est}"].ok.mean()
            solve = solvers[est]
            t0 = time.perf_counter()
            for s, po in zip(ep2.tactile, ps_obj, strict=True):
                solve(po, s.ps_palm)
            t_bare = time.perf_counter() - t0
            rows.append(
                dict(
                    name=f"replay {label}, tactile_{est} ({n} updates)",
                    value=t_replay,
                    unit="s",
                    baseline_name=f"bare solve_{est} loop, same contacts",
                    baseline_value=t_bare,
                    target="< 1 s",
                    note=(
                        f"{duration_s / t_replay:.0f}x faster than real time, "
                        f"{1e3 * t_replay / n:.3f} ms per update, {100 * ok:.0f} % ok"
                    ),
                )
            )
        rows.append(
            dict(
                name=f"write_session, {label} (+ ground truth)",
                value=t_write,
                unit="s",
                baseline_name="session duration (real time)",
                baseline_value=duration_s,
                target="",
                note="",
            )
        )
    return rows
