"""Compile the vision side's kernels ahead of the first frame: ``python -m workbench.vision.warm``.

The edge fits, the all-edges corners, the per-marker IPPE pose and the joint pose fit are
numba kernels (:mod:`workbench.vision._jit`), compiled on their first call and cached on
disk. A fresh checkout would compile them inside the first run (a few seconds of the demo's
first start); ``scripts/setup.sh`` runs this module once instead. It estimates from one
synthetic frame (three markers on a tilted card, drawn by OpenCV's warp at 4x and
area-averaged down, no renderer needed) with the single-marker and the marker-set
estimators, through an ideal lens and distorting ones (five coefficients, and eight, which
the edge fit leaves to OpenCV), in colour and grey, and fits a covered marker's free edges;
that calls every kernel with the argument types the pipeline gives it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def _frame(camera: Any, markers: Any, T_palm_object: np.ndarray, *, ss: int = 4) -> np.ndarray:
    """RGB (H, W, 3) of ``markers`` (each with a one-module quiet zone) at the pose."""
    import cv2

    from ..geometry import inv_T
    from ..markers import marker_image

    size = (camera.width * ss, camera.height * ss)
    hi = np.full((size[1], size[0]), 180.0, dtype=np.float32)
    for mk in markers:
        img = marker_image(mk.dictionary, mk.id, module_px=20, margin_modules=1.0)
        n = img.shape[0]
        bits = n // 20 - 4
        half = 0.5 * mk.size * (bits + 4) / (bits + 2)
        sq = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
        T_cm = inv_T(camera.T_palm_camera) @ T_palm_object @ mk.T_object_marker
        ps = sq @ T_cm[:3, :3].T + T_cm[:3, 3]
        uv = ps @ camera.K.T
        uv = (ss * uv[:, :2] / uv[:, 2:3] + (ss - 1) / 2.0).astype(np.float32)
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
        H = cv2.getPerspectiveTransform(src.astype(np.float32), uv)
        warped = cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR).astype(np.float32)
        mask = cv2.warpPerspective(np.full_like(img, 255), H, size, flags=cv2.INTER_LINEAR)
        hi = (warped * mask + hi * (255.0 - mask)) / 255.0
    out = cv2.resize(hi, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    g = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return np.dstack([g, g, g])


def warm_scene() -> tuple[Any, list[Any], np.ndarray]:
    """The warm-up's camera (0.35 m from the card, looking along +y), its three 2 cm
    markers (DICT_4X4_50 ids 1-3, 3 cm apart) and the card's pose T_palm_object."""
    from ..episode import CameraSpec, MarkerSpec
    from ..geometry import make_T, rot_x, rot_y

    R_pc = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # camera looks along +y
    cam = CameraSpec.kinect_like(make_T(R_pc, [0.0, -0.35, 0.0]))
    face = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # z out towards -y
    markers = [
        MarkerSpec("DICT_4X4_50", i, 0.02, make_T(face, [x, -0.02, 0.0]))
        for i, x in enumerate([-0.03, 0.0, 0.03], start=1)
    ]
    return cam, markers, make_T(rot_x(np.radians(12.0)) @ rot_y(np.radians(8.0)), [0, 0, 0])


def warm() -> float:
    """Run every vision kernel once (compiling it, or loading it from numba's cache); the
    seconds it took."""
    import dataclasses

    from .aruco import ArucoEstimator, detect_markers, make_detector
    from .markerset import MarkerSetEstimator, partial_corners

    t0 = time.perf_counter()
    cam, markers, T = warm_scene()
    rgb = _frame(cam, markers, T)
    five = np.array([0.05, -0.1, 0.001, 0.001, 0.02])
    eight = np.concatenate([five, [0.01, -0.02, 0.005]])  # OpenCV distorts (the edge fit's mode 2)
    lenses = (cam, dataclasses.replace(cam, dist=five), dataclasses.replace(cam, dist=eight))
    for camera in lenses:
        for img in (rgb, rgb[:, :, 0].copy()):
            ArucoEstimator(camera, markers[0], prior=T).estimate(img, 0.0)
            mset = MarkerSetEstimator(camera, markers, prior=T)
            mset.estimate(img, 0.0)
            mset.estimate(img, 1.0 / 30.0)  # tracked: detection in the labels' window
            MarkerSetEstimator(camera, markers[:1], prior=T).estimate(img, 0.0)  # one marker
            det = make_detector("DICT_4X4_50", refine="edges")
            est = ArucoEstimator(camera, markers[0])
            ids, corners = detect_markers(det, img, None)
            for c in corners[:1]:
                partial_corners(img, c, est.lens, est.fitter.bits, shift_px=0.2)
    # the covered label's gate (the warm frame covers no label, so the set never reaches it)
    from ._edges_jit import partial_gate

    pc = np.column_stack([np.zeros((4, 2)), np.ones(4)])
    partial_gate(pc, 600.0, 600.0, 320.0, 240.0, np.zeros((4, 2)), np.zeros(4), 0.15, 1.5)
    return time.perf_counter() - t0


def main() -> int:
    print(f"[warm] vision kernels ready in {warm():.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
