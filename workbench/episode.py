"""One experiment in memory, shared by simulation, sessions, the pipeline and the viewer.

An :class:`Episode` is what the workbench knows about one run of an object held in a hand:
the object model, the initial pose (A5), time-stamped tactile samples (palm-frame contacts per
finger), and optionally ground truth, a camera with its frames, markers, and hand joints.
Simulation (`workbench.sim`) produces one, a recorded session (`workbench.session`) reads one,
`workbench.pipeline` runs the estimators over one and returns a :class:`RunResult`, and the
viewer plays both.

This module is pure (numpy only); frames are produced by a :class:`FrameSource`, which a
renderer or an image folder implements.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from .geometry import check_transform

if TYPE_CHECKING:
    from .tactile.surfaces import Surface

Array = NDArray[np.float64]

Status = Literal["ok", "lost", "underdetermined"]


def _as_array(x: Any, shape_tail: tuple[int, ...], name: str) -> Array:
    a = np.asarray(x, dtype=float)
    if a.shape[a.ndim - len(shape_tail) :] != shape_tail:
        raise ValueError(f"{name} must have shape (..., {shape_tail}), got {a.shape}")
    return a


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera: intrinsics, distortion and its pose in the palm frame.

    ``T_palm_camera`` uses OpenCV camera axes (x right, y down, z forward).
    ``K`` is 3x3 in pixels; ``dist`` are OpenCV distortion coefficients (k1, k2, p1, p2[, k3...]).
    ``fps`` is the frame rate [Hz] of the stream.
    """

    width: int
    height: int
    K: Array
    T_palm_camera: Array
    dist: Array = field(default_factory=lambda: np.zeros(5))
    fps: float = 30.0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera K must be a finite 3x3 with positive focal lengths, got {K}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not self.fps > 0:
            raise ValueError(f"camera fps must be > 0, got {self.fps}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=float).ravel())
        object.__setattr__(
            self, "T_palm_camera", check_transform(self.T_palm_camera, name="T_palm_camera")
        )

    @classmethod
    def kinect_like(
        cls, T_palm_camera: Array, *, width: int = 640, height: int = 480, f: float = 525.0
    ) -> CameraSpec:
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
        return cls(width=width, height=height, K=K, T_palm_camera=T_palm_camera)


@dataclass(frozen=True)
class MarkerSpec:
    """An ArUco marker on the object.

    ``dictionary`` is an OpenCV name such as ``"DICT_4X4_50"``; ``size`` is the black square's
    side [m]; ``T_object_marker`` places the marker frame (OpenCV ArUco axes: x right, y up,
    z out of the marker face, origin at the centre) in the object frame.
    """

    dictionary: str
    id: int
    size: float
    T_object_marker: Array

    def __post_init__(self) -> None:
        if not (self.size > 0 and np.isfinite(self.size)):
            raise ValueError(f"marker size must be a positive length in metres, got {self.size}")
        if self.id < 0:
            raise ValueError(f"marker id must be >= 0, got {self.id}")
        object.__setattr__(
            self, "T_object_marker", check_transform(self.T_object_marker, name="T_object_marker")
        )


class _MarkerSet(tuple):  # type: ignore[type-arg]
    """A normalized marker set (what ``Episode.markers`` holds): remembers its first marker, so
    that ``dataclasses.replace(x, marker=...)`` (which passes the old set along) is told apart
    from a set given afresh."""

    first: MarkerSpec | None = None


def marker_set(
    marker: MarkerSpec | None, markers: Sequence[MarkerSpec] = ()
) -> tuple[MarkerSpec, ...]:
    """The markers on an object from the single ``marker`` and the set ``markers``.

    ``markers`` (the set, ``[[markers]]``) wins; ``marker`` (the single ``[marker]``, the first
    of the set) alone gives a set of one. Both given: ``marker`` must be the set's first, or
    replace a set of one. On a set this function made (``dataclasses.replace(x, marker=m)``
    on old code passes the old set along), a ``marker`` other than its first replaces the first
    (None: no markers at all); so to hand an episode's set on, pass ``marker=`` with it (or a
    plain tuple).
    Raises ValueError on two markers with the same dictionary and id (a detector could not
    tell them apart).
    """
    ms = tuple(markers)
    for m in ms:
        if not isinstance(m, MarkerSpec):
            raise ValueError(f"markers must be MarkerSpec values, got {type(m).__name__}")
    if isinstance(markers, _MarkerSet) and marker is not markers.first:
        ms = () if marker is None else (marker, *ms[1:])
    elif marker is not None and (not ms or (len(ms) == 1 and ms[0] is not marker)):
        ms = (marker,)
    elif marker is not None and ms[0] is not marker:
        raise ValueError(
            f"marker (id {marker.id}) must be the first of markers "
            f"(ids {[m.id for m in ms]}) when both are given"
        )
    seen: dict[tuple[str, int], int] = {}
    for k, m in enumerate(ms):
        key = (m.dictionary, int(m.id))
        if key in seen:
            raise ValueError(
                f"markers {seen[key]} and {k} are both {m.dictionary} id {m.id}: "
                "ids in a set must be distinct"
            )
        seen[key] = k
    out = _MarkerSet(ms)
    out.first = ms[0] if ms else None
    return out


@dataclass(frozen=True)
class TactileSample:
    """One tactile reading of the whole hand at time ``t`` [s].

    ``fingers[i]`` is in contact at ``ps_palm[i]`` (palm frame, metres). ``ps_sensor[i]``, when
    known, is the same contact on the fingertip sensor surface in the sensor (fingertip) frame
    (what the Eq 18 contact sensing measures), and ``Rs_palm_sensor[i]`` (3, 3) that frame's
    orientation in the palm (from finger kinematics, Eq 17); the change of ``ps_sensor`` between
    readings is the rolling displacement the tracker moves anchored contacts by.
    ``normals_palm`` and ``forces_palm`` (N, 3) are optional.
    """

    t: float
    fingers: tuple[str, ...]
    ps_palm: Array
    ps_sensor: Array | None = None
    Rs_palm_sensor: Array | None = None
    normals_palm: Array | None = None
    forces_palm: Array | None = None

    def __post_init__(self) -> None:
        n = len(self.fingers)
        if len(set(self.fingers)) != n:
            raise ValueError(f"fingers must be unique at t={self.t}, got {self.fingers}")
        ps = np.asarray(self.ps_palm, dtype=float).reshape(-1, 3) if n else np.zeros((0, 3))
        if ps.shape != (n, 3):
            raise ValueError(f"ps_palm must have shape ({n}, 3) at t={self.t}, got {ps.shape}")
        object.__setattr__(self, "ps_palm", ps)
        for name in ("ps_sensor", "normals_palm", "forces_palm"):
            v = getattr(self, name)
            if v is not None:
                v = np.asarray(v, dtype=float)
                if v.shape != (n, 3):
                    raise ValueError(
                        f"{name} must have shape ({n}, 3) at t={self.t}, got {v.shape}"
                    )
                object.__setattr__(self, name, v)
        if self.Rs_palm_sensor is not None:
            Rs = np.asarray(self.Rs_palm_sensor, dtype=float)
            if Rs.shape != (n, 3, 3):
                raise ValueError(
                    f"Rs_palm_sensor must have shape ({n}, 3, 3) at t={self.t}, got {Rs.shape}"
                )
            object.__setattr__(self, "Rs_palm_sensor", Rs)

    def as_dict(self) -> dict[str, Array]:
        return {f: self.ps_palm[i] for i, f in enumerate(self.fingers)}


class FrameSource(Protocol):
    """Camera frames of an episode: ``times`` (F,) [s] and ``get(i)`` -> RGB uint8 (H, W, 3).

    ``get`` may return None for a frame that is missing (a session with a lost file).
    """

    times: Array

    def __len__(self) -> int: ...

    def get(self, i: int) -> NDArray[np.uint8] | None: ...


@dataclass(frozen=True)
class JointTrajectory:
    """Hand joint angles over time: ``q[k, j]`` is joint ``names[j]`` [rad] at ``t[k]``."""

    names: tuple[str, ...]
    t: Array
    q: Array

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float).ravel()
        q = np.asarray(self.q, dtype=float).reshape(len(t), len(self.names))
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)

    def at(self, t: float) -> dict[str, float]:
        """Joint angles at time ``t`` (nearest earlier sample)."""
        k = int(np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 1))
        return {n: float(self.q[k, j]) for j, n in enumerate(self.names)}


@dataclass(frozen=True)
class Episode:
    """One experiment: object, initial pose, tactile stream, and optional truth/camera/hand.

    ``gt_t`` (K,) and ``Ts_palm_object_gt`` (K, 4, 4) give the ground truth when known.
    ``manipulation_axis_object`` (3,) is the object-frame axis the hand turns the object about
    (Fig. 5 plots the angle about it); z, the cylinder axis, by default.
    ``markers`` is every marker on the object (a marker set); ``marker`` is its first (the
    paper's single marker), kept for code that knows one: give either (see :func:`marker_set`).
    """

    name: str
    surface: Surface
    T_palm_object_initial: Array
    tactile: tuple[TactileSample, ...]
    gt_t: Array | None = None
    Ts_palm_object_gt: Array | None = None
    camera: CameraSpec | None = None
    marker: MarkerSpec | None = None
    frames: FrameSource | None = None
    joints: JointTrajectory | None = None
    hand_urdf: Path | None = None
    manipulation_axis_object: Array = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    meta: dict[str, Any] = field(default_factory=dict)
    markers: tuple[MarkerSpec, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "markers", marker_set(self.marker, self.markers))
        object.__setattr__(self, "marker", self.markers[0] if self.markers else None)
        object.__setattr__(
            self,
            "T_palm_object_initial",
            check_transform(self.T_palm_object_initial, name="T_palm_object_initial"),
        )
        ts = [s.t for s in self.tactile]
        if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise ValueError("tactile sample times must be strictly increasing")
        if (self.gt_t is None) != (self.Ts_palm_object_gt is None):
            raise ValueError("gt_t and Ts_palm_object_gt must be given together")
        if self.gt_t is not None:
            gt_t = np.asarray(self.gt_t, dtype=float).ravel()
            Ts = _as_array(self.Ts_palm_object_gt, (4, 4), "Ts_palm_object_gt")
            if Ts.shape != (len(gt_t), 4, 4):
                raise ValueError(
                    f"Ts_palm_object_gt must have shape ({len(gt_t)}, 4, 4), got {Ts.shape}"
                )
            object.__setattr__(self, "gt_t", gt_t)
            object.__setattr__(self, "Ts_palm_object_gt", Ts)

    @property
    def duration(self) -> float:
        ends = [self.tactile[-1].t if self.tactile else 0.0]
        if self.gt_t is not None and len(self.gt_t):
            ends.append(float(self.gt_t[-1]))
        if self.frames is not None and len(self.frames):
            ends.append(float(self.frames.times[-1]))
        return max(ends)

    def ground_truth_at(self, t: float) -> Array | None:
        """Ground truth T_palm_object at time ``t`` (nearest sample), or None when unknown."""
        if self.gt_t is None or self.Ts_palm_object_gt is None or len(self.gt_t) == 0:
            return None
        k = int(np.argmin(np.abs(self.gt_t - t)))
        return self.Ts_palm_object_gt[k]


@dataclass(frozen=True)
class EstimateTrack:
    """One estimator's output over time (a *source* in estimates.csv).

    ``Ts_palm_object[k]`` is NaN where ``status[k] != "ok"``. ``fitting_error`` [m] (Eq 13) and
    ``correction`` (eps = ||R - R~||_F) are NaN where not defined; ``latency_s`` the time each
    update took [s]; ``extra`` holds any per-sample array of length K (e.g. reprojection error).
    """

    source: str
    t: Array
    Ts_palm_object: Array
    status: tuple[str, ...]
    fitting_error: Array | None = None
    correction: Array | None = None
    latency_s: Array | None = None
    extra: dict[str, Array] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float).ravel()
        Ts = np.asarray(self.Ts_palm_object, dtype=float).reshape(len(t), 4, 4)
        if len(self.status) != len(t):
            raise ValueError(f"status must have {len(t)} entries, got {len(self.status)}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "Ts_palm_object", Ts)

    @property
    def ok(self) -> NDArray[np.bool_]:
        return np.array([s == "ok" for s in self.status], dtype=bool)


@dataclass(frozen=True)
class RunResult:
    """What the pipeline produced for an episode: one track per source, occlusion per frame.

    Sources: ``ground_truth``, ``vision``, ``tactile_paper``, ``tactile_rigid``,
    ``tactile_robust``, ``fused``. ``occlusion_t`` / ``marker_visible_fraction`` are per camera
    frame (NaN where unknown, e.g. recorded frames without a segmentation pass).
    ``metrics`` is what metrics.json holds.
    """

    episode: Episode
    tracks: dict[str, EstimateTrack]
    occlusion_t: Array | None = None
    marker_visible_fraction: Array | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    contacts_object: dict[str, Sequence[Array]] = field(default_factory=dict)
