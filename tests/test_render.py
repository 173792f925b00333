"""Offscreen rendering: camera conventions, marker texture, occlusion measure.

References: the pinhole projection through K (corners found by OpenCV's detector in the
rendered image must sit where K puts them), an occluder whose covered share is known by
construction, and the two occlusion methods (depth buffer, segmentation passes) against each
other.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from workbench.episode import CameraSpec, MarkerSpec
from workbench.errors import RenderError
from workbench.geometry import make_T, rot_x, rot_y, rot_z

pytestmark = pytest.mark.render

# Camera 0.4 m in front of the object (object -y side), looking along +y, image up = object +z.
R_PALM_CAMERA = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _camera(distance=0.4, **kw):
    return CameraSpec.kinect_like(make_T(R_PALM_CAMERA, [0.0, -distance, 0.0]), **kw)


def _looking_at(eye, target):
    """A Kinect-like camera at ``eye`` looking at ``target`` (palm frame), image up ~ palm +z."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, -1.0])
    x /= np.linalg.norm(x)
    return CameraSpec.kinect_like(make_T(np.column_stack([x, np.cross(z, x), z]), eye))


def _box_and_marker(size=0.03):
    from workbench.markers import placement_T_object_marker
    from workbench.tactile.surfaces import Box

    box = Box([0.05, 0.05, 0.08])
    T = placement_T_object_marker({"face": "-y"}, box)
    return box, MarkerSpec("DICT_4X4_50", 7, size, T)


def _detect(rgb, marker):
    from workbench.vision import make_detector

    c, ids, _ = make_detector(marker.dictionary).detectMarkers(rgb)
    if ids is None or len(c) == 0:
        return None
    hit = [k for k, i in enumerate(ids.ravel()) if i == marker.id]
    return c[hit[0]].reshape(4, 2) if hit else None


def test_import_does_not_load_pyrender():
    code = "import sys, workbench.render, workbench.pipeline; print('pyrender' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    "R, p",
    [
        (np.eye(3), [0.0, 0.0, 0.0]),
        (rot_z(np.radians(35)) @ rot_x(0.2), [0.012, 0.01, -0.008]),
        (rot_z(np.radians(-50)) @ rot_y(0.3), [-0.01, 0.02, 0.01]),
    ],
)
def test_rendered_corners_match_pinhole_projection(R, p):
    from workbench.render import SceneRenderer, project_points

    cam = _camera()
    box, marker = _box_and_marker()
    with SceneRenderer(cam, box, marker) as r:
        T = make_T(R, p)
        f = r.render(T)
    # independent projection of the square's corners through K
    from workbench.geometry import inv_T
    from workbench.markers import marker_corners_marker

    T_cm = inv_T(cam.T_palm_camera) @ T @ marker.T_object_marker
    ps = marker_corners_marker(marker.size) @ T_cm[:3, :3].T + T_cm[:3, 3]
    expected = project_points(cam.K, ps)
    np.testing.assert_allclose(f.corners_px, expected, atol=1e-9)
    found = _detect(f.rgb, marker)
    assert found is not None, "the rendered marker (right id, not mirrored) must be detected"
    # ArUco order (top-left first) and sub-pixel agreement: the camera conventions are right
    assert np.abs(found - expected).max() < 0.8
    assert f.visible_fraction == 1.0
    assert f.marker_pixels == pytest.approx(_polygon_area(expected), rel=0.08)


def _polygon_area(c):
    x, y = c[:, 0], c[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _plate(width, height):
    import trimesh

    return trimesh.creation.box(extents=[width, 0.002, height])


@pytest.mark.parametrize("mode", ["depth", "segmentation"])
def test_visible_fraction_of_a_half_covering_plate(mode):
    """A plate in front of the marker covering exactly its left half (x < 0): fraction ~0.5,
    and 1.0 with the plate moved aside; both occlusion methods."""
    from workbench.render import SceneRenderer

    cam = _camera()
    box, marker = _box_and_marker(size=0.04)
    y_plate = -0.025 - 0.01  # 1 cm in front of the face, between camera and marker
    # Plate seen from the camera: covers x in [-0.05, 0] (image left half of the marker).
    # Parallax: the plate's edge at x=0 projects onto the marker centre line (the camera sits
    # on x=0), so exactly half of the square is hidden.
    with SceneRenderer(
        cam, box, marker, hand_links=[("plate", _plate(0.05, 0.1))], occlusion=mode
    ) as r:
        f = r.render(np.eye(4), link_poses={"plate": make_T(np.eye(3), [-0.025, y_plate, 0.0])})
        assert f.visible_fraction == pytest.approx(0.5, abs=0.03)
        g = r.render(np.eye(4), link_poses={"plate": make_T(np.eye(3), [0.2, y_plate, 0.0])})
        assert g.visible_fraction == pytest.approx(1.0, abs=1e-9)
        h = r.render(np.eye(4), link_poses={"plate": make_T(np.eye(3), [0.0, y_plate, 0.0])})
        assert h.visible_fraction == pytest.approx(0.0, abs=1e-9)
        assert _detect(h.rgb, marker) is None


def test_depth_and_segmentation_occlusion_agree_with_fingers():
    """Finger-like capsules over the marker at assorted poses: the cheap depth-buffer measure
    agrees with two segmentation passes."""
    import trimesh

    from workbench.render import SceneRenderer

    cam = _camera()
    box, marker = _box_and_marker(size=0.04)
    links = [(f"finger{k}", trimesh.creation.capsule(height=0.05, radius=0.008)) for k in range(2)]
    rng = np.random.default_rng(3)
    poses = []
    for _ in range(6):
        x = rng.uniform(-0.03, 0.03, size=2)
        a = rng.uniform(-0.6, 0.6, size=2)
        poses.append(
            {
                f"finger{k}": make_T(
                    rot_y(a[k]), [x[k], -0.04 - 0.01 * k, rng.uniform(-0.02, 0.02)]
                )
                for k in range(2)
            }
        )
    fractions = {}
    for mode in ("depth", "segmentation"):
        with SceneRenderer(cam, box, marker, hand_links=links, occlusion=mode) as r:
            fractions[mode] = np.array(
                [r.render(np.eye(4), link_poses=p).visible_fraction for p in poses]
            )
    assert np.ptp(fractions["depth"]) > 0.2  # the poses cover a range of occlusions
    np.testing.assert_allclose(fractions["depth"], fractions["segmentation"], atol=0.03)


def test_segmentation_skips_the_hand_pass_only_where_the_hand_cannot_reach_the_label(
    monkeypatch,
):
    """Fingers near and far from the label: the visible fractions with the second
    segmentation pass skipped (no link's projected box overlaps a label's) equal those from
    both passes on every frame, and both cases occur."""
    import trimesh

    from workbench.render import SceneRenderer, offscreen

    cam = _camera()
    box, marker = _box_and_marker(size=0.04)
    links = [(f"finger{k}", trimesh.creation.capsule(height=0.05, radius=0.008)) for k in range(2)]
    rng = np.random.default_rng(5)
    poses = []
    for _ in range(10):
        x = rng.uniform(-0.09, 0.09, size=2)  # over the label, beside it or well away
        poses.append(
            {f"finger{k}": make_T(rot_y(0.3), [x[k], -0.04 - 0.01 * k, 0.0]) for k in range(2)}
        )
    check = offscreen.SceneRenderer._hand_may_cover_markers
    skipped = []

    def spy(self):
        out = check(self)
        skipped.append(not out)
        return out

    results = {}
    for name, fn in (("both passes", lambda self: True), ("with the check", spy)):
        monkeypatch.setattr(offscreen.SceneRenderer, "_hand_may_cover_markers", fn)
        with SceneRenderer(cam, box, marker, hand_links=links, occlusion="segmentation") as r:
            results[name] = np.array(
                [r.render(np.eye(4), link_poses=p).visible_fraction for p in poses]
            )
    np.testing.assert_array_equal(results["with the check"], results["both passes"])
    assert any(skipped) and not all(skipped)
    assert results["both passes"].min() < 0.9  # some frames have the label partly hidden


def test_marker_facing_away_is_not_visible():
    from workbench.render import SceneRenderer

    box, marker = _box_and_marker()
    with SceneRenderer(_camera(), box, marker) as r:
        f = r.render(make_T(rot_z(np.pi), [0, 0, 0]))
    assert f.visible_fraction == 0.0 and f.marker_pixels == 0


def test_noise_is_repeatable_per_frame_and_blur_smooths():
    from workbench.render import SceneRenderer

    box, marker = _box_and_marker()
    with SceneRenderer(_camera(), box, marker, noise_std=4.0, blur_sigma=0.8) as r:
        a = r.render(np.eye(4), noise_seed=(1, 5)).rgb
        b = r.render(np.eye(4), noise_seed=(1, 5)).rgb
        c = r.render(np.eye(4), noise_seed=(1, 6)).rgb
    with SceneRenderer(_camera(), box, marker) as r:
        clean = r.render(np.eye(4)).rgb
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    resid = a.astype(float) - clean
    assert 1.0 < resid[:50, :50].std() < 8.0  # background: noise only


def test_distortion_is_refused():
    from workbench.render import SceneRenderer

    cam = CameraSpec(
        width=640,
        height=480,
        K=_camera().K,
        T_palm_camera=_camera().T_palm_camera,
        dist=np.array([0.1, 0, 0, 0, 0]),
    )
    box, marker = _box_and_marker()
    with pytest.raises(RenderError, match="dist"):
        SceneRenderer(cam, box, marker)


def test_no_gl_gives_render_error():
    """Without a display, EGL or OSMesa the package says what to install (run in a child)."""
    code = (
        "import workbench.render._gl as g\n"
        "g._probe_egl = lambda: 'no EGL (test)'\n"
        "g._probe_osmesa = lambda: 'no OSMesa (test)'\n"
        "import os\n"
        "os.environ.pop('PYOPENGL_PLATFORM', None); os.environ.pop('DISPLAY', None)\n"
        "os.environ.pop('WAYLAND_DISPLAY', None)\n"
        "from workbench.errors import RenderError\n"
        "try:\n    g.ensure_gl()\nexcept RenderError as e:\n    print('RenderError:', e)\n"
    )
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("PYOPENGL_PLATFORM",)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert "RenderError:" in out.stdout and "apt-get install" in out.stdout, out.stderr


def test_skinned_hand_matches_one_node_per_link():
    """The one-draw-call skinned hand against pyrender drawing every link as its own node, and
    the fast Lambert shader against pyrender's PBR shader (same scene, same poses)."""
    from pathlib import Path

    from workbench.hand import Hand
    from workbench.render import SceneRenderer
    from workbench.tactile.surfaces import Cylinder

    hand = Hand.from_urdf(Path(__file__).resolve().parents[1] / "scenes/hands/shadow_like.urdf")
    links = [(name, mesh) for name, mesh, _ in hand.link_meshes()]
    cam = _looking_at([0.02, -0.3, 0.35], [0.0, -0.05, 0.1])
    cyl = Cylinder(0.02, 0.08)
    T_obj = make_T(rot_y(np.pi / 2), [0.01, -0.07, 0.12])
    images = {}
    for label, kw in (("skin", {}), ("nodes", {"skin": False}), ("pbr", {"shading": "pbr"})):
        with SceneRenderer(cam, cyl, None, hand_links=links, **kw) as r:
            for q in (hand.preferred, 0.5 * (hand.lower + hand.upper) * 0.3):
                poses = hand.link_transforms(q)
                images[label, len(images) % 2] = r.render(T_obj, link_poses=poses).rgb
    for k in (0, 1):
        a, b = images["skin", k].astype(int), images["nodes", k].astype(int)
        assert np.abs(a - b).max() <= 2
        assert np.abs(a - images["pbr", k]).mean() < 4.0
        bg = images["skin", k][0, 0]
        assert np.count_nonzero(np.any(images["skin", k] != bg, axis=2)) > 5000  # the hand is drawn
    assert np.abs(images["skin", 0].astype(int) - images["skin", 1]).max() > 50  # and it moved


@pytest.mark.parametrize("cx, cy", [(250.0, 180.0), (400.0, 300.0)])
def test_off_centre_principal_point_is_where_opencv_finds_the_corners(cx, cy):
    """A calibrated camera's principal point is rarely the image centre: the rendered marker's
    corners must still be where K projects them (OpenCV's detector as the reference)."""
    from workbench.geometry import inv_T
    from workbench.markers import marker_corners_marker
    from workbench.render import SceneRenderer, project_points

    K = np.array([[525.0, 0.0, cx], [0.0, 525.0, cy], [0.0, 0.0, 1.0]])
    cam = CameraSpec(640, 480, K, _camera().T_palm_camera)
    box, marker = _box_and_marker()
    T = make_T(rot_z(np.radians(20)), [0.03, 0.0, 0.02])
    for crop in (True, False):
        with SceneRenderer(cam, box, marker, crop=crop) as r:
            f = r.render(T)
        T_cm = inv_T(cam.T_palm_camera) @ T @ marker.T_object_marker
        expected = project_points(
            K, marker_corners_marker(marker.size) @ T_cm[:3, :3].T + T_cm[:3, 3]
        )
        found = _detect(f.rgb, marker)
        assert found is not None
        assert np.abs(found - expected).max() < 0.8, (crop, found, expected)


def test_cropped_frames_are_the_full_frames():
    """Drawing only the box the geometry can cover gives the frame drawn whole: every pixel
    equal but for a few anti-aliased edge pixels, the same occlusion and depth."""
    from pathlib import Path

    from workbench.hand import Hand
    from workbench.markers import placement_T_object_marker
    from workbench.render import SceneRenderer
    from workbench.tactile.surfaces import Cylinder

    hand = Hand.from_urdf(Path(__file__).resolve().parents[1] / "scenes/hands/shadow_like.urdf")
    links = [(name, mesh) for name, mesh, _ in hand.link_meshes()]
    cam = _looking_at([0.02, -0.45, 0.35], [0.0, -0.05, 0.1])
    cyl = Cylinder(0.02, 0.08)
    marker = MarkerSpec(
        "DICT_4X4_50", 7, 0.02, placement_T_object_marker({"direction": [0.0, -1.0, 0.0]}, cyl)
    )
    frames = {}
    for crop in (True, False):
        with SceneRenderer(cam, cyl, marker, hand_links=links, crop=crop, keep_depth=True) as r:
            for k, q in enumerate((hand.preferred, 0.5 * (hand.lower + hand.upper) * 0.3)):
                T_obj = make_T(rot_y(np.pi / 2) @ rot_z(0.4 * k), [0.01, -0.07, 0.12])
                f = r.render(T_obj, link_poses=hand.link_transforms(q))
                frames[crop, k] = (f, r._crop_rect)
    for k in (0, 1):
        (a, rect), (b, _) = frames[True, k], frames[False, k]
        assert rect is not None and rect[2] * rect[3] < 0.6 * 640 * 480  # it did crop
        bg = b.rgb[0, 0]
        assert np.count_nonzero(np.any(b.rgb != bg, axis=2)) > 5000  # hand and object drawn
        diff = np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max(axis=2)
        assert np.count_nonzero(diff) <= 40, np.count_nonzero(diff)
        assert a.marker_pixels > 0
        assert a.visible_fraction == pytest.approx(b.visible_fraction, abs=0.01)
        both = (a.depth > 0) & (b.depth > 0)
        assert np.count_nonzero((a.depth > 0) != (b.depth > 0)) <= 40
        np.testing.assert_allclose(a.depth[both], b.depth[both], atol=1e-4)
