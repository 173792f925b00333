"""Marker sets: scene/session formats, the multi-marker estimator against ground truth and
OpenCV's own board pose, outliers, covariance, AprilTags, and the Fig. 5 comparison."""

from __future__ import annotations

import copy
import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest

from workbench.episode import CameraSpec, marker_set
from workbench.errors import SceneError
from workbench.geometry import inv_T, make_T, rot_x, rot_y, rot_z, rotation_error_deg
from workbench.scene import load_scene, scene_from_dict

REPO = Path(__file__).resolve().parents[1]
SCENES = REPO / "scenes"
R_PALM_CAMERA = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # looks along +y


def _camera(distance=0.35):
    return CameraSpec.kinect_like(make_T(R_PALM_CAMERA, [0.0, -distance, 0.0]))


def _box_set(dictionary="DICT_4X4_50", size=0.02):
    """A 5 cm cube with markers on the -y face (two), the -x and +x faces and the top."""
    from workbench.markers import MarkerDefinition, place_marker
    from workbench.tactile.surfaces import Box

    surf = Box((0.05, 0.05, 0.05))
    rules = [
        ("-y", [0.0, 0.012], 3),
        ("-y", [0.0, -0.012], 4),
        ("-x", [0.0, 0.0], 5),
        ("+x", [0.0, 0.0], 6),
        ("+z", [0.0, 0.0], 8),
    ]
    ms = [
        place_marker(
            MarkerDefinition(f"m{i}", dictionary, i, size, placement={"face": face, "offset": off}),
            surf,
            check_fit=False,
        )
        for face, off, i in rules
    ]
    return surf, tuple(ms)


# --------------------------------------------------------------------------- formats


def test_shipped_marker_set_scenes_load_with_the_papers_marker_first():
    for name, single, n in (
        ("cylinder_markers", "cylinder_rotate", 8),
        ("box_markers", "box_rotate", 8),
    ):
        s = load_scene(SCENES / f"{name}.toml")
        ref = load_scene(SCENES / f"{single}.toml")
        assert len(s.markers) == n and s.marker is s.markers[0]
        ids = [m.id for m in s.markers]
        assert len(set(ids)) == n
        np.testing.assert_allclose(s.marker.T_object_marker, ref.marker.T_object_marker, atol=1e-12)
        assert s.motion == ref.motion
        np.testing.assert_allclose(s.T_palm_object, ref.T_palm_object)
        # every label on the object: centre on the surface, face out of it
        for m in s.markers:
            q, nrm = s.surface.closest_points(m.T_object_marker[:3, 3][None])
            assert np.linalg.norm(q[0] - m.T_object_marker[:3, 3]) < 1e-3
            assert nrm[0] @ m.T_object_marker[:3, 2] > 0.99


@pytest.mark.parametrize("name", ["cylinder_markers", "box_markers"])
def test_shipped_labels_that_share_a_face_do_not_overlap(name):
    """Two labels (black square plus its one-module quiet zone) in one plane must not overlap:
    their squares, in the plane's own axes, are apart along one of them."""
    from workbench.markers import aruco_dictionary

    s = load_scene(SCENES / f"{name}.toml")
    ms = s.markers
    pairs = 0
    for i in range(len(ms)):
        for j in range(i + 1, len(ms)):
            Ti, Tj = ms[i].T_object_marker, ms[j].T_object_marker
            ni, nj = Ti[:3, 2], Tj[:3, 2]
            coplanar = ni @ nj > 0.9998 and abs(ni @ (Tj[:3, 3] - Ti[:3, 3])) < 1e-4
            if not coplanar:
                continue
            pairs += 1
            d = Ti[:3, :3].T @ (Tj[:3, 3] - Ti[:3, 3])  # in marker i's axes
            half = []
            for m in (ms[i], ms[j]):
                bits = aruco_dictionary(m.dictionary).markerSize
                half.append(0.5 * m.size * (bits + 4) / (bits + 2))
            gap = max(abs(d[0]), abs(d[1])) - (half[0] + half[1])
            assert gap >= -1e-9, (name, ms[i].id, ms[j].id, gap)
    if name == "box_markers":
        assert pairs >= 3  # the three labels on the -y face, and the two on -x


def _scene_dict(name="box_markers"):
    path = SCENES / f"{name}.toml"
    d = tomllib.loads(path.read_text())
    for m in d["markers"]:
        if "file" in m:
            m["file"] = str(REPO / "markers" / "markers.toml")
    d["hand"]["urdf"] = str(SCENES / "hands" / "shadow_like.urdf")
    return d


def test_marker_set_bad_input_is_one_clear_scene_error():
    d = _scene_dict()
    assert len(scene_from_dict(d, path="x.toml").markers) == 8
    bad = copy.deepcopy(d)
    bad["markers"][3]["id"] = bad["markers"][1]["id"]
    with pytest.raises(
        SceneError, match=r"x\.toml: \[\[markers\]\] #4 id: DICT_4X4_50 id 20 is already marker #2"
    ):
        scene_from_dict(bad, path="x.toml")
    bad = copy.deepcopy(d)
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.03, 0.0]  # 10 mm in front of the -y face
    T[:3, :3] = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    bad["markers"][2] = {
        "dictionary": "DICT_4X4_50",
        "id": 30,
        "size": 0.02,
        "T_object_marker": T.tolist(),
    }
    with pytest.raises(
        SceneError, match=r"x\.toml: \[\[markers\]\] #3 T_object_marker: .*off the object's surface"
    ):
        scene_from_dict(bad, path="x.toml")
    T[:3, 3] = [0.0, -0.0203, 0.0]
    T[:3, :3] = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # facing into the box
    bad["markers"][2]["T_object_marker"] = T.tolist()
    with pytest.raises(SceneError, match=r"#3 T_object_marker: .*does not face out"):
        scene_from_dict(bad, path="x.toml")
    bad = copy.deepcopy(d)
    bad["markers"][5]["dictionary"] = "DICT_5X5_NOPE"
    with pytest.raises(SceneError, match=r"x\.toml: \[\[markers\]\] #6.*dictionary.*DICT_5X5_NOPE"):
        scene_from_dict(bad, path="x.toml")
    bad = copy.deepcopy(d)
    bad["marker"] = bad["markers"][0]
    with pytest.raises(
        SceneError,
        match=r"x\.toml: markers: .*either one \[marker\] table or a \[\[markers\]\] list",
    ):
        scene_from_dict(bad, path="x.toml")
    bad = copy.deepcopy(d)
    bad["markers"] = {"id": 3}
    with pytest.raises(SceneError, match=r"\[\[markers\]\]: expected a non-empty list"):
        scene_from_dict(bad, path="x.toml")
    bad = copy.deepcopy(d)
    del bad["markers"]
    bad["marker"] = {"dictionary": "DICT_NOPE", "id": 3, "size": 0.02, "face": "-y"}
    with pytest.raises(SceneError, match=r"x\.toml: \[marker\].*DICT_NOPE"):
        scene_from_dict(bad, path="x.toml")


def test_marker_set_rules():
    _, ms = _box_set()
    assert marker_set(None, ms) == ms
    assert marker_set(ms[0], ms) == ms
    assert marker_set(ms[1], ms[:1]) == (ms[1],)  # replace() of a set of one
    with pytest.raises(ValueError, match="must be the first"):
        marker_set(ms[1], ms)
    with pytest.raises(ValueError, match="ids in a set must be distinct"):
        marker_set(None, (ms[0], dataclasses.replace(ms[1], id=ms[0].id)))
    # dataclasses.replace(x, marker=...) on a set this made: the new marker replaces the first
    s = marker_set(None, ms)
    assert marker_set(ms[0], s) == ms and marker_set(None, s) == ()
    other = dataclasses.replace(ms[0], id=40)
    assert marker_set(other, s) == (other, *ms[1:])
    surf, _ = _box_set()
    sc = load_scene(SCENES / "box_markers.toml")
    assert dataclasses.replace(sc, marker=None).markers == ()
    assert len(dataclasses.replace(sc, camera_noise_std=1.0).markers) == 8


def test_session_with_a_marker_set_round_trips_through_a_ros2_bag(tmp_path):
    pytest.importorskip("rosbags")
    from test_session import rich_episode

    from workbench.rosbag import export_bag, import_bag
    from workbench.session import read_session, write_session

    _, ms = _box_set()
    ep = dataclasses.replace(rich_episode(), marker=None, markers=ms)
    assert ep.marker is ms[0]
    write_session(ep, tmp_path / "s")
    text = (tmp_path / "s" / "session.toml").read_text()
    assert text.count("[[markers]]") == len(ms) and "[marker]" not in text
    a = read_session(tmp_path / "s")
    export_bag(tmp_path / "s", tmp_path / "bag")
    import_bag(tmp_path / "bag", tmp_path / "back")
    b = read_session(tmp_path / "back")
    for e in (a, b):
        assert [m.id for m in e.markers] == [m.id for m in ms]
        assert e.marker.id == ms[0].id
        for m, m0 in zip(e.markers, ms, strict=True):
            assert (m.dictionary, m.size) == (m0.dictionary, m0.size)
            np.testing.assert_allclose(m.T_object_marker, m0.T_object_marker, atol=1e-15)
    assert len(a.frames) == len(b.frames)
    for i in range(len(a.frames)):
        np.testing.assert_array_equal(a.frames.get(i), b.frames.get(i))


def test_old_single_marker_session_still_loads_and_bad_sets_are_refused(tmp_path):
    from test_session import rich_episode

    from workbench.errors import SessionError
    from workbench.session import read_session, write_session

    ep = rich_episode()
    write_session(ep, tmp_path / "one")
    text = (tmp_path / "one" / "session.toml").read_text()
    assert "[marker]" in text and "[[markers]]" not in text
    e = read_session(tmp_path / "one")
    assert e.markers == (e.marker,) and e.marker.id == ep.marker.id
    _, ms = _box_set()
    write_session(dataclasses.replace(ep, marker=None, markers=ms[:2]), tmp_path / "two")
    p = tmp_path / "two" / "session.toml"
    p.write_text(p.read_text().replace("id = 4\n", "id = 3\n"))
    with pytest.raises(
        SessionError, match=r"session\.toml: \[\[markers\]\] #2 id: DICT_4X4_50 id 3"
    ):
        read_session(tmp_path / "two")


# --------------------------------------------------------------------------- estimator


def _render_set(ms, surf, poses, *, noise_std=1.0, camera=None):
    from workbench.render import SceneRenderer

    cam = camera or _camera()
    with SceneRenderer(cam, surf, markers=ms, noise_std=noise_std) as r:
        return cam, [r.render(T, noise_seed=k) for k, T in enumerate(poses)]


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    return [
        make_T(
            rot_z(np.radians(rng.uniform(-60, 60)))
            @ rot_x(np.radians(rng.uniform(-25, 25)))
            @ rot_y(np.radians(rng.uniform(-15, 15))),
            rng.uniform(-0.02, 0.02, 3),
        )
        for _ in range(n)
    ]


@pytest.mark.render
def test_set_pose_from_several_markers_matches_truth_and_opencvs_board():
    """Rendered frames of a cube with five markers at random poses: the set's pose against the
    truth, and against OpenCV's own board pose (matchImagePoints + solvePnP) on the same
    detections; the set is at least as good as its best single marker."""
    import cv2

    from workbench.vision import ArucoEstimator
    from workbench.vision.markerset import MarkerSetEstimator, board

    surf, ms = _box_set()
    poses = _poses(12, 3)
    cam, frames = _render_set(ms, surf, poses)
    b = board(ms)
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    err_set, err_board, err_single, n_used = [], [], [], []
    for T, f in zip(poses, frames, strict=True):
        est = MarkerSetEstimator(cam, ms, prior=None).estimate(f.rgb, t=0.0)
        assert est.status == "ok", est.reason
        n_used.append(len(est.markers_used))
        err_set.append(rotation_error_deg(est.T_palm_object[:3, :3], T[:3, :3]))
        assert np.linalg.norm(est.T_palm_object[:3, 3] - T[:3, 3]) < 2e-3
        corners, ids, _ = det.detectMarkers(f.rgb)
        obj, img = b.matchImagePoints(corners, ids)
        ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_SQPNP)
        assert ok
        T_co = np.eye(4)
        T_co[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_co[:3, 3] = tvec.ravel()
        err_board.append(rotation_error_deg((cam.T_palm_camera @ T_co)[:3, :3], T[:3, :3]))
        singles = []
        for m in ms:
            e1 = ArucoEstimator(cam, m, prior=T).estimate(f.rgb, t=0.0)
            if e1.status == "ok":
                singles.append(rotation_error_deg(e1.T_palm_object[:3, :3], T[:3, :3]))
        err_single.append(np.mean(singles))  # a marker of the set on its own
        # the covariance from the fit: symmetric positive definite, rotation sigma < 1 deg
        C = est.covariance
        np.testing.assert_allclose(C, C.T, atol=1e-12 * np.abs(C).max())
        assert np.all(np.linalg.eigvalsh(C) > 0)
        assert np.degrees(np.sqrt(np.diag(C)[:3])).max() < 1.0
    assert max(n_used) >= 3
    assert max(err_set) < 1.0 and np.mean(err_set) < 0.5, err_set
    assert np.mean(err_set) <= np.mean(err_board) + 0.05, (err_set, err_board)
    assert np.mean(err_set) <= np.mean(err_single) + 0.05, (err_set, err_single)


@pytest.mark.render
@pytest.mark.render
def test_batched_edge_fit_is_every_markers_own_fit():
    """fit_edges (one batch over a frame's markers) gives each marker what EdgeFitter.fit gives
    it alone, on noisy renders of the box set, also for corners pushed off (the rejections)."""
    import cv2

    from workbench.vision.aruco import fit_edges
    from workbench.vision.markerset import MarkerSetEstimator

    surf, ms = _box_set()
    poses = _poses(6, 5)
    cam, frames = _render_set(ms, surf, poses, noise_std=2.0)
    est = MarkerSetEstimator(cam, ms)
    det = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
    )
    index = {m.id: k for k, m in enumerate(ms)}
    rng = np.random.default_rng(3)
    n_fit = n_none = 0
    for f in frames:
        corners, ids, _ = det.detectMarkers(f.rgb)
        assert ids is not None and len(ids) >= 2
        fitters = [est._per[index[int(i)]].fitter for i in ids.ravel()]
        C = np.asarray(corners, dtype=float).reshape(-1, 4, 2)
        for Ck in (C, C + rng.normal(0.0, 2.0, C.shape)):
            batch = fit_edges(fitters, f.rgb, Ck)
            for fitter, c, b in zip(fitters, Ck, batch, strict=True):
                a = fitter.fit(f.rgb, c)
                assert (a is None) == (b is None)
                if a is None:
                    n_none += 1
                    continue
                n_fit += 1
                for fld in dataclasses.fields(a):
                    np.testing.assert_allclose(
                        getattr(b, fld.name), getattr(a, fld.name), rtol=1e-9, atol=1e-9
                    )
    assert n_fit >= 12 and n_none >= 1


def test_two_markers_end_the_single_markers_ambiguity_and_an_outlier_is_dropped():
    """Head-on, a lone small square has two near-equal IPPE poses; with a second marker on
    another part of the object (here 40 deg further round a cylinder) the set is never
    ambiguous. A marker glued elsewhere than the set says is dropped as an outlier."""
    from workbench.markers import MarkerDefinition, place_marker
    from workbench.tactile.surfaces import Cylinder
    from workbench.vision import ArucoEstimator
    from workbench.vision.markerset import MarkerSetEstimator

    cyl = Cylinder(0.03, 0.08)
    two = tuple(
        place_marker(
            MarkerDefinition(
                f"m{i}", "DICT_4X4_50", i, 0.018, placement={"direction": d, "offset": [0, z]}
            ),
            cyl,
        )
        for i, d, z in ((1, [0, -1, 0], 0.012), (2, [np.cos(-0.873), np.sin(-0.873), 0], -0.012))
    )
    cam = _camera(0.45)
    poses = [
        make_T(rot_x(np.radians(a)) @ rot_z(np.radians(b)), [0, 0, 0])
        for a, b in [(0, 0), (2, -2), (-2, 3), (3, 1), (-1, -3), (1, 2)]
    ]
    _, frames = _render_set(two, cyl, poses, noise_std=2.0, camera=cam)
    ratios, both = [], 0
    for T, f in zip(poses, frames, strict=True):
        one = ArucoEstimator(cam, two[0]).estimate(f.rgb, t=0.0)
        ratios.append(one.ambiguity_ratio)
        est = MarkerSetEstimator(cam, two).estimate(f.rgb, t=0.0)
        assert est.status == "ok"
        assert rotation_error_deg(est.T_palm_object[:3, :3], T[:3, :3]) < 1.5
        if len(est.markers_used) == 2:  # (the oblique one may fail its edge check)
            both += 1
            assert not est.ambiguous and est.ambiguity_ratio > 3.0
    assert both >= 4
    assert min(ratios) < 3.0  # the single marker was ambiguous in at least one of these views

    surf, ms = _box_set()
    # outlier: the set believes marker 6 (+x face) sits 4 mm lower than it is glued
    poses = _poses(6, 5)
    cam, frames = _render_set(ms, surf, poses)
    wrong = list(ms)
    k = [m.id for m in ms].index(5)
    wrong[k] = dataclasses.replace(
        ms[k], T_object_marker=ms[k].T_object_marker @ make_T(np.eye(3), [0, 0.004, 0])
    )
    dropped = 0
    for T, f in zip(poses, frames, strict=True):
        est = MarkerSetEstimator(cam, tuple(wrong)).estimate(f.rgb, t=0.0)
        assert est.status == "ok"
        trusted = [
            i for i, v in zip(est.markers_seen, est.per_marker, strict=True) if v.status == "ok"
        ]
        if 5 in trusted and len(trusted) >= 3:
            assert est.markers_dropped == (5,) and 5 not in est.markers_used
            dropped += 1
        assert rotation_error_deg(est.T_palm_object[:3, :3], T[:3, :3]) < 1.0
    assert dropped >= 1


def test_covariance_matches_the_spread_of_noisy_fits():
    """Gaussian corner noise (sigma 0.3 px) on projected true corners, 300 fits: the fit's
    covariance agrees with the empirical covariance of the pose errors (independent check)."""
    from workbench.vision.markerset import MarkerSetEstimator, set_corners_object

    surf, ms = _box_set()
    cam = _camera()
    T = make_T(rot_z(np.radians(35)) @ rot_x(np.radians(-20)), [0.005, 0.0, 0.01])
    est = MarkerSetEstimator(cam, ms, min_sigma_px=0.0)
    X = set_corners_object(ms)
    T_co = inv_T(cam.T_palm_camera) @ T
    ps = X.reshape(-1, 3) @ T_co[:3, :3].T + T_co[:3, 3]
    uv = ps @ cam.K.T
    uv = (uv[:, :2] / uv[:, 2:3]).reshape(len(ms), 4, 2)
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    errs, covs = [], []
    used = [0, 1, 2]  # the markers facing the camera (-y face and the sides)
    for _ in range(300):
        noisy = {k: uv[k] + rng.normal(0, 0.3, (4, 2)) for k in used}
        f = est._joint(used, [T], found_c=noisy)
        T_est, C = f.T_palm_object, est._cov_of(f)
        dth = Rotation.from_matrix(T_est[:3, :3] @ T[:3, :3].T).as_rotvec()
        errs.append(np.concatenate([dth, T_est[:3, 3] - T[:3, 3]]))
        covs.append(C)
    emp = np.cov(np.array(errs).T)
    pred = np.mean(covs, axis=0)
    ratio = np.diag(emp) / np.diag(pred)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio


def _project(cam, T, X):
    T_co = inv_T(cam.T_palm_camera) @ T
    ps = X.reshape(-1, 3) @ T_co[:3, :3].T + T_co[:3, 3]
    uv = ps @ cam.K.T
    return (uv[:, :2] / uv[:, 2:3]).reshape(X.shape[:-1] + (2,))


def test_joint_fit_jacobian_matches_finite_differences():
    """The joint fit's analytic Jacobian (rotation in camera axes about the object origin,
    translation, edge offset) against central differences of the same residuals."""
    from scipy.spatial.transform import Rotation

    from workbench.vision.markerset import MarkerSetEstimator

    def _rodrigues(v):
        return Rotation.from_rotvec(v).as_matrix()

    surf, ms = _box_set()
    cam = _camera()
    est = MarkerSetEstimator(cam, ms)
    X, D = est._X[:3].reshape(-1, 3), est._D[:3].reshape(-1, 3)
    T = make_T(rot_z(np.radians(30)) @ rot_x(np.radians(-15)), [0.004, 0.0, 0.01])
    x = _project(cam, T, est._X[:3]).reshape(-1, 2) + 0.3
    T_co = inv_T(cam.T_palm_camera) @ T
    R, t, b = T_co[:3, :3], T_co[:3, 3], 2e-4
    r0, J = est._residuals(R, t, b, X, D, x, 7)
    h = 1e-7
    num = np.empty_like(J)
    for j in range(7):
        e = np.zeros(7)
        e[j] = h
        rp = est._residuals(_rodrigues(e[:3]) @ R, t + e[3:6], b + e[6], X, D, x, 7)[0]
        rm = est._residuals(_rodrigues(-e[:3]) @ R, t - e[3:6], b - e[6], X, D, x, 7)[0]
        num[:, j] = (rp - rm) / (2 * h)
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-4 * np.abs(J).max())


def test_edge_offset_keeps_a_uniform_edge_shift_out_of_the_tilt():
    """Two coplanar labels seen near head-on whose black squares all look 0.08 px smaller
    (what gamma-encoded images and ink spread do to every edge alike): without the edge
    offset the joint fit turns the shift into a tilt about the line joining the labels; with
    it the pose stays within the noise of the truth (scipy Rotation as the reference)."""
    from scipy.spatial.transform import Rotation

    from workbench.markers import MarkerDefinition, place_marker
    from workbench.tactile.surfaces import Box
    from workbench.vision.markerset import MarkerSetEstimator, set_corners_object

    surf = Box((0.04, 0.04, 0.10))
    ms = tuple(
        place_marker(
            MarkerDefinition(
                f"m{i}", "DICT_4X4_50", i, 0.024, placement={"face": "-y", "offset": [0, z]}
            ),
            surf,
        )
        for i, z in ((1, 0.032), (2, -0.032))
    )
    cam = _camera(0.4)
    X = set_corners_object(ms)
    errs = {True: [], False: []}
    for a, c in [(20, 0), (15, 10), (25, -8), (18, 4)]:
        T = make_T(rot_x(np.radians(a)) @ rot_z(np.radians(c)), [0.01, 0.0, 0.005])
        uv = _project(cam, T, X)
        centre = uv.mean(axis=1, keepdims=True)
        d = (uv - centre) / np.linalg.norm(uv - centre, axis=2, keepdims=True)
        shrunk = uv - 0.08 * d  # every corner 0.08 px towards its marker's centre
        for on in (True, False):
            est = MarkerSetEstimator(cam, ms, edge_offset=on)
            f = est._joint([0, 1], [T], found_c={0: shrunk[0], 1: shrunk[1]})
            R_err = Rotation.from_matrix(f.T_palm_object[:3, :3] @ T[:3, :3].T)
            errs[on].append(np.degrees(R_err.magnitude()))
    assert max(errs[True]) < 0.05, errs
    assert min(errs[False]) > 0.15, errs  # the tilt the edge offset removes


@pytest.mark.render
@pytest.mark.parametrize("dictionary", ["DICT_APRILTAG_36h11", "DICT_APRILTAG_25h9"])
def test_apriltag_marker_detected_and_posed_on_a_rendered_frame(dictionary):
    from workbench.markers import APRILTAG_DICTIONARIES, dictionary_bits
    from workbench.vision import ArucoEstimator
    from workbench.vision.markerset import MarkerSetEstimator

    assert dictionary in APRILTAG_DICTIONARIES
    surf, ms = _box_set(dictionary=dictionary, size=0.018)
    assert (
        dictionary_bits(dictionary)
        == {"DICT_APRILTAG_36h11": 6, "DICT_APRILTAG_25h9": 5}[dictionary]
    )
    poses = _poses(6, 11)
    cam, frames = _render_set(ms, surf, poses)
    n_single = 0
    for T, f in zip(poses, frames, strict=True):
        e = ArucoEstimator(cam, ms[0], prior=T).estimate(f.rgb, t=0.0)
        if f.visible_fractions[0] == 1.0 and e.status == "ok":
            n_single += 1
            assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 3.0
            assert np.linalg.norm(e.T_palm_object[:3, 3] - T[:3, 3]) < 3e-3
        s = MarkerSetEstimator(cam, ms).estimate(f.rgb, t=0.0)
        assert s.status == "ok", s.reason
        assert rotation_error_deg(s.T_palm_object[:3, :3], T[:3, :3]) < 1.0
    assert n_single >= 3


def test_apriltag_in_a_scene_is_a_first_class_dictionary():
    d = _scene_dict()
    d["markers"][1] = {
        "dictionary": "DICT_APRILTAG_36h11",
        "id": 20,
        "size": 0.024,
        "face": "-y",
        "offset": [0.0, -0.032],
    }
    s = scene_from_dict(d, path="x.toml")
    assert s.markers[1].dictionary == "DICT_APRILTAG_36h11"
    d["markers"][1]["id"] = 100000
    with pytest.raises(SceneError, match=r"#2.*id: DICT_APRILTAG_36h11 holds ids 0\.\.586"):
        scene_from_dict(d, path="x.toml")


# --------------------------------------------------------------------------- printing


def test_markers_command_prints_a_sheet_per_face_at_true_scale(tmp_path):
    from PIL import Image

    from workbench.commands.markers import write_scene_sheets

    paths = write_scene_sheets(SCENES / "box_markers.toml", tmp_path, dpi=150)
    names = sorted(p.name for p in paths)
    assert "face_-y.png" in names and "face_-x.png" in names and "face_+z.png" in names
    assert "face_+x.png" not in names  # no label there
    assert (tmp_path / "sheets.pdf").is_file()
    img = np.asarray(Image.open(tmp_path / "face_-y.png").convert("L"))
    # the black squares at 150 dpi: a 24 mm marker is 24 / 25.4 * 150 = 141.7 px wide
    dark = img < 60
    cols = np.flatnonzero(dark.any(axis=0))
    runs = np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1)
    widths = [len(r) for r in runs]
    assert any(abs(w - 24 / 25.4 * 150) <= 3 for w in widths), widths


# --------------------------------------------------------------------------- comparison


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.parametrize("name", ["cylinder_markers", "box_markers"])
def test_fig5_on_marker_set_scenes_meets_the_targets(name, tmp_path):
    from workbench.pipeline import run_episode, write_outputs
    from workbench.sim import simulate

    res = run_episode(simulate(load_scene(SCENES / f"{name}.toml")))
    c = res.metrics["marker_set_comparison"]
    s = c["sources"]
    assert set(s) >= {"vision_single", "vision", "tactile_rigid", "fused"}
    # lost only while every marker is hidden
    assert c["lost_while_some_marker_whole"] == []
    assert s["vision"]["error_while_seen_deg"]["max"] < 10.0
    assert s["vision"]["fraction_lost"] < s["vision_single"]["fraction_lost"]
    assert (
        s["vision"]["error_while_seen_deg"]["max"]
        <= s["vision_single"]["error_while_seen_deg"]["max"]
    )
    write_outputs(res, tmp_path)
    assert (tmp_path / "fig5.png").is_file()
    # on the frames both visions see (the same moments), the set is at least as good
    both = s["vision"]["error_on_frames_both_visions_see_deg"]
    assert both["mean"] <= s["vision_single"]["error_on_frames_both_visions_see_deg"]["mean"]
    # (box_markers: 0.33 vs 0.21 deg before the set's corners came from every edge of each
    # marker and a fingertip-covered label's free edges joined the fit; 0.15 vs 0.21 after)
    assert (
        s["vision"]["error_while_seen_deg"]["mean"]
        <= s["vision_single"]["error_while_seen_deg"]["mean"]
    )


@pytest.mark.render
def test_detection_window_follows_fast_motion():
    """The set detects in a window around its last pose (the default): on a cube crossing
    the image at about 25 px a frame the window, grown by the last motion, still holds every
    marker, so from the third frame (the first with a motion measured) each frame gives what
    whole-image detection gives."""
    from workbench.vision.markerset import MarkerSetEstimator

    surf, ms = _box_set()
    poses = [
        make_T(rot_z(np.radians(-25 + 2.0 * k)) @ rot_x(np.radians(10)), [-0.06 + 0.016 * k, 0, 0])
        for k in range(8)
    ]
    cam, frames = _render_set(ms, surf, poses)
    kw = dict(prior=poses[0], max_jump_m=1.0, max_speed_m_s=100.0)
    win = MarkerSetEstimator(cam, ms, **kw)
    whole = MarkerSetEstimator(cam, ms, roi=False, **kw)
    H, W = frames[0].rgb.shape[:2]
    for k, (T, f) in enumerate(zip(poses, frames, strict=True)):
        t = k / 30.0
        if k >= 2:
            box = win._view_box(f.rgb.shape, t)
            assert box is not None and (box[2] - box[0]) * (box[3] - box[1]) < 0.5 * H * W
        a, b = win.estimate(f.rgb, t), whole.estimate(f.rgb, t)
        assert a.status == b.status == "ok", (k, a.reason, b.reason)
        if k < 2:
            continue
        assert a.markers_seen == b.markers_seen and len(a.markers_seen) >= 2, k
        np.testing.assert_allclose(a.T_palm_object, b.T_palm_object, atol=1e-9)
        assert rotation_error_deg(a.T_palm_object[:3, :3], T[:3, :3]) < 1.0
    # the motion the window followed: the cube's centre in the image [px a frame]
    c = np.array([(inv_T(cam.T_palm_camera) @ T)[:3, 3] for T in poses]) @ cam.K.T
    uv = c[:, :2] / c[:, 2:]
    assert np.linalg.norm(np.diff(uv, axis=0), axis=1).min() > 20.0
