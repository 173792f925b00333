"""Speed of the vision side, each figure beside a baseline measured in the same run.

- the whole vision estimate of a 640x480 frame (detection, edge-line corners in undistorted
  coordinates, noise estimate, IPPE pose, ambiguity handling, trust checks) against OpenCV's
  bare ``detectMarkers`` with the same detector on the same frames (target <= 1.2x), on the
  rendered frames and on the same frames through the real-camera model
  (:mod:`workbench.render.realcam`: lens distortion, JPEG, noise, defocus, vignetting); both
  are timed alternately, frame by frame, so machine load hits them alike;
- rendering the shipped 20 s scenario at 30 fps offscreen (colour + depth, occlusion from the
  depth buffer), and the whole ``run_episode`` (render + vision + tactile + fusion), against the
  scenario's own duration (real time; target < 1.0x);
- the segmentation-pass occlusion (two extra passes) against the depth-buffer one.

Frames come from ``scenes/cylinder_rotate.toml`` (hand in front of the marker, with occluded
and visible frames) when the scene module is there, else from a synthetic rotating box.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

Row = dict[str, Any]

_SCENE = Path(__file__).resolve().parents[2] / "scenes" / "cylinder_rotate.toml"


def _episode(duration: float | None = None) -> Any:
    """The shipped rotation scene's episode (or a synthetic one when it cannot be loaded)."""
    try:
        from ..scene import load_scene
        from ..sim import simulate

        ep = simulate(load_scene(_SCENE))
        note = _SCENE.name
    except (ImportError, FileNotFoundError) as e:  # scene module or file not there
        ep = _synthetic_episode()
        note = f"synthetic box ({type(e).__name__})"
    if duration is not None and ep.duration > duration and ep.gt_t is not None:
        import dataclasses

        assert ep.Ts_palm_object_gt is not None

        keep = tuple(s for s in ep.tactile if s.t <= duration)
        k = ep.gt_t <= duration
        meta = dict(ep.meta)
        if meta.get("camera_times") is not None:
            ct = np.asarray(meta["camera_times"])
            meta["camera_times"] = ct[ct <= duration]
        ep = dataclasses.replace(
            ep, tactile=keep, gt_t=ep.gt_t[k], Ts_palm_object_gt=ep.Ts_palm_object_gt[k], meta=meta
        )
    return ep, note


def _synthetic_episode(duration: float = 20.0, rate: float = 100.0) -> Any:
    from ..episode import CameraSpec, Episode, TactileSample
    from ..geometry import make_T, rot_z, transform_points
    from ..markers import load_markers, place_marker
    from ..tactile.surfaces import Box

    reg = load_markers(Path(__file__).resolve().parents[2] / "markers" / "markers.toml")
    surf = Box((0.05, 0.05, 0.08))
    mk = place_marker(reg["box_side"], surf)
    T0 = make_T(np.eye(3), [0.0, -0.05, 0.15])
    R = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    cam = CameraSpec.kinect_like(make_T(R, [0.0, -0.6, 0.15]))
    ts = np.arange(int(duration * rate) + 1) / rate
    ang = np.radians(30) * np.sin(2 * np.pi * ts / 10.0)
    Ts = np.array([T0 @ make_T(rot_z(a), [0, 0, 0]) for a in ang])
    P = np.array([[0.025, 0, 0.02], [-0.025, 0, 0.02], [0, 0.025, -0.02], [0.0, 0.025, 0.03]])
    samples = tuple(
        TactileSample(t=float(t), fingers=("th", "ff", "mf", "rf"), ps_palm=transform_points(T, P))
        for t, T in zip(ts, Ts, strict=True)
    )
    return Episode(
        name="synthetic_box",
        surface=surf,
        T_palm_object_initial=T0,
        tactile=samples,
        gt_t=ts,
        Ts_palm_object_gt=Ts,
        camera=cam,
        marker=mk,
    )


def bench_vision(*, quick: bool = False) -> list[Row]:
    """Measure vision and rendering; return table rows (see the module docstring)."""

    from ..pipeline import run_episode
    from ..render import RenderedFrameSource

    rows: list[Row] = []
    ep, note = _episode(5.0 if quick else None)
    # --- rendering the scenario (all frames) -----------------------------------------------
    src = RenderedFrameSource(ep)
    src.render(0)  # GL context, uploads
    t0 = time.perf_counter()
    frames = []
    step = 4  # keep every 4th frame, in order (the estimator tracks from frame to frame)
    for i in range(len(src)):
        f = src.render(i)
        if i % step == 0:
            frames.append(f.rgb)
    t_render = time.perf_counter() - t0
    src.close()
    duration = float(src.times[-1] - src.times[0] + 1.0 / ep.camera.fps)
    rows.append(
        {
            "name": f"render {len(src)} frames 640x480 "
            f"({duration:.0f} s at {ep.camera.fps:.0f} fps)",
            "value": t_render,
            "unit": "s",
            "baseline_name": "real time",
            "baseline_value": duration,
            "target": "< 1.0x",
            "note": f"{1000 * t_render / len(src):.1f} ms/frame, colour+depth, "
            f"occlusion from depth; {note}",
        }
    )
    # --- whole pipeline ---------------------------------------------------------------------
    t0 = time.perf_counter()
    res = run_episode(ep)
    t_run = time.perf_counter() - t0
    rows.append(
        {
            "name": "run_episode (render + vision + paper/rigid tactile + fused)",
            "value": t_run,
            "unit": "s",
            "baseline_name": "real time",
            "baseline_value": duration,
            "target": "< 1.0x",
            "note": f"{res.metrics['run']['camera_frames']} frames, "
            f"{res.metrics['run']['tactile_samples']} tactile samples",
        }
    )
    # --- segmentation-pass occlusion ----------------------------------------------------------
    seg = RenderedFrameSource(ep, occlusion="segmentation")
    seg.render(0)
    n_seg = min(len(seg), 30 if quick else 90)
    t0 = time.perf_counter()
    for i in range(n_seg):
        seg.render(i)
    t_seg = (time.perf_counter() - t0) / n_seg
    seg.close()
    rows.append(
        {
            "name": "render a frame, occlusion by 2 segmentation passes",
            "value": t_seg * 1000,
            "unit": "ms",
            "baseline_name": "occlusion from the depth buffer",
            "baseline_value": 1000 * t_render / len(src),
            "target": "",
            "note": "the exact method for non-convex meshes (auto-selected for them)",
        }
    )
    # --- vision estimate vs bare detectMarkers on the same frames -----------------------------
    repeats = 4 if quick else 10
    for label, opts in (
        ("vision estimate per 640x480 frame (detect + edge-line corners + IPPE + checks)", {}),
        ("  the same, whole-image detection every frame (roi=False)", {"roi": False}),
    ):
        rows.append(_time_vision(ep, frames, repeats, label, opts, dt=step / ep.camera.fps))
    # --- the same frames through the real-camera model (distortion, blur, noise, JPEG) ------
    import dataclasses

    from ..render.realcam import RealCameraModel

    model = RealCameraModel(
        jpeg_quality=85,
        full_well=6000.0,
        read_noise=2.0,
        defocus_px=0.7,
        vignetting=0.3,
        exposure_amplitude=0.2,
        exposure_jitter=0.03,
    )
    cam = dataclasses.replace(ep.camera, dist=np.array([0.0995, -0.206, 0.0075, 0.0034, 0.5]))
    rng = np.random.default_rng(0)
    real = [model.apply(f, cam, rng=rng, t=k * step / cam.fps) for k, f in enumerate(frames)]
    rows.append(
        _time_vision(
            dataclasses.replace(ep, camera=cam),
            real,
            repeats,
            "  the same frames through the real-camera model (lens distortion, JPEG 85, noise)",
            {},
            dt=step / ep.camera.fps,
        )
    )
    return rows


def _time_vision(
    ep: Any, frames: list[Any], repeats: int, label: str, opts: dict, *, dt: float
) -> Row:
    """Full estimate vs bare ``detectMarkers`` (OpenCV default parameters), alternately."""
    import cv2

    from ..markers import aruco_dictionary
    from .aruco import ArucoEstimator

    bare = cv2.aruco.ArucoDetector(
        aruco_dictionary(ep.marker.dictionary), cv2.aruco.DetectorParameters()
    )
    t_bare = t_full = 0.0
    n_ok = 0
    for img in frames:  # warm up
        bare.detectMarkers(img)
    # The estimator tracks frame to frame, so it sees the frames in order; ABBA order per
    # frame: whichever call comes second finds the image in cache.
    for r in range(repeats):
        est = ArucoEstimator(ep.camera, ep.marker, prior=ep.T_palm_object_initial, **opts)
        for j, img in enumerate(frames):
            t = j * dt
            if (r + j) % 2 == 0:
                a = time.perf_counter()
                bare.detectMarkers(img)
                b = time.perf_counter()
                e = est.estimate(img, t)
                c = time.perf_counter()
                t_bare += b - a
                t_full += c - b
            else:
                a = time.perf_counter()
                e = est.estimate(img, t)
                b = time.perf_counter()
                bare.detectMarkers(img)
                c = time.perf_counter()
                t_full += b - a
                t_bare += c - b
            n_ok += e.status == "ok"
    n = repeats * len(frames)
    return {
        "name": label,
        "value": 1000 * t_full / n,
        "unit": "ms",
        "baseline_name": "bare detectMarkers, same frames",
        "baseline_value": 1000 * t_bare / n,
        "target": "<= 1.2x",
        "note": f"{len(frames)} frames x {repeats}, trusted in {100 * n_ok / n:.0f} %, "
        f"cv2 threads {cv2.getNumThreads()}",
    }


def bench_marker_set(*, quick: bool = False) -> list[Row]:
    """The whole marker-set estimate (:class:`workbench.vision.markerset.MarkerSetEstimator`:
    detection, every marker's checks, the joint LM PnP, outliers, covariance) per frame of
    the shipped marker-set scenes, against bare ``detectMarkers`` (OpenCV defaults, whole
    image) on the same frames, timed alternately frame by frame, each frame's median over the
    repeats (target <= 1.5x); beside it the set with one round of the all-edges fit
    (``inner_rounds=1``: the cheaper setting, less accurate through the real-camera model; see
    docs/marker-sets.md) and the paper's single marker (:class:`ArucoEstimator`) on the same
    frames."""
    import cv2

    from ..markers import aruco_dictionary
    from ..render import RenderedFrameSource
    from ..scene import load_scene
    from ..sim import simulate
    from .aruco import ArucoEstimator
    from .markerset import MarkerSetEstimator

    rows: list[Row] = []
    root = Path(__file__).resolve().parents[2] / "scenes"
    step = 4
    repeats = 3 if quick else 6
    for name in ("cylinder_markers", "box_markers"):
        ep = simulate(load_scene(root / f"{name}.toml"))
        src = RenderedFrameSource(ep)
        n = len(src) if not quick else min(len(src), int(8 * ep.camera.fps))
        frames = [src.render(i).rgb for i in range(0, n, step)]
        src.close()
        dt = step / ep.camera.fps
        bare = cv2.aruco.ArucoDetector(
            aruco_dictionary(ep.markers[0].dictionary), cv2.aruco.DetectorParameters()
        )
        for img in frames:
            bare.detectMarkers(img)
        # per frame and repeat, each call's time; the figure is the sum over the frames of
        # each frame's median over the repeats (a machine shared with other jobs stalls a few
        # calls by 10-100x, which a mean over all calls would count)
        times = np.zeros((repeats, len(frames), 4))
        n_ok = n_one = n_fast = 0
        for r in range(repeats):
            prior = ep.T_palm_object_initial
            est = MarkerSetEstimator(ep.camera, ep.markers, prior=prior)
            fast = MarkerSetEstimator(ep.camera, ep.markers, prior=prior, inner_rounds=1)
            one = ArucoEstimator(ep.camera, ep.markers[0], prior=prior)
            for j, img in enumerate(frames):
                order = (r + j) % 4
                for k in range(4):
                    what = (order + k) % 4
                    a = time.perf_counter()
                    if what == 0:
                        bare.detectMarkers(img)
                    elif what == 1:
                        e = est.estimate(img, j * dt)
                        n_ok += e.status == "ok"
                    elif what == 2:
                        e1 = one.estimate(img, j * dt)
                        n_one += e1.status == "ok"
                    else:
                        e2 = fast.estimate(img, j * dt)
                        n_fast += e2.status == "ok"
                    times[r, j, what] = time.perf_counter() - a
        med = np.median(times, axis=0).mean(axis=0)  # per frame: median over the repeats
        mean = times.mean(axis=(0, 1))
        t_bare, t_set, t_one, t_fast = med
        m = repeats * len(frames)
        rows.append(
            {
                "name": f"marker-set estimate per frame, {name} ({len(ep.markers)} markers)",
                "value": 1000 * t_set,
                "unit": "ms",
                "baseline_name": "bare detectMarkers, same frames",
                "baseline_value": 1000 * t_bare,
                "target": "<= 1.5x",
                "note": f"{len(frames)} frames x {repeats}, each frame's median; pose in "
                f"{100 * n_ok / m:.0f} %; means over all calls {mean[1] / mean[0]:.2f}x",
            }
        )
        rows.append(
            {
                "name": f"  the set with one all-edges round (inner_rounds=1, {name})",
                "value": 1000 * t_fast,
                "unit": "ms",
                "baseline_name": "bare detectMarkers, same frames",
                "baseline_value": 1000 * t_bare,
                "target": "",
                "note": f"pose in {100 * n_fast / m:.0f} %",
            }
        )
        rows.append(
            {
                "name": f"  the paper's single marker on the same frames ({name})",
                "value": 1000 * t_one,
                "unit": "ms",
                "baseline_name": "bare detectMarkers, same frames",
                "baseline_value": 1000 * t_bare,
                "target": "",
                "note": f"pose in {100 * n_one / m:.0f} %",
            }
        )
    return rows
