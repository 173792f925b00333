"""Compare the vision estimators of two versions of the workbench on the same frames.

For speed work that must not change what vision decides: ``--base DIR`` is another checkout
(e.g. ``git worktree add ../wb-base main``); its ``workbench`` package is copied under the name
``wbbase`` and run beside this checkout's, frame by frame, on

- every frame of the shipped Fig. 5 scenes and their real-camera and marker-set variants
  (the single marker with and without the tracking window, and the set's estimator),
- every cell of the vision sweep (``scenes/vision_sweep.toml``, degraded renders),
- the real photo in ``shared/real_photos`` (``--shared``), each of its six markers,
- a corpus of ``scripts/foreign_frames.py`` (``--foreign DIR``, frames MuJoCo rendered),
- with ``--realcam``, the marker-set scenes' frames through the real-camera model of
  docs/marker-sets.md (JPEG 85, shot noise at 20000 e-, read noise 2, 1 px defocus, 30 %
  vignetting; one seed per scene).

It prints, per corpus, the estimates whose status, reason, ambiguity or markers used differ
(there should be none) and the largest differences of every numeric field. With ``--time``
it also times both versions and bare ``detectMarkers`` alternately on every fourth frame of
the scenes (each frame's median over the repeats, summed: the figure ``workbench bench``
prints). Not a test: it compares a version with another, not with the truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = (
    "box_rotate",
    "cylinder_rotate",
    "box_rotate_realcam",
    "cylinder_rotate_realcam",
    "box_markers",
    "cylinder_markers",
)
FIELDS = (
    "T_palm_object",
    "T_camera_marker",
    "corners_px",
    "reprojection_error_px",
    "ambiguity_ratio",
    "edge_contrast",
    "view_angle_deg",
    "edge_residual_px",
    "edge_limit_px",
    "noise_levels",
    "edge_width_px",
    "depth_sigma_m",
    "Ts_palm_object_candidates",
    "covariance",
    "corners_all_px",
)
DECIDED = ("status", "reason", "ambiguous", "markers_seen", "markers_used", "markers_dropped")


class Compare:
    def __init__(self) -> None:
        self.n = 0
        self.mismatches: list[tuple[Any, ...]] = []
        self.worst: dict[str, float] = {}

    def add(self, tag: str, a: Any, b: Any, *, count: bool = True) -> None:
        self.n += count
        for k in DECIDED:
            if getattr(a, k, None) != getattr(b, k, None):
                self.mismatches.append((tag, k, getattr(a, k, None), getattr(b, k, None)))
                return
        for k in FIELDS:
            va, vb = getattr(a, k, None), getattr(b, k, None)
            if va is None or vb is None:
                if (va is None) != (vb is None):
                    self.mismatches.append((tag, k, "None in one"))
                continue
            va, vb = np.asarray(va, float), np.asarray(vb, float)
            fa, fb = np.isfinite(va), np.isfinite(vb)
            if not np.array_equal(fa, fb):
                self.mismatches.append((tag, k, "finite in one"))
                continue
            if fa.any():
                d = float(np.abs(va[fa] - vb[fa]).max())
                if k == "covariance":  # relative
                    d /= max(float(np.abs(vb[fb]).max()), 1e-300)
                self.worst[k] = max(self.worst.get(k, 0.0), d)
        for pa, pb in zip(getattr(a, "per_marker", ()), getattr(b, "per_marker", ()), strict=True):
            self.add(tag + "/marker", pa, pb, count=False)

    def report(self, label: str) -> None:
        print(f"{label}: {self.n} estimates, {len(self.mismatches)} differ in what they decide")
        for m in self.mismatches[:10]:
            print("   DIFFERS", m)
        print(
            "   largest |difference|: "
            + ", ".join(f"{k} {v:.2g}" for k, v in sorted(self.worst.items())),
            flush=True,
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout's root")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared")
    ap.add_argument("--foreign", type=Path, action="append", default=[])
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--realcam", action="store_true", help="the set scenes through a real camera")
    ap.add_argument("--time", type=int, default=0, metavar="REPEATS")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="vision_versions_"))
    # without __pycache__: numba's cached kernels name the module they were compiled in
    # (workbench....), which under the name wbbase would load this checkout's module
    shutil.copytree(
        args.base / "workbench", tmp / "wbbase", ignore=shutil.ignore_patterns("__pycache__")
    )
    sys.path.insert(0, str(tmp))
    import cv2
    import wbbase.episode as BE  # type: ignore[import-not-found]
    import wbbase.vision.aruco as BA  # type: ignore[import-not-found]
    import wbbase.vision.markerset as BM  # type: ignore[import-not-found]

    import workbench.vision.aruco as A
    import workbench.vision.markerset as MS
    from workbench.episode import MarkerSpec
    from workbench.markers import aruco_dictionary

    def conv(obj: Any, cls: Any) -> Any:
        return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})

    def single(cam: Any, m: Any, prior: Any, **kw: Any) -> tuple[Any, Any]:
        return (
            A.ArucoEstimator(cam, m, prior=prior, **kw),
            BA.ArucoEstimator(conv(cam, BE.CameraSpec), conv(m, BE.MarkerSpec), prior=prior, **kw),
        )

    def markerset(cam: Any, ms: Any, prior: Any) -> tuple[Any, Any]:
        return (
            MS.MarkerSetEstimator(cam, ms, prior=prior),
            BM.MarkerSetEstimator(
                conv(cam, BE.CameraSpec), [conv(m, BE.MarkerSpec) for m in ms], prior=prior
            ),
        )

    def run(c: Compare, tag: str, frames: Any, times: Any, pair: tuple[Any, Any]) -> None:
        a, b = pair
        for i, (img, t) in enumerate(zip(frames, times, strict=True)):
            c.add(f"{tag}#{i}", a.estimate(img, float(t)), b.estimate(img, float(t)))

    from workbench.render import RenderedFrameSource
    from workbench.scene import load_scene
    from workbench.sim import simulate

    for name in args.scenes:
        ep = simulate(load_scene(ROOT / "scenes" / f"{name}.toml"))
        src = RenderedFrameSource(ep)
        frames = [src.render(i).rgb for i in range(len(src))]
        times = np.asarray(src.times)
        src.close()
        prior = ep.T_palm_object_initial
        for kw in ({}, {"roi": False}):
            c = Compare()
            run(c, name, frames, times, single(ep.camera, ep.markers[0], prior, **kw))
            c.report(f"{name}, single marker {kw or ''}")
        if len(ep.markers) > 1:
            c = Compare()
            run(c, name, frames, times, markerset(ep.camera, ep.markers, prior))
            c.report(f"{name}, marker set")
            if args.realcam:
                from workbench.render.realcam import RealCameraModel

                model = RealCameraModel(85, 20000.0, 2.0, 0.0, 1.0, 0.3)
                rng = np.random.default_rng(0)
                real = [
                    model.apply(f, ep.camera, rng=rng, t=float(t))
                    for f, t in zip(frames, times, strict=True)
                ]
                c = Compare()
                run(c, name, real, times, markerset(ep.camera, ep.markers, prior))
                c.report(f"{name}, marker set, real-camera model")
        if args.time:
            fr, ts = frames[::4], times[::4]
            bare = cv2.aruco.ArucoDetector(
                aruco_dictionary(ep.markers[0].dictionary), cv2.aruco.DetectorParameters()
            )
            for img in fr:
                bare.detectMarkers(img)
            T = np.zeros((args.time, len(fr), 3))
            for r in range(args.time):
                if len(ep.markers) > 1:
                    new, old = markerset(ep.camera, ep.markers, prior)
                else:
                    new, old = single(ep.camera, ep.markers[0], prior)
                calls = [lambda img, t, d=bare: d.detectMarkers(img), old.estimate, new.estimate]
                for j, (img, t) in enumerate(zip(fr, ts, strict=True)):
                    for k in range(3):
                        w = (r + j + k) % 3
                        t0 = time.perf_counter()
                        calls[w](img, float(t))
                        T[r, j, w] = time.perf_counter() - t0
            med = np.median(T, axis=0).sum(axis=0)
            print(
                f"   time ({len(fr)} frames x {args.time}): bare detectMarkers "
                f"{1e3 * med[0] / len(fr):.3f} ms, base {med[1] / med[0]:.2f}x, this "
                f"{med[2] / med[0]:.2f}x, this / base {med[2] / med[1]:.3f}",
                flush=True,
            )

    if not args.no_sweep:
        from workbench.vision.sweep import degraded_cells, load_vision_sweep

        spec = load_vision_sweep(ROOT / "scenes" / "vision_sweep.toml")
        c = Compare()
        for cell, corpus, cam, frames in degraded_cells(spec, spec.cells):
            run(
                c,
                f"{cell.degradation}:{cell.label}",
                frames,
                corpus.times,
                single(cam, spec.marker, corpus.Ts_palm_object[0]),
            )
        c.report(f"vision sweep ({len(spec.cells)} cells)")

    photo = args.shared / "real_photos"
    if (photo / "singlemarkersoriginal.jpg").is_file():
        from workbench.vision import load_camera

        rgb = cv2.cvtColor(cv2.imread(str(photo / "singlemarkersoriginal.jpg")), cv2.COLOR_BGR2RGB)
        cam = load_camera(
            photo / "tutorial_camera_params.yml", image_size=(rgb.shape[1], rgb.shape[0])
        )
        c = Compare()
        for mid in (40, 98, 62, 23, 124, 203):
            for size in (0.02, 0.05):
                for img in (rgb, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)):
                    a, b = single(cam, MarkerSpec("DICT_6X6_250", mid, size, np.eye(4)), None)
                    c.add(f"photo {mid}", a.estimate(img, 0.0), b.estimate(img, 0.0))
        c.report("real photo")

    for folder in args.foreign:
        from workbench.vision.foreign import load_corpus
        from workbench.vision.streams import ImageFolderSource, frame_size, read_calibration

        corpus = load_corpus(folder)
        src2 = ImageFolderSource(folder / "frames", fps=float(corpus.info.get("fps", 30.0)))
        cam = read_calibration(folder / "camera.yml").camera(image_size=frame_size(src2))
        frames = [src2.get(i) for i in range(len(src2))]
        c = Compare()
        for prior in (None, corpus.Ts_camera_marker[0]):
            run(c, "foreign", frames, corpus.times, single(cam, corpus.marker, prior))
        c.report(f"foreign frames {folder}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
