"""Time the edge fit alone: the compiled fit (``workbench.vision.aruco._fit_markers``) against
the numpy fit it replaced (``tests/_ref_fit_edges.py``), in one process, alternately.

For each scene: every fourth rendered frame, the markers ``detectMarkers`` finds there, fitted
in one batch and (the first of them) alone; each call's median over the repeats, averaged over
the frames. The first call (numba loading its cached kernels, or compiling them) is reported
apart and not timed with the rest. Not a test: it prints figures.

    python scripts/fit_edges_speed.py [SCENE ...] [--repeats N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenes", nargs="*", default=["box_markers", "box_rotate_realcam"])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    import _ref_fit_edges as ref  # type: ignore[import-not-found]
    import cv2

    from workbench.markers import aruco_dictionary
    from workbench.render import RenderedFrameSource
    from workbench.scene import load_scene
    from workbench.sim import simulate
    from workbench.vision import ArucoEstimator
    from workbench.vision.aruco import _fit_markers

    for name in args.scenes:
        ep = simulate(load_scene(ROOT / "scenes" / f"{name}.toml"))
        src = RenderedFrameSource(ep)
        frames = [src.render(i).rgb for i in range(0, len(src), 4)]
        src.close()
        fitters = {m.id: ArucoEstimator(ep.camera, m).fitter for m in ep.markers}
        det = cv2.aruco.ArucoDetector(
            aruco_dictionary(ep.markers[0].dictionary), cv2.aruco.DetectorParameters()
        )
        batches, singles = [], []
        for img in frames:
            corners, ids, _ = det.detectMarkers(img)
            if ids is None or len(corners) == 0:
                continue
            keep = [k for k, i in enumerate(ids.ravel()) if int(i) in fitters]
            if not keep:
                continue
            C = np.asarray(corners, dtype=float).reshape(-1, 4, 2)[keep]
            F = [fitters[int(ids.ravel()[k])] for k in keep]
            batches.append((F, img, C))
            singles.append((F[:1], img, C[:1]))
        if not batches:
            print(f"{name}: no marker detected")
            continue
        t0 = time.perf_counter()
        _fit_markers(*batches[0])
        print(f"{name}: first call (numba loading or compiling) {time.perf_counter() - t0:.3f} s")
        for job in batches[:3] + singles[:3]:  # warm both
            _fit_markers(*job)
            ref.fit_markers_ref(*job)
        for label, jobs in (("batch", batches), ("one marker", singles)):
            T = np.zeros((args.repeats, len(jobs), 2))
            for r in range(args.repeats):
                for q, job in enumerate(jobs):
                    for w in (0, 1) if (r + q) % 2 == 0 else (1, 0):
                        fn = _fit_markers if w == 0 else ref.fit_markers_ref
                        a = time.perf_counter()
                        fn(*job)
                        T[r, q, w] = time.perf_counter() - a
            med = np.median(T, axis=0).mean(axis=0)
            n_m = np.mean([len(j[0]) for j in jobs])
            print(
                f"  {label} ({n_m:.2f} markers a frame, {len(jobs)} frames x {args.repeats}): "
                f"compiled {1e3 * med[0]:.3f} ms, numpy {1e3 * med[1]:.3f} ms, "
                f"ratio {med[0] / med[1]:.3f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
