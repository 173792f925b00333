"""Vision on frames the workbench did not render (issue 10): MuJoCo's own renderer draws a
marked box turning 0 / +25 / 0 / -25 / 0 deg with fingers crossing the label
(``scripts/foreign_frames.py``, no workbench code), and the engine gives the ground truth.

Target: lost at most 1.5x bare OpenCV's loss rate (``ArucoDetector`` default parameters +
``SOLVEPNP_IPPE_SQUARE``, same frames), no pose more than 10 deg off.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def corpus_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("foreign_frames") / "small"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "foreign_frames.py"), "--out", str(out),
         "--small"],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    if r.returncode == 3:
        pytest.skip(f"MuJoCo cannot render headless here (no EGL or OSMesa): {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def scored(corpus_dir):
    from workbench.vision.foreign import evaluate_foreign_frames

    return evaluate_foreign_frames(corpus_dir)


def test_corpus_is_the_protocol_with_fingers_over_the_label_for_about_a_quarter(scored):
    corpus, _ = scored
    F = len(corpus.times)
    assert 60 <= F <= 130
    not_full = 1.0 - corpus.full_view.mean()
    assert 0.15 <= not_full <= 0.35, not_full
    assert (corpus.hidden > 0.5).any()  # some frames have most of the label covered
    # the box turns +-25 deg: the label's normal swings through 50 deg of view
    assert corpus.view_deg.max() - corpus.view_deg.min() > 35.0


def test_ground_truth_matches_the_rendered_label(scored):
    """The engine's T_camera_marker puts the label where OpenCV finds it in the frames: on
    full-view frames, the true corners projected through the camera lie within 1.6 px of bare
    OpenCV's (whose contour corners sit up to ~1 px inside the edges) and within 0.3 px of the
    workbench's edge-line corners; a texture mapped the wrong way round would be 10+ px off."""
    import cv2

    from workbench.markers import marker_corners_marker
    from workbench.vision import read_calibration

    corpus, scores = scored
    K = read_calibration(corpus.folder / "camera.yml").K
    obj = marker_corners_marker(corpus.marker.size)
    worst = {"opencv": 0.0, "workbench": 0.0}
    n = 0
    for i in np.flatnonzero(corpus.full_view):
        T = corpus.Ts_camera_marker[i]
        p, _ = cv2.projectPoints(obj, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)
        for m in worst:
            c = scores[m].corners_px[i]
            if c is not None and scores[m].status[i] == "ok":
                worst[m] = max(worst[m], float(np.abs(c - p.reshape(4, 2)).max()))
                n += 1
    assert n > 100
    assert worst["opencv"] < 1.6, worst
    assert worst["workbench"] < 0.3, worst


def test_lost_at_most_1_5x_bare_opencv_and_no_pose_10_deg_off(scored):
    corpus, s = scored
    ours, bare = s["workbench"], s["opencv"]
    assert bare.lost > 0  # the fingers hide the label
    assert ours.lost_rate <= 1.5 * bare.lost_rate, (ours.lost, bare.lost)
    for m in ("workbench", "workbench+prior"):
        r = s[m].rot_err_deg
        assert np.nanmax(r) <= 10.0, (m, np.nanmax(r))
        assert s[m].false_acceptances == 0
        assert s[m].lost_rate <= 1.5 * bare.lost_rate
    # full-view frames are posed: false rejections (marker in full view, no pose) few
    assert ours.false_rejections <= max(2, 0.05 * ours.full_view), ours.reasons
    # bare OpenCV, same frames: many poses more than 10 deg or 10 mm off (its contour corners
    # sit inside the edges: the distance is off by several mm; near head-on IPPE flips)
    assert bare.false_acceptances > 0


def test_vision_foreign_script_prints_the_table(corpus_dir):
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "vision_foreign.py"), str(corpus_dir)],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    for key in ("lost (no pose)", "false rejections", "poses > 10 deg", "opencv", "workbench"):
        assert key in r.stdout


def test_corners_from_every_edge_nearer_the_engines_truth(scored):
    """On MuJoCo's frames (a renderer the project did not write): the marker set's corners
    from all the marker's black-to-white edges (``inner_edge_corners``) are nearer the
    engine's projected true corners than the edge-line corners on the full-view frames
    (measured on the full corpus: 0.088 -> 0.043 px RMS over 443 frames)."""
    from workbench.markers import aruco_dictionary, marker_corners_marker
    from workbench.vision import ArucoEstimator, read_calibration
    from workbench.vision.aruco import detect_markers, make_detector
    from workbench.vision.markerset import inner_edge_corners, marker_edge_samples
    from workbench.vision.streams import ImageFolderSource, frame_size

    corpus, _ = scored
    cal = read_calibration(corpus.folder / "camera.yml")
    src = ImageFolderSource(corpus.folder / "frames", fps=30.0)
    cam = cal.camera(image_size=frame_size(src))
    m = corpus.marker
    est = ArucoEstimator(cam, m)
    det = make_detector(m.dictionary, refine="edges")
    dic = aruco_dictionary(m.dictionary)
    bits = int(dic.markerSize)
    pattern = dic.getBitsFromByteList(dic.bytesList[m.id : m.id + 1], bits)
    samples = marker_edge_samples(np.asarray(pattern))
    obj = marker_corners_marker(m.size)
    K = cam.K
    e_line, e_all = [], []
    for i in np.flatnonzero(corpus.full_view):
        img = src.get(int(i))
        ids, corners = detect_markers(det, img, None)
        if m.id not in ids.tolist():
            continue
        fit = est.fitter.fit(img, corners[ids.tolist().index(m.id)])
        if fit is None:
            continue
        got = inner_edge_corners(img, fit.corners_ideal, est.lens, samples)
        if got is None:
            continue
        T = corpus.Ts_camera_marker[i]
        pc = obj @ T[:3, :3].T + T[:3, 3]
        truth = pc[:, :2] / pc[:, 2:3] * (K[0, 0], K[1, 1]) + K[:2, 2]
        e_line.append(np.linalg.norm(fit.corners_ideal - truth, axis=1))
        e_all.append(np.linalg.norm(got[0] - truth, axis=1))
    assert len(e_all) >= 0.9 * corpus.full_view.sum()
    rms_line = float(np.sqrt(np.mean(np.square(e_line))))
    rms_all = float(np.sqrt(np.mean(np.square(e_all))))
    assert rms_all < 0.75 * rms_line, (rms_all, rms_line)
    assert rms_all < 0.07, rms_all
