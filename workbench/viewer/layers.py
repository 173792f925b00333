"""The 3D scene of the viewer: hand, palm axes, the object once per source, contacts, camera.

The viser world frame is the palm frame (all poses are ``T_palm_*``). Scene tree (one per tab:
``target`` is the server, or one browser tab's ClientHandle):

- ``/palm``: the palm frame axes; ``/hand``: the hand URDF (viser's ``ViserUrdf``).
- ``/objects/<source>`` for every source of the run, listed generically (``ground_truth``,
  every ``tactile_*``, ``fused``, ``vision``, any other): ground truth a thin outline (the
  model's edges, no triangulation), every estimate a solid in its own colour, each with its
  object-frame axes (they turn with the object about a symmetry axis, where the outline alone
  would not) and the marker(s) drawn on it as textured quads from the marker definition.
  The solids are nested shells (the tactile sources slightly inside the truth outline,
  fused and vision translucent slightly outside), so no two surfaces coincide: no z-fighting.
  ``ghost`` places the sources side by side (each with a copy of the truth outline).
- ``/gaps/<source>``: where a source has no valid pose (lost, underdetermined, ambiguous...)
  its outline is drawn greyed at its last valid pose with a label naming the state, instead of
  the object vanishing; ``/candidates/<source>/<i>``: the candidate poses of an ambiguous
  source (e.g. vision's two IPPE solutions), outlined in its colour.
- ``/contacts/...``: measured contacts, the estimator's projections, residual links, normals,
  forces; ``/camera``: the camera frustum with the current frame.

:class:`SceneLayers` holds no math: it places what a :class:`~workbench.viewer.playback.Moment`
says.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec
from .playback import Moment

if TYPE_CHECKING:
    import trimesh
    import viser

Array = NDArray[np.float64]

#: RGB colours of the sources and layers (the plots and the legend use the same ones).
COLOURS: dict[str, tuple[int, int, int]] = {
    "ground_truth": (40, 170, 70),
    "tactile": (255, 140, 0),
    "tactile_rigid": (255, 140, 0),
    "tactile_paper": (225, 190, 30),
    "tactile_robust": (190, 40, 90),
    "vision": (30, 110, 255),
    "vision_lost": (150, 150, 150),
    "gap": (150, 150, 150),
    "fused": (160, 60, 200),
    "contacts": (220, 30, 30),
    "projected": (255, 200, 0),
    "links": (120, 120, 120),
    "normals": (0, 170, 170),
    "forces": (200, 0, 120),
    "hand": (185, 185, 200),
    "camera": (60, 60, 60),
}

#: Colours given, in order, to sources COLOURS does not name (new estimators).
PALETTE = (
    (0, 150, 150),
    (140, 90, 40),
    (230, 100, 160),
    (90, 110, 20),
    (20, 60, 140),
    (120, 120, 0),
)

#: Layers other than the sources (one GUI checkbox each); every source is a layer of its own.
FIXED_LAYERS = ("hand", "palm axes", "contacts", "projections", "normals", "forces", "camera")
#: Kept for callers that list the layers of a scene without sources.
LAYERS = ("hand", "palm axes", "ground truth", "tactile", "vision") + FIXED_LAYERS[2:]

#: Arrow length per newton of contact force [m/N].
FORCE_SCALE = 0.01
#: Length of the drawn contact normals [m].
NORMAL_LENGTH = 0.015
#: Gap between the object's surface and a marker quad drawn on it [m].
MARKER_LIFT = 0.0004


def R_to_quat_wxyz(R: Any) -> Array:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z), w >= 0, in numpy alone
    (Shepperd's method: the largest of the four squared components decides the branch).
    The same result as :func:`workbench.geometry.R_to_quat_wxyz` (scipy), which the viewer
    does not import: scipy.spatial costs seconds of a start on a busy machine."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    d = (tr, m[0, 0], m[1, 1], m[2, 2])
    i = int(np.argmax(d))
    if i == 0:
        s = 2.0 * np.sqrt(max(1.0 + tr, 0.0))
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif i == 1:
        s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif i == 2:
        s = 2.0 * np.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 0.0))
        q = np.array(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = 2.0 * np.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 0.0))
        q = np.array(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quat_wxyz_to_R(q: Any) -> Array:
    """Unit quaternion (w, x, y, z) -> rotation matrix (3, 3), in numpy alone (normalized)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _hex(rgb: Sequence[int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def source_colour(name: str) -> tuple[int, int, int]:
    """RGB of a source: COLOURS, else a palette colour fixed by the name."""
    if name in COLOURS:
        return COLOURS[name]
    return PALETTE[sum(name.encode()) % len(PALETTE)]


def source_style(name: str) -> str:
    """How a source is drawn: "outline" (ground truth), "solid" (touch) or "translucent"."""
    if name == "ground_truth":
        return "outline"
    if name.startswith("tactile_"):
        return "solid"
    return "translucent"


def camera_fov_aspect(camera: CameraSpec) -> tuple[float, float]:
    """Vertical field of view [rad] and aspect (width / height) of a pinhole camera."""
    fy = float(camera.K[1, 1])
    return 2.0 * float(np.arctan2(camera.height / 2.0, fy)), camera.width / camera.height


def outline_segments(mesh: Any, *, crease_deg: float = 1.0, max_segments: int = 600) -> Any:
    """Line segments (M, 2, 3) float32 of a mesh's edges that are not flat: boundary edges and
    edges between faces meeting at more than ``crease_deg`` (a cylinder's rims and its
    generator lines, a box's 12 edges; no triangulation diagonals). Beyond ``max_segments``
    (a finely curved mesh) every k-th is kept, evenly."""
    import trimesh

    if not isinstance(mesh, trimesh.Trimesh):
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    crease = mesh.face_adjacency_edges[mesh.face_adjacency_angles > np.radians(crease_deg)]
    boundary = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    edges = np.concatenate([crease, mesh.edges_sorted[boundary]]).reshape(-1, 2)
    if len(edges) == 0:  # a flat mesh: all of its unique edges
        edges = mesh.edges_unique
    if len(edges) > max_segments:
        edges = edges[:: int(np.ceil(len(edges) / max_segments))]
    return np.asarray(mesh.vertices, dtype=np.float32)[edges]


@dataclass(frozen=True)
class ObjectGeometry:
    """What the viewer draws of an object model, as plain arrays (no trimesh needed to draw
    it): vertices (V, 3) float32 [m], faces (F, 3) uint32, and the feature-edge outline
    (M, 2, 3) float32 of :func:`outline_segments` (20 deg creases)."""

    vertices: NDArray[np.float32]
    faces: NDArray[np.uint32]
    outline: NDArray[np.float32]


def object_geometry(mesh: Any) -> ObjectGeometry:
    """An object model (a trimesh, or an ObjectGeometry already) as an :class:`ObjectGeometry`."""
    if isinstance(mesh, ObjectGeometry):
        return mesh
    return ObjectGeometry(
        np.asarray(mesh.vertices, dtype=np.float32),
        np.asarray(mesh.faces, dtype=np.uint32),
        np.asarray(outline_segments(mesh, crease_deg=20.0), dtype=np.float32),
    )


def marker_texture(marker: Any) -> NDArray[np.uint8]:
    """RGB image of a marker (its black square only, as ``marker.size`` measures it)."""
    from ..markers import marker_image

    img = marker_image(marker.dictionary, int(marker.id), module_px=16, margin_modules=0.0)
    return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))


def marker_meshes(marker: Any, *, margin_modules: float = 1.0) -> tuple[Any, Any, Any, Any]:
    """The marker as two flat meshes in its own frame (ArUco axes, z out of the face):
    ``(V_white, F_white, V_black, F_black)``, a white square with the quiet zone and one quad
    per black module of the marker's bit pattern (the marker definition's image, one pixel
    per module). Geometry, not a texture: WebGL software renderers draw it at once."""
    from ..markers import marker_image

    bits = marker_image(marker.dictionary, int(marker.id), module_px=1, margin_modules=0.0)
    n = bits.shape[0]  # modules across the black square (bits + 2)
    m = float(marker.size) / n
    h = 0.5 * float(marker.size) + margin_modules * m
    Vw = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=np.float32)
    Fw = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    quads = []
    for r in range(n):
        for c in range(n):
            if bits[r, c] < 128:  # black module; row 0 is the top (+y)
                x0 = -0.5 * marker.size + c * m
                y1 = 0.5 * marker.size - r * m
                quads.append([[x0, y1 - m], [x0 + m, y1 - m], [x0 + m, y1], [x0, y1]])
    q = np.asarray(quads, dtype=np.float32).reshape(-1, 4, 2)
    Vb = np.concatenate([q, np.zeros((len(q), 4, 1), np.float32)], axis=2).reshape(-1, 3)
    base = 4 * np.arange(len(q), dtype=np.uint32)[:, None]
    Fb = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.uint32)
    return Vw, Fw, Vb, Fb


#: Least distance between two nested source shells [m] (see :func:`shell_step`).
SHELL_STEP_MIN = 4e-4


def shell_step(extent: float) -> float:
    """Distance [m] between two nested source shells of an object ``extent`` [m] across:
    0.4 % of its size and at least :data:`SHELL_STEP_MIN`, several times the depth
    resolution of a 16-bit depth buffer (software WebGL) at arm's length (~0.1 mm at 0.3 m
    with the viewer's 1 cm near plane), so that coincident shells never fight."""
    return max(SHELL_STEP_MIN, 0.004 * float(extent))


def vertex_normals(V: NDArray[np.floating], F: NDArray[np.integer]) -> Array:
    """Outward offset directions (V, 3) of a triangle mesh's vertices: the angle-weighted mean
    of the adjacent face normals (summed over every vertex at the same position, so a mesh
    whose seams duplicate vertices, a cylinder's rims, moves as one piece and opens no
    crack), lengthened by ``1 / min(n . f)`` over the adjacent face normals ``f`` (a mitre,
    at most x2) so that moving a vertex by ``d`` along it moves every adjacent face's plane by
    at least ``d``; flipped when the mesh is wound inside out (negative signed volume). Zero
    where undefined (an isolated vertex)."""
    V = np.asarray(V, dtype=float)
    F = np.asarray(F, dtype=np.int64)
    if len(V) == 0 or len(F) == 0:
        return np.zeros_like(V)
    _, merged = np.unique(np.round(V / 1e-7).astype(np.int64), axis=0, return_inverse=True)
    merged = merged.reshape(-1)
    P = V[F]  # (F, 3, 3)
    fn = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    fnorm = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.divide(fn, fnorm, out=np.zeros_like(fn), where=fnorm > 0)
    if np.einsum("ij,ij->i", P[:, 0], np.cross(P[:, 1], P[:, 2])).sum() < 0:  # 6 x volume
        fn = -fn
    M = int(merged.max()) + 1
    acc = np.zeros((M, 3))
    for k in range(3):
        e1 = P[:, (k + 1) % 3] - P[:, k]
        e2 = P[:, (k + 2) % 3] - P[:, k]
        cos = np.einsum("ij,ij->i", e1, e2) / np.maximum(
            np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-30
        )
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        np.add.at(acc, merged[F[:, k]], angle[:, None] * fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    n = np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
    least = np.ones(M)
    for k in range(3):
        np.minimum.at(least, merged[F[:, k]], np.einsum("ij,ij->i", n[merged[F[:, k]]], fn))
    n = n / np.clip(least, 0.5, 1.0)[:, None]
    return n[merged]


def offset_shell(V: NDArray[np.floating], normals: Array, distance: float) -> NDArray[np.float32]:
    """The mesh moved ``distance`` [m] along :func:`vertex_normals` (negative: inward)."""
    return (np.asarray(V, dtype=float) + distance * normals).astype(np.float32)


def _lift_T(T: Array, lift: float) -> Array:
    """A pose on the model (e.g. ``T_object_marker``) moved ``lift`` [m] along its own z (out
    of the face it sits on)."""
    out = np.array(T, dtype=float)
    out[:3, 3] = out[:3, 3] + lift * out[:3, 2]
    return out


def _quat_axis_angle(axis: Array, q: Array) -> Array:
    """wxyz (N, 4) of rotations by angles q (N,) [rad] about unit axes (N, 3)."""
    h = 0.5 * q
    return np.concatenate([np.cos(h)[:, None], np.sin(h)[:, None] * axis], axis=1)


def _quat_mul(a: Array, b: Array) -> Array:
    """Hamilton products of wxyz quaternions, row by row (N, 4)."""
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=1,
    )


class _JointWriter:
    """Places a ViserUrdf's joint frames for a configuration, without yourdfpy's forward
    kinematics of the whole scene graph (ViserUrdf.update_cfg: ~0.1 s per update for a
    22-joint hand, the viewer's bottleneck). Each joint frame is the joint's parent-to-child
    transform, ``origin @ motion(q)`` (a rotation about the axis, or a translation along it),
    with mimic joints following their leader; the same transform yourdfpy computes."""

    def __init__(self, viser_urdf: Any) -> None:
        urdf = viser_urdf._urdf
        self.frames = list(viser_urdf._joint_frames)
        joints = list(viser_urdf._joint_map_values)
        if len(joints) != len(self.frames):
            raise ValueError("ViserUrdf joint frames and joints do not pair up")
        names = list(urdf.actuated_joint_names)
        index = {n: i for i, n in enumerate(names)}
        J = len(joints)
        self.origin_q = np.zeros((J, 4))
        self.origin_p = np.zeros((J, 3))
        self.axis = np.zeros((J, 3))
        self.kind = np.zeros(J, dtype=np.int64)  # 0 fixed, 1 rotation, 2 translation
        self.src = np.full(J, -1, dtype=np.int64)
        self.mult = np.ones(J)
        self.offset = np.zeros(J)
        self.scale = float(viser_urdf._scale)
        for j, joint in enumerate(joints):
            T = np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)
            self.origin_q[j] = R_to_quat_wxyz(T[:3, :3])
            self.origin_p[j] = T[:3, 3]
            axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis)
            self.axis[j] = axis / np.linalg.norm(axis)
            if joint.type in ("revolute", "continuous"):
                self.kind[j] = 1
            elif joint.type == "prismatic":
                self.kind[j] = 2
            elif joint.type != "fixed":
                raise ValueError(f"joint type {joint.type!r} is not handled")
            name = joint.name
            if joint.mimic is not None:
                name = joint.mimic.joint
                self.mult[j] = float(joint.mimic.multiplier or 1.0)
                self.offset[j] = float(joint.mimic.offset or 0.0)
            if self.kind[j] and name in index:
                self.src[j] = index[name]
        self._written = False

    def write(self, cfg: Array) -> None:
        q = np.where(self.src >= 0, np.asarray(cfg, dtype=float)[np.maximum(self.src, 0)], 0.0)
        q = self.mult * q + self.offset
        rot = self.kind == 1
        quat = self.origin_q.copy()
        pos = self.origin_p.copy()
        if rot.any():
            quat[rot] = _quat_mul(self.origin_q[rot], _quat_axis_angle(self.axis[rot], q[rot]))
        tr = self.kind == 2
        if tr.any():
            R = np.stack([quat_wxyz_to_R(w) for w in self.origin_q[tr]])
            pos[tr] = self.origin_p[tr] + np.einsum("nij,nj->ni", R, self.axis[tr] * q[tr, None])
        for j, frame in enumerate(self.frames):
            kind = self.kind[j]
            if kind == 1 or not self._written:
                frame.wxyz = quat[j]
            if kind == 2 or not self._written:
                frame.position = pos[j] * self.scale
        self._written = True


class SceneLayers:
    """Builds the scene nodes once and places them for each :class:`Moment`.

    Args:
        target: the viser server (a scene every tab shares) or one tab's ClientHandle.
        mesh: the object model in the object frame (a trimesh, or an :class:`ObjectGeometry`).
        urdf: the hand URDF (a path, or a loaded ``yourdfpy.URDF``), or None for no hand.
        joint_names: names of the joints a Moment's ``joints`` array holds, in order.
        camera: the camera, or None.
        scale: a length [m] used to size axes, points and arrows (e.g. the object's size).
        sources: the sources drawn (default: ground truth, tactile, vision); any names.
        markers: MarkerSpecs drawn on the object (textured quads).
        T_initial: the object's initial pose: where a source never seen yet shows its gap
            when there is no ground truth.
    """

    def __init__(
        self,
        target: viser.ViserServer | viser.ClientHandle,
        mesh: trimesh.Trimesh | ObjectGeometry,
        *,
        urdf: Any = None,
        joint_names: Sequence[str] = (),
        camera: CameraSpec | None = None,
        scale: float = 0.06,
        sources: Sequence[str] = ("ground_truth", "tactile_rigid", "vision"),
        markers: Sequence[Any] = (),
        T_initial: Array | None = None,
    ) -> None:
        self.server = target
        self.T_initial = None if T_initial is None else np.asarray(T_initial, dtype=float)
        scene = target.scene
        self.scale = scale
        self.sources = tuple(dict.fromkeys(sources))
        self.layer_names = ("hand", "palm axes", *self.sources, *FIXED_LAYERS[2:])
        self.nodes: dict[str, list[Any]] = {name: [] for name in self.layer_names}
        self.layer_on: dict[str, bool] = dict.fromkeys(self.layer_names, True)
        self._last_joints: Array | None = None
        self._last_frame = -2
        self.ghost = 0.0
        V = np.asarray(mesh.vertices, dtype=np.float32)
        F = np.asarray(mesh.faces, dtype=np.uint32)
        self._centre = (0.5 * (V.min(axis=0) + V.max(axis=0))).astype(np.float32)
        extent = float(np.max(V.max(axis=0) - V.min(axis=0))) if len(V) else scale
        self._ghost_step = 1.3 * extent

        palm = scene.add_frame("/palm", axes_length=0.05, axes_radius=0.0015)
        self.nodes["palm axes"].append(palm)

        self.urdf: Any = None
        self._joint_map: NDArray[np.int64] | None = None
        if urdf is not None:
            from .urdf_light import PrimitiveUrdf, PrimitiveUrdfDrawer

            hand_root = scene.add_frame("/hand", show_axes=False)
            if isinstance(urdf, str | Path):
                urdf = load_hand_urdf(urdf)
            if isinstance(urdf, PrimitiveUrdf):  # no yourdfpy / trimesh import
                self.urdf = PrimitiveUrdfDrawer(
                    target, urdf, root_node_name="/hand",
                    mesh_color_override=(*COLOURS["hand"], 0.55),
                )  # fmt: skip
            else:
                from viser.extras import ViserUrdf

                self.urdf = ViserUrdf(
                    target, urdf, root_node_name="/hand",
                    mesh_color_override=(*COLOURS["hand"], 0.55),
                )  # fmt: skip
            self.nodes["hand"].append(hand_root)
            actuated = self.urdf.get_actuated_joint_names()
            index = {n: i for i, n in enumerate(joint_names)}
            # -1: a URDF joint the trajectory does not drive (held at 0 rad, or its lower limit).
            self._joint_map = np.array([index.get(n, -1) for n in actuated], dtype=np.int64)
            limits = self.urdf.get_actuated_joint_limits()
            self._joint_rest = np.array(
                [
                    float(np.clip(0.0, -np.inf if lo is None else lo, np.inf if hi is None else hi))
                    for lo, hi in limits.values()
                ]
            )
            try:
                self._joints_out: Any = _JointWriter(self.urdf)
                self._joints_out.write(self._joint_rest)
            except (ValueError, AttributeError, TypeError):  # an unusual URDF: viser's way
                self._joints_out = None
                self.urdf.update_cfg(self._joint_rest)

        # Feature edges only (a cylinder's rims, a box's edges): the thin truth outline; the
        # marker outline and the axes show the turn about a symmetry axis.
        outline = (
            mesh.outline
            if isinstance(mesh, ObjectGeometry)
            else outline_segments(mesh, crease_deg=20.0)
        )
        self.markers = tuple(markers)
        marker_geometry = [marker_meshes(mk) for mk in self.markers]
        axes = dict(axes_length=0.75 * extent, axes_radius=0.012 * scale)
        self.objects: dict[str, Any] = {}
        self.truth_copies: dict[str, Any] = {}
        # Nested shells: each solid (touch) source one step further inside the truth outline,
        # each translucent one one step further outside, so no two surfaces coincide.
        self.shell_step = shell_step(extent)
        normals = vertex_normals(V, F)
        #: signed offset [m] of each source's surface from the model's (negative: inside)
        self.shell_offset: dict[str, float] = {}
        #: the nodes drawing each solid source's surface (mesh and markers, not its axes)
        self.surface_nodes: dict[str, list[Any]] = {}
        #: the farthest a model point lies from the object frame's origin [m]
        self._reach = float(np.linalg.norm(V, axis=1).max()) if len(V) else scale
        tactile_i = 0
        outside_i = 0
        for name in self.sources:
            style = source_style(name)
            colour = source_colour(name)
            frame = scene.add_frame(f"/objects/{name}", visible=False, **axes)  # type: ignore[arg-type]
            if style == "outline":
                self.shell_offset[name] = 0.0
                scene.add_line_segments(
                    f"/objects/{name}/outline", outline, colors=colour, thickness=1.5,
                    thickness_units="screen",
                )  # fmt: skip
                for j, mk in enumerate(self.markers):
                    from ..markers import marker_corners_marker

                    T = _lift_T(mk.T_object_marker, MARKER_LIFT)
                    c = marker_corners_marker(mk.size) @ T[:3, :3].T + T[:3, 3]
                    seg = np.stack([c, np.roll(c, -1, axis=0)], axis=1).astype(np.float32)
                    scene.add_line_segments(
                        f"/objects/{name}/marker{j}", seg, colors=colour, thickness=2.0,
                        thickness_units="screen",
                    )  # fmt: skip
            else:
                if style == "solid":
                    tactile_i += 1
                    d, opacity = -tactile_i * self.shell_step, None
                else:
                    outside_i += 1
                    d, opacity = outside_i * self.shell_step, 0.3
                self.shell_offset[name] = d
                surface: list[Any] = [
                    scene.add_mesh_simple(
                        f"/objects/{name}/mesh", offset_shell(V, normals, d), F, color=colour,
                        side="double", opacity=opacity,
                    )
                ]  # fmt: skip
                for j, (mk, (Vw, Fw, Vb, Fb)) in enumerate(
                    zip(self.markers, marker_geometry, strict=True)
                ):
                    T = _lift_T(mk.T_object_marker, d + MARKER_LIFT)
                    node = scene.add_frame(
                        f"/objects/{name}/marker{j}", show_axes=False,
                        wxyz=R_to_quat_wxyz(T[:3, :3]), position=T[:3, 3],
                    )  # fmt: skip
                    scene.add_mesh_simple(
                        f"/objects/{name}/marker{j}/white", Vw, Fw, color=(255, 255, 255),
                        side="double", cast_shadow=False, receive_shadow=False,
                    )  # fmt: skip
                    scene.add_mesh_simple(
                        f"/objects/{name}/marker{j}/black", Vb + [0, 0, 0.5 * MARKER_LIFT], Fb,
                        color=(15, 15, 15), side="double", cast_shadow=False,
                        receive_shadow=False,
                    )  # fmt: skip
                    surface.append(node)
                if style == "solid":
                    self.surface_nodes[name] = surface
                # the truth's outline beside this source, shown with the ghost offset only
                self.truth_copies[name] = scene.add_line_segments(
                    f"/objects/{name}_truth", outline, colors=COLOURS["ground_truth"],
                    thickness=1.0, thickness_units="screen", visible=False,
                )  # fmt: skip
            self.objects[name] = frame
            self.nodes[name].append(frame)
        #: solid sources whose surface is hidden now: enclosed in an outer one (same pose)
        self.enclosed: set[str] = set()

        # Gaps: a greyed outline at the last valid pose and a label naming the state.
        self.gaps: dict[str, Any] = {}
        self.gap_labels: dict[str, Any] = {}
        self.candidates: dict[str, list[Any]] = {}
        for name in self.sources:
            if name == "ground_truth":
                continue
            self.gaps[name] = scene.add_line_segments(
                f"/gaps/{name}", outline, colors=COLOURS["gap"], thickness=1.0,
                thickness_units="screen", visible=False,
            )  # fmt: skip
            self.gap_labels[name] = scene.add_label(
                f"/gap_labels/{name}", f"{name}: lost", visible=False, anchor="bottom-center",
                font_screen_scale=0.8,
            )  # fmt: skip
            self.nodes[name] += [self.gaps[name], self.gap_labels[name]]
            self.candidates[name] = []
            for i in range(2):
                light = tuple(int(0.5 * c + 0.5 * 255) for c in source_colour(name))
                node = scene.add_line_segments(
                    f"/candidates/{name}/{i}", outline, colors=light, thickness=1.5,
                    thickness_units="screen", visible=False,
                )  # fmt: skip
                self.candidates[name].append(node)
                self.nodes[name].append(node)

        z = np.zeros((1, 3))
        r = 0.06 * scale
        self.palm_points = scene.add_point_cloud(
            "/contacts/palm", z, COLOURS["contacts"], point_size=r, point_shape="circle",
            precision="float32", visible=False,
        )  # fmt: skip
        self.projected_points = scene.add_point_cloud(
            "/contacts/projected", z, COLOURS["projected"], point_size=0.8 * r,
            point_shape="diamond", precision="float32", visible=False,
        )  # fmt: skip
        seg = np.zeros((1, 2, 3))
        self.links = scene.add_line_segments(
            "/contacts/links", seg, COLOURS["links"], thickness=2.0, thickness_units="screen",
            visible=False,
        )  # fmt: skip
        self.normals = scene.add_arrows(
            "/contacts/normals", seg, COLOURS["normals"], shaft_radius=0.0008,
            head_radius=0.002, head_length=0.004, visible=False,
        )  # fmt: skip
        self.forces = scene.add_arrows(
            "/contacts/forces", seg, COLOURS["forces"], shaft_radius=0.0012,
            head_radius=0.003, head_length=0.006, visible=False,
        )  # fmt: skip
        self.nodes["contacts"].append(self.palm_points)
        self.nodes["projections"] += [self.projected_points, self.links]
        self.nodes["normals"].append(self.normals)
        self.nodes["forces"].append(self.forces)
        # Nodes whose content can be missing at a step: shown iff layer on and data present.
        self._has_data: dict[int, bool] = {}

        self.frustum = None
        if camera is not None:
            fov, aspect = camera_fov_aspect(camera)
            p = camera.T_palm_camera[:3, 3]
            self.frustum = scene.add_camera_frustum(
                "/camera", fov=fov, aspect=aspect, scale=0.6 * scale,
                thickness=1.5, thickness_units="screen", color=COLOURS["camera"],
                wxyz=R_to_quat_wxyz(camera.T_palm_camera[:3, :3]), position=p,
            )  # fmt: skip
            self.nodes["camera"].append(self.frustum)

    # ------------------------------------------------------------------ legend
    def legend(self) -> list[tuple[str, str, str]]:
        """(source, CSS colour, how it is drawn) for every source this scene draws."""
        words = {
            "outline": "thin outline",
            "solid": "solid",
            "translucent": "translucent",
        }
        return [(n, _hex(source_colour(n)), words[source_style(n)]) for n in self.sources]

    # ------------------------------------------------------------------ visibility
    def set_layer(self, layer: str, on: bool) -> None:
        """Show or hide one layer (a source, or one of :data:`FIXED_LAYERS`)."""
        aliases = {"ground truth": "ground_truth"}
        layer = aliases.get(layer, layer)
        if layer not in self.layer_on:
            raise ValueError(f"unknown layer {layer!r}; layers are {', '.join(self.layer_names)}")
        self.layer_on[layer] = on
        for node in self.nodes[layer]:
            node.visible = on and self._has_data.get(id(node), True)
        if layer in self.truth_copies:
            self.truth_copies[layer].visible = on and self.ghost > 0

    def set_ghost(self, on: bool) -> None:
        """Side by side ("ghost" offset): each source beside the truth, with its own outline."""
        self.ghost = 1.0 if on else 0.0
        for name, node in self.truth_copies.items():
            node.visible = bool(on) and self.layer_on[name]

    def _show(self, node: Any, layer: str, has_data: bool) -> None:
        self._has_data[id(node)] = has_data
        visible = self.layer_on[layer] and has_data
        if node.visible != visible:
            node.visible = visible

    def _offset(self, name: str) -> Array:
        if self.ghost <= 0 or name == "ground_truth":
            return np.zeros(3)
        slot = [n for n in self.sources if n != "ground_truth" and self.layer_on[n]]
        i = slot.index(name) + 1 if name in slot else 0
        # to the right of the default view (which looks along about (-0.16, 0.20, -0.10))
        right = np.array([0.78, 0.62, 0.0])
        return self.ghost * i * self._ghost_step * right

    def _place(self, node: Any, T: Array, offset: Array | None = None) -> None:
        node.position = T[:3, 3] + (0.0 if offset is None else offset)
        node.wxyz = R_to_quat_wxyz(T[:3, :3])

    # ------------------------------------------------------------------ one step
    def apply(
        self,
        m: Moment,
        *,
        estimator: str,
        frame: NDArray[np.uint8] | None = None,
        frame_index: int = -1,
    ) -> None:
        """Place every node for moment ``m`` (``estimator``: whose contact projections)."""
        poses: Mapping[str, Array | None] = m.poses
        T_truth = poses.get("ground_truth")
        for name in self.sources:
            T = poses.get(name)
            off = self._offset(name)
            if T is not None:
                self._place(self.objects[name], T, off)
            self._show(self.objects[name], name, T is not None)
            if name in self.truth_copies and self.ghost > 0:
                tc = self.truth_copies[name]
                if T_truth is not None:
                    self._place(tc, T_truth, off)
                self._show(tc, name, T_truth is not None)
            if name == "ground_truth":
                continue
            st = m.status.get(name, "none")
            has_track = name in m.status
            gap = has_track and T is None
            last = m.last_poses.get(name)
            # never seen yet: the gap is drawn at the truth, else at the initial pose
            where = (
                last if last is not None else (T_truth if T_truth is not None else self.T_initial)
            )
            cands = m.candidates.get(name)
            if gap and where is not None:
                self._place(self.gaps[name], where, off)
                self.gap_labels[name].position = (
                    where[:3, 3]
                    + off
                    + np.array([0.0, 0.0, 0.7 * self.scale + 0.012 * self.sources.index(name)])
                )
                text = f"{name}: {st}"
                if self.gap_labels[name].text != text:
                    self.gap_labels[name].text = text
            self._show(self.gaps[name], name, gap and where is not None)
            self._show(self.gap_labels[name], name, gap and where is not None)
            for i, node in enumerate(self.candidates[name]):
                has = cands is not None and i < len(cands)
                if has:
                    assert cands is not None
                    self._place(node, cands[i], off)
                self._show(node, name, has)

        self._hide_enclosed(poses)

        n = len(m.ps_palm)
        if n:
            self.palm_points.points = m.ps_palm.astype(np.float32)
        self._show(self.palm_points, "contacts", n > 0)
        P = m.ps_projected_palm
        has_proj = P is not None and len(P) > 0
        if has_proj:
            assert P is not None
            self.projected_points.points = P.astype(np.float32)
        self._show(self.projected_points, "projections", has_proj)
        paired = has_proj and P is not None and len(P) == n
        if paired:
            assert P is not None
            self.links.points = np.stack([m.ps_palm, P], axis=1).astype(np.float32)
        self._show(self.links, "projections", paired)
        base = P if paired else m.ps_palm
        has_normals = m.normals_palm is not None and n > 0 and base is not None
        if has_normals:
            assert m.normals_palm is not None and base is not None
            tips = base + NORMAL_LENGTH * m.normals_palm
            self.normals.points = np.stack([base, tips], axis=1).astype(np.float32)
        self._show(self.normals, "normals", has_normals)
        has_forces = m.forces_palm is not None and n > 0
        if has_forces:
            assert m.forces_palm is not None
            tips = m.ps_palm + FORCE_SCALE * m.forces_palm
            self.forces.points = np.stack([m.ps_palm, tips], axis=1).astype(np.float32)
        self._show(self.forces, "forces", has_forces)

        if self.urdf is not None and self._joint_map is not None and m.joints is not None:
            q = np.where(
                self._joint_map >= 0, m.joints[np.maximum(self._joint_map, 0)], self._joint_rest
            )
            q = np.where(np.isfinite(q), q, self._joint_rest)  # a joint not reported yet
            if self._last_joints is None or not np.array_equal(q, self._last_joints):
                if self._joints_out is not None:
                    self._joints_out.write(q)
                else:
                    self.urdf.update_cfg(q)
                self._last_joints = q

        if self.frustum is not None and frame is not None and frame_index != self._last_frame:
            self.frustum.image = frame
            self._last_frame = frame_index

    def _hide_enclosed(self, poses: Mapping[str, Array | None]) -> None:
        """Hide the surface of a solid source lying wholly inside another shown solid's
        (poses equal to within the gap between their shells): it could not be seen anyway,
        and two nearly coincident surfaces would fight for the depth buffer. The pose that
        moves every model point by less than the gap: ``|dt| + theta * reach < gap``
        (``theta`` the relative rotation angle, ``reach`` the model's farthest point from the
        object origin)."""
        shown = [
            (n, poses.get(n))
            for n in self.surface_nodes
            if self.layer_on[n] and poses.get(n) is not None and self.ghost <= 0
        ]
        enclosed: set[str] = set()
        for i, (inner, Ti) in enumerate(shown):
            assert Ti is not None
            for outer, To in shown[:i]:  # outer: earlier, so nearer the truth's surface
                assert To is not None
                gap = abs(self.shell_offset[inner]) - abs(self.shell_offset[outer])
                dR = Ti[:3, :3].T @ To[:3, :3]
                theta = float(np.arccos(np.clip(0.5 * (np.trace(dR) - 1.0), -1.0, 1.0)))
                move = float(np.linalg.norm(Ti[:3, 3] - To[:3, 3])) + theta * self._reach
                if move < gap:
                    enclosed.add(inner)
                    break
        if enclosed != self.enclosed:
            for name, nodes in self.surface_nodes.items():
                for node in nodes:
                    node.visible = name not in enclosed
            self.enclosed = enclosed

    @property
    def actuated_joint_names(self) -> tuple[str, ...]:
        """The hand's actuated joints (URDF order), or () without a hand."""
        return self.urdf.get_actuated_joint_names() if self.urdf is not None else ()

    def set_joint_names(self, joint_names: Sequence[str]) -> None:
        """Say which joint each entry of a Moment's ``joints`` array is."""
        if self.urdf is None:
            return
        index = {n: i for i, n in enumerate(joint_names)}
        self._joint_map = np.array(
            [index.get(n, -1) for n in self.urdf.get_actuated_joint_names()], dtype=np.int64
        )
        self._last_joints = None

    def reset_caches(self) -> None:
        """Forget what was last sent (so the next :meth:`apply` sends everything)."""
        self._last_joints = None
        self._last_frame = -2


def load_hand_urdf(path: str | Path) -> Any:
    """A hand URDF loaded once for drawing: a :class:`~workbench.viewer.urdf_light.PrimitiveUrdf`
    when it is made of primitives (drawn without yourdfpy, trimesh or scipy), else yourdfpy's
    URDF with its meshes (as ``ViserUrdf`` would load it)."""
    from .urdf_light import NotPrimitive, parse_primitive_urdf

    p = Path(path)
    try:
        return parse_primitive_urdf(p)
    except NotPrimitive:
        pass
    from functools import partial

    import yourdfpy

    return yourdfpy.URDF.load(
        p,
        build_scene_graph=True,
        build_collision_scene_graph=False,
        load_meshes=True,
        load_collision_meshes=False,
        filename_handler=partial(yourdfpy.filename_handler_magic, dir=p.parent),
    )


def hex_colour(key: str) -> str:
    """CSS hex colour of a source or layer (see :data:`COLOURS`; other names: the palette)."""
    return _hex(source_colour(key))
