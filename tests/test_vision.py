"""The ArUco vision estimator against ground truth.

Frames come from two independent generators: pyrender (the workbench's renderer, marked
``render``) and, for the tests of the pose logic, OpenCV's ``warpPerspective`` of the marker
image through the true pose's homography (no rendering involved).
"""

from __future__ import annotations

import numpy as np
import pytest

from workbench.episode import CameraSpec, MarkerSpec
from workbench.errors import VisionError
from workbench.geometry import inv_T, make_T, rot_x, rot_y, rot_z, rotation_error_deg
from workbench.markers import marker_corners_marker, marker_image
from workbench.vision import ArucoEstimator

R_PALM_CAMERA = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _camera(distance=0.4):
    return CameraSpec.kinect_like(make_T(R_PALM_CAMERA, [0.0, -distance, 0.0]))


def _marker(size=0.03, marker_id=7, dictionary="DICT_4X4_50"):
    # marker on the -y face of a 5 cm box: z out along -y, y up along +z
    R = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    return MarkerSpec(dictionary, marker_id, size, make_T(R, [0.0, -0.0253, 0.0]))


def synthetic_view(camera, marker, T_palm_object, *, noise=0.0, seed=0, bg=110, ss=4):
    """RGB image of the marker (with a one-module quiet zone) at the true pose, by a
    homography warp at ``ss`` x the resolution, area-averaged down (anti-aliased): an image
    generator independent of the renderer."""
    import cv2

    img = marker_image(marker.dictionary, marker.id, module_px=40, margin_modules=1.0)
    n = img.shape[0]
    bits = n // 40 - 4
    half = 0.5 * marker.size * (bits + 4) / (bits + 2)
    corners_m = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    T_cm = inv_T(camera.T_palm_camera) @ T_palm_object @ marker.T_object_marker
    ps = corners_m @ T_cm[:3, :3].T + T_cm[:3, 3]
    uv = ps @ camera.K.T
    uv = uv[:, :2] / uv[:, 2:3]
    # pixel centres at integers: low-res pixel u covers [u - 0.5, u + 0.5], which is ss high-res
    # pixels whose centres are ss * u + (ss - 1) / 2 + k - (ss - 1)
    uv_hi = (ss * uv + (ss - 1) / 2.0).astype(np.float32)
    src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
    H = cv2.getPerspectiveTransform(src, uv_hi)
    size = (camera.width * ss, camera.height * ss)
    hi = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR, borderValue=bg)
    mask = cv2.warpPerspective(np.full_like(img, 255), H, size, flags=cv2.INTER_LINEAR)
    hi = (hi.astype(np.float32) * mask + bg * (255.0 - mask)) / 255.0
    out = cv2.resize(hi, (camera.width, camera.height), interpolation=cv2.INTER_AREA).astype(
        np.float64
    )
    if noise:
        out += np.random.default_rng(seed).normal(0, noise, out.shape)
    g = np.clip(out, 0, 255).astype(np.uint8)
    return np.dstack([g, g, g])


def _true_corners(camera, marker, T):
    T_cm = inv_T(camera.T_palm_camera) @ T @ marker.T_object_marker
    ps = marker_corners_marker(marker.size) @ T_cm[:3, :3].T + T_cm[:3, 3]
    uv = ps @ camera.K.T
    return uv[:, :2] / uv[:, 2:3]


# --------------------------------------------------------------------------- pose logic


def test_full_view_synthetic_pose_matches_truth():
    cam, mk = _camera(), _marker()
    rng = np.random.default_rng(1)
    rot, trans = [], []
    for k in range(20):
        T = make_T(
            rot_z(np.radians(rng.uniform(-45, 45))) @ rot_x(np.radians(rng.uniform(-20, 20))),
            rng.uniform(-0.02, 0.02, 3),
        )
        prior = T @ make_T(rot_z(np.radians(2.0)), [0, 0, 0])  # e.g. the last frame's pose
        est = ArucoEstimator(cam, mk, prior=prior)
        e = est.estimate(synthetic_view(cam, mk, T, noise=2.0, seed=k), t=0.0)
        assert e.status == "ok", e.reason
        rot.append(rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]))
        trans.append(np.linalg.norm(e.T_palm_object[:3, 3] - T[:3, 3]))
        assert e.reprojection_error_px < 0.6
        # viewing angle: the marker normal against the line of sight, from the true pose
        T_cm = inv_T(cam.T_palm_camera) @ T @ mk.T_object_marker
        ray = T_cm[:3, 3] / np.linalg.norm(T_cm[:3, 3])
        view = np.degrees(np.arccos(abs(T_cm[:3, 2] @ ray)))
        assert e.view_angle_deg == pytest.approx(view, abs=1.5)
    # A 30 mm marker 0.4 m away spans ~40 px. Nearly head-on a 0.3 px corner error tilts the
    # pose by ~7 deg (error ~ distance^2 / (f side^2)); the edge-line corners are within ~0.1 px.
    assert np.median(rot) < 0.6 and max(rot) < 2.5, rot
    assert max(trans) < 0.002, trans


def test_edge_line_corners_beat_opencv_subpix_on_oblique_views():
    """Anti-aliased synthetic views 25-55 deg off-axis: the estimator's edge-line corners are
    within a fraction of a pixel of the truth, well inside OpenCV's sub-pixel corners'."""
    from workbench.vision import make_detector

    cam, mk = _camera(), _marker()
    standard = make_detector(mk.dictionary, refine="subpix")
    rng = np.random.default_rng(5)
    err_edges, err_subpix = [], []
    for k in range(12):
        a = np.radians(rng.uniform(25, 55)) * rng.choice([-1, 1])
        T = make_T(rot_z(a) @ rot_x(np.radians(rng.uniform(-15, 15))), [0.0, 0.0, 0.0])
        img = synthetic_view(cam, mk, T, noise=1.0, seed=k)
        truth = _true_corners(cam, mk, T)
        e = ArucoEstimator(cam, mk, prior=T).estimate(img, t=0.0)
        assert e.status == "ok", e.reason
        err_edges.append(np.abs(e.corners_px - truth).max())
        raw, _, _ = standard.detectMarkers(img)
        err_subpix.append(np.abs(raw[0].reshape(4, 2) - truth).max())
    assert np.median(err_edges) < 0.2 and max(err_edges) < 0.4, err_edges
    assert np.median(err_edges) < 0.5 * np.median(err_subpix), (err_edges, err_subpix)


def test_ambiguity_resolved_by_the_previous_pose():
    """Nearly head-on, far and small: the two IPPE solutions have close errors and the lowest
    error one is often the mirrored tilt. With a prior near the truth the estimator takes the
    solution nearer the truth (both solutions recomputed here with OpenCV from the corners)."""
    import cv2

    cam, mk = _camera(distance=0.6), _marker(size=0.025)
    rng = np.random.default_rng(7)
    picked_true = picked_true_lowest = n_amb = 0
    err_prior, err_lowest = [], []
    for k in range(40):
        tilt = np.radians(rng.uniform(6, 14)) * rng.choice([-1, 1])
        T = make_T(rot_z(tilt) @ rot_x(np.radians(rng.uniform(-3, 3))), [0, 0, 0])
        img = synthetic_view(cam, mk, T, noise=2.0, seed=100 + k)
        prior = T @ make_T(rot_z(np.radians(rng.uniform(-2, 2))), [0, 0, 0])
        with_prior = ArucoEstimator(cam, mk, prior=prior).estimate(img, t=0.0)
        lowest = ArucoEstimator(cam, mk, ambiguity_ratio=0.0).estimate(img, t=0.0)
        if with_prior.status != "ok" or lowest.status != "ok" or not with_prior.ambiguous:
            continue
        n_amb += 1
        _, rvecs, _, _ = cv2.solvePnPGeneric(
            marker_corners_marker(mk.size),
            with_prior.corners_px,
            cam.K,
            cam.dist,
            flags=cv2.SOLVEPNP_IPPE_SQUARE,
        )
        R_true = (inv_T(cam.T_palm_camera) @ T @ mk.T_object_marker)[:3, :3]
        Rs = [cv2.Rodrigues(r)[0] for r in rvecs]
        best = int(np.argmin([rotation_error_deg(R, R_true) for R in Rs]))
        picked_true += np.allclose(with_prior.T_camera_marker[:3, :3], Rs[best], atol=1e-9)
        picked_true_lowest += np.allclose(lowest.T_camera_marker[:3, :3], Rs[best], atol=1e-9)
        err_prior.append(rotation_error_deg(with_prior.T_palm_object[:3, :3], T[:3, :3]))
        err_lowest.append(rotation_error_deg(lowest.T_palm_object[:3, :3], T[:3, :3]))
    assert n_amb >= 15, "the scenario must be ambiguous (IPPE error ratio < 3)"
    assert picked_true >= 0.9 * n_amb
    assert picked_true_lowest <= 0.8 * n_amb, "the lowest-error choice must flip sometimes"
    assert np.mean(err_prior) < np.mean(err_lowest)


def test_tracking_roi_gives_the_whole_image_result():
    """Detection in a window around the last corners (the default) finds what whole-image
    detection finds, and falls back to the whole image when the marker left the window."""
    cam, mk = _camera(), _marker()
    Ts = [make_T(rot_z(np.radians(-20 + 4 * k)), [0.002 * k, 0.0, 0.0]) for k in range(8)]
    Ts.append(make_T(rot_z(0.1), [0.09, 0.0, 0.06]))  # jumps far across the image
    roi = ArucoEstimator(cam, mk, prior=Ts[0], max_jump_m=1.0, max_speed_m_s=100.0)
    whole = ArucoEstimator(cam, mk, prior=Ts[0], roi=False, max_jump_m=1.0, max_speed_m_s=100.0)
    for k, T in enumerate(Ts):
        img = synthetic_view(cam, mk, T, noise=1.0, seed=k)
        a, b = roi.estimate(img, t=0.1 * k), whole.estimate(img, t=0.1 * k)
        assert a.status == b.status == "ok", (k, a.reason, b.reason)
        np.testing.assert_allclose(a.corners_px, b.corners_px, atol=0.02)
        assert rotation_error_deg(a.T_palm_object[:3, :3], T[:3, :3]) < 2.0


def test_jump_from_last_pose_is_rejected():
    cam, mk = _camera(), _marker()
    est = ArucoEstimator(cam, mk, max_jump_deg=8.0, max_speed_deg_s=90.0)
    T0 = make_T(rot_z(np.radians(30)), [0, 0, 0])
    T1 = make_T(rot_z(np.radians(-10)), [0, 0, 0])
    assert est.estimate(synthetic_view(cam, mk, T0), t=0.0).status == "ok"
    e = est.estimate(synthetic_view(cam, mk, T1), t=0.033)
    assert (e.status, e.reason, e.T_palm_object) == ("lost", "jump", None)
    # long after the last trusted pose the jump check no longer applies
    assert est.estimate(synthetic_view(cam, mk, T1), t=2.0).status == "ok"


def test_not_found_cases_give_no_pose():
    cam, mk = _camera(), _marker()
    blank = np.full((480, 640, 3), 120, np.uint8)
    e = ArucoEstimator(cam, mk).estimate(blank, t=0.0)
    assert (e.status, e.reason, e.T_palm_object) == ("lost", "not_found", None)
    T = make_T(rot_z(0.2), [0, 0, 0])
    other_id = synthetic_view(cam, _marker(marker_id=3), T)
    assert ArucoEstimator(cam, mk).estimate(other_id).reason == "not_found"
    # the dictionary is the scene's, not a constant: a 6x6 spec does not see the 4x4 marker
    six = _marker(dictionary="DICT_6X6_250")
    assert ArucoEstimator(cam, six).estimate(synthetic_view(cam, mk, T)).reason == "not_found"
    # but it sees a 6x6 marker
    assert ArucoEstimator(cam, six).estimate(synthetic_view(cam, six, T)).status == "ok"


def test_opencv5_ids_without_corners_is_not_found():
    cam, mk = _camera(), _marker()
    est = ArucoEstimator(cam, mk)

    class Fake:
        def detectMarkers(self, image):  # noqa: N802 - OpenCV's name
            return (), np.array([[7]], dtype=np.int32), ()

    est.detector = Fake()
    e = est.estimate(np.zeros((480, 640, 3), np.uint8))
    assert (e.status, e.reason) == ("lost", "not_found")


def test_bad_input_raises():
    est = ArucoEstimator(_camera(), _marker())
    with pytest.raises(VisionError, match="uint8"):
        est.estimate(np.zeros((480, 640), np.float32))
    with pytest.raises(VisionError):
        ArucoEstimator(_camera(), "DICT_4X4_50")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- rendered frames


def _scene_renderer(links=(), **kw):
    from workbench.render import SceneRenderer
    from workbench.tactile.surfaces import Box

    return SceneRenderer(_camera(), Box([0.05, 0.05, 0.08]), _marker(), hand_links=links, **kw)


@pytest.mark.render
def test_rendered_full_view_pose_within_a_few_degrees_and_mm():
    rng = np.random.default_rng(2)
    rot, trans = [], []
    with _scene_renderer(noise_std=2.0) as r:
        for k in range(15):
            T = make_T(
                rot_z(np.radians(rng.uniform(-40, 40))) @ rot_x(np.radians(rng.uniform(-15, 15))),
                rng.uniform(-0.02, 0.02, 3),
            )
            f = r.render(T, noise_seed=k)
            assert f.visible_fraction == 1.0
            e = ArucoEstimator(r.camera, r.marker, prior=T).estimate(f.rgb, t=0.0)
            assert e.status == "ok", e.reason
            rot.append(rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]))
            trans.append(1000 * np.linalg.norm(e.T_palm_object[:3, 3] - T[:3, 3]))
    assert max(rot) < 4.0 and np.mean(rot) < 2.5, rot
    assert max(trans) < 6.0, trans


def _finger_links(n=3):
    import trimesh

    return [(f"finger{k}", trimesh.creation.capsule(height=0.05, radius=0.009)) for k in range(n)]


@pytest.mark.render
def test_fingers_covering_the_marker_give_lost_never_a_pose():
    rng = np.random.default_rng(4)
    fractions = []
    with _scene_renderer(_finger_links(), noise_std=2.0) as r:
        for k in range(30):
            # three fingers across the marker face, 1-2 cm in front of it, roughly vertical
            poses = {
                f"finger{j}": make_T(
                    rot_y(rng.uniform(-0.4, 0.4)) @ rot_x(rng.uniform(-0.2, 0.2)),
                    [rng.uniform(-0.025, 0.025), -0.04 - 0.005 * j, rng.uniform(-0.03, 0.0)],
                )
                for j in range(3)
            }
            f = r.render(
                make_T(rot_z(np.radians(rng.uniform(-20, 20))), [0, 0, 0]),
                link_poses=poses,
                noise_seed=k,
            )
            e = ArucoEstimator(r.camera, r.marker, prior=np.eye(4)).estimate(f.rgb, t=0.0)
            fractions.append(f.visible_fraction)
            if f.visible_fraction < 0.7:
                assert e.status == "lost" and e.T_palm_object is None, (f.visible_fraction, e)
    fractions = np.array(fractions)
    assert np.sum(fractions < 0.5) >= 10  # mostly hidden frames were tested


@pytest.mark.render
def test_partly_covered_marker_with_a_pulled_corner_is_caught():
    """A fingertip at a corner: standard ArUco often still finds the marker, with that corner
    pulled onto the finger's outline by pixels; the estimator must not report the pose that
    implies: it reports "lost", or (rarely) corners recovered to the truth by its edge fit."""
    import trimesh

    from workbench.vision import make_detector

    standard = make_detector("DICT_4X4_50", refine="subpix")
    rng = np.random.default_rng(0)
    links = [("tip", trimesh.creation.capsule(height=0.06, radius=0.008))]
    pulled = []
    clean_ok = 0
    with _scene_renderer(links, noise_std=2.0) as r:
        for k in range(80):
            corner = np.array([rng.choice([-1, 1]) * 0.015, rng.choice([-1, 1]) * 0.015])
            cx, cz = corner + rng.uniform(-0.011, 0.011, 2)
            Rl = rot_y(rng.uniform(-np.pi, np.pi))
            p = np.array([cx, -0.035, cz]) - Rl @ np.array([0, 0, 0.038])
            T = make_T(rot_z(rng.uniform(-0.4, 0.4)) @ rot_x(rng.uniform(-0.2, 0.2)), [0, 0, 0])
            f = r.render(T, link_poses={"tip": make_T(Rl, p)}, noise_seed=k)
            # what standard ArUco (OpenCV's detector with sub-pixel corners) finds
            raw, ids, _ = standard.detectMarkers(f.rgb)
            if ids is None or len(raw) == 0 or r.marker.id not in ids.ravel():
                continue
            k_id = int(np.flatnonzero(ids.ravel() == r.marker.id)[0])
            err = np.abs(raw[k_id].reshape(4, 2) - f.corners_px).max()
            e = ArucoEstimator(r.camera, r.marker, prior=T).estimate(f.rgb, t=0.0)
            if err > 2.0:
                pulled.append((err, e.status, e.reason))
                if e.status == "ok":
                    # not the pose the pulled corner implies: the edge-line fit recovered the
                    # true corners from the straight, unhidden parts of the edges
                    assert np.abs(e.corners_px - f.corners_px).max() < 0.5, (err, e)
                    assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 3.0
                else:
                    assert e.T_palm_object is None
        # the same poses without the finger: trusted
        for k in range(20):
            T = make_T(rot_z(rng.uniform(-0.4, 0.4)) @ rot_x(rng.uniform(-0.2, 0.2)), [0, 0, 0])
            f = r.render(
                T, link_poses={"tip": make_T(np.eye(3), [0.5, 0.0, 0.0])}, noise_seed=1000 + k
            )
            clean_ok += (
                ArucoEstimator(r.camera, r.marker, prior=T).estimate(f.rgb, t=0.0).status == "ok"
            )
    assert len(pulled) >= 5, f"the sweep must produce found-but-pulled detections: {pulled}"
    assert sum(p[1] == "lost" for p in pulled) >= len(pulled) // 2, pulled
    assert clean_ok == 20


# --------------------------------------------------------------------------- streams


def _frames(cam, mk, n=6):
    Ts = [make_T(rot_z(np.radians(-20 + 8 * k)), [0.0, 0.0, 0.002 * k]) for k in range(n)]
    return Ts, [synthetic_view(cam, mk, T, noise=1.0, seed=k) for k, T in enumerate(Ts)]


def test_image_folder_and_video_streams(tmp_path):
    import cv2

    from workbench.vision import ImageFolderSource, VideoFileSource, track_stream

    cam, mk = _camera(), _marker()
    Ts, imgs = _frames(cam, mk)
    folder = tmp_path / "imgs"
    folder.mkdir()
    with open(folder / "frames.csv", "w") as f:
        f.write("t,file\n")
        for k, img in enumerate(imgs):
            cv2.imwrite(str(folder / f"f{k:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            f.write(f"{0.1 * k:.3f},f{k:03d}.png\n")
    src = ImageFolderSource(folder)
    np.testing.assert_allclose(src.times, 0.1 * np.arange(len(imgs)))
    got = list(track_stream(src, ArucoEstimator(cam, mk, prior=Ts[0])))
    direct = ArucoEstimator(cam, mk, prior=Ts[0])
    for k, (e, T) in enumerate(zip(got, Ts, strict=True)):
        assert e.status == "ok" and e.t == pytest.approx(0.1 * k)
        # PNG is lossless: the stream gives what the in-memory image gives
        np.testing.assert_allclose(e.T_palm_object, direct.estimate(imgs[k], 0.1 * k).T_palm_object)
        assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 8.0
    (folder / "frames.csv").unlink()
    with pytest.raises(VisionError, match="fps"):
        ImageFolderSource(folder)
    assert len(ImageFolderSource(folder, fps=30.0)) == len(imgs)

    video = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    for img in imgs:
        w.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    w.release()
    vs = VideoFileSource(video)
    assert len(vs) == len(imgs)
    got = list(track_stream(vs, ArucoEstimator(cam, mk, prior=Ts[0])))
    vs.close()
    assert sum(e.status == "ok" for e in got) >= len(imgs) - 1
    for e, T in zip(got, Ts, strict=True):
        if e.status == "ok":
            assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 8.0


def test_load_camera_toml_and_opencv(tmp_path):
    import cv2

    from workbench.vision import LiveCamera, load_camera

    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    p = tmp_path / "cam.toml"
    p.write_text(
        "[camera]\nwidth = 640\nheight = 480\n"
        f"K = {K.tolist()}\ndist = [0.01, 0.0, 0.0, 0.0, 0.0]\nfps = 15\n"
    )
    c = load_camera(p)
    np.testing.assert_allclose(c.K, K)
    assert c.fps == 15 and c.dist[0] == 0.01
    y = tmp_path / "calib.yaml"
    fs = cv2.FileStorage(str(y), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 800)
    fs.write("image_height", 600)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.array([[0.1, -0.05, 0, 0, 0]]))
    fs.release()
    c = load_camera(y)
    assert (c.width, c.height) == (800, 600)
    np.testing.assert_allclose(c.dist, [0.1, -0.05, 0, 0, 0])
    with pytest.raises(VisionError, match="missing keys"):
        bad = tmp_path / "bad.toml"
        bad.write_text("[camera]\nwidth = 640\n")
        load_camera(bad)
    with pytest.raises(VisionError, match="cannot open camera"):
        LiveCamera(str(tmp_path / "no-such-device"))


def test_flip_the_corners_prefer_is_not_taken_against_the_last_decided_pose():
    """A still marker seen 9 deg from head-on. Two frames with its true corners give decided
    poses; the third frame's corners are those IPPE's mirrored solution projects (what a
    fraction of a pixel of corner error does near head-on, as on the clipped-white frames of
    docs/vision-real-cameras.md), so that solution's reprojection error is ~0 and the true
    one's large: decisive by the errors alone. With the jump limit wide enough to let it
    through, the estimator without the flip check takes the mirrored pose; with it the frame is
    ``ambiguous`` ("flip"), no pose, one candidate at the truth, and the next true frame is
    posed again. (The candidates are recomputed here with OpenCV; truth is the pose drawn.)"""
    import cv2

    cam, mk = _camera(), _marker()
    T = make_T(rot_z(np.radians(9.0)) @ rot_x(np.radians(2.0)), [0.0, 0.0, 0.0])
    c_true = _true_corners(cam, mk, T)
    obj = marker_corners_marker(mk.size)
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
        obj, c_true, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    assert n == 2
    R_cm_true = (inv_T(cam.T_palm_camera) @ T @ mk.T_object_marker)[:3, :3]
    k_flip = int(np.argmax([rotation_error_deg(cv2.Rodrigues(r)[0], R_cm_true) for r in rvecs[:2]]))
    c_flip = cv2.projectPoints(obj, rvecs[k_flip], tvecs[k_flip], cam.K, cam.dist)[0].reshape(4, 2)
    sep = rotation_error_deg(cv2.Rodrigues(rvecs[k_flip])[0], R_cm_true)
    assert 12.0 < sep < 30.0, sep  # a flip, not noise; beyond the midpoint rule
    img = synthetic_view(cam, mk, T, noise=1.0)

    class Fake:
        corners = c_true

        def detectMarkers(self, image):  # noqa: N802 - OpenCV's name
            return (self.corners[None].astype(np.float32),), np.array([[7]], np.int32), ()

    def run(**kw):
        est = ArucoEstimator(cam, mk, refine="none", roi=False, max_jump_deg=40.0, **kw)
        est.detector = Fake()
        out = []
        for i, c in enumerate([c_true, c_true, c_flip, c_true]):
            est.detector.corners = c
            out.append(est.estimate(img, t=i / 30.0))
        return out

    off = run(flip_check=False)
    on = run()
    assert [e.status for e in off[:2]] == [e.status for e in on[:2]] == ["ok", "ok"]
    for e in on[:2]:
        assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 1.0
    assert off[2].status == "ok" and not off[2].ambiguous  # decisive by the errors
    assert rotation_error_deg(off[2].T_palm_object[:3, :3], T[:3, :3]) > 10.0
    e = on[2]
    assert (e.status, e.reason, e.T_palm_object) == ("ambiguous", "flip", None)
    errs = [rotation_error_deg(C[:3, :3], T[:3, :3]) for C in e.Ts_palm_object_candidates]
    assert min(errs) < 1.0 and max(errs) > 10.0, errs
    assert on[3].status == "ok"
    assert rotation_error_deg(on[3].T_palm_object[:3, :3], T[:3, :3]) < 1.0


def test_detect_markers_grey_conversion_gives_the_detectors_own_result():
    """``detect_markers`` turns a colour window grey itself: the ids and corners are exactly
    those of the detector given the colour image (which converts it inside), on noisy
    synthetic views, whole image and windows, for a colour image with unequal channels."""
    from workbench.vision.aruco import detect_markers, make_detector

    cam, mk = _camera(0.35), _marker(0.03)
    det = make_detector(mk.dictionary, refine="edges")
    rng = np.random.default_rng(5)
    n = 0
    for k in range(6):
        T = make_T(
            rot_x(np.radians(rng.uniform(-30, 30))) @ rot_z(np.radians(rng.uniform(-40, 40))),
            [0, 0, 0],
        )
        img = synthetic_view(cam, mk, T, noise=3.0, seed=k)
        img[:, :, 0] = np.clip(img[:, :, 0].astype(int) * 0.8 + 20, 0, 255).astype(np.uint8)  # tint
        for box in (None, (150, 100, 500, 400), (200, 120, 460, 380)):
            ids, corners = detect_markers(det, img, box)
            view = img if box is None else img[box[1] : box[3], box[0] : box[2]]
            c_ref, ids_ref, _ = det.detectMarkers(view)
            assert len(ids) == (0 if ids_ref is None else len(ids_ref))
            if len(ids):
                off = np.zeros(2) if box is None else np.array(box[:2], float)
                np.testing.assert_array_equal(ids, np.asarray(ids_ref).ravel())
                np.testing.assert_array_equal(corners, np.asarray(c_ref).reshape(-1, 4, 2) + off)
                n += 1
    assert n >= 12
