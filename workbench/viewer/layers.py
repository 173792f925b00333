"""The 3D scene of the viewer: hand, palm axes, the object three times, contacts, camera.

The viser world frame is the palm frame (all poses are ``T_palm_*``). Scene tree:

- ``/palm``: the palm frame axes.
- ``/hand``: the hand URDF (viser's ``ViserUrdf`` through yourdfpy), joints updated each step.
- ``/objects/ground_truth``, ``/objects/tactile``, ``/objects/vision``: the object model placed
  at each source's pose, each in its own colour and style: truth a green wireframe, touch
  solid orange, vision translucent blue (each with short object-frame axes);
  ``/objects/vision_lost`` is the vision object greyed at its last pose while vision is lost,
  with the ``/badges/vision_lost`` label.
- ``/contacts/palm`` (measured contacts on the fingertips), ``/contacts/projected`` (the
  estimator's object-frame contacts placed with its estimate), ``/contacts/links`` (from one to
  the other: the residual), ``/contacts/normals`` and ``/contacts/forces`` (arrows).
- ``/camera``: the camera frustum with the current frame.

:class:`SceneLayers` holds no math: it places what a :class:`~workbench.viewer.playback.Moment`
says.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec
from ..geometry import R_to_quat_wxyz
from .playback import Moment

if TYPE_CHECKING:
    import trimesh
    import viser

Array = NDArray[np.float64]

#: RGB colours of the sources (the plots use the same ones).
COLOURS: dict[str, tuple[int, int, int]] = {
    "ground_truth": (40, 170, 70),
    "tactile": (255, 140, 0),
    "vision": (30, 110, 255),
    "vision_lost": (150, 150, 150),
    "fused": (160, 60, 200),
    "contacts": (220, 30, 30),
    "projected": (255, 200, 0),
    "links": (120, 120, 120),
    "normals": (0, 170, 170),
    "forces": (200, 0, 120),
    "hand": (185, 185, 200),
    "camera": (60, 60, 60),
}

#: Layer name -> scene nodes it shows/hides. The GUI makes one checkbox per layer.
LAYERS = (
    "hand",
    "palm axes",
    "ground truth",
    "tactile",
    "vision",
    "contacts",
    "projections",
    "normals",
    "forces",
    "camera",
)

#: Arrow length per newton of contact force [m/N].
FORCE_SCALE = 0.01
#: Length of the drawn contact normals [m].
NORMAL_LENGTH = 0.015


def _hex(rgb: Sequence[int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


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


class SceneLayers:
    """Builds the scene nodes once and places them for each :class:`Moment`.

    Args:
        server: the viser server (the scene is shared by every connected tab).
        mesh: the object model in the object frame.
        urdf: the hand URDF, or None for no hand.
        joint_names: names of the joints a Moment's ``joints`` array holds, in order.
        camera: the camera, or None.
        scale: a length [m] used to size axes, points and arrows (e.g. the object's size).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        mesh: trimesh.Trimesh,
        *,
        urdf: Path | None,
        joint_names: Sequence[str] = (),
        camera: CameraSpec | None = None,
        scale: float = 0.06,
    ) -> None:
        self.server = server
        scene = server.scene
        self.scale = scale
        self.nodes: dict[str, list[Any]] = {name: [] for name in LAYERS}
        self.layer_on: dict[str, bool] = dict.fromkeys(LAYERS, True)
        self._last_joints: Array | None = None
        self._last_frame = -2
        self._last_vision_pose: Array | None = None

        palm = scene.add_frame("/palm", axes_length=0.05, axes_radius=0.0015)
        self.nodes["palm axes"].append(palm)

        self.urdf = None
        self._joint_map: NDArray[np.int64] | None = None
        if urdf is not None:
            from viser.extras import ViserUrdf

            hand_root = scene.add_frame("/hand", show_axes=False)
            self.urdf = ViserUrdf(
                server,
                Path(urdf),
                root_node_name="/hand",
                mesh_color_override=(*COLOURS["hand"], 0.55),
            )
            self.nodes["hand"].append(hand_root)
            actuated = self.urdf.get_actuated_joint_names()
            index = {n: i for i, n in enumerate(joint_names)}
            # -1: a URDF joint the trajectory does not drive (held at 0 rad, or its lower limit).
            self._joint_map = np.array([index.get(n, -1) for n in actuated], dtype=np.int64)
            limits = self.urdf.get_actuated_joint_limits()
            # Undriven joints rest at 0 rad, or at the nearest limit when 0 is outside.
            self._joint_rest = np.array(
                [
                    float(np.clip(0.0, -np.inf if lo is None else lo, np.inf if hi is None else hi))
                    for lo, hi in limits.values()
                ]
            )
            self.urdf.update_cfg(self._joint_rest)

        V = np.asarray(mesh.vertices, dtype=np.float32)
        F = np.asarray(mesh.faces, dtype=np.uint32)
        axes = dict(axes_length=0.6 * scale, axes_radius=0.01 * scale)
        self.objects: dict[str, Any] = {}
        for key, layer, style in (
            ("ground_truth", "ground truth", dict(opacity=0.7, wireframe=True)),
            ("tactile", "tactile", dict(opacity=None, wireframe=False)),
            ("vision", "vision", dict(opacity=0.6, wireframe=False)),
            ("vision_lost", "vision", dict(opacity=0.25, wireframe=True)),
        ):
            frame = scene.add_frame(f"/objects/{key}", visible=False, **axes)  # type: ignore[arg-type]
            if style["wireframe"]:
                # the model's edges only (no triangulation diagonals or cap spokes): a
                # 64-section cylinder's triangle wireframe hides the solid object inside it
                scene.add_line_segments(
                    f"/objects/{key}/mesh",
                    outline_segments(mesh),
                    colors=COLOURS[key],
                    thickness=1.5,
                    thickness_units="screen",
                )
            else:
                scene.add_mesh_simple(
                    f"/objects/{key}/mesh", V, F, color=COLOURS[key], side="double", **style
                )  # type: ignore[arg-type]
            self.objects[key] = frame
            self.nodes[layer].append(frame)
        self.badge = scene.add_label(
            "/badges/vision_lost", "vision lost", visible=False, anchor="bottom-center"
        )
        self.nodes["vision"].append(self.badge)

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

    # ------------------------------------------------------------------ visibility
    def set_layer(self, layer: str, on: bool) -> None:
        """Show or hide one layer (see :data:`LAYERS`)."""
        if layer not in self.layer_on:
            raise ValueError(f"unknown layer {layer!r}; layers are {', '.join(LAYERS)}")
        self.layer_on[layer] = on
        for node in self.nodes[layer]:
            node.visible = on and self._has_data.get(id(node), True)

    def _show(self, node: Any, layer: str, has_data: bool) -> None:
        self._has_data[id(node)] = has_data
        visible = self.layer_on[layer] and has_data
        if node.visible != visible:
            node.visible = visible

    @staticmethod
    def _place(node: Any, T: Array) -> None:
        node.position = T[:3, 3]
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
        """Place every node for moment ``m`` (``estimator`` is the one shown as "tactile")."""
        poses: Mapping[str, Array | None] = m.poses
        for key, source in (("ground_truth", "ground_truth"), ("tactile", estimator)):
            T = poses.get(source)
            if T is not None:
                self._place(self.objects[key], T)
            self._show(self.objects[key], key.replace("_", " "), T is not None)

        T_vision = poses.get("vision")
        has_vision_track = "vision" in poses and m.status.get("vision", "none") != "none"
        if T_vision is not None:
            self._place(self.objects["vision"], T_vision)
            self._last_vision_pose = T_vision
        # Greyed at its last pose (or, never seen yet, at the truth); the badge goes there, or
        # on the tactile estimate when there is neither.
        ghost = (
            self._last_vision_pose
            if self._last_vision_pose is not None
            else poses.get("ground_truth")
        )
        anchor = ghost if ghost is not None else poses.get(estimator)
        lost = T_vision is None and has_vision_track
        self._show(self.objects["vision"], "vision", T_vision is not None)
        if lost and ghost is not None:
            self._place(self.objects["vision_lost"], ghost)
        if lost and anchor is not None:
            self.badge.position = anchor[:3, 3] + np.array([0.0, 0.0, 0.8 * self.scale])
        self._show(self.objects["vision_lost"], "vision", lost and ghost is not None)
        self._show(self.badge, "vision", lost and anchor is not None)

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
                self.urdf.update_cfg(q)
                self._last_joints = q

        if self.frustum is not None and frame is not None and frame_index != self._last_frame:
            self.frustum.image = frame
            self._last_frame = frame_index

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


def hex_colour(key: str) -> str:
    """CSS hex colour of a source or layer (see :data:`COLOURS`)."""
    return _hex(COLOURS[key])
