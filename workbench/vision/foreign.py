"""Vision on frames the workbench did not render: the workbench's estimate and bare OpenCV
against another engine's ground truth.

``scripts/foreign_frames.py`` renders a corpus with MuJoCo's own renderer (no workbench code):
``frames/`` (PNG + ``frames.csv``), ``camera.yml`` (OpenCV calibration), ``marker.json`` and
``ground_truth.csv`` (the engine's ``T_camera_marker`` and the label's visibility from a
segmentation render). :func:`evaluate_foreign_frames` runs on those frames

- ``workbench``: what ``workbench run --frames DIR --camera FILE`` runs
  (:func:`workbench.vision.read_calibration`, :class:`~workbench.vision.ImageFolderSource`,
  ``ArucoEstimator(camera, marker)`` with no prior, :func:`~workbench.vision.track_stream`);
- ``workbench+prior``: the same with the first frame's true pose as ``prior`` (what a scene
  run has: the episode's known initial pose, the paper's A5);
- ``opencv``: bare OpenCV, ``ArucoDetector`` with default parameters + ``solvePnP``
  ``SOLVEPNP_IPPE_SQUARE`` (:func:`~workbench.vision.aruco.bare_opencv_pose`, the vision
  sweep's bare row);

and scores each against the ground truth: lost (no pose, any reason; ``ambiguous`` gives no
pose), false rejections (lost while ``full_view``), poses more than ``fa_deg`` or ``fa_mm``
off, errors. ``python scripts/vision_foreign.py`` prints the table.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..episode import MarkerSpec
from ..errors import VisionError
from ..geometry import rotation_error_deg

Array = NDArray[np.float64]

__all__ = ["ForeignCorpus", "MethodScore", "evaluate_foreign_frames", "format_table", "load_corpus"]


@dataclass(frozen=True)
class ForeignCorpus:
    """A corpus written by ``scripts/foreign_frames.py``: ``times`` (F,), ``Ts_camera_marker``
    (F, 4, 4) ground truth, ``hidden`` (F,) fraction of the label covered, ``full_view`` (F,)
    bool, ``view_deg`` (F,), ``marker`` (its T_object_marker the identity: object = marker)."""

    folder: Path
    times: Array
    Ts_camera_marker: Array
    hidden: Array
    full_view: NDArray[np.bool_]
    view_deg: Array
    marker: MarkerSpec
    info: dict[str, Any]


@dataclass
class MethodScore:
    """One method's figures on a corpus (see :func:`evaluate_foreign_frames`)."""

    method: str
    frames: int
    lost: int
    full_view: int
    false_rejections: int
    poses: int
    false_acceptances: int
    poses_hidden: int = 0
    rot_err_deg: Array = field(default_factory=lambda: np.zeros(0))
    trans_err_mm: Array = field(default_factory=lambda: np.zeros(0))
    reasons: dict[str, int] = field(default_factory=dict)
    status: list[str] = field(default_factory=list)
    corners_px: list[Array | None] = field(default_factory=list)

    @property
    def lost_rate(self) -> float:
        return self.lost / max(self.frames, 1)

    @property
    def false_rejection_rate(self) -> float:
        return self.false_rejections / max(self.full_view, 1)


def _quat_to_R(q: Array) -> Array:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def load_corpus(folder: str | Path) -> ForeignCorpus:
    """Read ``ground_truth.csv`` and ``marker.json`` of a corpus folder."""
    folder = Path(folder)
    gt, mj = folder / "ground_truth.csv", folder / "marker.json"
    for p in (gt, mj):
        if not p.is_file():
            raise VisionError(f"{p}: not found; expected a corpus of scripts/foreign_frames.py")
    info = json.loads(mj.read_text())
    try:
        marker = MarkerSpec(
            str(info["dictionary"]), int(info["id"]), float(info["size"]), np.eye(4)
        )
    except KeyError as e:
        raise VisionError(f"{mj}: missing key {e.args[0]!r}") from None
    with open(gt, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise VisionError(f"{gt}: no frames")
    F = len(rows)
    Ts = np.tile(np.eye(4), (F, 1, 1))
    for i, r in enumerate(rows):
        Ts[i, :3, 3] = [float(r[k]) for k in ("x", "y", "z")]
        Ts[i, :3, :3] = _quat_to_R(np.array([float(r[k]) for k in ("qw", "qx", "qy", "qz")]))
    return ForeignCorpus(
        folder=folder,
        times=np.array([float(r["t"]) for r in rows]),
        Ts_camera_marker=Ts,
        hidden=np.array([float(r["hidden_fraction"]) for r in rows]),
        full_view=np.array([int(r["full_view"]) == 1 for r in rows]),
        view_deg=np.array([float(r["view_angle_deg"]) for r in rows]),
        marker=marker,
        info=info,
    )


def _score(
    method: str,
    res: list[tuple[str, str, Array | None, Array | None]],
    corpus: ForeignCorpus,
    fa_deg: float,
    fa_mm: float,
) -> MethodScore:
    given = np.array([T is not None for _, _, T, _ in res])
    rot = np.full(len(res), np.nan)
    trans = np.full(len(res), np.nan)
    reasons: dict[str, int] = {}
    for i, (_, reason, T, _) in enumerate(res):
        if T is None:
            reasons[reason] = reasons.get(reason, 0) + 1
            continue
        T_true = corpus.Ts_camera_marker[i]
        rot[i] = float(rotation_error_deg(T[:3, :3], T_true[:3, :3]))
        trans[i] = 1000.0 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    bad = given & ((rot > fa_deg) | (trans > fa_mm))
    full = corpus.full_view
    return MethodScore(
        method=method,
        frames=len(res),
        lost=int((~given).sum()),
        full_view=int(full.sum()),
        false_rejections=int((full & ~given).sum()),
        poses=int(given.sum()),
        false_acceptances=int(bad.sum()),
        poses_hidden=int((given & (corpus.hidden > 0)).sum()),
        rot_err_deg=rot,
        trans_err_mm=trans,
        reasons=reasons,
        status=[s for s, _, _, _ in res],
        corners_px=[c for _, _, _, c in res],
    )


def evaluate_foreign_frames(
    folder: str | Path, *, fa_deg: float = 10.0, fa_mm: float = 10.0, prior: bool = True
) -> tuple[ForeignCorpus, dict[str, MethodScore]]:
    """Run the workbench (as ``workbench run --frames`` does; and with the known initial pose
    as prior when ``prior``) and bare OpenCV on a corpus; their scores by method name."""
    import cv2

    from ..markers import aruco_dictionary
    from .aruco import ArucoEstimator, bare_opencv_pose
    from .streams import ImageFolderSource, frame_size, read_calibration, track_stream

    corpus = load_corpus(folder)
    folder = corpus.folder
    calibration = read_calibration(folder / "camera.yml")
    source = ImageFolderSource(folder / "frames", fps=float(corpus.info.get("fps", 30.0)))
    if len(source) != len(corpus.times):
        raise VisionError(
            f"{folder}: {len(source)} frames but {len(corpus.times)} ground-truth rows"
        )
    camera = calibration.camera(image_size=frame_size(source))
    marker = corpus.marker
    ests = {"workbench": ArucoEstimator(camera, marker)}  # as workbench run --frames
    if prior:
        ests["workbench+prior"] = ArucoEstimator(camera, marker, prior=corpus.Ts_camera_marker[0])
    results: dict[str, list[tuple[str, str, Array | None, Array | None]]] = {
        k: [] for k in [*ests, "opencv"]
    }
    for name, est in ests.items():
        for e in track_stream(source, est):
            T = e.T_palm_object if e.status == "ok" else None
            results[name].append((e.status, e.reason, T, e.corners_px))
    bare = cv2.aruco.ArucoDetector(
        aruco_dictionary(marker.dictionary), cv2.aruco.DetectorParameters()
    )
    for i in range(len(source)):
        img = source.get(i)
        if img is None:
            results["opencv"].append(("lost", "missing", None, None))
            continue
        c, T_cm = bare_opencv_pose(bare, img, marker, camera)
        reason = "ok" if T_cm is not None else "not_found"
        results["opencv"].append(("ok" if T_cm is not None else "lost", reason, T_cm, c))
    return corpus, {k: _score(k, v, corpus, fa_deg, fa_mm) for k, v in results.items()}


def _pct(a: int, b: int) -> str:
    return f"{a} of {b} ({100.0 * a / max(b, 1):.1f} %)"


def format_table(corpus: ForeignCorpus, scores: dict[str, MethodScore]) -> str:
    """A Markdown table of the scores (one column per method) and the corpus it came from."""
    F = len(corpus.times)
    n_full = int(corpus.full_view.sum())
    n_hidden = int((corpus.hidden > 0).sum())
    names = list(scores)
    head = "| | " + " | ".join(names) + " |"
    sep = "|---|" + "---|" * len(names)

    def row(label: str, f: Any) -> str:
        return f"| {label} | " + " | ".join(f(scores[k]) for k in names) + " |"

    def worst(a: Array, unit: str) -> str:
        v = a[np.isfinite(a)]
        return f"{np.median(v):.2f} / {v.max():.2f} {unit}" if len(v) else "-"

    def worst_full(s: MethodScore) -> str:
        m = corpus.full_view & np.isfinite(s.rot_err_deg)
        return f"{s.rot_err_deg[m].max():.2f} deg" if m.any() else "-"

    lines = [
        f"{corpus.folder}: {F} frames ({corpus.info.get('renderer', '?')}), "
        f"{n_full} with the label in full view, {n_hidden} partly hidden "
        f"(view angle {corpus.view_deg.min():.0f}-{corpus.view_deg.max():.0f} deg)",
        "",
        head,
        sep,
        row("lost (no pose), all frames", lambda s: _pct(s.lost, s.frames)),
        row("false rejections (full view, no pose)", lambda s: _pct(s.false_rejections, n_full)),
        row("poses > 10 deg or 10 mm off", lambda s: _pct(s.false_acceptances, s.poses)),
        row("poses given while partly hidden", lambda s: f"{s.poses_hidden} of {n_hidden}"),
        row("rotation error, median / worst", lambda s: worst(s.rot_err_deg, "deg")),
        row("translation error, median / worst", lambda s: worst(s.trans_err_mm, "mm")),
        row("worst rotation error in full view", worst_full),
        row(
            "why lost",
            lambda s: ", ".join(f"{k} {v}" for k, v in sorted(s.reasons.items())) or "-",
        ),
    ]
    if "opencv" in scores and scores["opencv"].lost:
        base = scores["opencv"].lost_rate
        lines.append(
            row("lost over bare OpenCV's", lambda s: f"{s.lost_rate / base:.2f}x" if base else "-")
        )
    return "\n".join(lines)
