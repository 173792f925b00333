"""Time the partly-hidden-marker path of the marker-set estimate
(``MarkerSetEstimator._with_partial``) of this checkout against another checkout's (``--base``,
e.g. main), in one process, alternately, on the calls one pass over a scene's frames makes.

One pass of this checkout's estimator over every fourth rendered frame records each
``_with_partial`` call (its arguments); the other checkout's package is loaded under another
name and its estimator, built alike, takes the same calls. Each call is timed with both, in
alternating order, ``--repeats`` times; the medians are averaged over the calls. Also timed
alone: ``partial_corners`` and ``inner_edge_corners(..., rounds=4)`` of each call's partly
hidden marker (its first). The results of both checkouts are compared (the decision,
the pose, the corners used; each piece's values) and the largest difference printed. Each
call's time is the median over the repeats; the mean over the calls is printed. Not a
test: it prints figures.

    python scripts/partial_speed.py --base ../other-checkout [--scene box_markers] [--repeats N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _twin import as_base as _as  # noqa: E402
from _twin import load_as as _load_as  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, required=True, help="the other checkout (e.g. main)")
    ap.add_argument("--scene", default="box_markers")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--clock", choices=["wall", "thread"], default="wall")
    ap.add_argument("--frames", type=Path, help="an .npz of frames to load or save (speed-up)")
    args = ap.parse_args()

    from workbench.scene import load_scene
    from workbench.sim import simulate
    from workbench.vision import markerset as new_ms

    ep = simulate(load_scene(ROOT / "scenes" / f"{args.scene}.toml"))
    if args.frames is not None and args.frames.exists():
        frames = list(np.load(args.frames)["frames"])
    else:
        from workbench.render import RenderedFrameSource

        src = RenderedFrameSource(ep)
        frames = [src.render(i).rgb for i in range(0, len(src), 4)]
        src.close()
        if args.frames is not None:
            np.savez(args.frames, frames=np.array(frames))

    base = _load_as(args.base.resolve(), "workbench_base")
    import importlib

    old_ms = importlib.import_module("workbench_base.vision.markerset")

    calls = []
    orig = new_ms.MarkerSetEstimator._with_partial

    def record(self, image, fit, used, ideal, partial, found, shifts):
        calls.append(
            (image, fit, list(used), dict(ideal), list(partial), dict(found), list(shifts))
        )
        return orig(self, image, fit, used, ideal, partial, found, shifts)

    new_ms.MarkerSetEstimator._with_partial = record
    est = new_ms.MarkerSetEstimator(ep.camera, ep.markers, prior=ep.T_palm_object_initial)
    for j, img in enumerate(frames):
        est.estimate(img, j * 4 / ep.camera.fps)
    new_ms.MarkerSetEstimator._with_partial = orig
    print(f"{args.scene}: {len(frames)} frames, {len(calls)} _with_partial calls ({base.__name__})")
    if not calls:
        return 0
    new = new_ms.MarkerSetEstimator(ep.camera, ep.markers, prior=ep.T_palm_object_initial)
    old = old_ms.MarkerSetEstimator(
        _as(ep.camera, base), [_as(m, base) for m in ep.markers], prior=ep.T_palm_object_initial
    )

    # the results: identical decisions, poses to rounding
    d_pose = 0.0
    n_diff = 0
    for c in calls:
        a, b = new._with_partial(*c), old._with_partial(*c)
        if (a is None) != (b is None) or (a is not None and a[1] != b[1]):
            n_diff += 1
            continue
        if a is not None:
            d_pose = max(d_pose, float(np.abs(a[0].T_palm_object - b[0].T_palm_object).max()))
    print(f"results: {n_diff} calls decide differently; largest pose difference {d_pose:.2e}")

    # per call (image, estimator's marker k): the two pieces alone, and the whole step
    def parts(ms, e):
        def pc(c):
            image, k = c[0], c[4][0]
            p = e._per[k]
            return ms.partial_corners(image, c[5][k], p.lens, p.fitter.bits, shift_px=0.2)

        def iec(c):
            image, k = c[0], c[4][0]
            p = e._per[k]
            seed = p.lens.undistort(c[5][k])
            return ms.inner_edge_corners(image, seed, p.lens, e._edge_samples[k], rounds=4)

        return {
            "_with_partial": lambda c: e._with_partial(*c),
            "partial_corners": pc,
            "inner_edge_corners r=4": iec,
        }

    jobs = {"new": parts(new_ms, new), "base": parts(old_ms, old)}
    for label in ("partial_corners", "inner_edge_corners r=4"):
        worst = 0.0
        for c in calls:
            a, b = jobs["new"][label](c), jobs["base"][label](c)
            if (a is None) != (b is None):
                worst = np.inf
            elif a is not None:
                for x, y in zip(a, b, strict=True):
                    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
                    same = (x == y) | (np.isnan(x) & np.isnan(y))
                    worst = max(worst, float(np.abs(np.where(same, 0.0, x - y)).max()))
        print(f"{label}: largest difference of the results {worst:.2e}")
    clock = time.thread_time if args.clock == "thread" else time.perf_counter
    print(
        f"times: {args.clock} clock, per call the median of {args.repeats} repeats, mean over calls"
    )
    for label in jobs["new"]:
        fns = (jobs["new"][label], jobs["base"][label])
        for c in calls[:3]:
            fns[0](c), fns[1](c)  # warm (numba loading)
        T = np.zeros((args.repeats, len(calls), 2))
        for r in range(args.repeats):
            for q, c in enumerate(calls):
                for w in (0, 1) if (r + q) % 2 == 0 else (1, 0):
                    t0 = clock()
                    fns[w](c)
                    T[r, q, w] = clock() - t0
        med = np.median(T, axis=0).mean(axis=0) * 1e3
        print(
            f"{label:24s} new {med[0]:.3f} ms  base {med[1]:.3f} ms  new/base {med[0] / med[1]:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
