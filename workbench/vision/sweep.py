"""The vision sweep: false rejections and false acceptances over every real-camera degradation.

``workbench sweep scenes/vision_sweep.toml --out DIR`` (``[sweep] kind = "vision"``) renders
one short trajectory of a marked box (turning +-35 deg about the vertical, tilting +-10 deg,
off-centre in the image where lens distortion matters, a fingertip crossing the marker for a
fifth of the frames), then degrades the frames with :class:`workbench.render.realcam.
RealCameraModel` one degradation at a time, at each of its levels, and all together at
realistic levels ("realistic"); small markers (15-40 px a side) are rendered from further away.
Every cell's frames go to two methods in the same run:

- ``workbench``: :class:`workbench.vision.ArucoEstimator` (tracking from frame to frame, the
  initial pose as prior, as the pipeline runs it);
- ``opencv``: bare OpenCV, ``ArucoDetector`` with default parameters +
  ``solvePnP(SOLVEPNP_IPPE_SQUARE)`` with the camera's distortion
  (:func:`workbench.vision.aruco.bare_opencv_pose`).

Per cell and method (``DIR/vision_sweep.csv``): ``frames``, ``full_view`` (frames with the whole
marker visible, from the renderer's occlusion pass), ``false_rejection_rate`` (full-view frames
given no pose: lost or ambiguous, over full-view frames), ``false_acceptances`` and
``false_acceptance_rate`` (poses more than ``fa_deg`` or ``fa_mm`` off the truth, over the
poses given), ``ambiguous`` (frames said ambiguous), ``rot_err_median_deg``,
``rot_err_max_deg``, ``trans_err_max_mm`` over the poses given, ``marker_px`` (median side).
``DIR/vision_sweep.png`` plots both rates per cell, both methods side by side.
"""

from __future__ import annotations

import csv
import math
import time
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import CameraSpec, MarkerSpec
from ..errors import SceneError
from ..geometry import inv_T, make_T, rot_x, rot_z, rotation_error_deg

Array = NDArray[np.float64]

__all__ = [
    "CSV_COLUMNS",
    "SweepCell",
    "VisionSweepSpec",
    "load_vision_sweep",
    "plot_vision_sweep",
    "run_vision_sweep",
    "write_vision_sweep_csv",
]

#: Columns of vision_sweep.csv.
CSV_COLUMNS = (
    "degradation",
    "level",
    "method",
    "frames",
    "full_view",
    "false_rejections",
    "false_rejection_rate",
    "poses",
    "false_acceptances",
    "false_acceptance_rate",
    "ambiguous",
    "rot_err_median_deg",
    "rot_err_max_deg",
    "trans_err_max_mm",
    "marker_px",
)

#: Degradations of the sweep and the RealCameraModel field (or special key) each level sets.
DEGRADATIONS: dict[str, str] = {
    "distortion": "dist",  # a list of OpenCV coefficient vectors
    "jpeg": "jpeg_quality",
    "noise": "full_well+read_noise",  # pairs [full_well, read_noise]
    "motion_blur": "exposure_time",
    "defocus": "defocus_px",
    "vignetting": "vignetting",
    "exposure": "exposure_amplitude",
    "small_marker": "marker_px",
}


@dataclass(frozen=True)
class SweepCell:
    """One column of the sweep: a degradation at a level (``label``), the camera model, the
    lens distortion (None: none) and the marker's target size in pixels (None: default)."""

    degradation: str
    label: str
    model: Any
    dist: tuple[float, ...] | None = None
    marker_px: float | None = None


@dataclass(frozen=True)
class VisionSweepSpec:
    """A vision sweep file (see the module docstring and ``scenes/vision_sweep.toml``)."""

    name: str
    camera: CameraSpec
    marker: MarkerSpec
    frames: int
    fps: float
    marker_px: float
    turn_deg: float
    tilt_deg: float
    offset_px: tuple[float, float]
    occluder: bool
    cells: tuple[SweepCell, ...]
    fa_deg: float = 10.0
    fa_mm: float = 10.0
    seed: int = 0


def load_vision_sweep(path: str | Path) -> VisionSweepSpec:
    """Read a vision sweep file (TOML with ``[sweep] kind = "vision"``); SceneError names the
    file and key of anything malformed."""
    from ..render.realcam import RealCameraModel
    from ..scene import _Table

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"sweep file not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{p}: not valid TOML: {e}") from None
    file = str(p)
    top = _Table(data, file, "")
    name = top.string("name", p.stem)
    top.string("description", "")
    cam_t = top.table("camera") if top.has("camera") else _Table({}, file, "camera")
    W = cam_t.integer("width", 640, lo=16)
    H = cam_t.integer("height", 480, lo=16)
    f = cam_t.number("f", 525.0, lo=1.0, unit="px")
    cam_t.finish()
    camera = CameraSpec(
        width=W,
        height=H,
        K=np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]]),
        T_palm_camera=np.eye(4),
    )
    mk_t = top.table("marker") if top.has("marker") else _Table({}, file, "marker")
    dictionary = mk_t.string("dictionary", "DICT_4X4_50")
    marker_id = mk_t.integer("id", 7, lo=0)
    size = mk_t.number("size", 0.03, lo=0.0, lo_open=True, unit="m")
    mk_t.finish()
    # the marker on the object's -y face, facing the camera (which looks along +z)
    R = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    marker = MarkerSpec(dictionary, marker_id, size, make_T(R, [0.0, -0.0253, 0.0]))
    tr = top.table("trajectory") if top.has("trajectory") else _Table({}, file, "trajectory")
    frames = tr.integer("frames", 90, lo=4)
    fps = tr.number("fps", 30.0, lo=0.0, lo_open=True, unit="Hz")
    marker_px = tr.number("marker_px", 55.0, lo=5.0, unit="px")
    turn = tr.number("turn_deg", 35.0, lo=0.0, hi=80.0, unit="deg")
    tilt = tr.number("tilt_deg", 10.0, lo=0.0, hi=60.0, unit="deg")
    off = tr.vector("offset_px", 2, [150.0, 60.0], unit="px")
    occluder = tr.boolean("occluder", True)
    tr.finish()
    if not top.has("sweep"):
        top.fail("sweep", "a [sweep] table with kind = 'vision' and the degradation levels")
    sw = top.table("sweep")
    kind = sw.string("kind", "vision", choices=("vision",))
    del kind
    fa_deg = sw.number("false_acceptance_deg", 10.0, lo=0.0, lo_open=True, unit="deg")
    fa_mm = sw.number("false_acceptance_mm", 10.0, lo=0.0, lo_open=True, unit="mm")
    seed = sw.integer("seed", 0, lo=0)
    cells: list[SweepCell] = [SweepCell("clean", "-", RealCameraModel())]
    for deg in DEGRADATIONS:
        if not sw.has(deg):
            continue
        levels = sw.raw(deg)
        where = f"[sweep] {deg}"
        if not isinstance(levels, list) or not levels:
            raise SceneError(f"{file}: {where}: expected a non-empty list of levels")
        for lv in levels:
            try:
                cells.append(_cell(deg, lv))
            except (ValueError, TypeError) as e:
                raise SceneError(f"{file}: {where}: level {lv!r}: {e}") from None
    if sw.has("realistic"):
        rt = sw.table("realistic")
        dist = rt.numbers("dist", [0.0995, -0.206, 0.0075, 0.0034, 0.5])
        sizes = rt.numbers("marker_px", [55.0], unit="px")
        kw = {k: rt.raw(k) for k in RealCameraModel.field_names() if rt.has(k)}
        rt.finish()
        try:
            model = RealCameraModel(**kw)
        except (ValueError, TypeError) as e:
            raise SceneError(f"{file}: [sweep.realistic]: {e}") from None
        for s in sizes:
            cells.append(
                SweepCell("realistic", f"{s:g} px", model, tuple(map(float, dist)), float(s))
            )
    sw.finish()
    top.finish({"name", "description", "camera", "marker", "trajectory", "sweep"})
    return VisionSweepSpec(
        name=name,
        camera=camera,
        marker=marker,
        frames=frames,
        fps=fps,
        marker_px=marker_px,
        turn_deg=turn,
        tilt_deg=tilt,
        offset_px=(float(off[0]), float(off[1])),
        occluder=occluder,
        cells=tuple(cells),
        fa_deg=fa_deg,
        fa_mm=fa_mm,
        seed=seed,
    )


def _cell(deg: str, lv: Any) -> SweepCell:
    from ..render.realcam import RealCameraModel

    if deg == "distortion":
        d = tuple(float(x) for x in lv)
        if len(d) not in (4, 5, 8, 12, 14):
            raise ValueError("expected 4, 5, 8, 12 or 14 OpenCV distortion coefficients")
        return SweepCell(deg, f"k1={d[0]:g} k3={d[4] if len(d) > 4 else 0:g}", RealCameraModel(), d)
    if deg == "noise":
        fw, rn = (float(x) for x in lv)
        return SweepCell(
            deg, f"fw={fw:g} read={rn:g}", RealCameraModel(full_well=fw, read_noise=rn)
        )
    if deg == "small_marker":
        return SweepCell(deg, f"{float(lv):g} px", RealCameraModel(), None, float(lv))
    if deg == "jpeg":
        return SweepCell(deg, f"q={int(lv)}", RealCameraModel(jpeg_quality=int(lv)))
    if deg == "exposure":
        a = float(lv)
        return SweepCell(
            deg,
            f"{a:g}",
            RealCameraModel(exposure_amplitude=a, exposure_period=2.0, exposure_jitter=0.25 * a),
        )
    field_name = DEGRADATIONS[deg]
    kw: dict[str, Any] = {field_name: float(lv)}
    return SweepCell(deg, f"{float(lv):g}", RealCameraModel(**kw))


# --------------------------------------------------------------------------- corpus


@dataclass(frozen=True)
class _Corpus:
    camera: CameraSpec
    Ts_palm_object: Array
    rgb: list[NDArray[np.uint8]]
    full_view: NDArray[np.bool_]
    corners_px: Array  # ideal (undistorted) true corners (F, 4, 2)
    blur_px: Array  # (F, 2) marker centre image motion per second [px/s]
    times: Array


def _trajectory(spec: VisionSweepSpec, distance: float) -> tuple[Array, Array]:
    """Object poses (F, 4, 4) in the camera frame (T_palm_camera = identity) and times."""
    f = spec.camera.K[0, 0]
    ts = np.arange(spec.frames) / spec.fps
    dur = spec.frames / spec.fps
    a = np.radians(spec.turn_deg) * np.sin(2 * np.pi * ts / dur)
    b = np.radians(spec.tilt_deg) * np.sin(2 * np.pi * ts / (0.7 * dur) + 0.5)
    # object frame: z up (image -y), the marker face (-y) towards the camera (-z)
    R0 = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    x = spec.offset_px[0] * distance / f
    y = -spec.offset_px[1] * distance / f
    Ts = np.array(
        [
            make_T(R0 @ rot_z(ai) @ rot_x(bi), [x + 0.01 * math.sin(3 * ti), y, distance])
            for ai, bi, ti in zip(a, b, ts, strict=True)
        ]
    )
    return Ts, ts


def _render_corpus(spec: VisionSweepSpec, marker_px: float) -> _Corpus:
    import trimesh

    from ..render import SceneRenderer
    from ..tactile.surfaces import Box

    f = spec.camera.K[0, 0]
    distance = f * spec.marker.size / marker_px
    Ts, ts = _trajectory(spec, distance)
    links = []
    if spec.occluder:
        links = [("tip", trimesh.creation.capsule(height=0.06, radius=0.008))]
    rgb: list[NDArray[np.uint8]] = []
    full = np.zeros(len(Ts), dtype=bool)
    corners = np.full((len(Ts), 4, 2), np.nan)
    n = len(Ts)
    a0, a1 = int(0.4 * n), int(0.6 * n)
    with SceneRenderer(spec.camera, Box((0.05, 0.05, 0.08)), spec.marker, hand_links=links) as r:
        for i, T in enumerate(Ts):
            poses = None
            if links:
                if a0 <= i < a1:
                    # a fingertip crossing the marker, 15 mm in front of it
                    s = (i - a0) / max(a1 - a0 - 1, 1)
                    p_obj = np.array([-0.03 + 0.06 * s, -0.045, 0.0])
                    p = T[:3, :3] @ p_obj + T[:3, 3]
                    poses = {"tip": make_T(T[:3, :3], p)}
                else:
                    poses = {"tip": make_T(np.eye(3), [10.0, 0.0, 0.0])}
            fr = r.render(T, link_poses=poses, noise_seed=(spec.seed, i))
            rgb.append(fr.rgb)
            full[i] = fr.visible_fraction >= 0.999
            corners[i] = fr.corners_px
    # marker centre image velocity [px/s] (central differences)
    c = corners.mean(axis=1)
    v = np.gradient(c, ts, axis=0)
    return _Corpus(spec.camera, Ts, rgb, full, corners, v, ts)


# --------------------------------------------------------------------------- run


def degraded_cells(
    spec: VisionSweepSpec, cells: Sequence[SweepCell]
) -> Iterator[tuple[SweepCell, _Corpus, CameraSpec, list[Any]]]:
    """Each cell with its clean corpus (rendered once per marker size), its camera (the cell's
    lens distortion, if any) and its degraded frames, in order."""
    corpora: dict[float, _Corpus] = {}
    for cell in cells:
        px = cell.marker_px or spec.marker_px
        if px not in corpora:
            corpora[px] = _render_corpus(spec, px)
        corpus = corpora[px]
        cam = corpus.camera
        if cell.dist is not None:
            cam = replace(cam, dist=np.array(cell.dist, dtype=float))
        yield cell, corpus, cam, _degrade(corpus, cell, cam, spec.seed)


def run_vision_sweep(
    spec: VisionSweepSpec, *, progress: bool = False, cells: int | None = None
) -> list[dict[str, Any]]:
    """Run every cell (the first ``cells`` when given) with both methods; rows of the CSV."""
    import cv2
    from tqdm import tqdm

    from ..markers import aruco_dictionary
    from .aruco import ArucoEstimator, bare_opencv_pose

    todo = spec.cells if cells is None else spec.cells[:cells]
    bare = cv2.aruco.ArucoDetector(
        aruco_dictionary(spec.marker.dictionary), cv2.aruco.DetectorParameters()
    )
    rows: list[dict[str, Any]] = []
    bar = tqdm(todo, desc="vision sweep", disable=not progress, leave=False)
    for cell, corpus, cam, frames in degraded_cells(spec, bar):
        est = ArucoEstimator(cam, spec.marker, prior=corpus.Ts_palm_object[0])
        results: dict[str, list[tuple[str, Array | None]]] = {"workbench": [], "opencv": []}
        for i, img in enumerate(frames):
            e = est.estimate(img, float(corpus.times[i]))
            results["workbench"].append((e.status, e.T_palm_object))
            _, T_cm = bare_opencv_pose(bare, img, spec.marker, cam)
            T = None if T_cm is None else T_cm @ inv_T(spec.marker.T_object_marker)
            results["opencv"].append(("ok" if T is not None else "lost", T))
        side = np.linalg.norm(corpus.corners_px - np.roll(corpus.corners_px, 1, axis=1), axis=2)
        for method, res in results.items():
            rows.append(
                _score(cell, method, res, corpus, spec, float(np.nanmedian(side.mean(axis=1))))
            )
    return rows


def _degrade(corpus: _Corpus, cell: SweepCell, cam: CameraSpec, seed: int) -> list[Any]:
    model = cell.model
    if cell.dist is None and all(
        getattr(model, k) == 0
        for k in (
            "jpeg_quality",
            "full_well",
            "read_noise",
            "exposure_time",
            "defocus_px",
            "vignetting",
            "exposure_amplitude",
            "exposure_jitter",
        )
    ):
        return corpus.rgb
    out = []
    for i, img in enumerate(corpus.rgb):
        rng = np.random.default_rng((seed, i, 11))
        out.append(
            model.apply(
                img,
                cam,
                rng=rng,
                t=float(corpus.times[i]),
                blur_px=corpus.blur_px[i] * model.exposure_time,
            )
        )
    return out


def _score(
    cell: SweepCell,
    method: str,
    res: list[tuple[str, Array | None]],
    corpus: _Corpus,
    spec: VisionSweepSpec,
    marker_px: float,
) -> dict[str, Any]:
    full = corpus.full_view
    status = [s for s, _ in res]
    given = np.array([T is not None and s == "ok" for s, T in res])
    fr = int(np.sum(full & ~given))
    rot, trans = [], []
    for (_, T), T_true in zip(res, corpus.Ts_palm_object, strict=True):
        if T is None:
            continue
        rot.append(float(rotation_error_deg(T[:3, :3], T_true[:3, :3])))
        trans.append(1000.0 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])))
    rot_a, trans_a = np.array(rot), np.array(trans)
    fa = int(np.sum((rot_a > spec.fa_deg) | (trans_a > spec.fa_mm)))
    n_full = int(full.sum())
    return {
        "degradation": cell.degradation,
        "level": cell.label,
        "method": method,
        "frames": len(res),
        "full_view": n_full,
        "false_rejections": fr,
        "false_rejection_rate": fr / n_full if n_full else math.nan,
        "poses": int(given.sum()),
        "false_acceptances": fa,
        "false_acceptance_rate": fa / len(rot) if rot else 0.0,
        "ambiguous": int(sum(s == "ambiguous" for s in status)),
        "rot_err_median_deg": float(np.median(rot_a)) if rot else math.nan,
        "rot_err_max_deg": float(rot_a.max()) if rot else math.nan,
        "trans_err_max_mm": float(trans_a.max()) if rot else math.nan,
        "marker_px": marker_px,
    }


# --------------------------------------------------------------------------- outputs


def write_vision_sweep_csv(rows: list[dict[str, Any]], path: str | Path) -> Path:
    p = Path(path)
    with open(p, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([f"{r[c]:.6g}" if isinstance(r[c], float) else r[c] for c in CSV_COLUMNS])
    return p


def plot_vision_sweep(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """Two panels (false rejection rate, false acceptance rate) per cell, both methods."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['degradation']} {r['level']}" for r in rows if r["method"] == "workbench"]
    x = np.arange(len(labels))
    fig, axes = plt.subplots(2, 1, figsize=(max(8.0, 0.45 * len(labels)), 7.5), sharex=True)
    for ax, key, title in (
        (axes[0], "false_rejection_rate", "false rejections (marker in full view, no pose)"),
        (axes[1], "false_acceptance_rate", "false acceptances (pose > 10 deg or 10 mm off)"),
    ):
        for k, (method, color) in enumerate((("workbench", "C0"), ("opencv", "C3"))):
            vals = [100 * r[key] for r in rows if r["method"] == method]
            ax.bar(x + (k - 0.5) * 0.4, vals, 0.4, color=color, label=method)
        ax.set_ylabel("% of frames")
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].axhline(5.0, color="k", lw=0.8, ls="--", label="target 5 %")
    axes[0].legend(fontsize=8)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(labels, rotation=60, ha="right", fontsize=8)
    fig.suptitle("vision over real-camera degradations: workbench vs bare OpenCV (IPPE_SQUARE)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def format_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        f"{'degradation':<14}{'level':<22}{'method':<11}{'FR %':>7}{'FA':>5}{'FA %':>7}"
        f"{'ambig':>7}{'med deg':>9}{'max deg':>9}"
    ]
    for r in rows:
        lines.append(
            f"{r['degradation']:<14}{r['level']:<22}{r['method']:<11}"
            f"{100 * r['false_rejection_rate']:>7.1f}{r['false_acceptances']:>5d}"
            f"{100 * r['false_acceptance_rate']:>7.1f}{r['ambiguous']:>7d}"
            f"{r['rot_err_median_deg']:>9.2f}{r['rot_err_max_deg']:>9.1f}"
        )
    return "\n".join(lines)


def run_cli(path: Path, out: Path, *, quiet: bool = False) -> int:
    """``workbench sweep`` for a ``[sweep] kind = "vision"`` file."""
    spec = load_vision_sweep(path)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = run_vision_sweep(spec, progress=not quiet)
    write_vision_sweep_csv(rows, out / "vision_sweep.csv")
    plot_vision_sweep(rows, out / "vision_sweep.png")
    if not quiet:
        print(format_table(rows))
        print(f"{time.perf_counter() - t0:.1f} s; wrote {out}/vision_sweep.csv, vision_sweep.png")
    return 0
