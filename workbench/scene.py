"""Scene files: an experiment described in TOML, loaded into a frozen :class:`Scene`.

A scene says what is held (``[object]``), where it starts in the palm frame (``[initial]``,
A5), which hand holds it (``[hand]``), how the hand moves it (``[motion]``), where each finger
touches it at t = 0 (``[contacts]``, fixed on the object afterwards up to rolling: A2), how the
measurements are corrupted (``[noise]``, Eq 15/16 and the sensor-level chain), and optionally
the camera and marker the vision side uses and a noise study (``[sweep]``). Relative paths
(URDF, mesh, marker registry) are taken from the scene file's folder. Units: metres, radians
unless a key ends in ``_deg``, seconds, hertz, newtons.

Every problem (unknown key, wrong type, missing file, impossible value) raises
:class:`workbench.errors.SceneError` naming the file, the key and what was expected; nothing is
silently fixed. A minimal scene::

    name = "cylinder"
    [object]
    primitive = "cylinder"          # or "box" (extents), "sphere" (radius), or mesh = "x.stl"
    radius = 0.025
    height = 0.10
    [initial]                       # T_palm_object at t = 0: one of
    position = [0.011, -0.075, 0.11]
    rpy_deg = [0, 90, 0]            #   extrinsic x-y-z angles, or quat_wxyz, or
                                    #   T_palm_object = 4x4 (row-major)
    [motion]
    kind = "steps"                  # "steps" (the paper's protocol), "sinusoid", "random"
    angles_deg = [25, 0, -25, 0]
    [contacts.ff]                   # cylinder: angle about the axis and height on it;
    angle_deg = 150                 # box: face = "+x".."-z" and uv in [-1, 1]^2;
    height = 0.022                  # sphere: azimuth_deg, elevation_deg; any: point = [x, y, z]

See ``scenes/*.toml`` for complete, commented examples of every table.
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from .episode import CameraSpec, MarkerSpec
from .errors import SceneError
from .geometry import check_transform, make_T

if TYPE_CHECKING:
    from .hand import Hand, TipSurface
    from .tactile.surfaces import Surface

Array = NDArray[np.float64]

__all__ = [
    "ContactSpec",
    "HandSpec",
    "MotionSpec",
    "NoiseSpec",
    "Scene",
    "SweepSpec",
    "default_scene_path",
    "load_default_scene",
    "load_scene",
    "scene_from_dict",
]

MotionKind = Literal["steps", "sinusoid", "random"]
NoiseReading = Literal["step", "size"]

#: ATI Nano17 (SI-25-0.25) resolution, the default F/T noise of the sensor-level chain.
NANO17_FORCE_STD = 1.0 / 320.0  # [N]
NANO17_TORQUE_STD = 1.0 / 64.0 * 1e-3  # [N m]


# ----------------------------------------------------------------------------- values


@dataclass(frozen=True)
class HandSpec:
    """``[hand]``: the URDF, the fingertip link and tip surface of each finger, joint couplings.

    ``fingertips`` finger -> tip link; ``tips`` finger -> :class:`workbench.hand.TipSurface`;
    ``couplings`` follower joint -> (leader joint, ratio); ``preferred`` joint -> angle [rad]
    (IK null-space posture); ``rest`` joint -> angle [rad] for joints of fingers not in contact.
    """

    urdf: Path
    fingertips: dict[str, str]
    tips: dict[str, TipSurface]
    couplings: dict[str, tuple[str, float]] = field(default_factory=dict)
    preferred: dict[str, float] = field(default_factory=dict)
    rest: dict[str, float] = field(default_factory=dict)

    def load(self) -> Hand:
        """The :class:`workbench.hand.Hand` (cached per spec: loading parses the URDF)."""
        return _load_hand(
            str(self.urdf),
            tuple(self.fingertips.items()),
            tuple((f, t.shape, tuple(t.radii)) for f, t in self.tips.items()),
            tuple((k, v[0], v[1]) for k, v in self.couplings.items()),
            tuple(self.preferred.items()),
        )


@functools.lru_cache(maxsize=16)
def _load_hand(
    urdf: str,
    fingertips: tuple[tuple[str, str], ...],
    tips: tuple[tuple[str, str, tuple[float, ...]], ...],
    couplings: tuple[tuple[str, str, float], ...],
    preferred: tuple[tuple[str, float], ...],
) -> Hand:
    from .hand import Hand, TipSurface

    return Hand.from_urdf(
        urdf,
        fingertips=dict(fingertips),
        tips={f: TipSurface(shape, np.array(r)) for f, shape, r in tips},  # type: ignore[arg-type]
        couplings={k: (le, r) for k, le, r in couplings},
        preferred=dict(preferred),
    )


@dataclass(frozen=True)
class MotionSpec:
    """``[motion]``: how the hand moves the object, relative to its initial pose.

    The object turns about ``axis`` (object frame, unit; the manipulation axis of Fig. 5)
    through ``pivot`` (object frame) [m]. Kinds:

    - ``"steps"``, the paper's protocol (Sec. VI-B): ``start_pause`` [s] at rest, then for each
      target in ``angles_deg`` a smooth (minimum-jerk) move of ``move_time`` [s] followed by a
      ``pause`` [s] (the paper paused >= 2 s at each pose); then at rest until ``duration``.
    - ``"sinusoid"``: angle ``amplitude_deg * sin(2 pi frequency_hz t)``.
    - ``"random"``: a smooth random in-hand trajectory (the noise study of Sec. IV): rotation
      about ``axis`` up to ``rot_amplitude_deg``, about the two other axes up to
      ``wobble_deg``, translation up to ``trans_amplitude`` [m] per axis, each a sum of
      sinusoids with frequencies up to ``bandwidth_hz``, starting at rest (smooth ramp over
      the first second) from the initial pose; drawn from ``seed``.

    ``tactile_rate`` and ``camera_rate`` [Hz] are the sample rates; ``duration`` [s].
    """

    kind: MotionKind
    duration: float
    tactile_rate: float = 100.0
    camera_rate: float = 30.0
    seed: int = 0
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angles_deg: tuple[float, ...] = (25.0, 0.0, -25.0, 0.0)
    move_time: float = 2.0
    pause: float = 2.5
    start_pause: float = 1.0
    amplitude_deg: float = 25.0
    frequency_hz: float = 0.1
    rot_amplitude_deg: float = 25.0
    wobble_deg: float = 5.0
    trans_amplitude: float = 0.002
    bandwidth_hz: float = 0.3

    def __post_init__(self) -> None:
        a = np.asarray(self.axis, dtype=float).reshape(3)
        n = float(np.linalg.norm(a))
        if not (np.isfinite(n) and n > 0):
            raise ValueError(f"motion axis must be a non-zero 3-vector, got {self.axis!r}")
        object.__setattr__(self, "axis", tuple(float(x) for x in a / n))
        p = np.asarray(self.pivot, dtype=float).reshape(3)
        object.__setattr__(self, "pivot", tuple(float(x) for x in p))
        object.__setattr__(self, "angles_deg", tuple(float(x) for x in self.angles_deg))

    def tactile_times(self) -> Array:
        """Tactile sample times (K,) [s]: 0, 1/rate, ... up to ``duration``."""
        return _grid(self.duration, self.tactile_rate)

    def camera_times(self) -> Array:
        """Camera frame times (F,) [s]."""
        return _grid(self.duration, self.camera_rate)

    def angle_deg(self, t: NDArray[np.float64] | float) -> Array:
        """Rotation angle about ``axis`` [deg] at times ``t`` (steps and sinusoid)."""
        t = np.asarray(t, dtype=float)
        if self.kind == "sinusoid":
            return self.amplitude_deg * np.sin(2 * math.pi * self.frequency_hz * t)
        if self.kind != "steps":
            raise ValueError("angle_deg is defined for 'steps' and 'sinusoid' motions")
        out = np.zeros_like(t)
        prev = 0.0
        t0 = self.start_pause
        for target in self.angles_deg:
            s = np.clip((t - t0) / self.move_time, 0.0, 1.0)
            blend = s**3 * (10 - 15 * s + 6 * s * s)  # minimum jerk
            out = np.where(t >= t0, prev + (target - prev) * blend, out)
            prev = target
            t0 += self.move_time + self.pause
        return out

    def relative_poses(self, t: NDArray[np.float64]) -> Array:
        """``Ts_object0_object`` (K, 4, 4): the object at times ``t`` in its initial frame."""
        from .geometry import axis_angle_to_R

        t = np.asarray(t, dtype=float).ravel()
        out = np.tile(np.eye(4), (len(t), 1, 1))
        pivot = np.asarray(self.pivot)
        if self.kind in ("steps", "sinusoid"):
            ang = np.radians(self.angle_deg(t))
            for k, a in enumerate(ang):
                R = axis_angle_to_R(self.axis, float(a))
                out[k, :3, :3] = R
                out[k, :3, 3] = pivot - R @ pivot
            return out
        rv, tr = self._random_signals(t)
        from scipy.spatial.transform import Rotation

        R = Rotation.from_rotvec(rv).as_matrix()
        out[:, :3, :3] = R
        out[:, :3, 3] = pivot - np.einsum("kij,j->ki", R, pivot) + tr
        return out

    def _random_signals(self, t: Array) -> tuple[Array, Array]:
        rng = np.random.default_rng(self.seed)
        # an orthonormal frame whose first axis is the manipulation axis
        a = np.asarray(self.axis)
        helper = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        b = np.cross(a, helper)
        b /= np.linalg.norm(b)
        c = np.cross(a, b)
        ramp = np.clip(t / 1.0, 0.0, 1.0)
        ramp = ramp**3 * (10 - 15 * ramp + 6 * ramp * ramp)

        def smooth(amplitude: float) -> Array:
            if amplitude == 0:
                return np.zeros_like(t)
            n = 5
            f = rng.uniform(0.15 * self.bandwidth_hz, self.bandwidth_hz, n)
            ph = rng.uniform(0, 2 * math.pi, n)
            w = rng.uniform(0.5, 1.0, n)
            s = (w[:, None] * (np.sin(2 * math.pi * f[:, None] * t + ph[:, None]))).sum(0)
            s = s - s[0] if len(s) else s
            s = s * ramp
            peak = float(np.max(np.abs(s))) if len(s) else 0.0
            return s * (amplitude / peak) if peak > 0 else s

        rot = smooth(np.radians(self.rot_amplitude_deg))[:, None] * a
        rot = rot + smooth(np.radians(self.wobble_deg))[:, None] * b
        rot = rot + smooth(np.radians(self.wobble_deg))[:, None] * c
        tr = np.stack([smooth(self.trans_amplitude) for _ in range(3)], axis=1)
        return rot, tr


def _grid(duration: float, rate: float) -> Array:
    n = int(math.floor(duration * rate + 1e-9)) + 1
    return np.arange(n) / rate


@dataclass(frozen=True)
class ContactSpec:
    """Where a finger touches the object at t = 0: ``p_object`` (3,) [m] on the surface and the
    outward unit normal ``n_object`` (3,) there; ``how`` says how the scene gave it."""

    finger: str
    p_object: Array
    n_object: Array
    how: str


@dataclass(frozen=True)
class NoiseSpec:
    """``[noise]``: measurement noise.

    Contact level (paper Sec. IV, Eq 15/16), ``percent`` [%] under a ``reading`` of "noise %"
    (the paper does not define it; see :mod:`workbench.study`):

    - ``"step"`` (default): the noise of a reading is ``percent/100`` times the step size
      ``Delta`` of that reading since the previous sample (Eq 15: ``V^ = V + Delta(V) v``,
      ``v ~ N(0, I)`` per axis).
    - ``"size"``: ``percent/100`` times the object's characteristic size, fresh every sample.

    In :func:`workbench.sim.simulate` the noise goes on the measured contact on the fingertip
    and, through Eq 17, on its palm-frame position; the object-frame part (Eq 16) then arises in
    the tracker's projection. :mod:`workbench.study` simulates Eq 16 explicitly.

    Sensor level (``sensor = true``): the F/T reading of each fingertip (grip force
    ``grip_force`` [N] along the contact normal plus a tangential part ``tangential_ratio``
    of it, local torque ``local_torque`` [N m]) gets Gaussian noise ``force_std`` [N] and
    ``torque_std`` [N m] per axis (default: the Nano17's resolution), the contact is recovered
    by Eq 18 (:func:`workbench.tactile.sensing.sense_contact`), and mapped to the palm by Eq 17
    through joint angles with encoder noise ``joint_std_deg`` [deg].
    """

    percent: float = 0.0
    reading: NoiseReading = "step"
    sensor: bool = False
    force_std: float = NANO17_FORCE_STD
    torque_std: float = NANO17_TORQUE_STD
    joint_std_deg: float = 0.0
    grip_force: float = 2.0
    tangential_ratio: float = 0.2
    local_torque: float = 0.0


@dataclass(frozen=True)
class SweepSpec:
    """``[sweep]``: the noise study of Sec. IV / Fig. 3 (see :mod:`workbench.study`).

    ``levels`` noise percentages; ``trajectories`` random trajectories per level (the scene's
    ``[motion]``, kind "random", drawn with seeds ``seed + j`` at its ``tactile_rate``);
    ``estimators`` rows of the study; ``reading`` of "noise %" ("step" or "size").
    """

    levels: tuple[float, ...]
    trajectories: int = 10
    estimators: tuple[str, ...] = ("paper", "rigid", "robust")
    reading: NoiseReading = "step"
    seed: int = 0


@dataclass(frozen=True)
class Scene:
    """One experiment, as loaded from a scene file (see the module docstring).

    ``surface`` is the object model (object frame); ``object_spec`` the ``[object]`` table with
    any mesh path resolved; ``T_palm_object`` (4, 4) the initial pose (A5); ``contacts`` finger
    -> :class:`ContactSpec` in ``[contacts]`` order; ``contact_model`` is ``"rolling"`` (A2: the
    tip rolls without slipping; the contact moves on the object by the same displacement as on
    the fingertip sensor) or ``"fixed"`` (the object-frame contact never moves: the tip slides
    over it); ``hand`` None means a contact-level scene (no kinematics).
    """

    name: str
    path: Path | None
    description: str
    object_spec: dict[str, Any]
    surface: Surface
    T_palm_object: Array
    motion: MotionSpec
    contacts: dict[str, ContactSpec]
    noise: NoiseSpec
    hand: HandSpec | None = None
    contact_model: Literal["rolling", "fixed"] = "rolling"
    camera: CameraSpec | None = None
    marker: MarkerSpec | None = None
    sweep: Any = None  # SweepSpec, or another kind's spec ([sweep] kind, see SWEEP_KINDS)
    camera_noise_std: float = 0.0
    camera_blur_sigma: float = 0.0
    engine: str = "kinematic"
    physics: Any = None  # a workbench.physics.PhysicsSpec when engine == "mujoco"

    @property
    def manipulation_axis_object(self) -> Array:
        """The object-frame axis the hand turns the object about (3,), unit."""
        return np.array(self.motion.axis)

    @property
    def fingers(self) -> tuple[str, ...]:
        return tuple(self.contacts)


# ----------------------------------------------------------------------------- reading


class _Table:
    """A TOML table being validated: typed getters that name the file and key on error."""

    def __init__(self, data: Any, file: str, key: str) -> None:
        self.file = file
        self.key = key
        if not isinstance(data, Mapping):
            self.fail("", f"a table, got {_kind(data)}")
        self.data = dict(data)
        self.used: set[str] = set()

    def where(self, k: str) -> str:
        if not k:
            return f"[{self.key}]" if self.key else "top level"
        return f"[{self.key}] {k}" if self.key else k

    def fail(self, k: str, expected: str) -> None:
        raise SceneError(f"{self.file}: {self.where(k)}: expected {expected}")

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str) -> Any:
        self.used.add(k)
        return self.data[k]

    def number(
        self,
        k: str,
        default: float | None = None,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
        unit: str = "",
    ) -> float:
        if k not in self.data:
            if default is None:
                self.fail(k, f"a number{_u(unit)} (missing)")
            return float(default)  # type: ignore[arg-type]
        v = self.raw(k)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            self.fail(k, f"a finite number{_u(unit)}, got {v!r}")
        v = float(v)
        bad = (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi)
        if bad:
            rng = f"{'>' if lo_open else '>='} {lo}" if lo is not None else ""
            if hi is not None:
                rng = f"{rng} and <= {hi}" if rng else f"<= {hi}"
            self.fail(k, f"a number {rng}{_u(unit)}, got {v!r}")
        return v

    def integer(self, k: str, default: int | None = None, *, lo: int | None = None) -> int:
        if k not in self.data:
            if default is None:
                self.fail(k, "an integer (missing)")
            return int(default)  # type: ignore[arg-type]
        v = self.raw(k)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(k, f"an integer, got {v!r}")
        if lo is not None and v < lo:
            self.fail(k, f"an integer >= {lo}, got {v!r}")
        return int(v)

    def string(self, k: str, default: str | None = None, *, choices: tuple[str, ...] = ()) -> str:
        if k not in self.data:
            if default is None:
                self.fail(k, "a string (missing)")
            return str(default)
        v = self.raw(k)
        if not isinstance(v, str):
            self.fail(k, f"a string, got {v!r}")
        if choices and v not in choices:
            self.fail(k, f"one of {list(choices)}, got {v!r}")
        return v

    def boolean(self, k: str, default: bool) -> bool:
        if k not in self.data:
            return default
        v = self.raw(k)
        if not isinstance(v, bool):
            self.fail(k, f"true or false, got {v!r}")
        return bool(v)

    def vector(self, k: str, n: int, default: Any = None, *, unit: str = "") -> Array:
        if k not in self.data:
            if default is None:
                self.fail(k, f"a list of {n} numbers{_u(unit)} (missing)")
            return np.asarray(default, dtype=float)
        v = self.raw(k)
        ok = (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        )
        if not ok or not all(math.isfinite(x) for x in v):
            self.fail(k, f"a list of {n} finite numbers{_u(unit)}, got {v!r}")
        return np.asarray(v, dtype=float)

    def numbers(self, k: str, default: Any = None, *, unit: str = "", min_len: int = 1) -> Array:
        if k not in self.data:
            if default is None:
                self.fail(k, f"a list of numbers{_u(unit)} (missing)")
            return np.asarray(default, dtype=float)
        v = self.raw(k)
        ok = isinstance(v, list) and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
        )
        if not ok or len(v) < min_len:
            self.fail(k, f"a list of at least {min_len} finite number(s){_u(unit)}, got {v!r}")
        return np.asarray(v, dtype=float)

    def matrix(self, k: str, shape: tuple[int, int]) -> Array:
        v = self.raw(k)
        rows, cols = shape
        ok = (
            isinstance(v, list)
            and len(v) == rows
            and all(
                isinstance(r, list)
                and len(r) == cols
                and all(isinstance(x, int | float) and not isinstance(x, bool) for x in r)
                for r in v
            )
        )
        if not ok:
            self.fail(k, f"a {rows}x{cols} matrix (a list of {rows} rows of {cols} numbers)")
        return np.asarray(v, dtype=float)

    def table(self, k: str) -> _Table:
        return _Table(self.raw(k), self.file, f"{self.key}.{k}" if self.key else k)

    def strings(self, k: str, default: tuple[str, ...]) -> tuple[str, ...]:
        if k not in self.data:
            return default
        v = self.raw(k)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v) or not v:
            self.fail(k, f"a non-empty list of strings, got {v!r}")
        return tuple(v)

    def path(self, k: str, base: Path) -> Path:
        v = self.string(k)
        p = Path(v)
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            raise SceneError(f"{self.file}: {self.where(k)}: file not found: {v!r} (looked at {p})")
        return p

    def finish(self, allowed: set[str] | None = None) -> None:
        allowed = set(self.used) if allowed is None else allowed | self.used
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            what = f"[{self.key}]" if self.key else "the top level"
            raise SceneError(
                f"{self.file}: {what}: unknown key(s) {unknown}; expected some of {sorted(allowed)}"
            )


def _u(unit: str) -> str:
    return f" [{unit}]" if unit else ""


def _kind(v: Any) -> str:
    return f"{type(v).__name__} {v!r}" if not isinstance(v, Mapping) else "a table"


# ----------------------------------------------------------------------------- sections

_TOP_KEYS = {
    "name",
    "description",
    "object",
    "initial",
    "hand",
    "motion",
    "contacts",
    "noise",
    "camera",
    "marker",
    "sweep",
    "engine",
    "physics",
}


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file (TOML). Raises SceneError / FileNotFoundError."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"scene file not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{p}: not a UTF-8 text file: {e}") from None
    return scene_from_dict(data, path=p)


def scene_from_dict(data: Mapping[str, Any], *, path: str | Path | None = None) -> Scene:
    """Validate a parsed scene (a dict as from ``tomllib``). Relative paths are taken from
    ``path``'s folder (the working directory when None)."""
    p = Path(path) if path is not None else None
    file = str(p) if p is not None else "<scene>"
    base = p.parent if p is not None else Path.cwd()
    top = _Table(data, file, "")
    name = top.string("name", p.stem if p is not None else "scene")
    description = top.string("description", "")
    if not top.has("object"):
        top.fail("object", "an [object] table (missing)")
    object_spec, surface = _object(top.table("object"), base)
    if not top.has("initial"):
        top.fail("initial", "an [initial] table with T_palm_object or position + rotation")
    T = _initial(top.table("initial"))
    if not top.has("motion"):
        top.fail("motion", "a [motion] table (missing)")
    motion = _motion(top.table("motion"))
    hand = _hand(top.table("hand"), base) if top.has("hand") else None
    if not top.has("contacts"):
        top.fail("contacts", "a [contacts] table with one sub-table per finger (missing)")
    contacts, contact_model = _contacts(top.table("contacts"), surface, hand)
    noise = _noise(top.table("noise"), hand) if top.has("noise") else NoiseSpec()
    camera = None
    cam_noise = cam_blur = 0.0
    if top.has("camera"):
        camera, cam_noise, cam_blur = _camera(top.table("camera"), motion)
    marker = None
    if top.has("marker"):
        marker = _marker(top.raw("marker"), surface, base, file)
    sweep = _sweep(top.table("sweep")) if top.has("sweep") else None
    engine, physics = _engine(top, hand)
    top.finish(_TOP_KEYS)
    return Scene(
        name=name,
        path=p,
        description=description,
        object_spec=object_spec,
        surface=surface,
        T_palm_object=T,
        motion=motion,
        contacts=contacts,
        noise=noise,
        hand=hand,
        contact_model=contact_model,
        camera=camera,
        marker=marker,
        sweep=sweep,
        camera_noise_std=cam_noise,
        camera_blur_sigma=cam_blur,
        engine=engine,
        physics=physics,
    )


def _engine(top: _Table, hand: HandSpec | None) -> tuple[str, Any]:
    """The top-level ``engine`` key and, for ``"mujoco"``, its ``[physics]`` table
    (:mod:`workbench.physics.spec`)."""
    from .physics.spec import ENGINES, physics_from_table

    engine = top.string("engine", "kinematic", choices=ENGINES)
    if engine == "kinematic":
        if top.has("physics"):
            top.fail("physics", 'engine = "mujoco" beside a [physics] table')
        return engine, None
    if hand is None:
        top.fail("engine", 'a [hand] table: engine = "mujoco" drives the hand\'s fingertips')
    table = top.table("physics") if top.has("physics") else None
    return engine, physics_from_table(table, top.file)


def _object(t: _Table, base: Path) -> tuple[dict[str, Any], Surface]:
    from .tactile.surfaces import surface_from_spec

    spec = dict(t.data)
    if "mesh" in spec:
        mp = t.path("mesh", base)
        spec["mesh"] = str(mp.resolve())  # absolute: surface_from_spec joins base_dir again
    try:
        surface = surface_from_spec(spec, base_dir=base, where=f"{t.file}: [object]")
    except FileNotFoundError as e:
        raise SceneError(f"{t.file}: [object] mesh: {e}") from None
    except ValueError as e:
        raise SceneError(f"{t.file}: [object]: {e}") from None
    return spec, surface


def _initial(t: _Table) -> Array:
    if t.has("T_palm_object"):
        T = t.matrix("T_palm_object", (4, 4))
        t.finish()
        try:
            return check_transform(T, name="T_palm_object")
        except ValueError as e:
            raise SceneError(
                f"{t.file}: [initial] T_palm_object: expected a rigid transform: {e}"
            ) from None
    pos = t.vector("position", 3, unit="m")
    n_rot = sum(t.has(k) for k in ("quat_wxyz", "rpy_deg"))
    if n_rot != 1:
        t.fail("", "T_palm_object, or position with exactly one of quat_wxyz / rpy_deg")
    if t.has("quat_wxyz"):
        q = t.vector("quat_wxyz", 4)
        if np.linalg.norm(q) < 1e-9:
            t.fail("quat_wxyz", f"a non-zero quaternion (w, x, y, z), got {q.tolist()}")
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            t.fail("quat_wxyz", f"a unit quaternion (w, x, y, z), got norm {np.linalg.norm(q):.6g}")
        from .geometry import quat_wxyz_to_R

        R = quat_wxyz_to_R(q)
    else:
        from scipy.spatial.transform import Rotation

        R = Rotation.from_euler("xyz", t.vector("rpy_deg", 3, unit="deg"), degrees=True).as_matrix()
    t.finish()
    return make_T(R, pos)


def _unit(t: _Table, k: str, default: Any) -> Array:
    v = t.vector(k, 3, default)
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        t.fail(k, f"a non-zero 3-vector, got {v.tolist()}")
    return v / n


def _motion(t: _Table) -> MotionSpec:
    kind = t.string("kind", choices=("steps", "sinusoid", "random"))
    rate = t.number("tactile_rate", 100.0, lo=0.0, lo_open=True, hi=10000.0, unit="Hz")
    cam_rate = t.number("camera_rate", 30.0, lo=0.0, lo_open=True, hi=1000.0, unit="Hz")
    seed = t.integer("seed", 0, lo=0)
    axis = _unit(t, "axis", [0.0, 0.0, 1.0])
    pivot = t.vector("pivot", 3, [0.0, 0.0, 0.0], unit="m")
    kw: dict[str, Any] = {}
    if kind == "steps":
        angles = t.numbers("angles_deg", [25.0, 0.0, -25.0, 0.0], unit="deg")
        if np.any(np.abs(angles) > 180):
            t.fail("angles_deg", f"angles within [-180, 180] deg, got {angles.tolist()}")
        move = t.number("move_time", 2.0, lo=0.0, lo_open=True, unit="s")
        pause = t.number("pause", 2.5, lo=0.0, unit="s")
        start = t.number("start_pause", 1.0, lo=0.0, unit="s")
        kw = dict(
            angles_deg=tuple(float(a) for a in angles),
            move_time=move,
            pause=pause,
            start_pause=start,
        )
        natural = start + len(angles) * (move + pause)
    elif kind == "sinusoid":
        kw = dict(
            amplitude_deg=t.number("amplitude_deg", 25.0, lo=0.0, hi=180.0, unit="deg"),
            frequency_hz=t.number("frequency_hz", 0.1, lo=0.0, lo_open=True, unit="Hz"),
        )
        natural = None
    else:
        kw = dict(
            rot_amplitude_deg=t.number("rot_amplitude_deg", 25.0, lo=0.0, hi=180.0, unit="deg"),
            wobble_deg=t.number("wobble_deg", 5.0, lo=0.0, hi=90.0, unit="deg"),
            trans_amplitude=t.number("trans_amplitude", 0.002, lo=0.0, hi=0.1, unit="m"),
            bandwidth_hz=t.number("bandwidth_hz", 0.3, lo=0.0, lo_open=True, unit="Hz"),
        )
        natural = None
    if t.has("duration") or natural is None:
        duration = t.number("duration", natural, lo=0.0, lo_open=True, hi=3600.0, unit="s")
    else:
        duration = float(natural)
    t.finish()
    return MotionSpec(
        kind=kind,  # type: ignore[arg-type]
        duration=duration,
        tactile_rate=rate,
        camera_rate=cam_rate,
        seed=seed,
        axis=tuple(axis),  # type: ignore[arg-type]
        pivot=tuple(pivot),  # type: ignore[arg-type]
        **kw,
    )


def _tip(t: _Table) -> TipSurface:
    from .hand import TipSurface

    shape = t.string("shape", "sphere", choices=("sphere", "ellipsoid"))
    if shape == "sphere":
        r = t.number("radius", lo=0.0, lo_open=True, hi=0.1, unit="m")
        t.finish()
        return TipSurface.sphere(r)
    radii = t.vector("radii", 3, unit="m")
    if np.any(radii <= 0) or np.any(radii > 0.1):
        t.fail("radii", f"3 semi-axes in (0, 0.1] m, got {radii.tolist()}")
    t.finish()
    return TipSurface("ellipsoid", radii)


def _hand(t: _Table, base: Path) -> HandSpec:
    from .errors import KinematicsError

    urdf = t.path("urdf", base)
    if not t.has("fingers"):
        t.fail("fingers", "a [hand.fingers.<finger>] table per finger with link and tip (missing)")
    fingers = t.table("fingers")
    fingertips: dict[str, str] = {}
    tips: dict[str, TipSurface] = {}
    for f in list(fingers.data):
        ft = fingers.table(f)
        fingertips[f] = ft.string("link")
        if not ft.has("tip"):
            ft.fail("tip", "a tip surface table {shape = 'sphere', radius = ...} (missing)")
        tips[f] = _tip(ft.table("tip"))
        ft.finish()
    fingers.finish()
    couplings: dict[str, tuple[str, float]] = {}
    if t.has("couplings"):
        ct = t.table("couplings")
        for follower in list(ct.data):
            v = ct.raw(follower)
            if isinstance(v, str):
                couplings[follower] = (v, 1.0)
            elif (
                isinstance(v, list)
                and len(v) == 2
                and isinstance(v[0], str)
                and isinstance(v[1], int | float)
                and not isinstance(v[1], bool)
            ):
                couplings[follower] = (v[0], float(v[1]))
            else:
                ct.fail(follower, f'a leader joint name or ["leader", ratio], got {v!r}')
        ct.finish()
    postures: dict[str, dict[str, float]] = {}
    for key in ("preferred", "rest"):
        postures[key] = {}
        if t.has(key):
            pt = t.table(key)
            for j in list(pt.data):
                postures[key][j] = pt.number(j, unit="rad")
            pt.finish()
    t.finish()
    spec = HandSpec(
        urdf=urdf,
        fingertips=fingertips,
        tips=tips,
        couplings=couplings,
        preferred=postures["preferred"],
        rest=postures["rest"],
    )
    try:
        hand = spec.load()
    except KinematicsError as e:
        raise SceneError(f"{t.file}: [hand]: {e}") from None
    except FileNotFoundError as e:
        raise SceneError(f"{t.file}: [hand] urdf: {e}") from None
    for j in spec.rest:
        if j not in hand.joint_names:
            raise SceneError(
                f"{t.file}: [hand.rest] {j}: expected a joint of {urdf.name} "
                f"({', '.join(hand.joint_names)})"
            )
    return spec


_FACES = {
    "+x": (0, 1.0),
    "-x": (0, -1.0),
    "+y": (1, 1.0),
    "-y": (1, -1.0),
    "+z": (2, 1.0),
    "-z": (2, -1.0),
}


def _contacts(
    t: _Table, surface: Surface, hand: HandSpec | None
) -> tuple[dict[str, ContactSpec], Literal["rolling", "fixed"]]:
    model = t.string("model", "rolling", choices=("rolling", "fixed"))
    out: dict[str, ContactSpec] = {}
    for f in [k for k in t.data if k != "model"]:
        if hand is not None and f not in hand.fingertips:
            raise SceneError(
                f"{t.file}: [contacts] {f}: expected a finger of [hand.fingers] "
                f"({', '.join(hand.fingertips)})"
            )
        out[f] = _contact(t.table(f), f, surface)
    t.finish({"model"})
    if len(out) < 3:
        raise SceneError(
            f"{t.file}: [contacts]: expected at least 3 fingers in contact (a pose needs 3), "
            f"got {list(out)}"
        )
    ps = np.array([c.p_object for c in out.values()])
    for i in range(len(ps)):
        for j in range(i):
            if np.linalg.norm(ps[i] - ps[j]) < 1e-3:
                raise SceneError(
                    f"{t.file}: [contacts]: {list(out)[i]} and {list(out)[j]} touch the object "
                    "within 1 mm of each other; expected distinct contacts"
                )
    return out, model  # type: ignore[return-value]


def _contact(t: _Table, finger: str, surface: Surface) -> ContactSpec:
    kind = surface.kind
    ways = [k for k in ("point", "angle_deg", "face", "azimuth_deg") if t.has(k)]
    if len(ways) != 1:
        t.fail(
            "",
            "exactly one way to place the contact: point = [x, y, z]; "
            "cylinder: angle_deg + height; box: face + uv; sphere: azimuth_deg + elevation_deg",
        )
    way = ways[0]
    if way == "point":
        p = t.vector("point", 3, unit="m")
        q, n = surface.closest_points(p[None])
        d = float(np.linalg.norm(q[0] - p))
        if d > 1e-5:
            t.fail(
                "point",
                f"a point on the object's surface (within 0.01 mm), got one "
                f"{d * 1000:.3f} mm away from it",
            )
        t.finish()
        return ContactSpec(finger, q[0], n[0], "point")
    if way == "angle_deg":
        if kind != "cylinder":
            t.fail(
                "angle_deg",
                f"angle_deg/height place contacts on a cylinder; the object is a {kind}",
            )
        a = math.radians(t.number("angle_deg", unit="deg"))
        r = float(getattr(surface, "radius"))  # noqa: B009 (a Cylinder)
        h = float(getattr(surface, "height"))  # noqa: B009
        z = t.number("height", lo=-h / 2, hi=h / 2, unit="m")
        t.finish()
        n = np.array([math.cos(a), math.sin(a), 0.0])
        return ContactSpec(finger, np.array([r * n[0], r * n[1], z]), n, "cylinder side")
    if way == "face":
        if kind != "box":
            t.fail("face", f"face/uv place contacts on a box; the object is a {kind}")
        face = t.string("face", choices=tuple(_FACES))
        uv = t.vector("uv", 2, [0.0, 0.0])
        if np.any(np.abs(uv) > 1):
            t.fail("uv", f"fractions of the face's half sides in [-1, 1], got {uv.tolist()}")
        t.finish()
        half = 0.5 * np.array(getattr(surface, "extents"), dtype=np.float64)  # noqa: B009 (a Box)
        axis, sign = _FACES[face]
        others = [i for i in range(3) if i != axis]
        p = np.zeros(3)
        p[axis] = sign * half[axis]
        p[others[0]] = uv[0] * half[others[0]]
        p[others[1]] = uv[1] * half[others[1]]
        n = np.zeros(3)
        n[axis] = sign
        return ContactSpec(finger, p, n, f"box face {face}")
    if kind != "sphere":
        t.fail(
            "azimuth_deg", f"azimuth/elevation place contacts on a sphere; the object is a {kind}"
        )
    az = math.radians(t.number("azimuth_deg", unit="deg"))
    el = math.radians(t.number("elevation_deg", 0.0, lo=-90.0, hi=90.0, unit="deg"))
    t.finish()
    n = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    radius = float(getattr(surface, "radius"))  # noqa: B009 (a Sphere)
    return ContactSpec(finger, radius * n, n, "sphere")


def _noise(t: _Table, hand: HandSpec | None) -> NoiseSpec:
    spec = NoiseSpec(
        percent=t.number("percent", 0.0, lo=0.0, hi=100.0, unit="%"),
        reading=t.string("reading", "step", choices=("step", "size")),  # type: ignore[arg-type]
        sensor=t.boolean("sensor", False),
        force_std=t.number("force_std", NANO17_FORCE_STD, lo=0.0, hi=10.0, unit="N"),
        torque_std=t.number("torque_std", NANO17_TORQUE_STD, lo=0.0, hi=1.0, unit="N m"),
        joint_std_deg=t.number("joint_std_deg", 0.0, lo=0.0, hi=10.0, unit="deg"),
        grip_force=t.number("grip_force", 2.0, lo=0.0, lo_open=True, hi=100.0, unit="N"),
        tangential_ratio=t.number("tangential_ratio", 0.2, lo=0.0, hi=1.0),
        local_torque=t.number("local_torque", 0.0, lo=-1.0, hi=1.0, unit="N m"),
    )
    if spec.sensor and hand is None:
        t.fail("sensor", "sensor = false: the sensor-level chain needs a [hand]")
    t.finish()
    return spec


def _look_at(eye: Array, target: Array, up: Array, t: _Table) -> Array:
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        t.fail("target", "a target different from eye")
    z = z / np.linalg.norm(z)
    y = -(up - (up @ z) * z)
    if np.linalg.norm(y) < 1e-9:
        t.fail("up", f"an up vector not along the viewing direction, got {up.tolist()}")
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    return make_T(np.column_stack([x, y, z]), eye)


def _camera(t: _Table, motion: MotionSpec) -> tuple[CameraSpec, float, float]:
    width = t.integer("width", 640, lo=1)
    height = t.integer("height", 480, lo=1)
    if t.has("K"):
        if any(t.has(k) for k in ("fx", "fy", "cx", "cy")):
            t.fail("K", "either K or fx/fy/cx/cy, not both")
        K = t.matrix("K", (3, 3))
    else:
        fx = t.number("fx", 525.0, lo=0.0, lo_open=True, unit="px")
        fy = t.number("fy", fx, lo=0.0, lo_open=True, unit="px")
        cx = t.number("cx", (width - 1) / 2, unit="px")
        cy = t.number("cy", (height - 1) / 2, unit="px")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = t.numbers("dist", [0.0, 0.0, 0.0, 0.0, 0.0]) if t.has("dist") else np.zeros(5)
    if len(dist) not in (4, 5, 8, 12, 14):
        t.fail("dist", f"4, 5, 8, 12 or 14 OpenCV distortion coefficients, got {len(dist)}")
    if t.has("T_palm_camera"):
        if any(t.has(k) for k in ("eye", "target", "up")):
            t.fail("T_palm_camera", "either T_palm_camera or eye/target/up, not both")
        T = t.matrix("T_palm_camera", (4, 4))
        try:
            T = check_transform(T, name="T_palm_camera")
        except ValueError as e:
            raise SceneError(f"{t.file}: [camera] T_palm_camera: {e}") from None
    else:
        eye = t.vector("eye", 3, unit="m")
        target = t.vector("target", 3, unit="m")
        up = t.vector("up", 3, [0.0, 0.0, 1.0])
        T = _look_at(eye, target, up, t)
    fps = motion.camera_rate
    if t.has("fps"):
        fps = t.number("fps", lo=0.0, lo_open=True, unit="Hz")
        if abs(fps - motion.camera_rate) > 1e-9:
            t.fail(
                "fps", f"the same rate as [motion] camera_rate ({motion.camera_rate} Hz), got {fps}"
            )
    noise_std = t.number("noise_std", 0.0, lo=0.0, hi=255.0, unit="grey levels")
    blur = t.number("blur_sigma", 0.0, lo=0.0, hi=50.0, unit="px")
    t.finish()
    try:
        cam = CameraSpec(width=width, height=height, K=K, T_palm_camera=T, dist=dist, fps=fps)
    except ValueError as e:
        raise SceneError(f"{t.file}: [camera]: {e}") from None
    return cam, noise_std, blur


def _marker(raw: Any, surface: Surface, base: Path, file: str) -> MarkerSpec:
    from .markers import marker_from_table

    if not isinstance(raw, Mapping):
        raise SceneError(f"{file}: [marker]: expected a table, got {_kind(raw)}")
    if "file" in raw and isinstance(raw["file"], str):
        mp = Path(raw["file"])
        mp = mp if mp.is_absolute() else base / mp
        if not mp.is_file():
            raise SceneError(
                f"{file}: [marker] file: file not found: {raw['file']!r} (looked at {mp})"
            )
    try:
        return marker_from_table(raw, surface, base_dir=base, where=f"{file}: [marker]")
    except (ValueError, FileNotFoundError) as e:
        raise SceneError(f"{file}: [marker]: {e}") from None


#: ``[sweep] kind`` -> (module, parser of the table) for the studies other than the noise one.
SWEEP_KINDS: dict[str, tuple[str, str]] = {
    "physics": ("workbench.physics.sweep", "physics_sweep_from_table"),
}


def _sweep(t: _Table) -> Any:
    kind = t.string("kind", "noise", choices=("noise", *SWEEP_KINDS))
    if kind != "noise":
        import importlib

        module, func = SWEEP_KINDS[kind]
        return getattr(importlib.import_module(module), func)(t)
    from .tactile.registry import estimator_names

    levels = t.numbers("levels", unit="%")
    if np.any(levels < 0) or np.any(levels > 100) or np.any(np.diff(levels) <= 0):
        t.fail("levels", f"increasing percentages in [0, 100], got {levels.tolist()}")
    est = t.strings("estimators", ("paper", "rigid", "robust"))
    for e in est:
        if e not in estimator_names():
            t.fail("estimators", f"registered estimator names {list(estimator_names())}, got {e!r}")
    spec = SweepSpec(
        levels=tuple(float(x) for x in levels),
        trajectories=t.integer("trajectories", 10, lo=1),
        estimators=est,
        reading=t.string("reading", "step", choices=("step", "size")),  # type: ignore[arg-type]
        seed=t.integer("seed", 0, lo=0),
    )
    t.finish()
    return spec


# ----------------------------------------------------------------------------- default


def default_scene_path() -> Path:
    """The embedded default scene (inside the installed package): a cylinder turned in the hand,
    the marker hidden by the fingers during the turn."""
    from importlib import resources

    p = Path(str(resources.files("workbench") / "data" / "scenes" / "demo.toml"))
    if not p.is_file():
        raise SceneError(f"the package's default scene is missing: {p}")
    return p


def load_default_scene() -> Scene:
    """:func:`load_scene` of :func:`default_scene_path`."""
    return load_scene(default_scene_path())
