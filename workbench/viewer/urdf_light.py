"""A hand URDF made of primitives (boxes, spheres, cylinders) drawn without yourdfpy.

viser's ``ViserUrdf`` loads a URDF through yourdfpy, which imports trimesh, networkx and
scipy.spatial: seconds of a viewer's start on a busy 2-core machine, before a tab can be
drawn. The workbench's hands (``data/hands/*.urdf``, the synthetic test hand) are primitives
only: :func:`parse_primitive_urdf` reads such a file with the standard library's XML parser
and :class:`PrimitiveUrdfDrawer` draws it with the same scene layout as ``ViserUrdf`` (one
frame per joint, ``/hand/visual/<link>/<child link>/...``, each joint frame the joint's
``origin @ motion(q)``, the visuals as meshes under their link) and the attributes the viewer
uses (``_urdf.actuated_joint_names``, ``_joint_frames``, ``_joint_map_values``, ``_scale``,
:meth:`~PrimitiveUrdfDrawer.get_actuated_joint_names`,
:meth:`~PrimitiveUrdfDrawer.get_actuated_joint_limits`,
:meth:`~PrimitiveUrdfDrawer.update_cfg`). A URDF with mesh files raises
:class:`NotPrimitive` and goes to ``ViserUrdf`` as before.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import WorkbenchError

Array = NDArray[np.float64]


class NotPrimitive(WorkbenchError):
    """The URDF has geometry other than box, sphere and cylinder (e.g. mesh files)."""


@dataclass(frozen=True)
class Mimic:
    joint: str
    multiplier: float = 1.0
    offset: float = 0.0


@dataclass(frozen=True)
class Limit:
    lower: float | None
    upper: float | None


@dataclass(frozen=True)
class Joint:
    """A URDF joint: ``origin`` (4, 4) parent link -> joint frame, ``axis`` (3,)."""

    name: str
    type: str
    parent: str
    child: str
    origin: Array
    axis: Array
    limit: Limit | None
    mimic: Mimic | None


@dataclass(frozen=True)
class Visual:
    """One visual of a link: ``kind`` box | sphere | cylinder, ``size`` (box: 3 extents;
    sphere: radius; cylinder: radius, length) [m], ``origin`` (4, 4) in the link frame."""

    link: str
    kind: str
    size: tuple[float, ...]
    origin: Array


@dataclass(frozen=True)
class PrimitiveUrdf:
    """A parsed primitive-only URDF (see the module docstring)."""

    path: Path
    root: str
    joints: tuple[Joint, ...]
    visuals: tuple[Visual, ...]

    @property
    def actuated_joints(self) -> tuple[Joint, ...]:
        """Moving joints that are not mimics, in file order (yourdfpy's order)."""
        return tuple(j for j in self.joints if j.type != "fixed" and j.mimic is None)

    @property
    def actuated_joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.actuated_joints)


def _floats(text: str | None, n: int, default: float, what: str) -> tuple[float, ...]:
    if text is None:
        return (default,) * n
    parts = text.split()
    if len(parts) != n:
        raise ValueError(f"{what}: expected {n} numbers, got {text!r}")
    return tuple(float(p) for p in parts)


def _origin(el: ET.Element | None, what: str) -> Array:
    """The 4x4 of a URDF ``<origin xyz rpy>`` (fixed-axis roll, pitch, yaw: R = Rz Ry Rx)."""
    T = np.eye(4)
    if el is None:
        return T
    x, y, z = _floats(el.get("xyz"), 3, 0.0, f"{what} origin xyz")
    r, p, yaw = _floats(el.get("rpy"), 3, 0.0, f"{what} origin rpy")
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(yaw), math.sin(yaw))  # fmt: skip
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = (x, y, z)
    return T


def parse_primitive_urdf(path: str | Path) -> PrimitiveUrdf:
    """Read a URDF whose visuals are boxes, spheres and cylinders.

    Raises NotPrimitive for any other geometry (the caller uses yourdfpy), ValueError for a
    malformed file (naming the element), OSError for a missing one."""
    p = Path(path)
    try:
        root_el = ET.parse(p).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{p}: not a URDF (XML) file: {e}") from None
    if root_el.tag != "robot":
        raise ValueError(f"{p}: expected a <robot> URDF, got <{root_el.tag}>")
    visuals: list[Visual] = []
    links: list[str] = []
    for link in root_el.findall("link"):
        name = link.get("name")
        if not name:
            raise ValueError(f"{p}: a <link> without a name")
        links.append(name)
        for vis in link.findall("visual"):
            geom = vis.find("geometry")
            if geom is None or len(geom) != 1:
                raise ValueError(f"{p}: link {name}: a <visual> needs one <geometry>")
            g = geom[0]
            what = f"{p}: link {name} {g.tag}"
            if g.tag == "box":
                size = _floats(g.get("size"), 3, 0.0, what)
            elif g.tag == "sphere":
                size = (float(g.get("radius", "nan")),)
            elif g.tag == "cylinder":
                size = (float(g.get("radius", "nan")), float(g.get("length", "nan")))
            else:
                raise NotPrimitive(f"{p}: link {name} has a <{g.tag}> visual")
            if not all(math.isfinite(s) and s > 0 for s in size):
                raise ValueError(f"{what}: sizes must be positive numbers, got {size}")
            visuals.append(Visual(name, g.tag, size, _origin(vis.find("origin"), what)))
    joints: list[Joint] = []
    children: set[str] = set()
    for j in root_el.findall("joint"):
        name = j.get("name", "")
        kind = j.get("type", "")
        parent = j.find("parent")
        child = j.find("child")
        if not name or parent is None or child is None:
            raise ValueError(f"{p}: joint {name!r} needs a name, <parent> and <child>")
        if kind not in ("fixed", "revolute", "continuous", "prismatic"):
            raise NotPrimitive(f"{p}: joint {name} is of type {kind!r}")
        axis = np.array(_floats(_attr(j.find("axis"), "xyz"), 3, 0.0, f"{p}: joint {name} axis"))
        if _attr(j.find("axis"), "xyz") is None:
            axis = np.array([1.0, 0.0, 0.0])
        lim = j.find("limit")
        limit = None
        if lim is not None:
            lo, hi = lim.get("lower"), lim.get("upper")
            limit = Limit(None if lo is None else float(lo), None if hi is None else float(hi))
        mim = j.find("mimic")
        mimic = None
        if mim is not None:
            mimic = Mimic(
                mim.get("joint", ""),
                float(mim.get("multiplier", "1")),
                float(mim.get("offset", "0")),
            )
        joints.append(
            Joint(
                name, kind, parent.get("link", ""), child.get("link", ""),
                _origin(j.find("origin"), f"{p}: joint {name}"), axis, limit, mimic,
            )
        )  # fmt: skip
        children.add(child.get("link", ""))
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise ValueError(f"{p}: expected one root link, got {roots}")
    return PrimitiveUrdf(p, roots[0], tuple(joints), tuple(visuals))


def _attr(el: ET.Element | None, name: str) -> str | None:
    return None if el is None else el.get(name)


# --------------------------------------------------------------------------- meshes


def box_mesh(extents: tuple[float, ...]) -> tuple[Array, NDArray[np.uint32]]:
    """A box centred at the origin: (8, 3) vertices and (12, 3) outward-wound faces."""
    h = 0.5 * np.asarray(extents, dtype=float)
    V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * h
    F = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        dtype=np.uint32,
    )  # fmt: skip
    return V, F


def cylinder_mesh(radius: float, length: float, sections: int = 20) -> tuple[Array, Any]:
    """A cylinder along z centred at the origin (URDF's convention)."""
    a = 2 * np.pi * np.arange(sections) / sections
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    z = 0.5 * length
    V = np.concatenate(
        [np.c_[ring, np.full(sections, -z)], np.c_[ring, np.full(sections, z)],
         [[0, 0, -z], [0, 0, z]]]
    )  # fmt: skip
    i = np.arange(sections)
    j = (i + 1) % sections
    bottom, top = 2 * sections, 2 * sections + 1
    F = np.concatenate(
        [np.c_[i, j, sections + j], np.c_[i, sections + j, sections + i],
         np.c_[np.full(sections, bottom), j, i], np.c_[np.full(sections, top), sections + i,
                                                       sections + j]]
    ).astype(np.uint32)  # fmt: skip
    return V, F


def sphere_mesh(radius: float, rings: int = 8, sectors: int = 14) -> tuple[Array, Any]:
    """A UV sphere centred at the origin."""
    th = np.pi * np.arange(1, rings) / rings
    ph = 2 * np.pi * np.arange(sectors) / sectors
    pts = [[0.0, 0.0, radius]]
    for t in th:
        for f in ph:
            pts.append([radius * np.sin(t) * np.cos(f), radius * np.sin(t) * np.sin(f),
                        radius * np.cos(t)])  # fmt: skip
    pts.append([0.0, 0.0, -radius])
    V = np.array(pts)
    faces = []
    s = sectors
    for k in range(s):
        faces.append([0, 1 + k, 1 + (k + 1) % s])
    for r in range(rings - 2):
        a0, b0 = 1 + r * s, 1 + (r + 1) * s
        for k in range(s):
            k1 = (k + 1) % s
            faces += [[a0 + k, b0 + k, b0 + k1], [a0 + k, b0 + k1, a0 + k1]]
    last = len(V) - 1
    a0 = 1 + (rings - 2) * s
    for k in range(s):
        faces.append([last, a0 + (k + 1) % s, a0 + k])
    return V, np.array(faces, dtype=np.uint32)


def visual_mesh(v: Visual) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """A visual's mesh in its link's frame (its origin applied)."""
    if v.kind == "box":
        V, F = box_mesh(v.size)
    elif v.kind == "sphere":
        V, F = sphere_mesh(v.size[0])
    else:
        V, F = cylinder_mesh(v.size[0], v.size[1])
    V = V @ v.origin[:3, :3].T + v.origin[:3, 3]
    return V.astype(np.float32), np.asarray(F, dtype=np.uint32)


# --------------------------------------------------------------------------- drawing


class PrimitiveUrdfDrawer:
    """Draws a :class:`PrimitiveUrdf` on ``target`` (a server or a ClientHandle) under
    ``root_node_name``, as ``ViserUrdf`` would (see the module docstring)."""

    def __init__(
        self,
        target: Any,
        urdf: PrimitiveUrdf,
        *,
        root_node_name: str = "/",
        mesh_color_override: tuple[float, ...] = (185, 185, 200, 1.0),
    ) -> None:
        self._target = target
        self._urdf = urdf
        self._scale = 1.0
        base = f"{root_node_name}/visual".replace("//", "/")
        self._visual_root_frame = target.scene.add_frame(base, show_axes=False)
        parent_of = {j.child: j for j in urdf.joints}
        paths: dict[str, str] = {urdf.root: base}

        def path(link: str) -> str:
            if link not in paths:
                j = parent_of[link]
                paths[link] = f"{path(j.parent)}/{link}"
            return paths[link]

        self._joint_map_values = list(urdf.joints)
        self._joint_frames = [
            target.scene.add_frame(path(j.child), show_axes=False) for j in urdf.joints
        ]
        colour = tuple(int(c) for c in mesh_color_override[:3])
        opacity = float(mesh_color_override[3]) if len(mesh_color_override) > 3 else None
        self._meshes = []
        counts: dict[str, int] = {}
        for v in urdf.visuals:
            i = counts[v.link] = counts.get(v.link, -1) + 1
            V, F = visual_mesh(v)
            self._meshes.append(
                target.scene.add_mesh_simple(
                    f"{path(v.link)}/{v.kind}{i}", V, F, color=colour, opacity=opacity
                )
            )
        self._writer: Any = None

    def get_actuated_joint_names(self) -> tuple[str, ...]:
        return self._urdf.actuated_joint_names

    def get_actuated_joint_limits(self) -> dict[str, tuple[float | None, float | None]]:
        out: dict[str, tuple[float | None, float | None]] = {}
        for j in self._urdf.actuated_joints:
            out[j.name] = (-np.pi, np.pi) if j.limit is None else (j.limit.lower, j.limit.upper)
        return out

    def update_cfg(self, configuration: Array) -> None:
        """Place the joint frames for ``configuration`` (actuated joints, in order)."""
        if self._writer is None:
            from .layers import _JointWriter

            self._writer = _JointWriter(self)
        self._writer.write(np.asarray(configuration, dtype=float))

    def remove(self) -> None:
        for node in (*self._meshes, *self._joint_frames, self._visual_root_frame):
            node.remove()
