"""Time the single-marker vision estimate on frames the workbench did not render (a corpus of
``scripts/foreign_frames.py``, MuJoCo's renders) against bare ``detectMarkers`` and, with
``--base``, against another checkout's estimator, in one process.

Every ``--step``-th frame; each frame's calls (bare ``detectMarkers``, this checkout's
:class:`~workbench.vision.aruco.ArucoEstimator`, the other's) run in rotating order,
``--repeats`` times, each pass with fresh estimators (no prior, as ``workbench run --frames``);
the figure is the sum over the frames of each frame's median, over bare ``detectMarkers``'s.
Not a test: it prints figures.

    python scripts/foreign_speed.py --foreign DIR [--base ../other-checkout] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _twin import as_base, load_as  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--foreign", type=Path, required=True, help="a foreign_frames.py corpus")
    ap.add_argument("--base", type=Path, help="another checkout to time beside this one")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--step", type=int, default=2)
    args = ap.parse_args()

    import cv2

    from workbench.markers import aruco_dictionary
    from workbench.vision.aruco import ArucoEstimator
    from workbench.vision.foreign import load_corpus
    from workbench.vision.streams import ImageFolderSource, frame_size, read_calibration

    corpus = load_corpus(args.foreign)
    src = ImageFolderSource(args.foreign / "frames", fps=float(corpus.info.get("fps", 30.0)))
    cam = read_calibration(args.foreign / "camera.yml").camera(image_size=frame_size(src))
    idx = list(range(0, len(src), max(1, args.step)))
    frames = [src.get(i) for i in idx]
    ts = corpus.times[idx]
    mk = corpus.marker
    makers = [lambda: ArucoEstimator(cam, mk, prior=None)]
    if args.base is not None:
        base = load_as(args.base.resolve(), "workbench_base")
        from workbench_base.vision.aruco import ArucoEstimator as BaseEstimator  # type: ignore

        cam_b, mk_b = as_base(cam, base), as_base(mk, base)
        makers.append(lambda: BaseEstimator(cam_b, mk_b, prior=None))
    bare = cv2.aruco.ArucoDetector(aruco_dictionary(mk.dictionary), cv2.aruco.DetectorParameters())
    n = 1 + len(makers)
    T = np.zeros((args.repeats, len(frames), n))
    for r in range(args.repeats + 1):  # the first pass warms up
        ests = [m() for m in makers]
        for j, (img, t) in enumerate(zip(frames, ts, strict=True)):
            for w in [(r + j + q) % n for q in range(n)]:
                a = time.perf_counter()
                if w == 0:
                    bare.detectMarkers(img)
                else:
                    ests[w - 1].estimate(img, float(t))
                if r:
                    T[r - 1, j, w] = time.perf_counter() - a
    med = np.median(T, axis=0).mean(axis=0)
    line = f"{len(frames)} frames x {args.repeats}: bare detectMarkers {1000 * med[0]:.3f} ms"
    line += f", this checkout {med[1] / med[0]:.3f}x"
    if n > 2:
        line += f", {args.base} {med[2] / med[0]:.3f}x"
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
