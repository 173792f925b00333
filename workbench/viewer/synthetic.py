"""A small synthetic :class:`~workbench.episode.RunResult` for the viewer's tests and benchmark.

It stands in for ``simulate`` + ``run_episode`` where the viewer itself is under test: a
cylinder (3 cm radius) turning +-25 deg about its own axis, four anchored fingertip contacts,
a four-finger hand URDF made of primitives (written to a temporary folder), a camera whose
frames are drawn with numpy, and estimate tracks made from the ground truth with seeded noise:
``tactile_rigid``, ``tactile_paper``, ``fused`` always present, ``vision`` lost while the
turn exceeds 15 deg (the marker "hidden by the fingers"). Nothing here is an estimator: the
numbers only have to look like the real ones so the viewer has something to show.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..episode import (
    CameraSpec,
    Episode,
    EstimateTrack,
    JointTrajectory,
    MarkerSpec,
    RunResult,
    TactileSample,
)
from ..geometry import axis_angle_to_R, inv_T, make_T, rot_x, rot_y, rot_z, transform_points

#: Colour of the synthetic marker square drawn in the frames (RGB).
MARKER_DARK = (20, 20, 20)

_FINGERS = ("th", "ff", "mf", "rf")
# (origin in palm, joint axis) of each finger's base; three revolute joints per finger.
_FINGER_BASES = {
    "ff": (0.033, 0.0, 0.095),
    "mf": (0.011, 0.0, 0.099),
    "rf": (-0.011, 0.0, 0.095),
    "th": (0.034, -0.009, 0.029),
}


def _finger_urdf(finger: str) -> str:
    x, y, z = _FINGER_BASES[finger]
    rpy = "0 0.785 0" if finger == "th" else "0 0 0"
    parts = []
    parent = "palm"
    lengths = (0.045, 0.025, 0.026)
    radii = (0.010, 0.008, 0.007)
    for j, (length, radius) in enumerate(zip(lengths, radii, strict=True)):
        link = f"{finger}_link{j}"
        origin = f"{x} {y} {z}" if j == 0 else f"0 0 {lengths[j - 1]}"
        joint_rpy = rpy if j == 0 else "0 0 0"
        parts.append(
            f"""
  <link name="{link}">
    <visual>
      <origin xyz="0 0 {length / 2}" rpy="0 0 0"/>
      <geometry><cylinder radius="{radius}" length="{length}"/></geometry>
      <material name="skin"><color rgba="0.75 0.72 0.68 1"/></material>
    </visual>
  </link>
  <joint name="{finger}_j{j}" type="revolute">
    <parent link="{parent}"/>
    <child link="{link}"/>
    <origin xyz="{origin}" rpy="{joint_rpy}"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="1.6" effort="1" velocity="1"/>
  </joint>"""
        )
        parent = link
    parts.append(
        f"""
  <link name="{finger}tip">
    <visual>
      <geometry><sphere radius="{radii[-1]}"/></geometry>
      <material name="skin"><color rgba="0.75 0.72 0.68 1"/></material>
    </visual>
  </link>
  <joint name="{finger}_tip" type="fixed">
    <parent link="{parent}"/>
    <child link="{finger}tip"/>
    <origin xyz="0 0 {lengths[-1]}" rpy="0 0 0"/>
  </joint>"""
    )
    return "".join(parts)


def synthetic_urdf_text() -> str:
    """A four-finger hand of primitives (palm box + 3 revolute joints per finger)."""
    fingers = "".join(_finger_urdf(f) for f in _FINGERS)
    return f"""<?xml version="1.0"?>
<robot name="synthetic_hand">
  <link name="palm">
    <visual>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><box size="0.09 0.02 0.09"/></geometry>
      <material name="skin"><color rgba="0.75 0.72 0.68 1"/></material>
    </visual>
  </link>{fingers}
</robot>
"""


@dataclass
class SyntheticFrames:
    """A :class:`~workbench.episode.FrameSource` drawing a dark square that moves with the turn.

    ``times`` (F,) [s]; ``angles`` (F,) [rad], the object's turn at each frame.
    """

    times: NDArray[np.float64]
    angles: NDArray[np.float64]
    width: int = 320
    height: int = 240

    def __len__(self) -> int:
        return len(self.times)

    def get(self, i: int) -> NDArray[np.uint8] | None:
        h, w = self.height, self.width
        img = np.empty((h, w, 3), dtype=np.uint8)
        img[...] = np.linspace(150, 220, w, dtype=np.uint8)[None, :, None]
        cx = int(w / 2 + self.angles[i] * w * 0.8)
        half = int(h * 0.12 * max(0.2, np.cos(self.angles[i] * 2.0)))
        img[h // 2 - half : h // 2 + half, max(cx - half, 0) : max(cx + half, 1)] = MARKER_DARK
        return img

    def corners(self, i: int) -> NDArray[np.float64]:
        """The square's corners (4, 2) [px], the way an ArUco detector reports them."""
        w, h = self.width, self.height
        cx = w / 2 + self.angles[i] * w * 0.8
        half = h * 0.12 * max(0.2, np.cos(self.angles[i] * 2.0))
        cy = h / 2
        return np.array(
            [[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half],
             [cx - half, cy + half]]
        )  # fmt: skip


def _perturb(Ts: NDArray[np.float64], rng: np.random.Generator, deg: float, mm: float):
    out = Ts.copy()
    for k in range(len(Ts)):
        axis = rng.normal(size=3)
        dR = axis_angle_to_R(axis, np.radians(rng.normal(scale=deg)))
        out[k, :3, :3] = Ts[k, :3, :3] @ dR
        out[k, :3, 3] = Ts[k, :3, 3] + rng.normal(scale=mm * 1e-3, size=3)
    return out


def synthetic_result(
    *,
    duration: float = 4.0,
    rate: float = 50.0,
    fps: float = 15.0,
    seed: int = 0,
    urdf_dir: Path | None = None,
) -> RunResult:
    """A synthetic RunResult: cylinder turning +-25 deg, vision lost beyond 15 deg.

    Args:
        duration: [s] of the episode (one full back-and-forth turn).
        rate: tactile sample rate [Hz].
        fps: camera frame rate [Hz].
        seed: seed of the noise added to the fake estimates.
        urdf_dir: where to write the hand URDF (a new temporary folder by default).
    """
    from ..tactile.surfaces import Cylinder

    rng = np.random.default_rng(seed)
    surface = Cylinder(radius=0.03, height=0.10)
    T0 = make_T(rot_y(np.pi / 2), [0.01, -0.05, 0.12])

    def turn(t: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.radians(25.0) * np.sin(2 * np.pi * t / duration)

    t = np.arange(0.0, duration, 1.0 / rate)
    Ts_gt = np.stack([T0 @ make_T(rot_z(a), np.zeros(3)) for a in turn(t)])

    angles = np.radians([-110.0, -20.0, 40.0, 160.0])
    ps_object = np.stack(
        [0.03 * np.cos(angles), 0.03 * np.sin(angles), np.array([0.02, -0.02, 0.03, 0.0])],
        axis=1,
    )
    _, normals_object = surface.closest_points(ps_object)
    samples = []
    for k, tk in enumerate(t):
        ps_palm = transform_points(Ts_gt[k], ps_object)
        normals = normals_object @ Ts_gt[k, :3, :3].T
        forces = -normals * (1.0 + 0.5 * np.sin(tk + np.arange(4)))[:, None]
        samples.append(
            TactileSample(
                t=float(tk),
                fingers=_FINGERS,
                ps_palm=ps_palm,
                normals_palm=normals,
                forces_palm=forces,
            )
        )

    T_palm_camera = make_T(rot_x(-np.pi / 2), [0.0, -0.35, 0.12])
    f = 300.0
    camera = CameraSpec(
        width=320,
        height=240,
        K=np.array([[f, 0, 159.5], [0, f, 119.5], [0, 0, 1.0]]),
        T_palm_camera=T_palm_camera,
        fps=fps,
    )
    marker = MarkerSpec(
        dictionary="DICT_4X4_50", id=0, size=0.02, T_object_marker=make_T(rot_y(0.0), [0, 0, 0.05])
    )
    t_frames = np.arange(0.0, duration, 1.0 / fps)
    frames = SyntheticFrames(times=t_frames, angles=turn(t_frames))

    if urdf_dir is None:
        urdf_dir = Path(tempfile.mkdtemp(prefix="workbench-synthetic-"))
    urdf_path = Path(urdf_dir) / "synthetic_hand.urdf"
    urdf_path.write_text(synthetic_urdf_text())
    names = tuple(f"{fi}_j{j}" for fi in _FINGERS for j in range(3))
    q = 0.4 + 0.2 * np.sin(2 * np.pi * t[:, None] / duration + np.arange(len(names))[None, :])
    joints = JointTrajectory(names=names, t=t, q=q)

    episode = Episode(
        name="synthetic",
        surface=surface,
        T_palm_object_initial=Ts_gt[0],
        tactile=tuple(samples),
        gt_t=t,
        Ts_palm_object_gt=Ts_gt,
        camera=camera,
        marker=marker,
        frames=frames,
        joints=joints,
        hand_urdf=urdf_path,
        meta={"synthetic": True},
    )

    def tactile_track(source: str, deg: float, mm: float, latency: float) -> EstimateTrack:
        Ts = _perturb(Ts_gt, rng, deg, mm)
        return EstimateTrack(
            source=source,
            t=t,
            Ts_palm_object=Ts,
            status=("ok",) * len(t),
            fitting_error=np.abs(rng.normal(scale=mm * 1e-3, size=len(t))),
            correction=np.abs(rng.normal(scale=0.01, size=len(t))) if "paper" in source else None,
            latency_s=np.full(len(t), latency) + rng.uniform(0, latency / 4, len(t)),
        )

    Ts_gt_frames = np.stack([T0 @ make_T(rot_z(a), np.zeros(3)) for a in turn(t_frames)])
    lost = np.abs(np.degrees(turn(t_frames))) > 15.0
    Ts_vision = _perturb(Ts_gt_frames, rng, 3.0, 2.0)
    Ts_vision[lost] = np.nan
    corners = np.stack([frames.corners(i) for i in range(len(t_frames))])
    corners[lost] = np.nan
    vision = EstimateTrack(
        source="vision",
        t=t_frames,
        Ts_palm_object=Ts_vision,
        status=tuple("lost" if x else "ok" for x in lost),
        latency_s=np.full(len(t_frames), 4e-3),
        extra={"marker_corners": corners},
    )
    tracks = {
        "ground_truth": EstimateTrack(
            source="ground_truth", t=t, Ts_palm_object=Ts_gt, status=("ok",) * len(t)
        ),
        "tactile_paper": tactile_track("tactile_paper", 2.0, 1.0, 2e-3),
        "tactile_rigid": tactile_track("tactile_rigid", 1.0, 0.5, 0.3e-3),
        "vision": vision,
        "fused": tactile_track("fused", 0.8, 0.4, 0.4e-3),
    }
    visible = np.clip(1.0 - np.abs(np.degrees(turn(t_frames))) / 20.0, 0.0, 1.0)
    contacts_object: dict[str, Sequence[NDArray[np.float64]]] = {
        name: [
            transform_points(inv_T(tr.Ts_palm_object[k]), samples[k].ps_palm) for k in range(len(t))
        ]
        for name, tr in tracks.items()
        if name.startswith("tactile_")
    }
    return RunResult(
        episode=episode,
        tracks=tracks,
        occlusion_t=t_frames,
        marker_visible_fraction=visible,
        metrics={"synthetic": True},
        contacts_object=contacts_object,
    )
