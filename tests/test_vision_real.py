"""Vision on real cameras: a real photo, lens distortion, calibration files, the camera model,
ambiguity, the vision sweep.

References are independent of the code under test: OpenCV's own detector and its tutorial
test's gold corners for the real photo, ``cv2.projectPoints`` / ``cv2.undistort`` for lens
distortion, the true pose of synthetic and rendered views.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from workbench.episode import CameraSpec, MarkerSpec
from workbench.errors import SceneError, VisionError
from workbench.geometry import make_T, rot_x, rot_z, rotation_error_deg
from workbench.vision import ArucoEstimator, load_camera, read_calibration

#: Corners of the six markers in OpenCV's tutorial photo, from OpenCV's own test
#: (opencv modules/objdetect/test/test_arucodetection.cpp, CV_ArucoTutorial
#: can_find_singlemarkersoriginal; Apache-2.0): id -> 4 corners (x, y), OpenCV's order.
GOLD_CORNERS = {
    40: [359, 310, 404, 310, 410, 350, 362, 350],
    98: [427, 255, 469, 256, 477, 289, 434, 288],
    62: [233, 273, 190, 273, 196, 241, 237, 241],
    23: [298, 185, 334, 186, 335, 212, 297, 211],
    124: [425, 163, 430, 186, 394, 186, 390, 162],
    203: [195, 155, 230, 155, 227, 178, 190, 178],
}


def _photo(shared_dir):
    import cv2

    d = shared_dir / "real_photos"
    img = cv2.imread(str(d / "singlemarkersoriginal.jpg"), cv2.IMREAD_COLOR)
    assert img is not None
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    # the calibration file has no image size: it comes from the photo
    cam = load_camera(d / "tutorial_camera_params.yml", image_size=(rgb.shape[1], rgb.shape[0]))
    return rgb, cam


def test_real_photo_every_marker_posed_corners_match_opencv_no_flip(shared_dir):
    """OpenCV's tutorial photo (JPEG, phone camera, six 6x6 markers in full view): every marker
    is detected and posed, none lost nor ambiguous; the corners agree with bare OpenCV's and
    with the gold corners of OpenCV's own test; the six poses lie on one flat sheet (their
    normals agree within a few degrees: no flip) and agree with bare OpenCV's."""
    import cv2

    from workbench.vision import make_detector
    from workbench.vision.aruco import bare_opencv_pose

    rgb, cam = _photo(shared_dir)
    bare = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), cv2.aruco.DetectorParameters()
    )
    subpix = make_detector("DICT_6X6_250", refine="subpix")
    sub_c, sub_ids, _ = subpix.detectMarkers(rgb)
    sub = {int(i): c.reshape(4, 2) for i, c in zip(sub_ids.ravel(), sub_c, strict=True)}
    normals, diffs_bare, offsets = [], [], []
    for marker_id, gold in GOLD_CORNERS.items():
        mk = MarkerSpec("DICT_6X6_250", marker_id, 0.05, np.eye(4))  # the tutorial's 5 cm
        e = ArucoEstimator(cam, mk).estimate(rgb, t=0.0)
        assert e.status == "ok", (marker_id, e.reason, e)
        c_bare, T_bare = bare_opencv_pose(bare, rgb, mk, cam)
        gold = np.array(gold, float).reshape(4, 2)
        np.testing.assert_allclose(c_bare, gold, atol=1.0)  # bare OpenCV is the gold
        # without refinement OpenCV's corners are contour pixels: whole pixel positions, so a
        # sub-pixel corner differs from them by up to half a pixel a coordinate on top of the
        # contour's inward bias (why one of the 24 is more than 1 px from them)
        np.testing.assert_array_equal(c_bare, np.round(c_bare))
        d = np.abs(e.corners_px - c_bare).max()
        diffs_bare.append(d)
        # OpenCV's contour corners sit on the dark pixels, inward of the edge (0.58 px on
        # synthetic views with known truth, test below); the edge-line corners are outward
        cen = gold.mean(axis=0)
        rad = (gold - cen) / np.linalg.norm(gold - cen, axis=1)[:, None]
        offsets.append(float(((e.corners_px - c_bare) * rad).sum(axis=1).mean()))
        assert np.abs(e.corners_px - sub[marker_id]).max() < 0.8
        assert rotation_error_deg(e.T_camera_marker[:3, :3], T_bare[:3, :3]) < 5.0
        normals.append(e.T_camera_marker[:3, 2])
    assert max(diffs_bare) < 1.15, diffs_bare
    assert np.sum(np.array(diffs_bare) < 1.0) >= 5, diffs_bare
    assert 0.2 < np.mean(offsets) < 0.8, offsets
    N = np.array(normals)
    m = N.mean(axis=0) / np.linalg.norm(N.mean(axis=0))
    assert np.degrees(np.arccos(np.clip(N @ m, -1, 1))).max() < 6.0


def test_opencv_contour_corners_are_inward_of_the_truth():
    """Why the real photo's corners differ from bare OpenCV's by ~0.5 px: on anti-aliased
    synthetic views (true corners known) bare ``detectMarkers`` corners lie inward of the
    truth by about half a pixel, the edge-line corners within ~0.2 px."""
    import cv2
    from test_vision import _camera, _marker, _true_corners, synthetic_view

    from workbench.vision.aruco import bare_opencv_pose

    cam, mk = _camera(0.8), _marker(dictionary="DICT_6X6_250", marker_id=23)
    bare = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), cv2.aruco.DetectorParameters()
    )
    rng = np.random.default_rng(0)
    inward, ours = [], []
    for k in range(8):
        T = make_T(rot_z(np.radians(rng.uniform(-40, 40))), rng.uniform(-0.04, 0.04, 3))
        img = synthetic_view(cam, mk, T, noise=2, seed=k)
        truth = _true_corners(cam, mk, T)
        c, _ = bare_opencv_pose(bare, img, mk, cam)
        e = ArucoEstimator(cam, mk, prior=T).estimate(img, 0.0)
        rad = (truth - truth.mean(0)) / np.linalg.norm(truth - truth.mean(0), axis=1)[:, None]
        inward.append(float(-((c - truth) * rad).sum(axis=1).mean()))
        ours.append(np.abs(e.corners_px - truth).max())
    assert 0.3 < np.mean(inward) < 0.8, inward
    assert np.median(ours) < 0.3, ours


# --------------------------------------------------------------------------- distortion


def _distorted_camera(dist=(0.25, -0.6, 0.002, -0.001, 3.0)):
    R = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    c = CameraSpec.kinect_like(make_T(R, [0.0, -0.4, 0.0]))
    import dataclasses

    return dataclasses.replace(c, dist=np.array(dist))


def test_distortion_remap_puts_points_where_opencv_projects_them():
    """A dot drawn in the ideal image appears, after the camera model's remap, where
    ``cv2.projectPoints`` with the distortion puts the same 3D ray; and ``cv2.undistort`` of
    the distorted image gives back the ideal one."""
    import cv2

    from workbench.render.realcam import RealCameraModel, distort_points

    cam = _distorted_camera()
    ideal = np.full((480, 640, 3), 40, np.uint8)
    pts = np.array([[100.0, 80.0], [560.0, 400.0], [320.0, 240.0], [500.0, 120.0]])
    for u, v in pts:
        cv2.circle(ideal, (int(u), int(v)), 6, (255, 255, 255), -1, lineType=cv2.LINE_AA)
    out = RealCameraModel().apply(ideal, cam, rng=np.random.default_rng(0))
    g = out[..., 0].astype(float)
    K = cam.K
    rays = np.column_stack([(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1]])
    expect, _ = cv2.projectPoints(
        np.column_stack([rays, np.ones(len(rays))]), np.zeros(3), np.zeros(3), K, cam.dist
    )
    expect = expect.reshape(-1, 2)
    np.testing.assert_allclose(distort_points(cam, pts), expect, atol=1e-6)
    for e in expect:
        x0, y0 = int(e[0]) - 12, int(e[1]) - 12
        patch = g[y0 : y0 + 25, x0 : x0 + 25] - 40.0
        ys, xs = np.mgrid[y0 : y0 + 25, x0 : x0 + 25]
        c = np.array([(patch * xs).sum(), (patch * ys).sum()]) / patch.sum()
        assert np.abs(c - e).max() < 0.3, (c, e)
    back = cv2.undistort(out, K, cam.dist)
    core = (slice(120, 360), slice(160, 480))
    assert np.abs(back[core].astype(float) - ideal[core]).mean() < 2.0


def test_pose_through_a_strongly_distorted_lens():
    """Marker near the image corner of a strongly distorted lens (k1 0.25, k3 3): the edges
    are curved in the image; fitted in undistorted coordinates the pose is right."""
    from test_vision import _marker, synthetic_view

    from workbench.render.realcam import RealCameraModel

    cam = _distorted_camera()
    ideal_cam = CameraSpec.kinect_like(cam.T_palm_camera)
    mk = _marker()
    model = RealCameraModel()
    rng = np.random.default_rng(3)
    errs = []
    for k in range(8):
        T = make_T(
            rot_z(np.radians(rng.uniform(-30, 30))) @ rot_x(np.radians(rng.uniform(-10, 10))),
            [rng.choice([-1, 1]) * 0.11, 0.0, rng.choice([-1, 1]) * 0.08],
        )
        img = model.apply(synthetic_view(ideal_cam, mk, T, noise=1.0, seed=k), cam, rng=rng)
        e = ArucoEstimator(cam, mk, prior=T).estimate(img, 0.0)
        assert e.status == "ok", (k, e.reason)
        errs.append(rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]))
        assert np.linalg.norm(e.T_palm_object[:3, 3] - T[:3, 3]) < 0.003
    assert max(errs) < 3.0, errs


def test_camera_model_effects_and_keys():
    from workbench.render.realcam import RealCameraModel

    cam = CameraSpec.kinect_like(np.eye(4))
    img = np.full((480, 640, 3), 128, np.uint8)
    rng = np.random.default_rng(0)
    assert np.array_equal(RealCameraModel().apply(img, cam, rng=rng), img)
    noisy = RealCameraModel(full_well=2000.0, read_noise=2.0).apply(img, cam, rng=rng)
    # shot + read noise: var = 2^2 + 128 * 255 / 2000
    assert np.std(noisy.astype(float)) == pytest.approx(math.sqrt(4 + 128 * 255 / 2000), rel=0.05)
    vig = RealCameraModel(vignetting=0.5).apply(img, cam, rng=rng)
    assert vig[240, 320, 0] == 128 and vig[0, 0, 0] == pytest.approx(64, abs=1)
    edge = np.zeros((480, 640, 3), np.uint8)
    edge[:, 320:] = 200
    blurred = RealCameraModel(exposure_time=0.01).apply(
        edge, cam, rng=rng, blur_px=np.array([8.0, 0.0])
    )
    ramp = blurred[240, 310:332, 0].astype(float)
    assert 6 <= np.sum((ramp > 10) & (ramp < 190)) <= 10  # an 8 px ramp
    with pytest.raises(ValueError, match="jpeg_quality"):
        RealCameraModel(jpeg_quality=101)


def test_realcam_scene_keys(tmp_path):
    from pathlib import Path

    from workbench.scene import load_scene

    root = Path(__file__).resolve().parents[1] / "scenes"
    assert load_scene(root / "cylinder_rotate.toml").camera_realcam is None  # off in Fig. 5
    assert "realcam" not in (root / "box_rotate.toml").read_text()
    for name in ("cylinder_rotate", "box_rotate"):
        s = load_scene(root / f"{name}_realcam.toml")
        assert s.camera_realcam.jpeg_quality == 85 and s.camera.dist[0] > 0
    text = (root / "cylinder_rotate_realcam.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text.replace("jpeg_quality = 85", "jpeg_quality = 85\nfocus = 2")
        .replace("../markers", str(root.parent / "markers"))
        .replace('urdf = "hands/', f'urdf = "{root}/hands/')
    )
    with pytest.raises(SceneError, match=r"camera\.realcam.*focus"):
        load_scene(bad)


# --------------------------------------------------------------------------- calibration


def test_calibration_files_as_users_have_them(tmp_path):
    import cv2

    K = np.array([[600.0, 0, 321.5], [0, 601.0, 239.0], [0, 0, 1]])
    d = np.array([[0.1, -0.2, 0.001, 0.002, 0.05]])
    # OpenCV YAML without the image size: taken from the frames
    y = tmp_path / "no_size.yml"
    fs = cv2.FileStorage(str(y), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", d)
    fs.release()
    cal = read_calibration(y)
    assert (cal.width, cal.height, cal.format) == (None, None, "opencv")
    with pytest.raises(VisionError, match=r"no_size\.yml: image_width/image_height"):
        load_camera(y)
    c = load_camera(y, image_size=(640, 480))
    assert (c.width, c.height) == (640, 480)
    np.testing.assert_allclose(c.K, K)
    np.testing.assert_allclose(c.dist, d.ravel())
    # OpenCV XML with the size: checked against the frames
    x = tmp_path / "with_size.xml"
    fs = cv2.FileStorage(str(x), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 800)
    fs.write("image_height", 600)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", d)
    fs.release()
    assert (load_camera(x).width, load_camera(x, image_size=(800, 600)).height) == (800, 600)
    with pytest.raises(VisionError, match=r"with_size\.xml: image_width x image_height.*800x600"):
        load_camera(x, image_size=(640, 480))
    # ROS camera_info YAML (camera_calibration's output)
    r = tmp_path / "ost.yaml"
    r.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [600.0, 0.0, 321.5, 0.0, 601.0, 239.0, "
        "0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n"
        "  cols: 5\n  data: [0.1, -0.2, 0.001, 0.002, 0.05]\nrectification_matrix:\n  rows: 3\n"
        "  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nprojection_matrix:\n  rows: 3\n"
        "  cols: 4\n  data: [600, 0, 321.5, 0, 0, 601, 239, 0, 0, 0, 1, 0]\n"
    )
    c = load_camera(r)
    assert read_calibration(r).format == "ros" and (c.width, c.height) == (640, 480)
    np.testing.assert_allclose(c.K, K)
    np.testing.assert_allclose(c.dist, d.ravel())
    r.write_text(r.read_text().replace("data: [600.0, 0.0, 321.5,", "data: [600.0, 0.0,"))
    with pytest.raises(VisionError, match=r"ost\.yaml: camera_matrix: expected 3x3"):
        load_camera(r)
    r.write_text(
        r.read_text()
        .replace("data: [600.0, 0.0,", "data: [600.0, 0.0, 321.5,")
        .replace("plumb_bob", "equidistant")
    )
    with pytest.raises(VisionError, match="distortion_model"):
        read_calibration(r)


# --------------------------------------------------------------------------- ambiguity


def test_ambiguous_without_a_prior_never_a_guessed_pose():
    """Small, far, nearly head-on marker, no prior: where the two IPPE solutions are
    near-equally good and far apart the status is "ambiguous" with both candidates (one of
    them right), never a pose; a pose given is never more than 10 deg off."""
    from test_vision import _camera, _marker, synthetic_view

    cam, mk = _camera(distance=0.6), _marker(size=0.025)
    rng = np.random.default_rng(7)
    n_amb = 0
    for k in range(24):
        tilt = np.radians(rng.uniform(6, 14)) * rng.choice([-1, 1])
        T = make_T(rot_z(tilt) @ rot_x(np.radians(rng.uniform(-3, 3))), [0, 0, 0])
        img = synthetic_view(cam, mk, T, noise=2.0, seed=100 + k)
        e = ArucoEstimator(cam, mk).estimate(img, t=0.0)
        if e.status == "ok":
            assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 10.0
        elif e.status == "ambiguous":
            n_amb += 1
            assert e.T_palm_object is None and e.Ts_palm_object_candidates.shape == (2, 4, 4)
            errs = [rotation_error_deg(c[:3, :3], T[:3, :3]) for c in e.Ts_palm_object_candidates]
            assert min(errs) < 5.0 and max(errs) > 10.0, errs
    assert n_amb >= 6


def test_fusion_takes_the_candidate_consistent_with_touch():
    from workbench.fusion import FusedEstimator

    T_true = make_T(rot_z(0.3), [0.0, 0.0, 0.1])
    flip = T_true @ make_T(rot_x(np.radians(25)), [0, 0, 0])
    near = T_true @ make_T(rot_z(np.radians(1.0)), [0.001, 0, 0])
    for order in ((flip, near), (near, flip)):
        f = FusedEstimator(T_true)
        f.touch(0.0, T_true)
        up, k = f.vision_candidates(0.01, np.array(order))
        assert up.accepted and order[k] is near
        assert rotation_error_deg(f.T_palm_object[:3, :3], T_true[:3, :3]) < 1.0
    # two candidates equally far from touch: neither is taken
    f = FusedEstimator(T_true)
    a = T_true @ make_T(rot_x(np.radians(12)), [0, 0, 0])
    b = T_true @ make_T(rot_x(np.radians(-12)), [0, 0, 0])
    up, k = f.vision_candidates(0.01, np.array([a, b]))
    assert k is None and not up.accepted


def test_pipeline_ambiguous_frames_keep_both_candidates():
    """The vision track of run_episode says "ambiguous" and keeps the candidates in
    ``extra["T_candidates"]`` (F, 2, 4, 4) (NaN elsewhere); estimates.csv writes the status."""
    import csv
    import tempfile
    from pathlib import Path

    from test_vision import _camera, _marker, synthetic_view

    from workbench.episode import Episode, RunResult
    from workbench.pipeline import run_episode, write_estimates_csv

    cam, mk = _camera(distance=0.6), _marker(size=0.025)
    rng = np.random.default_rng(7)
    Ts, imgs = [], []
    for k in range(12):
        tilt = np.radians(rng.uniform(6, 14)) * rng.choice([-1, 1])
        T = make_T(rot_z(tilt) @ rot_x(np.radians(rng.uniform(-3, 3))), [0, 0, 0])
        Ts.append(T)
        imgs.append(synthetic_view(cam, mk, T, noise=2.0, seed=100 + k))

    class Frames:
        times = np.arange(12) * 1.0  # far apart: the last pose decides nothing (no jump window)

        def __len__(self):
            return 12

        def get(self, i):
            return imgs[i]

    from workbench.episode import TactileSample
    from workbench.tactile.surfaces import Box

    P = np.array([[0.025, 0, 0.02], [-0.025, 0, 0.02], [0, 0.025, -0.02], [0.0, 0.025, 0.03]])
    tac = tuple(
        TactileSample(
            t=float(t), fingers=("th", "ff", "mf", "rf"), ps_palm=(P @ T[:3, :3].T) + T[:3, 3]
        )
        for t, T in zip(Frames.times, Ts, strict=True)
    )
    far = make_T(rot_z(np.radians(90)), [0, 0, 0])  # a prior that decides nothing
    ep = Episode(
        name="amb",
        surface=Box((0.05, 0.05, 0.08)),
        T_palm_object_initial=far,
        tactile=tac,
        camera=cam,
        marker=mk,
        frames=Frames(),
    )
    res: RunResult = run_episode(ep, estimators=("rigid",), prefetch_frames=False)
    vt = res.tracks["vision"]
    amb = np.array([s == "ambiguous" for s in vt.status])
    assert amb.sum() >= 3
    cands = vt.extra["T_candidates"]
    assert cands.shape == (12, 2, 4, 4)
    assert np.all(np.isfinite(cands[amb])) and np.all(np.isnan(cands[~amb]))
    for i in np.flatnonzero(amb):
        errs = [rotation_error_deg(c[:3, :3], Ts[i][:3, :3]) for c in cands[i]]
        assert min(errs) < 5.0
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "estimates.csv"
        write_estimates_csv(res, p)
        rows = [r for r in csv.DictReader(open(p)) if r["source"] == "vision"]
    assert sum(r["status"] == "ambiguous" for r in rows) == amb.sum()
    assert all(r["x"] == "" for r in rows if r["status"] == "ambiguous")


# --------------------------------------------------------------------------- sweep


def _small_sweep(tmp_path):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "scenes" / "vision_sweep.toml").read_text()
    text = text.replace("frames = 90", "frames = 16")
    p = tmp_path / "vs.toml"
    p.write_text(text)
    return p


@pytest.mark.render
def test_vision_sweep_cli_small(tmp_path):
    """``workbench sweep`` dispatches on ``[sweep] kind = "vision"``; a few cells of a short
    trajectory write the CSV (both methods per cell) and the plot."""
    import csv

    from workbench.vision.sweep import load_vision_sweep, run_vision_sweep

    spec = load_vision_sweep(_small_sweep(tmp_path))
    assert {c.degradation for c in spec.cells} >= {
        "clean",
        "distortion",
        "jpeg",
        "noise",
        "motion_blur",
        "defocus",
        "vignetting",
        "exposure",
        "small_marker",
        "realistic",
    }
    rows = run_vision_sweep(spec, cells=3)
    assert [r["method"] for r in rows] == ["workbench", "opencv"] * 3
    for r in rows:
        assert r["frames"] == 16 and 0 <= r["false_rejection_rate"] <= 1
        if r["method"] == "workbench" and r["degradation"] in ("clean", "distortion"):
            assert r["false_acceptances"] == 0 and r["rot_err_max_deg"] < 10
    from workbench.cli import main

    p = _small_sweep(tmp_path)
    p.write_text(
        p.read_text()
        .replace("jpeg = [90, 70, 50]", "")
        .replace("noise = [[6000.0, 2.0], [2000.0, 4.0], [800.0, 6.0]]", "")
    )
    sp = load_vision_sweep(p)
    assert sum(c.degradation == "jpeg" for c in sp.cells) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text(p.read_text().replace('kind = "vision"', 'kind = "nonsense"'))
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) != 0
    del csv


@pytest.mark.slow
@pytest.mark.render
@pytest.mark.timeout(3600)  # 24 cells x 90 frames rendered and estimated twice, on a shared box
def test_vision_sweep_full_targets(tmp_path):
    """The full sweep: no false acceptance by the workbench in any cell, false rejections
    <= 5 % of the full-view frames over the corpus. A full-view frame given no pose counts as
    a false rejection whatever the reason, ``uncertain`` (a 15 px marker too small for its
    distance) and ``ambiguous`` included. Bare OpenCV's rows come from the same frames: its
    flips show the false-acceptance count does count."""
    from pathlib import Path

    from workbench.vision.sweep import load_vision_sweep, run_vision_sweep

    spec = load_vision_sweep(Path(__file__).resolve().parents[1] / "scenes" / "vision_sweep.toml")
    rows = run_vision_sweep(spec)
    ours = [r for r in rows if r["method"] == "workbench"]
    bare = [r for r in rows if r["method"] == "opencv"]
    assert len(ours) == len(bare) == len(spec.cells)
    assert sum(r["false_acceptances"] for r in ours) == 0, ours
    fr = sum(r["false_rejections"] for r in ours) / sum(r["full_view"] for r in ours)
    assert fr <= 0.05, fr
    assert sum(r["false_acceptances"] for r in bare) > 0


def test_undistorted_fit_helpers_round_trip():
    from workbench.vision.aruco import Lens

    cam = _distorted_camera()
    lens = Lens(cam.K, cam.dist)
    rng = np.random.default_rng(0)
    px = rng.uniform([20, 20], [620, 460], (50, 2))
    np.testing.assert_allclose(lens.distort(lens.undistort(px)), px, atol=1e-4)


# --------------------------------------------------------------------------- border width


def _saturated_view(T, *, gain, blur_sigma=1.0, cover=None):
    """A synthetic view (independent of the renderer), blurred, then over-exposed: the white
    clips at 255 as a real sensor's does. ``cover``: (x0, x1) columns painted a finger's grey
    (the image's full height)."""
    import cv2
    from test_vision import _camera, _marker, synthetic_view

    cam, mk = _camera(0.35), _marker()
    img = synthetic_view(cam, mk, T, bg=200).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if cover is not None:
        img[:, cover[0] : cover[1]] = 170.0
    out = np.clip(np.rint(img * gain), 0, 255).astype(np.uint8)
    return cam, mk, out


def test_saturated_white_does_not_shrink_the_marker():
    """Over-exposed, blurred frames: every black-white edge looks moved into the black (the
    white side clips), so a plain edge fit makes the marker short and the pose too far. The
    black border's measured width undoes it: the side within 0.1 px of the truth and the
    distance within 1 mm, where the uncorrected fit is short by more than 0.3 px."""
    from test_vision import _true_corners

    T = make_T(rot_z(np.radians(25.0)) @ rot_x(np.radians(10.0)), [0.01, 0.0, 0.005])
    cam, mk, img = _saturated_view(T, gain=1.7)
    truth = _true_corners(cam, mk, T)
    side_true = np.linalg.norm(truth - np.roll(truth, 1, axis=0), axis=1)
    est = ArucoEstimator(cam, mk, prior=T)
    e = est.estimate(img, t=0.0)
    assert e.status == "ok", e.reason
    side = np.linalg.norm(e.corners_px - np.roll(e.corners_px, 1, axis=0), axis=1)
    assert abs(float(np.mean(side - side_true))) < 0.1, side - side_true
    assert np.linalg.norm(e.T_palm_object[:3, 3] - T[:3, 3]) < 1e-3
    plain = ArucoEstimator(cam, mk, prior=T)
    plain.fitter._inner = None  # the fit without the border-width measurement
    p = plain.estimate(img, t=0.0)
    side_p = np.linalg.norm(p.corners_px - np.roll(p.corners_px, 1, axis=0), axis=1)
    assert float(np.mean(side_p - side_true)) < -0.3, side_p - side_true


def test_a_finger_outline_taken_for_an_edge_is_rejected():
    """A grey finger over one edge's quiet zone and a strip of the black border: the detector
    takes the finger's straight outline for the marker's edge (straight, with a dark-to-light
    step), but that edge's black border is then thinner than the others': rejected
    ("edges"), never a pose. Without the finger the same view is posed."""
    from test_vision import _true_corners

    T = make_T(rot_z(np.radians(10.0)), [0.0, 0.0, 0.0])
    cam, mk, clean = _saturated_view(T, gain=1.0)
    truth = _true_corners(cam, mk, T)
    assert ArucoEstimator(cam, mk, prior=T).estimate(clean, t=0.0).status == "ok"
    right = float(truth[:, 0].max())
    module = float(np.ptp(truth[:, 0])) / 6.0
    x0 = int(round(right - 0.2 * module))  # a fifth of the border hidden: straight, still found
    _, _, img = _saturated_view(T, gain=1.0, cover=(x0, x0 + 60))
    e = ArucoEstimator(cam, mk, prior=T).estimate(img, t=0.0)
    assert e.status == "lost" and e.reason == "edges", (e.status, e.reason)


def test_reference_weighed_against_the_corners_errors():
    """``choose_candidate`` with a reference's sigma: the log odds of the two IPPE solutions
    are the corners' (``2 (e2^2 - e1^2) / sigma_c^2``) plus the reference's (``(d1^2 - d0^2) /
    (2 sigma_ref^2)``), computed here by hand from scipy rotations."""
    from scipy.spatial.transform import Rotation

    from workbench.vision.aruco import choose_candidate

    R0 = Rotation.from_euler("xyz", [8.0, 0.0, 0.0], degrees=True).as_matrix()
    R1 = Rotation.from_euler("xyz", [-8.0, 0.0, 0.0], degrees=True).as_matrix()
    Rs = np.array([R0, R1])
    errs = np.array([0.02, 0.12])  # near-equal below 3 x sigma_c = 0.3 px
    ref = Rotation.from_euler("xyz", [-4.0, 0.0, 0.0], degrees=True).as_matrix()

    def odds(sr_deg):
        d0, d1 = np.radians(12.0), np.radians(4.0)
        return 2 * (0.12**2 - 0.02**2) / 0.1**2 + (d1**2 - d0**2) / (2 * np.radians(sr_deg) ** 2)

    for sr in (2.0, 5.0, 30.0):
        k, near, _ = choose_candidate(
            Rs, errs, R_reference=ref, corner_sigma_px=0.1, reference_sigma_deg=sr
        )
        lo = odds(sr)
        want = None if abs(lo) <= 2.0 else (0 if lo > 0 else 1)
        assert near and k == want, (sr, lo, k)
    # a sharp reference (2 deg) overrules the corners; a stale one (30 deg) does not
    assert odds(2.0) < -2.0 and odds(30.0) > 2.0


def _half_level_crossings(gray, corners):
    """Independent edge points of a marker in a real photo: along the normal of each edge
    (through ``corners`` (4, 2), at 7 points), where the raw pixels (bilinear) cross halfway
    between the black border's level (0.7-1.2 px inside) and the paper's (1.8-2.6 px outside).
    Returns [(edge k, point (2,), outward normal (2,))]."""
    import cv2

    cen = corners.mean(axis=0)
    t = np.arange(-1.2, 2.61, 0.05)
    out = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([d[1], -d[0]])
        n = n if n @ (a - cen) > 0 else -n
        for s in np.linspace(0.2, 0.8, 7):
            pts = (a + s * (b - a) + t[:, None] * n).astype(np.float32)
            v = cv2.remap(gray, pts[:, None, 0].copy(), pts[:, None, 1].copy(), cv2.INTER_LINEAR)
            v = v.ravel()
            level = 0.5 * (np.median(v[t <= -0.7]) + np.median(v[t >= 1.8]))
            j = np.flatnonzero((v[:-1] < level) & (v[1:] >= level))
            if len(j):
                j = int(j[0])
                out.append(
                    (k, a + s * (b - a) + (t[j] + 0.05 * (level - v[j]) / (v[j + 1] - v[j])) * n, n)
                )
    return out


def test_real_photo_edges_lie_on_the_half_level_crossings(shared_dir):
    """Why some corners of the real photo are more than 1 px from bare OpenCV's: measured on
    the raw pixels (the half-level crossing across each edge, a locator independent of the
    estimator's gradient centroids), the edge-line corners' edges pass within 0.3 px of the
    crossings (mean offset within 0.1 px), while bare OpenCV's contour edges lie inward of
    them by 0.2-0.45 px on average (up to about 1 px)."""
    import cv2

    from workbench.vision.aruco import bare_opencv_pose

    rgb, cam = _photo(shared_dir)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    bare = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), cv2.aruco.DetectorParameters()
    )

    def offsets(c, crossings):  # + : the crossing lies outward of the line through c
        r = []
        for k, q, n in crossings:
            a, b = c[k], c[(k + 1) % 4]
            d = (b - a) / np.linalg.norm(b - a)
            nn = np.array([d[1], -d[0]])
            r.append(float((q - a) @ (nn if nn @ n > 0 else -nn)))
        return np.array(r)

    for marker_id in GOLD_CORNERS:
        mk = MarkerSpec("DICT_6X6_250", marker_id, 0.05, np.eye(4))
        e = ArucoEstimator(cam, mk).estimate(rgb, t=0.0)
        c_bare, _ = bare_opencv_pose(bare, rgb, mk, cam)
        cr = _half_level_crossings(gray, c_bare)
        assert len(cr) >= 24
        ours, theirs = offsets(e.corners_px, cr), offsets(c_bare, cr)
        assert abs(ours.mean()) < 0.1 and np.abs(ours).max() < 0.3, (marker_id, ours)
        assert 0.15 < theirs.mean() < 0.5, (marker_id, theirs)


def test_real_photo_corners_agree_with_the_all_edges_homography(shared_dir):
    """A second corner locator on the real photo: the marker-plane homography fitted to all of
    a marker's black-to-white edges, its bit edges as well as its border (204-240 edge samples
    a marker, :func:`workbench.vision.markerset.inner_edge_corners`), against the estimator's
    edge-line corners (the border's four lines): the two agree within 0.3 px on every corner,
    where bare OpenCV's contour corners are up to ~1.1 px from both."""
    import cv2

    from workbench.markers import aruco_dictionary
    from workbench.vision.aruco import bare_opencv_pose
    from workbench.vision.markerset import inner_edge_corners, marker_edge_samples

    rgb, cam = _photo(shared_dir)
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    bare = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250), cv2.aruco.DetectorParameters()
    )
    dic = aruco_dictionary("DICT_6X6_250")
    worst_two, worst_bare = 0.0, 0.0
    for marker_id in GOLD_CORNERS:
        mk = MarkerSpec("DICT_6X6_250", marker_id, 0.05, np.eye(4))
        est = ArucoEstimator(cam, mk)
        e = est.estimate(rgb, t=0.0)
        assert e.status == "ok"
        pat = dic.getBitsFromByteList(dic.bytesList[marker_id : marker_id + 1], 6)
        fit = inner_edge_corners(
            gray, est.lens.undistort(e.corners_px), est.lens, marker_edge_samples(np.asarray(pat))
        )
        assert fit is not None and fit[3] > 150
        c_all = est.lens.distort(fit[0])
        c_bare, _ = bare_opencv_pose(bare, rgb, mk, cam)
        worst_two = max(worst_two, float(np.abs(c_all - e.corners_px).max()))
        worst_bare = max(worst_bare, float(np.abs(c_all - c_bare).max()))
    assert worst_two < 0.3, worst_two
    assert worst_bare > 2 * worst_two  # OpenCV's corners are the outliers, not ours
