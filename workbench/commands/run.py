"""``workbench run SCENE.toml --out DIR``: the vision-vs-touch experiment (the paper's Fig. 5).

Simulates the scene (ground truth, hand joints, tactile samples), renders the shoulder camera's
frames offscreen (30 fps for the shipped scenes) with the hand in front of the marked object,
runs the tactile estimators, ArUco vision and the fused estimate on the same timeline, and
writes ``DIR/estimates.csv``, ``DIR/occlusion.csv``, ``DIR/metrics.json`` and ``DIR/fig5.png``
(``--save-frames``: also ``DIR/frames/*.png`` with the detected corners drawn).

Vision alone on a recorded or live stream (no scene): ``--frames DIR_OR_VIDEO`` or ``--live
DEVICE`` with ``--camera FILE`` (TOML with ``[camera]`` and ``[marker]`` tables as in a session's
session.toml, or an OpenCV calibration file plus ``--marker-dictionary/--marker-id/--marker-size``)
writes ``DIR/estimates.csv`` with the ``vision`` source and ``DIR/metrics.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from . import add_estimators


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="run the vision-vs-touch experiment on a scene (Fig. 5), or vision on a stream",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "scene", type=Path, nargs="?", help="scene TOML (e.g. scenes/cylinder_rotate.toml)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    add_estimators(p, ("paper", "rigid"))
    p.add_argument("--mode", choices=("anchored", "reproject"), default="anchored")
    p.add_argument("--noise", type=float, default=None, help="contact noise [%%] (scene default)")
    p.add_argument("--seed", type=int, default=None, help="random seed (scene default)")
    p.add_argument("--no-vision", action="store_true", help="touch only: no frames, no vision")
    p.add_argument("--no-fused", action="store_true", help="no fused estimate")
    p.add_argument("--save-frames", action="store_true", help="write annotated frames too")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    g = p.add_argument_group("vision on a recorded or live stream (instead of a scene)")
    g.add_argument("--frames", type=Path, default=None, help="image folder or video file")
    g.add_argument("--live", default=None, help="camera device index or URL (cv2.VideoCapture)")
    g.add_argument(
        "--camera", type=Path, default=None, help="camera (+ marker) TOML or OpenCV file"
    )
    g.add_argument("--fps", type=float, default=None, help="frame rate of an image folder/video")
    g.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    g.add_argument("--marker-dictionary", default=None, help="e.g. DICT_4X4_50")
    g.add_argument("--marker-id", type=int, default=None)
    g.add_argument("--marker-size", type=float, default=None, help="black square side [m]")
    p.set_defaults(func=run)


def _summary(result) -> str:  # RunResult -> text
    lines = []
    src = result.metrics.get("sources", {})
    for name, m in src.items():
        if name == "ground_truth":
            continue
        r = m.get("rotation_about_axis_deg") or {}
        t = m.get("translation_error_mm") or {}
        if r.get("n"):
            lines.append(
                f"  {name:15s} angle error mean {r['mean_abs']:.2f} deg "
                f"(min {r['min']:+.2f}, max {r['max']:+.2f}), "
                f"translation {t['mean']:.2f} mm, lost {100 * (m.get('fraction_lost') or 0):.0f} %"
            )
        else:
            lines.append(f"  {name:15s} no pose (lost {100 * (m.get('fraction_lost') or 0):.0f} %)")
    v = src.get("vision")
    if v and "first_lost_at_gt_angle_deg" in v:
        lines.append(
            f"  vision first lost the marker at t={v['first_lost_t']:.2f} s, "
            f"object turned {v['first_lost_at_gt_angle_deg']:+.1f} deg (paper: 25 deg)"
        )
    return "\n".join(lines)


def _run_stream(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from ..episode import MarkerSpec
    from ..errors import VisionError
    from ..vision import (
        ArucoEstimator,
        ImageFolderSource,
        LiveCamera,
        VideoFileSource,
        frame_size,
        read_calibration,
        track_stream,
    )

    if args.camera is None:
        raise VisionError("--frames/--live need --camera (intrinsics, and a [marker] table)")
    calibration = read_calibration(args.camera)
    marker = None
    if args.camera.suffix.lower() == ".toml":
        import tomllib

        from ..markers import marker_from_table

        table = tomllib.loads(args.camera.read_text()).get("marker")
        if table is not None:
            if "T_object_marker" not in table:
                table = {**table, "T_object_marker": np.eye(4).tolist()}
            marker = marker_from_table(
                table, None, base_dir=args.camera.parent, where=f"{args.camera} [marker]"
            )
    if any(v is not None for v in (args.marker_dictionary, args.marker_id, args.marker_size)):
        if None in (args.marker_dictionary, args.marker_id, args.marker_size):
            raise VisionError("give all of --marker-dictionary, --marker-id and --marker-size")
        marker = MarkerSpec(args.marker_dictionary, args.marker_id, args.marker_size, np.eye(4))
    if marker is None:
        raise VisionError(f"{args.camera}: no [marker] table; pass --marker-dictionary/-id/-size")
    source: Any
    if args.live is not None:
        device = int(args.live) if str(args.live).isdigit() else args.live
        source = LiveCamera(device)
        size = source.size
    elif args.frames.is_dir():
        source = ImageFolderSource(args.frames, fps=args.fps or calibration.fps or 30.0)
        size = frame_size(source)
    else:
        source = VideoFileSource(args.frames, fps=args.fps)
        size = frame_size(source)
    # the image size from the frames when the file has none (checked when it has)
    camera = calibration.camera(image_size=size)
    est = ArucoEstimator(camera, marker)
    from ..geometry import T_to_pos_quat
    from . import check_out_dir

    out = check_out_dir(Path(args.out))
    out.mkdir(parents=True, exist_ok=True)
    n = lost = 0
    reasons: dict[str, int] = {}
    try:
        with open(out / "estimates.csv", "w") as f:
            f.write("t,source,x,y,z,qw,qx,qy,qz,status\n")
            for e in track_stream(source, est, max_frames=args.max_frames):
                n += 1
                if e.status == "ok" and e.T_palm_object is not None:
                    p, q = T_to_pos_quat(e.T_palm_object)
                    vals = ",".join(f"{v:.9g}" for v in (*p, *q))
                else:
                    lost += 1
                    reasons[e.reason] = reasons.get(e.reason, 0) + 1
                    vals = ",,,,,,"
                f.write(f"{e.t:.6f},vision,{vals},{e.status}\n")
                f.flush()
    finally:
        if hasattr(source, "close"):
            source.close()
    metrics = {
        "sources": {
            "vision": {
                "samples": n,
                "ok": n - lost,
                "fraction_lost": lost / n if n else None,
                "lost_reasons": reasons,
            }
        }
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if not args.quiet:
        print(
            f"vision on {args.live if args.live is not None else args.frames}: "
            f"{n} frames, {lost} lost -> {out}"
        )
    return 0


def _renders(path: Path) -> bool:
    """Whether the scene file has a camera and a marker (a quick look before it is loaded, to
    start the render processes early; the loader checks the file properly)."""
    import tomllib

    try:
        t = tomllib.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return "camera" in t and ("marker" in t or "markers" in t)


def run(args: argparse.Namespace) -> int:
    if args.frames is not None or args.live is not None:
        if args.scene is not None:
            raise ValueError("give a scene, or --frames/--live, not both")
        return _run_stream(args)
    if args.scene is None:
        raise ValueError("expected a scene TOML (or --frames/--live with --camera)")
    from . import check_out_dir

    check_out_dir(args.out)
    from ..render.ahead import prestart, quick_handoff, simulate_rendering

    if not args.no_vision and _renders(Path(args.scene)):
        prestart()  # the render processes start up while the scene loads and simulates
    from ..pipeline import run_episode, write_outputs
    from ..scene import load_scene
    from ..sim import simulate

    scene = load_scene(args.scene)

    progress = not args.quiet and sys.stderr.isatty()
    with quick_handoff():  # frames render in a thread beside the simulation and the estimators
        if args.no_vision:
            episode = simulate(scene, noise_percent=args.noise, seed=args.seed)
        else:
            episode = simulate_rendering(scene, noise_percent=args.noise, seed=args.seed)
        result = run_episode(
            episode,
            estimators=args.estimators,
            mode=args.mode,
            vision=not args.no_vision,
            fused=not args.no_fused and not args.no_vision,
            progress=progress,
        )
    write_outputs(result, args.out, save_frames=args.save_frames, progress=progress)
    if not args.quiet:
        print(f"ran {episode.name} ({', '.join(result.tracks)}) -> {args.out}")
        print(_summary(result))
    return 0
