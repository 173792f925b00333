"""Offscreen frames of the hand and the marked object from a shoulder camera (pyrender).

:class:`SceneRenderer` keeps one pyrender scene and one offscreen renderer for a whole episode:
every frame only moves the object, the marker label and the hand links (``set_pose``), renders
colour and depth once, and measures how much of the marker the camera sees.

Camera axes: :class:`workbench.episode.CameraSpec` gives ``T_palm_camera`` in OpenCV axes
(x right, y down, z forward); pyrender's camera looks down its -z with y up, so its node pose is
``T_palm_camera @ diag(1, -1, -1, 1)``. OpenCV puts pixel centres at integer coordinates and
OpenGL at +0.5, so pyrender's principal point is ``(cx + 0.5, H - cy - 0.5)`` (the image is
flipped vertically on read-back). With these, a point projects to the same pixel through
``K`` and through the renderer (tests check the marker corners to a fraction of a pixel).
Distortion is not rendered: a camera with non-zero ``dist`` raises RenderError.

Occlusion (the marker's *visible fraction*): the share of the black square's pixels that the
camera sees, against the same frame without the hand.

- ``"depth"``: free of extra passes. The square's pixels without the hand are the pixels of its
  projected outline (for a convex object nothing but the hand can hide a label stuck on its
  outside: the object lies behind the label's plane); a pixel is visible when the rendered depth
  equals the depth of the label's plane along that pixel's ray (within ``depth_tol``).
- ``"segmentation"``: two segmentation passes (with and without the hand nodes), exact for
  any geometry (a non-convex mesh can hide its own label); about 2 x 6 ms more per frame.
- ``"auto"`` (default): segmentation for mesh objects, depth for primitives.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec, Episode, MarkerSpec
from ..errors import RenderError
from ..geometry import inv_T
from ..markers import dictionary_bits, marker_corners_marker, marker_image
from ._gl import import_pyrender

if TYPE_CHECKING:
    import trimesh

    from ..tactile.surfaces import Surface

Array = NDArray[np.float64]

__all__ = ["RenderedFrame", "RenderedFrameSource", "SceneRenderer", "project_points"]

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
OcclusionMode = Literal["auto", "depth", "segmentation"]


def project_points(K: Array, ps_camera: Array) -> Array:
    """Pinhole projection of camera-frame points (N, 3) [m] (OpenCV axes) to pixels (N, 2)."""
    ps = np.asarray(ps_camera, dtype=float)
    uvw = ps @ np.asarray(K, dtype=float).T
    return uvw[:, :2] / uvw[:, 2:3]


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered camera frame.

    ``rgb`` (H, W, 3) uint8 (noise and blur applied); ``depth`` (H, W) float32 [m] z-depth
    (0 where nothing was drawn) when kept; ``corners_px`` (4, 2) the marker square's true corners
    projected with K, ArUco order (NaN when behind the camera); ``marker_pixels`` the square's
    pixel count without the hand, ``visible_pixels`` with it; ``visible_fraction`` their ratio
    (0 when the marker faces away or is out of view, NaN without a marker);
    ``T_camera_marker`` (4, 4) the true marker pose (OpenCV camera axes). These are the first
    marker's; with a marker set, ``visible_fractions`` (M,) and ``corners_px_all`` (M, 4, 2)
    give every marker's, in the set's order.
    """

    rgb: NDArray[np.uint8]
    visible_fraction: float
    marker_pixels: int
    visible_pixels: int
    corners_px: Array
    T_camera_marker: Array | None
    depth: NDArray[np.float32] | None = None
    visible_fractions: Array | None = None
    corners_px_all: Array | None = None


# pyrender's EGL platform terminates the (process-wide) EGL display when a renderer is deleted,
# which breaks every other live context. Renderers are therefore pooled per viewport size and
# never deleted: a closed SceneRenderer hands its renderer back for the next one.
_POOL: dict[tuple[int, int], list[Any]] = {}


def _acquire_renderer(pyrender: Any, width: int, height: int) -> Any:
    free = _POOL.setdefault((width, height), [])
    if free:
        return free.pop()
    try:
        r = pyrender.OffscreenRenderer(width, height)
        _release_context(r)
        return r
    except Exception as e:
        raise RenderError(
            f"could not create a {width}x{height} offscreen GL context: {type(e).__name__}: {e}"
        ) from e


def _release_context(renderer: Any) -> None:
    """Make the renderer's GL context current in no thread, so that any thread can render next
    (an EGL context can be current in one thread at a time; pyrender never releases it)."""
    platform = getattr(renderer, "_platform", None)
    if platform is None:
        return
    display = getattr(platform, "_egl_display", None)
    if display is not None:  # pyrender's EGL make_uncurrent() does nothing
        from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

        eglMakeCurrent(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
    else:
        platform.make_uncurrent()


def _single_sample(renderer: Any) -> None:
    """Let the pyrender renderer draw without multisampling when its ``_wb_single`` flag is set.

    pyrender draws every pass into a 4x multisampled framebuffer and resolves it into a single
    sampled one with two blits before reading back. On a CPU rasterizer the four samples per
    pixel and the resolve cost about half of the frame; drawn straight into the single-sampled
    framebuffer the edges are not anti-aliased and everything else is the same (depth is then
    the pixel centre's, which the depth occlusion measure assumes anyway).
    """
    inner = renderer._renderer
    if getattr(inner, "_wb_patched", False):
        return
    from OpenGL import GL

    configure = inner._configure_forward_pass_viewport
    read = inner._read_main_framebuffer
    pr = import_pyrender()

    def configure_single(flags: int) -> None:
        if not (inner._wb_single and flags & pr.RenderFlags.OFFSCREEN):
            return configure(flags)
        inner._configure_main_framebuffer()
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, inner._main_fb)
        GL.glViewport(0, 0, inner.viewport_width, inner.viewport_height)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthRange(0.0, 1.0)
        return None

    def read_single(scene: Any, flags: int) -> Any:
        if not inner._wb_single:
            return read(scene, flags)
        w, h = inner._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb)
        buf = GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT)
        z = np.frombuffer(buf, dtype=np.float32).reshape(h, w)[::-1]
        far = z == 1.0
        cam = scene.main_camera_node.camera
        zn, zf = cam.znear, cam.zfar
        ndc = 2.0 * z - 1.0
        if zf is None:
            depth = 2.0 * zn / (1.0 - ndc)
        else:
            depth = (2.0 * zn * zf) / (zf + zn - ndc * (zf - zn))
        depth[far] = 0.0
        depth = depth.astype(np.float32, copy=False)
        if flags & pr.RenderFlags.DEPTH_ONLY:
            return depth
        fmt, k = (GL.GL_RGBA, 4) if flags & pr.RenderFlags.RGBA else (GL.GL_RGB, 3)
        buf = GL.glReadPixels(0, 0, w, h, fmt, GL.GL_UNSIGNED_BYTE)
        color = np.frombuffer(buf, dtype=np.uint8).reshape(h, w, k)[::-1]
        return color, depth

    inner._configure_forward_pass_viewport = configure_single
    inner._read_main_framebuffer = read_single
    inner._wb_single = False
    inner._wb_patched = True


def _release_renderer(renderer: Any) -> None:
    key = (int(renderer.viewport_width), int(renderer.viewport_height))
    _POOL.setdefault(key, []).append(renderer)


def _skinned_primitive(pyrender: Any, links: Sequence[tuple[str, Any]]) -> Any:
    """All link meshes as one flat-shaded primitive; texcoord_1.x holds each vertex's link
    index (the fast vertex shader poses it by ``link_poses[index]``)."""
    pos, nrm, col, idx = [], [], [], []
    for k, (_, mesh) in enumerate(links):
        faces = np.asarray(mesh.faces)
        pos.append(np.asarray(mesh.vertices, dtype=float)[faces].reshape(-1, 3))
        nrm.append(np.repeat(np.asarray(mesh.face_normals, dtype=float), 3, axis=0))
        try:
            fc = np.asarray(mesh.visual.face_colors, dtype=float)[:, :4] / 255.0
        except Exception:  # textured visuals have no face colours
            fc = np.tile([0.6, 0.6, 0.6, 1.0], (len(faces), 1))
        col.append(np.repeat(fc, 3, axis=0))
        idx.append(np.full(3 * len(faces), float(k)))
    uv1 = np.zeros((sum(len(i) for i in idx), 2))
    uv1[:, 0] = np.concatenate(idx)
    return pyrender.Primitive(
        positions=np.concatenate(pos),
        normals=np.concatenate(nrm),
        color_0=np.concatenate(col),
        texcoord_1=uv1,
        material=pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=0.8
        ),
    )


def _box_corners(V: Array) -> Array:
    """The 8 corners (8, 3) of the axis-aligned box around points ``V`` (N, 3)."""
    lo, hi = V.min(axis=0), V.max(axis=0)
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


def _material(pyrender: Any, rgba: Sequence[float]) -> Any:
    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=list(rgba), metallicFactor=0.0, roughnessFactor=0.8
    )


class SceneRenderer:
    """Renders the object (with its marker label) and, optionally, hand links.

    ``camera``: intrinsics and T_palm_camera (OpenCV axes; no distortion).
    ``surface``: the object (``to_trimesh()``); ``marker``: the marker and its ``T_object_marker``
    (None: a plain object), or ``markers`` a marker set (every label drawn, each one's
    visibility measured); ``hand_links``: ``[(link, mesh in the link frame), ...]`` for the hand
    (e.g. from ``workbench.hand.Hand.link_meshes``), posed per frame by name.
    ``noise_std`` [grey levels] Gaussian sensor noise per pixel and channel, ``blur_sigma`` [px]
    Gaussian blur (optics/motion), both applied to the colour image; ``seed`` makes the noise
    repeatable. ``margin_modules``: the label's white quiet zone in marker modules.
    ``keep_depth``: return the depth image in each frame. ``skin``: draw the hand as one skinned
    mesh (needs ``shading="fast"``; one draw call instead of one per link). ``shading``:
    ``"fast"`` (default) a Lambert shader (:mod:`workbench.render._shaders`, ~3x faster on the
    CPU) or ``"pbr"``
    pyrender's own physically based one. ``antialias``: draw with pyrender's 4x multisampling
    (default: smooth edges, as a real camera's pixels integrate light; the vision figures and
    trust checks are measured on these); off, each pixel is sampled at its centre, about half
    the frame time on the CPU, but a partly covered marker's aliased edges then pass the trust
    checks with a pulled corner (tests/test_vision.py shows it), so it is for speed studies only.
    ``crop``: draw only the part of the frame the scene's geometry can cover (the projected
    bounding boxes of the object, its labels and the hand's links, a few pixels wider, rounded
    up to 32 px) and fill the rest with the background, which is all a full frame has there:
    the rasterizer's cost is per pixel, and the hand and object cover about 5 % of the
    Fig. 5 camera's frame. The crop's camera is the full camera's intrinsics shifted to the
    crop, so every pixel it draws is the full frame's (tests/test_render.py compares the two).
    Frames whose geometry reaches behind the camera, or covers most of it, are drawn whole.
    """

    def __init__(
        self,
        camera: CameraSpec,
        surface: Surface,
        marker: MarkerSpec | None = None,
        *,
        markers: Sequence[MarkerSpec] = (),
        hand_links: Sequence[tuple[str, trimesh.Trimesh]] = (),
        noise_std: float = 0.0,
        blur_sigma: float = 0.0,
        seed: int | None = 0,
        occlusion: OcclusionMode = "auto",
        margin_modules: float = 1.0,
        object_rgba: Sequence[float] = (0.82, 0.80, 0.74, 1.0),
        background_rgb: Sequence[float] = (0.35, 0.37, 0.40),
        depth_tol: float = 1.5e-3,
        keep_depth: bool = False,
        shading: Literal["fast", "pbr"] = "fast",
        skin: bool = True,
        antialias: bool = True,
        crop: bool = True,
        znear: float = 0.02,
        zfar: float = 5.0,
    ) -> None:
        if np.any(np.abs(camera.dist) > 0):
            raise RenderError(
                "the renderer draws an ideal pinhole image: expected camera dist all zero, "
                f"got {camera.dist.tolist()}"
            )
        if noise_std < 0 or blur_sigma < 0:
            raise ValueError(
                f"noise_std and blur_sigma must be >= 0, got {noise_std}, {blur_sigma}"
            )
        if occlusion not in ("auto", "depth", "segmentation"):
            raise ValueError(f"occlusion must be auto, depth or segmentation, got {occlusion!r}")
        if occlusion == "auto":
            occlusion = "segmentation" if getattr(surface, "kind", "") == "mesh" else "depth"
        self.occlusion: str = occlusion
        from ..episode import marker_set

        self.camera = camera
        self.markers = marker_set(marker, markers)
        self.marker = self.markers[0] if self.markers else None
        self.noise_std = float(noise_std)
        self.blur_sigma = float(blur_sigma)
        self.depth_tol = float(depth_tol)
        self.keep_depth = keep_depth
        self._rng = np.random.default_rng(seed)
        pyrender = import_pyrender()
        self._pyrender = pyrender
        W, H = camera.width, camera.height
        K = camera.K
        self._renderer = _acquire_renderer(pyrender, W, H)
        if shading not in ("fast", "pbr"):
            raise ValueError(f"shading must be 'fast' or 'pbr', got {shading!r}")
        from ._shaders import install

        self._shaders = install(self._renderer, pyrender)
        self.antialias = bool(antialias)
        _single_sample(self._renderer)
        self.shading = shading
        self._scene = pyrender.Scene(
            ambient_light=[0.45, 0.45, 0.45], bg_color=[*background_rgb, 1.0]
        )
        cam = pyrender.IntrinsicsCamera(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=znear, zfar=zfar
        )
        self._cam = cam
        self._full_size = (W, H)
        self._znear = float(znear)
        # cropping needs framebuffers that can be resized without a new context (EGL, not OSMesa)
        platform = getattr(self._renderer, "_platform", None)
        self.crop = bool(crop) and bool(platform is not None and platform.supports_framebuffers())
        self._crop_rect: tuple[int, int, int, int] | None = None
        self._bg_u8 = np.round(np.clip(np.asarray(background_rgb, float), 0, 1) * 255).astype(
            np.uint8
        )
        T_palm_camgl = camera.T_palm_camera @ _GL_FROM_CV
        self._scene.add(cam, pose=T_palm_camgl)
        # A key light at the camera and a fill light from above-left.
        self._scene.add(pyrender.DirectionalLight(intensity=2.5), pose=T_palm_camgl)
        # Object
        obj_mesh = surface.to_trimesh()
        self._object_node = self._scene.add(
            pyrender.Mesh.from_trimesh(obj_mesh, material=_material(pyrender, object_rgba)),
            pose=np.eye(4),
        )
        # Marker label: a textured quad with the white quiet zone around the black square.
        self._marker_node = None
        self._corners_marker = None
        self._marker_nodes: list[Any] = []
        for marker in self.markers:
            bits = dictionary_bits(marker.dictionary)
            module = marker.size / (bits + 2)
            half = 0.5 * marker.size + margin_modules * module
            img = marker_image(
                marker.dictionary, marker.id, module_px=16, margin_modules=margin_modules
            )
            tex = pyrender.Texture(
                source=np.ascontiguousarray(np.dstack([img] * 3)),
                source_channels="RGB",
                sampler=pyrender.Sampler(
                    magFilter=9728, minFilter=9987
                ),  # NEAREST, LINEAR_MIPMAP_LINEAR
            )
            mat = pyrender.MetallicRoughnessMaterial(
                baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=1.0
            )
            quad = np.array(
                [[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]]
            )
            prim = pyrender.Primitive(
                positions=quad,
                normals=np.tile([0.0, 0.0, 1.0], (4, 1)),
                texcoord_0=np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]]),
                indices=np.array([[0, 3, 2], [0, 2, 1]]),
                material=mat,
            )
            self._marker_nodes.append(
                self._scene.add(pyrender.Mesh([prim]), pose=marker.T_object_marker)
            )
        if self._marker_nodes:
            self._marker_node = self._marker_nodes[0]
            self._corners_marker = marker_corners_marker(self.markers[0].size)
        # Hand links: one skinned mesh (one draw call; each vertex follows its link's pose,
        # uploaded once per frame) with the fast shaders, else one node per link.
        from ._shaders import MAX_SKIN_LINKS

        self._link_nodes: dict[str, Any] = {}
        self._hand_nodes: list[Any] = []
        self._skin_index: dict[str, int] = {}
        self._skin_poses = np.zeros((0, 4, 4), dtype=np.float32)
        if hand_links and skin and shading == "fast" and len(hand_links) <= MAX_SKIN_LINKS:
            self._skin_index = {name: k for k, (name, _) in enumerate(hand_links)}
            self._skin_poses = np.tile(np.eye(4, dtype=np.float32), (len(hand_links), 1, 1))
            node = self._scene.add(
                pyrender.Mesh([_skinned_primitive(pyrender, hand_links)]),
                pose=np.eye(4),
                name="hand",
            )
            self._hand_nodes.append(node)
        else:
            for name, mesh in hand_links:
                self._link_nodes[name] = self._scene.add(
                    pyrender.Mesh.from_trimesh(mesh, smooth=False), pose=np.eye(4), name=name
                )
            self._hand_nodes.extend(self._link_nodes.values())
        self._seg_with = None
        self._seg_cache: Any = None
        self._seg_without = None
        if self._marker_node is not None:
            # marker k is drawn (255, k, 0): one pass tells every marker's pixels apart
            labels = {n: (255, k, 0) for k, n in enumerate(self._marker_nodes)}
            self._seg_with = {self._object_node: (0, 0, 255), **labels}
            self._seg_with.update({n: (0, 255, 0) for n in self._hand_nodes})
            self._seg_without = {self._object_node: (0, 0, 255), **labels}
        # What the crop must hold: the object's and labels' box corners (object frame) and each
        # hand link's box corners (link frame), at the links' last poses.
        box = [_box_corners(np.asarray(obj_mesh.vertices, dtype=float))]
        for marker in self.markers:
            bits = dictionary_bits(marker.dictionary)
            half = 0.5 * marker.size + margin_modules * marker.size / (bits + 2)
            q = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
            box.append(q @ marker.T_object_marker[:3, :3].T + marker.T_object_marker[:3, 3])
        self._object_box = np.vstack(box)
        self._link_names = [name for name, _ in hand_links]
        self._link_boxes = np.array(
            [_box_corners(np.asarray(m.vertices, dtype=float)) for _, m in hand_links]
        ).reshape(len(hand_links), 8, 3)
        self._link_T = np.tile(np.eye(4), (len(hand_links), 1, 1))
        self._link_row = {name: k for k, name in enumerate(self._link_names)}

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        r = getattr(self, "_renderer", None)
        if r is not None:
            self._renderer = None
            full = getattr(self, "_full_size", None)
            if full is not None:  # back to the size it is pooled under
                r.viewport_width, r.viewport_height = full
            _release_renderer(r)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ rendering
    def render(
        self,
        T_palm_object: Array,
        *,
        link_poses: Mapping[str, Array] | None = None,
        show_hand: bool = True,
        noise_seed: int | Sequence[int] | None = None,
    ) -> RenderedFrame:
        """Render one frame with the object at ``T_palm_object`` (4, 4) and the hand links at
        ``link_poses`` ({link: T_palm_link}); links not given keep their last pose.
        ``show_hand=False`` draws the object alone. ``noise_seed`` draws this frame's sensor
        noise from its own generator (repeatable frame by frame), else from the renderer's."""
        if self._renderer is None:
            raise RenderError("the renderer was closed")
        pr = self._pyrender
        scene = self._scene
        T_po = np.asarray(T_palm_object, dtype=float)
        scene.set_pose(self._object_node, T_po)
        T_camera_marker = None
        Ts_camera_marker = []
        T_camera_palm = inv_T(self.camera.T_palm_camera)
        for node, mk in zip(self._marker_nodes, self.markers, strict=True):
            T_palm_marker = T_po @ mk.T_object_marker
            scene.set_pose(node, T_palm_marker)
            Ts_camera_marker.append(T_camera_palm @ T_palm_marker)
        if Ts_camera_marker:
            T_camera_marker = Ts_camera_marker[0]
        if link_poses:
            for name, T in link_poses.items():
                row = self._link_row.get(name)
                if row is not None:
                    self._link_T[row] = T
                k = self._skin_index.get(name)
                if k is not None:
                    self._skin_poses[k] = T
                    continue
                node = self._link_nodes.get(name)
                if node is not None:
                    scene.set_pose(node, T)
        for node in self._hand_nodes:
            node.mesh.is_visible = show_hand
        self._shaders.fast = self.shading == "fast"
        if self._skin_index:
            self._shaders.skin_poses = self._skin_poses
            self._shaders.skin_version += 1
        self._renderer._renderer._wb_single = not self.antialias
        self._set_crop(T_po, show_hand)
        try:
            color, depth = self._pass(pr.RenderFlags.NONE)
            corners_px = np.full((4, 2), np.nan)
            marker_px = visible_px = 0
            fraction = float("nan")
            M = len(self.markers)
            fractions = np.full(M, np.nan)
            corners_all = np.full((M, 4, 2), np.nan)
            self._seg_cache = None
            for k, T_cm in enumerate(Ts_camera_marker):
                c_k, m_px, v_px = self._marker_visibility(T_cm, depth, show_hand, k)
                corners_all[k] = c_k
                fractions[k] = v_px / m_px if m_px > 0 else 0.0
                if k == 0:
                    corners_px, marker_px, visible_px = c_k, m_px, v_px
                    fraction = float(fractions[0])
        finally:
            _release_context(self._renderer)
        rng = self._rng if noise_seed is None else np.random.default_rng(noise_seed)
        rgb = self._sensor(color, rng)
        return RenderedFrame(
            rgb=rgb,
            visible_fraction=float(fraction),
            marker_pixels=int(marker_px),
            visible_pixels=int(visible_px),
            corners_px=corners_px,
            T_camera_marker=T_camera_marker,
            depth=depth if self.keep_depth else None,
            visible_fractions=fractions if M else None,
            corners_px_all=corners_all if M else None,
        )

    def _set_crop(self, T_palm_object: Array, show_hand: bool) -> None:
        """Point the GL camera and viewport at the part of the frame the geometry can cover
        (see ``crop`` in the class docstring), or at the whole frame."""
        W, H = self._full_size
        rect = self._crop_for(T_palm_object, show_hand) if self.crop else None
        x0, y0, w, h = rect if rect is not None else (0, 0, W, H)
        K = self.camera.K
        # pyrender's IntrinsicsCamera puts pixel row v = cy + fy Y/Z, (u, v) counted from the
        # top-left pixel's corner: OpenCV's (pixel centres) plus a half pixel
        self._cam.cx = K[0, 2] + 0.5 - x0
        self._cam.cy = K[1, 2] + 0.5 - y0
        self._renderer.viewport_width = w
        self._renderer.viewport_height = h
        self._crop_rect = rect

    def _crop_for(self, T_palm_object: Array, show_hand: bool) -> tuple[int, int, int, int] | None:
        W, H = self._full_size
        T_cp = inv_T(self.camera.T_palm_camera)
        T_co = T_cp @ T_palm_object
        pts = [self._object_box @ T_co[:3, :3].T + T_co[:3, 3]]
        if show_hand and len(self._link_names):
            pts.append(self._link_box_corners(T_cp).reshape(-1, 3))
        P = np.vstack(pts)
        if not np.all(np.isfinite(P)) or P[:, 2].min() <= 1.05 * self._znear:
            return None  # something reaches behind the camera: no safe box
        K = self.camera.K
        u = K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2]
        v = K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]
        pad = 3
        bx0 = max(int(np.floor(u.min())) - pad, 0)
        by0 = max(int(np.floor(v.min())) - pad, 0)
        bx1 = min(int(np.ceil(u.max())) + pad + 1, W)
        by1 = min(int(np.ceil(v.max())) + pad + 1, H)
        if bx1 <= bx0 or by1 <= by0:  # nothing in view: a small patch of background
            bx0, by0, bx1, by1 = 0, 0, min(W, 32), min(H, 32)
        step = 32  # sizes in steps, so the framebuffers are rarely re-made
        w = min(W, -(-(bx1 - bx0) // step) * step)
        h = min(H, -(-(by1 - by0) // step) * step)
        if w * h > 0.6 * W * H:
            return None
        x0 = min(bx0, W - w)
        y0 = min(by0, H - h)
        return x0, y0, w, h

    def _pass(self, flags: int, seg_node_map: Any = None) -> tuple[Any, Any]:
        """One render pass, pasted into a full frame when cropped (background colour, or black
        for a segmentation pass; depth 0, pyrender's "nothing here")."""
        if seg_node_map is None:
            color, depth = self._renderer.render(self._scene, flags=flags)
        else:
            color, depth = self._renderer.render(
                self._scene, flags=flags, seg_node_map=seg_node_map
            )
        rect = self._crop_rect
        if rect is None:
            return color, depth
        W, H = self._full_size
        x0, y0, w, h = rect
        full = np.empty((H, W, color.shape[2]), dtype=np.uint8)
        if seg_node_map is None:
            full[...] = self._bg_u8[: color.shape[2]] if color.shape[2] <= 3 else 255
            if color.shape[2] == 4:
                full[..., :3] = self._bg_u8
        else:
            full[...] = 0
        full[y0 : y0 + h, x0 : x0 + w] = color
        dfull = np.zeros((H, W), dtype=np.float32)
        dfull[y0 : y0 + h, x0 : x0 + w] = depth
        return full, dfull

    def _sensor(self, color: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
        if self.blur_sigma == 0 and self.noise_std == 0:
            return np.array(color)  # pyrender returns a flipped read-only view
        import cv2

        img: Any = np.ascontiguousarray(color)
        if self.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma)
        if self.noise_std > 0:
            noise = rng.standard_normal(img.shape, dtype=np.float32)
            noise *= self.noise_std
            noise += img
            img = np.clip(noise, 0, 255, out=noise).astype(np.uint8)
        return img

    def _link_box_corners(self, T_camera_palm: Array) -> Array:
        """Each hand link's box corners (L, 8, 3) in the camera frame, at the links' last
        poses."""
        T_cl = np.einsum("ij,ljk->lik", T_camera_palm, self._link_T)
        return np.einsum("lij,lkj->lki", T_cl[:, :3, :3], self._link_boxes) + T_cl[:, None, :3, 3]

    def _hand_may_cover_markers(self) -> bool:
        """Whether any hand link's projected box (at the links' last poses) overlaps any
        label's projected box: when none does, the hand cannot hide a label's pixel and the
        segmentation pass with the hand equals the one without it."""
        if not self._hand_nodes:
            return False
        if not len(self._link_names):
            return True  # links we have no boxes for
        T_cp = inv_T(self.camera.T_palm_camera)
        K = self.camera.K

        def rect(P: Array) -> Array | None:
            if not np.all(np.isfinite(P)) or P[..., 2].min() <= 1e-6:
                return None
            u = K[0, 0] * P[..., 0] / P[..., 2] + K[0, 2]
            v = K[1, 1] * P[..., 1] / P[..., 2] + K[1, 2]
            return np.stack([u.min(-1), v.min(-1), u.max(-1), v.max(-1)], axis=-1)

        T_po = self._scene.get_pose(self._object_node)
        T_co = T_cp @ T_po
        labels = self._object_box[8:]  # the labels' corners (after the object's box)
        if not len(labels):
            return False
        m = rect(labels @ T_co[:3, :3].T + T_co[:3, 3])
        links = rect(self._link_box_corners(T_cp))
        if m is None or links is None:
            return True  # something behind the camera: no safe answer
        pad = 2.0
        return bool(
            np.any(
                (links[:, 0] <= m[2] + pad)
                & (links[:, 2] >= m[0] - pad)
                & (links[:, 1] <= m[3] + pad)
                & (links[:, 3] >= m[1] - pad)
            )
        )

    def _marker_visibility(
        self, T_camera_marker: Array, depth: NDArray[np.float32], show_hand: bool, k: int = 0
    ) -> tuple[Array, int, int]:
        """Marker ``k``'s projected corners (4, 2), its square's pixels without the hand and
        the visible ones."""
        import cv2

        K = self.camera.K
        W, H = self.camera.width, self.camera.height
        corners_marker = marker_corners_marker(self.markers[k].size)
        ps = corners_marker @ T_camera_marker[:3, :3].T + T_camera_marker[:3, 3]
        if np.any(ps[:, 2] <= 1e-6):
            return np.full((4, 2), np.nan), 0, 0
        corners = project_points(K, ps)
        n = T_camera_marker[:3, 2]
        c = T_camera_marker[:3, 3]
        if n @ c >= 0:  # the label faces away from the camera
            return corners, 0, 0
        x0 = int(max(np.floor(corners[:, 0].min()), 0))
        x1 = int(min(np.ceil(corners[:, 0].max()) + 1, W))
        y0 = int(max(np.floor(corners[:, 1].min()), 0))
        y1 = int(min(np.ceil(corners[:, 1].max()) + 1, H))
        if x1 <= x0 or y1 <= y0:
            return corners, 0, 0
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        shift = 4
        pts = np.round((corners - [x0, y0]) * (1 << shift)).astype(np.int32)
        cv2.fillConvexPoly(mask, pts, 1, lineType=cv2.LINE_8, shift=shift)
        inside = mask.astype(bool)
        if self.occlusion == "segmentation":
            if self._seg_cache is None:  # two passes per frame, shared by every marker
                flags = self._pyrender.RenderFlags.SEG
                seg_b, _ = self._pass(flags, self._seg_without)
                if show_hand and self._hand_may_cover_markers():
                    seg_a, _ = self._pass(flags, self._seg_with)
                else:  # nothing of the hand can reach a label: the same pass
                    seg_a = seg_b
                self._seg_cache = (seg_a, seg_b)
            seg_a, seg_b = self._seg_cache
            a = seg_a[y0:y1, x0:x1]
            b = seg_b[y0:y1, x0:x1]
            red_a = (a[..., 0] == 255) & (a[..., 1] == k) & (a[..., 2] == 0)
            red_b = (b[..., 0] == 255) & (b[..., 1] == k) & (b[..., 2] == 0)
            total = int(np.count_nonzero(inside & red_b))
            return corners, total, int(np.count_nonzero(inside & red_a & red_b))
        total = int(np.count_nonzero(inside))
        if total == 0:
            return corners, 0, 0
        # Depth of the label plane n.X = n.c along each pixel's ray r = K^-1 [u, v, 1].
        us = (np.arange(x0, x1) - K[0, 2]) / K[0, 0]
        vs = (np.arange(y0, y1) - K[1, 2]) / K[1, 1]
        denom = n[0] * us[None, :] + n[1] * vs[:, None] + n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_plane = (n @ c) / denom
        d = depth[y0:y1, x0:x1]
        visible = inside & (np.abs(d - z_plane) < self.depth_tol) & (d > 0)
        return corners, total, int(np.count_nonzero(visible))


class RenderedFrameSource:
    """A :class:`workbench.episode.FrameSource` that renders an episode's camera frames.

    Frame ``i`` is taken at ``times[i]`` (``0, 1/fps, ...`` up to the episode's duration) with
    the object at its ground-truth pose and the hand at its joint angles then. The
    occlusion of every rendered frame is kept: ``visible_fraction[i]`` (NaN until rendered) and
    ``corners_px[i]`` (4, 2). ``renderer_options`` go to :class:`SceneRenderer`; by default
    the episode's ``meta["camera_noise_std"]`` / ``meta["camera_blur_sigma"]`` when present.
    ``realcam`` (default ``meta["camera_realcam"]``): a
    :class:`workbench.render.realcam.RealCameraModel` applied to every rendered frame (motion
    blur from the marker centre's image motion over the exposure, from the ground truth). A
    camera with non-zero ``dist`` is rendered ideal and then remapped through its distortion
    (``corners_px`` are then the distorted corners).
    Frame ``i``'s noise is drawn from ``seed`` and ``i`` alone, so rendering it again (e.g. to
    save it after a run) gives the same image.
    Needs ``episode.camera``, ``episode.marker`` and ground truth; the hand is drawn when the
    episode has ``hand_urdf`` and ``joints`` (or a ``hand`` is passed).
    """

    def __init__(
        self,
        episode: Episode,
        *,
        hand: Any = None,
        times: Array | None = None,
        **renderer_options: Any,
    ) -> None:
        if episode.camera is None:
            raise RenderError(f"episode {episode.name!r} has no camera to render from")
        if episode.gt_t is None:
            raise RenderError(f"episode {episode.name!r} has no ground truth to render")
        self.episode = episode
        cam = episode.camera
        if times is None:
            meta_times = episode.meta.get("camera_times")
            if meta_times is not None:
                times = np.asarray(meta_times, dtype=float)
            else:
                n = int(np.floor(episode.duration * cam.fps + 1e-9)) + 1
                times = np.arange(n) / cam.fps
        self.times = np.asarray(times, dtype=float)
        if hand is None and episode.hand_urdf is not None and episode.joints is not None:
            hand = episode.meta.get("hand")
            if hand is None:
                from ..hand import Hand

                hand = Hand.from_urdf(episode.hand_urdf)
        self.hand = hand if episode.joints is not None else None
        opts: dict[str, Any] = {
            "noise_std": float(episode.meta.get("camera_noise_std", 0.0)),
            "blur_sigma": float(episode.meta.get("camera_blur_sigma", 0.0)),
        }
        opts.update(renderer_options)
        realcam = opts.pop("realcam", episode.meta.get("camera_realcam"))
        if realcam is None and np.any(cam.dist != 0):
            from .realcam import RealCameraModel

            realcam = RealCameraModel()  # the lens distortion alone
        self.realcam = realcam
        self._render_camera = (
            dataclasses.replace(cam, dist=np.zeros(5)) if realcam is not None else cam
        )
        seed = opts.pop("seed", episode.meta.get("seed", 0))
        self._seed = int(seed) if seed is not None else 0
        self._options = opts
        self._renderer: SceneRenderer | None = None
        self.visible_fraction = np.full(len(self.times), np.nan)
        #: every marker's visible fraction per frame (F, M), the set's order
        self.visible_fractions = np.full((len(self.times), len(episode.markers)), np.nan)
        self.marker_pixels = np.zeros(len(self.times), dtype=int)
        self.corners_px = np.full((len(self.times), 4, 2), np.nan)
        self._last: tuple[int, NDArray[np.uint8]] | None = None

    def __len__(self) -> int:
        return len(self.times)

    def _ensure(self) -> SceneRenderer:
        if self._renderer is None:
            links: list[tuple[str, Any]] = []
            if self.hand is not None:
                links = [(name, mesh) for name, mesh, _ in self.hand.link_meshes()]
            self._renderer = SceneRenderer(
                self._render_camera,
                self.episode.surface,
                self.episode.marker,
                markers=self.episode.markers,
                hand_links=links,
                **self._options,
            )
        return self._renderer

    def render(self, i: int) -> RenderedFrame:
        """Render frame ``i`` and record its occlusion."""
        if not 0 <= i < len(self.times):
            raise IndexError(f"frame {i} out of range 0..{len(self.times) - 1}")
        t = float(self.times[i])
        T = self.episode.ground_truth_at(t)
        if T is None:
            raise RenderError(f"episode {self.episode.name!r} has no ground truth at t={t}")
        link_poses = None
        if self.hand is not None and self.episode.joints is not None:
            link_poses = self.hand.link_transforms(self.episode.joints.at(t))
        return self.render_at(i, T, link_poses)

    def render_at(
        self, i: int, T_palm_object: Array, link_poses: Mapping[str, Array] | None
    ) -> RenderedFrame:
        """Render frame ``i`` with the object and the hand's links at the poses given (what
        :meth:`render` takes from the episode), e.g. while the episode is still being
        simulated (:mod:`workbench.render.ahead`)."""
        r = self._ensure()
        t = float(self.times[i])
        T = T_palm_object
        f = r.render(T, link_poses=link_poses, noise_seed=(self._seed, i))
        if self.realcam is not None:
            f = self._real(f, t, i)
        self.visible_fraction[i] = f.visible_fraction
        self.marker_pixels[i] = f.marker_pixels
        if f.visible_fractions is not None:
            self.visible_fractions[i] = f.visible_fractions
        self.corners_px[i] = f.corners_px
        self._last = (i, f.rgb)
        return f

    def _real(self, f: RenderedFrame, t: float, i: int) -> RenderedFrame:
        """Frame ``f`` through the real-camera model (distorted corners, degraded image)."""
        from .realcam import distort_points

        cam = self.episode.camera
        assert cam is not None and self.realcam is not None
        blur = None
        exposure = float(self.realcam.exposure_time)
        mk = self.episode.marker
        gt_t = self.episode.gt_t
        if exposure > 0 and mk is not None and gt_t is not None and len(gt_t) > 1:
            # image velocity of the marker centre from the ground truth around t (central
            # difference over >= 20 ms), times the exposure
            dt = max(0.02, exposure)
            ka = int(np.clip(np.searchsorted(gt_t, t - dt), 0, len(gt_t) - 1))
            kb = int(np.clip(np.searchsorted(gt_t, t + dt), 0, len(gt_t) - 1))
            if kb > ka:
                ends = []
                for k in (ka, kb):
                    T_cm = inv_T(cam.T_palm_camera) @ self.episode.Ts_palm_object_gt[k]  # type: ignore[index]
                    p = cam.K @ (T_cm @ mk.T_object_marker)[:3, 3]
                    ends.append(p[:2] / p[2] if p[2] > 1e-6 else np.full(2, np.nan))
                v = (ends[1] - ends[0]) / float(gt_t[kb] - gt_t[ka])
                if np.all(np.isfinite(v)):
                    blur = v * exposure
        rng = np.random.default_rng((self._seed, i, 7))
        rgb = self.realcam.apply(f.rgb, cam, rng=rng, t=t, blur_px=blur)
        corners = f.corners_px
        if np.all(np.isfinite(corners)):
            corners = distort_points(cam, corners)
        return dataclasses.replace(f, rgb=rgb, corners_px=corners)

    def get(self, i: int) -> NDArray[np.uint8]:
        """RGB uint8 (H, W, 3) of frame ``i`` (rendered on demand; the last one is cached)."""
        if self._last is not None and self._last[0] == i:
            return self._last[1]
        return self.render(i).rgb

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> RenderedFrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
