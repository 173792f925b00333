"""Time the marker-set estimate on a real photo (``shared/real_photos``: OpenCV's tutorial
photo, six markers on one printed sheet, JPEG from a phone camera) against bare
``detectMarkers`` on it, alternately, in one process; and print what the set estimate gives.

The sheet's layout is not published, so the set is laid out from the photo itself: the
sheet's plane from the single-marker estimator's poses (mean normal, through the mean
centre), every marker's edge-line corners back-projected onto it, and each marker a square
fitted to its four points there (centre, in-plane angle; one side for all, their mean; the
tutorial's 5 cm sets the scale). The layout comes from the photo, so the figure here is a
speed on real pixels (real blur, JPEG, lighting, lens), not an accuracy; how well one flat
layout fits the sheet shows in the RMS and the markers dropped. Each repeat uses a fresh estimator
(no last pose: whole-image detection, as on a first frame); and, as a camera watching the
still sheet, one estimator given the photo as frame after frame at 30 fps (detection in the
window around the last pose). Not a test: it prints figures.

    python scripts/real_photo_set_speed.py [--shared DIR] [--repeats N]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared")
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()

    import cv2

    from workbench.episode import MarkerSpec
    from workbench.geometry import make_T, rot_z
    from workbench.markers import aruco_dictionary
    from workbench.vision import ArucoEstimator, load_camera
    from workbench.vision.markerset import MarkerSetEstimator

    d = args.shared / "real_photos"
    bgr = cv2.imread(str(d / "singlemarkersoriginal.jpg"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{d / 'singlemarkersoriginal.jpg'}: not found")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    cam = load_camera(d / "tutorial_camera_params.yml", image_size=(rgb.shape[1], rgb.shape[0]))
    ids, size = (40, 98, 62, 23, 124, 203), 0.05  # the tutorial's 5 cm
    est1 = {}
    for i in ids:
        e = ArucoEstimator(cam, MarkerSpec("DICT_6X6_250", i, size, np.eye(4))).estimate(rgb, 0.0)
        if e.status != "ok":
            raise SystemExit(f"marker {i}: {e.status} ({e.reason})")
        est1[i] = e
    # the sheet's plane (camera frame) and its axes: marker ids[0]'s x projected onto it
    normals = np.array([est1[i].T_camera_marker[:3, 2] for i in ids])
    n = normals.mean(axis=0)
    n /= np.linalg.norm(n)
    p0 = np.mean([est1[i].T_camera_marker[:3, 3] for i in ids], axis=0)
    x = est1[ids[0]].T_camera_marker[:3, 0]
    x = x - (x @ n) * n
    x /= np.linalg.norm(x)
    R_cs = np.column_stack([x, np.cross(n, x), n])  # sheet axes in the camera frame
    o = est1[ids[0]].T_camera_marker[:3, 3]
    o = o - ((o - p0) @ n) * n  # origin: the first marker's centre on the plane
    sq = []
    for i in ids:
        c = est1[i].corners_px.reshape(-1, 1, 2).astype(np.float64)
        rays = cv2.undistortPoints(c, cam.K, cam.dist).reshape(-1, 2)
        rays = np.column_stack([rays, np.ones(len(rays))])
        pts = rays * ((p0 @ n) / (rays @ n))[:, None]  # on the plane
        q = (pts - o) @ R_cs  # sheet frame (z ~ 0)
        ex = 0.5 * ((q[1] - q[0]) + (q[2] - q[3]))  # ArUco order: TL, TR, BR, BL
        side = 0.25 * sum(np.linalg.norm(q[(k + 1) % 4, :2] - q[k, :2]) for k in range(4))
        sq.append((q[:, :2].mean(axis=0), math.atan2(ex[1], ex[0]), side))
    side = float(np.mean([s_ for _, _, s_ in sq]))
    markers = [
        MarkerSpec("DICT_6X6_250", i, side, make_T(rot_z(ang), [cen[0], cen[1], 0.0]))
        for i, (cen, ang, _) in zip(ids, sq, strict=True)
    ]
    bare = cv2.aruco.ArucoDetector(aruco_dictionary("DICT_6X6_250"), cv2.aruco.DetectorParameters())
    t = np.zeros((args.repeats, 3))
    last = None
    track = MarkerSetEstimator(cam, markers)
    for r in range(args.repeats + 1):  # the first pass warms up
        est = MarkerSetEstimator(cam, markers)
        for w in ((0, 1, 2), (1, 2, 0), (2, 0, 1))[r % 3]:
            a = time.perf_counter()
            if w == 0:
                bare.detectMarkers(rgb)
            elif w == 1:
                last = est.estimate(rgb, 0.0)
            else:
                got = track.estimate(rgb, r / 30.0)
                if got.status != "ok":
                    raise SystemExit(f"tracking frame {r}: {got.status} ({got.reason})")
            if r:
                t[r - 1, w] = time.perf_counter() - a
    med = np.median(t, axis=0)
    assert last is not None
    print(
        f"real photo, 6 markers, {args.repeats} repeats: bare detectMarkers {1000 * med[0]:.3f} ms,"
        f" the set {1000 * med[1]:.3f} ms ({med[1] / med[0]:.2f}x) on a first frame,"
        f" {1000 * med[2]:.3f} ms ({med[2] / med[0]:.2f}x) tracking; the set: {last.status},"
        f" markers used {list(last.markers_used)}, dropped {list(last.markers_dropped)},"
        f" RMS {last.reprojection_error_px:.3f} px"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
