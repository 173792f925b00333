"""Marker registry, placement on objects, images and the printable sheet.

Independent references: OpenCV's own detector decodes the images we write (id, and the black
square's size in pixels at the stated dpi), and placements are checked against the object's
geometry computed by hand.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from workbench.errors import SceneError, VisionError
from workbench.geometry import is_rotation
from workbench.markers import (
    DEFAULT_GAP,
    aruco_dictionary,
    load_markers,
    marker_corners_marker,
    marker_from_table,
    marker_image,
    place_marker,
)
from workbench.tactile.surfaces import Box, Cylinder

REGISTRY = Path(__file__).resolve().parents[1] / "markers" / "markers.toml"


def _detect(img: np.ndarray, dictionary: str):
    det = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(img)
    if ids is None or len(corners) == 0:
        return [], []
    return [c.reshape(4, 2) for c in corners], [int(i) for i in ids.ravel()]


def test_registry_entries_are_unique_and_decodable():
    reg = load_markers(REGISTRY)
    assert {"cylinder_label", "box_side"} <= set(reg)
    keys = {(d.dictionary, d.id) for d in reg.values()}
    assert len(keys) == len(reg)
    for d in reg.values():
        img = marker_image(d.dictionary, d.id, module_px=10, margin_modules=d.margin_modules)
        corners, ids = _detect(img, d.dictionary)
        assert ids == [d.id]
        # The black square spans (bits + 2) modules, centred in the quiet zone.
        side = np.linalg.norm(corners[0][1] - corners[0][0])
        assert side == pytest.approx(10 * (d.bits + 2), abs=1.5)


def test_box_face_placement_matches_geometry():
    box = Box([0.05, 0.06, 0.08])
    d = load_markers(REGISTRY)["box_side"]
    spec = place_marker(d, box)
    T = spec.T_object_marker
    assert is_rotation(T[:3, :3])
    # on the -y face: normal (marker z) is -y, centre on the face plus the gap
    np.testing.assert_allclose(T[:3, 2], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0, -0.03 - DEFAULT_GAP, 0], atol=1e-12)
    # marker y axis is the object's +z (upright label)
    np.testing.assert_allclose(T[:3, 1], [0, 0, 1], atol=1e-12)
    assert spec.dictionary == d.dictionary and spec.id == d.id and spec.size == d.size


def test_cylinder_label_is_tangent_and_upright():
    cyl = Cylinder(0.03, 0.1)
    spec = marker_from_table(
        {"file": "markers.toml", "name": "cylinder_label", "direction": [1.0, 1.0, 0.0]},
        cyl,
        base_dir=REGISTRY.parent,
    )
    T = spec.T_object_marker
    n = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    np.testing.assert_allclose(T[:3, 2], n, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], n * (0.03 + DEFAULT_GAP), atol=1e-9)
    np.testing.assert_allclose(T[:3, 1], [0, 0, 1], atol=1e-9)
    # the label's corners are in front of (outside) the cylinder: tangent plane of a convex body
    ps = marker_corners_marker(spec.size) @ T[:3, :3].T + T[:3, 3]
    assert np.all(np.hypot(ps[:, 0], ps[:, 1]) >= 0.03)


def test_inline_and_override():
    box = Box([0.05, 0.05, 0.08])
    T = np.eye(4)
    T[:3, 3] = [0, 0, 0.0403]
    spec = marker_from_table(
        {"dictionary": "DICT_6X6_250", "id": 101, "size": 0.02, "T_object_marker": T.tolist()}, box
    )
    np.testing.assert_allclose(spec.T_object_marker, T)
    over = marker_from_table(
        {"file": "markers.toml", "name": "box_side", "id": 9, "face": "+x"},
        box,
        base_dir=REGISTRY.parent,
    )
    assert over.id == 9
    np.testing.assert_allclose(over.T_object_marker[:3, 2], [1, 0, 0], atol=1e-12)


@pytest.mark.parametrize(
    "table, match",
    [
        ({"dictionary": "DICT_4X4_50", "id": 1, "size": 0.02, "face": "+q"}, "face"),
        ({"dictionary": "DICT_4X4_50", "id": 50, "size": 0.02, "face": "+x"}, "ids 0..49"),
        ({"dictionary": "DICT_9X9_7", "id": 1, "size": 0.02, "face": "+x"}, "dictionary"),
        ({"dictionary": "DICT_4X4_50", "id": 1, "size": 20, "face": "+x"}, "size"),
        ({"dictionary": "DICT_4X4_50", "id": 1, "size": 0.02, "colour": 3}, "unknown keys"),
        ({"dictionary": "DICT_4X4_50", "id": 1, "size": 0.07, "face": "-y"}, "overhangs"),
        ({"file": "markers.toml", "name": "nope"}, "no marker 'nope'"),
        ({"file": "markers.toml", "name": ["box_side"]}, r"no marker \['box_side'\]"),
        ({"dictionary": "DICT_4X4_50", "id": 1, "size": 0.02, "face": ["+x"]}, "face"),
        ({"dictionary": ["DICT_4X4_50"], "id": 1, "size": 0.02, "face": "+x"}, "dictionary"),
        ({"dictionary": "DICT_4X4_50", "id": 1}, "missing keys"),
    ],
)
def test_bad_marker_tables_raise_scene_error(table, match):
    with pytest.raises(SceneError, match=match):
        marker_from_table(
            table, Box([0.05, 0.05, 0.08]), base_dir=REGISTRY.parent, where="scene.toml [marker]"
        )


def test_unknown_dictionary_is_vision_error():
    with pytest.raises(VisionError, match="unknown ArUco dictionary"):
        aruco_dictionary("DICT_FOO")


def test_duplicate_ids_in_registry(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(
        '[markers.a]\ndictionary = "DICT_4X4_50"\nid = 3\nsize = 0.02\n'
        '[markers.b]\ndictionary = "DICT_4X4_50"\nid = 3\nsize = 0.03\n'
    )
    with pytest.raises(SceneError, match="reuses DICT_4X4_50 id 3"):
        load_markers(p)


def test_markers_command_writes_true_scale_images(tmp_path):
    from workbench.cli import main

    dpi = 300
    assert main(["markers", "--out", str(tmp_path), "--dpi", str(dpi)]) == 0
    reg = load_markers(REGISTRY)
    px_per_m = dpi / 0.0254
    for name, d in reg.items():
        png = tmp_path / f"{name}_{d.dictionary}_id{d.id}.png"
        img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        assert img.shape[0] == pytest.approx(d.label_size * px_per_m, abs=1)
        corners, ids = _detect(img, d.dictionary)
        assert ids == [d.id]
        side = np.mean(np.linalg.norm(np.roll(corners[0], -1, axis=0) - corners[0], axis=1))
        assert side / px_per_m == pytest.approx(d.size, rel=0.01)
    assert (tmp_path / "sheet.pdf").stat().st_size > 1000
    # The sheet PNG (page 1, 300 dpi): every marker is there at its true size.
    sheet = cv2.imread(str(tmp_path / "sheet.png"), cv2.IMREAD_GRAYSCALE)
    assert sheet.shape[1] == pytest.approx(210 / 25.4 * dpi, abs=2)
    corners, ids = _detect(sheet, "DICT_4X4_50")
    found = dict(zip(ids, corners, strict=True))
    for d in reg.values():
        c = found[d.id]
        side = np.mean(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1))
        assert side / px_per_m == pytest.approx(d.size, rel=0.02), d.name


@pytest.mark.parametrize(
    "scene,name", [("cylinder_rotate.toml", "cylinder_label"), ("box_rotate.toml", "box_side")]
)
def test_shipped_scenes_use_the_printed_markers(scene, name):
    """What ``workbench markers`` prints (the registry) is what the shipped scenes expect:
    same dictionary, id and size, so a printed marker on a real object matches the scene."""
    from workbench.scene import load_scene

    mk = load_scene(REGISTRY.parents[1] / "scenes" / scene).marker
    d = load_markers(REGISTRY)[name]
    assert (mk.dictionary, mk.id) == (d.dictionary, d.id)
    assert mk.size == pytest.approx(d.size)
