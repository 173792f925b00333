"""Simulate a scene under real physics (MuJoCo): the engine decides contacts, forces, rolling and
slip, and its object pose is the ground truth.

:func:`simulate_physics` turns a :class:`workbench.scene.Scene` with ``engine = "mujoco"`` into an
ordinary :class:`workbench.episode.Episode`:

1. **Plan.** ``[physics] tips = "hand"``: the kinematic simulator (:func:`workbench.sim.simulate`
   at ``[physics] plan_rate``) solves the Shadow-like hand's inverse kinematics along the
   scene's ``[motion]`` with the ``[contacts]`` (their ``model``): each fingertip's pose over time
   and the hand's joints. ``tips = "orbit"``: each tip stays at its t = 0 place on the object
   as the object follows the planned motion (a no-slip grasp, tips turning with the object);
   no hand joints (the Shadow-like hand cannot reach a force-balanced pinch over the turn).
2. **Engine.** Each fingertip in ``[contacts]`` is a MuJoCo body (its tip surface, a sphere) on
   three slide joints (palm x, y, z) and three hinges (intrinsic X-Y-Z about the tip centre),
   each with a position servo (``kp`` [N/m], ``kp_rot`` [N m/rad]; the bodies have real
   velocities, so friction drags the object). The servos follow the planned tip paths, each
   pushed ``squeeze`` [m] into the object along the planned contact normal (the grip:
   ``grip_force = kp * squeeze``). The object is a free body (box, cylinder, sphere geoms, or
   the convex hull of its mesh) with ``mass`` or ``density``, under ``gravity`` (palm frame).
   Contacts are tip-object only (the fingers' other links and the palm do not collide), with
   ``friction`` and softness ``solref`` / ``solimp``. Before t = 0, during ``settle`` [s], the
   grip closes (a smooth ramp over its first 20 %), then gravity ramps in (until 60 %); the
   object's pose at t = 0 is the episode's initial pose (A5).
3. **Measurements**, through the same sensor chain as the kinematic simulator: at every tactile
   sample the engine's contact force on each tip and the contact point on the tip surface (the
   force-weighted contact position, projected onto the tip sphere, in the tip frame) make the F/T
   wrench ``M = p x F`` (Eq 18); with ``[noise] sensor = true`` it gets the F/T noise and the
   contact is recovered by Eq 18 (:mod:`workbench.tactile.sensing`); the palm-frame contact is the
   tip pose (the engine's fingertip joints: this hand's kinematics, Eq 17, with encoder noise
   ``joint_std_deg`` on the hinges) applied to it. Every optional contact column is filled:
   ``ps_sensor``, ``Rs_palm_sensor``, ``normals_palm`` (the object's outward normal),
   ``forces_palm`` (the force the tip applies to the object). A finger without an engine contact
   at a sample is absent from that sample.
4. **Slip**, from the engine's own velocities: at every engine step, for every tip-object contact,
   the relative velocity of the two bodies' material points at the contact minus its normal part
   (read in bulk from MuJoCo's constraint velocities ``efc_vel = J qvel``: the tangent rows of
   each contact, elliptic or pyramidal cones), integrated over time per finger (``slip_mm`` per
   finger; ``slip_mm_max`` the largest).
   ``sink_mm`` is the object's drop along gravity over the run (t = 0 to the end; also its largest
   value and the drop while settling).

``episode.meta`` keys: ``"engine"`` ("mujoco"), ``"physics_run"`` (a :class:`PhysicsRun`: the
engine's raw record, true contacts included), ``"hand"``, ``"camera_times"``, ``"seed"``, ...
(as :func:`workbench.sim.simulate` leaves them). ``episode.meta["physics"]`` holds those figures
(``workbench run`` copies it into metrics.json's ``physics`` table); ``episode.joints`` are the
hand's joints at the camera frames, solved so the fingertips sit where the engine put them (the
renderer draws the hand from them).
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..episode import Episode, JointTrajectory, TactileSample
from ..errors import KinematicsError, SceneError

if TYPE_CHECKING:
    from ..scene import Scene
    from .spec import PhysicsSpec

Array = NDArray[np.float64]

__all__ = ["PhysicsRun", "build_mjcf", "simulate_physics"]

#: A tip deeper than this in the object after settling [m] "starts inside it".
MAX_START_DEPTH = 0.004


def _fmt(v: Any) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(v, dtype=float).ravel())


def _quat_wxyz(R: Array) -> Array:
    from ..geometry import R_to_quat_wxyz

    return np.asarray(R_to_quat_wxyz(R), dtype=float)


def _object_geom_xml(scene: Scene, ph: PhysicsSpec) -> tuple[str, str]:
    """(asset xml, geom xml) of the object: native primitives, a mesh's convex hull."""
    surf = scene.surface
    kind = surf.kind
    massattr = f'mass="{ph.mass:.9g}"' if ph.mass is not None else f'density="{ph.density:.9g}"'
    common = f'name="object" contype="1" conaffinity="2" rgba="0.8 0.8 0.7 1" {massattr}'
    if kind == "box":
        half = 0.5 * np.asarray(getattr(surf, "extents"), dtype=float)  # noqa: B009
        return "", f'<geom type="box" size="{_fmt(half)}" {common}/>'
    if kind == "cylinder":
        r = float(getattr(surf, "radius"))  # noqa: B009
        h = float(getattr(surf, "height"))  # noqa: B009
        return "", f'<geom type="cylinder" size="{r:.9g} {h / 2:.9g}" {common}/>'
    if kind == "sphere":
        r = float(getattr(surf, "radius"))  # noqa: B009
        return "", f'<geom type="sphere" size="{r:.9g}" {common}/>'
    mesh = surf.to_trimesh()
    asset = (
        f'<mesh name="object_mesh" vertex="{_fmt(mesh.vertices)}" '
        f'face="{" ".join(str(int(i)) for i in np.asarray(mesh.faces).ravel())}"/>'
    )
    return asset, f'<geom type="mesh" mesh="object_mesh" {common}/>'


def build_mjcf(
    scene: Scene,
    tip_centres: Array,
    tip_radii: Array,
    *,
    physics: PhysicsSpec | None = None,
    T_palm_object: Array | None = None,
) -> str:
    """The MJCF model: the object (free body at ``T_palm_object``) and one fingertip body per
    contact finger, at ``tip_centres`` (F, 3) [m] with sphere radii ``tip_radii`` (F,) [m]."""
    ph = physics if physics is not None else scene.physics
    T = scene.T_palm_object if T_palm_object is None else T_palm_object
    asset, geom = _object_geom_xml(scene, ph)
    zeta = 1.0
    kv = 2.0 * zeta * math.sqrt(ph.kp * ph.tip_mass)
    # hinge inertia: armature sized so the orientation servo's natural frequency is 100 rad/s
    arm = ph.kp_rot / 100.0**2
    kv_rot = 2.0 * zeta * math.sqrt(ph.kp_rot * arm)
    bodies = []
    acts = []
    for i, f in enumerate(scene.fingers):
        joints = "".join(
            f'<joint name="{f}_{a}" type="slide" axis="{ax}" damping="{kv:.9g}"/>'
            for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
        ) + "".join(
            f'<joint name="{f}_r{a}" type="hinge" axis="{ax}" damping="{kv_rot:.9g}" '
            f'armature="{arm:.9g}"/>'
            for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
        )
        bodies.append(
            f'<body name="tip_{f}" pos="{_fmt(tip_centres[i])}" gravcomp="1">{joints}'
            f'<geom name="tip_{f}" type="sphere" size="{tip_radii[i]:.9g}" '
            f'mass="{ph.tip_mass:.9g}" '
            f'contype="2" conaffinity="1" rgba="0.3 0.3 0.8 1"/></body>'
        )
        for a in ("x", "y", "z"):
            acts.append(f'<position joint="{f}_{a}" kp="{ph.kp:.9g}"/>')
        for a in ("x", "y", "z"):
            acts.append(f'<position joint="{f}_r{a}" kp="{ph.kp_rot:.9g}"/>')
    mu = ph.friction
    return f"""<mujoco model="{scene.name}">
  <compiler angle="radian"/>
  <option timestep="{ph.timestep:.9g}" gravity="{_fmt(ph.gravity)}" cone="{ph.cone}"
          impratio="{ph.impratio:.9g}" noslip_iterations="{ph.noslip_iterations:d}"
          integrator="implicitfast"/>
  <default><geom friction="{mu:.9g} 0.005 0.0001" condim="3" solref="{_fmt(ph.solref)}"
                 solimp="{_fmt(ph.solimp)}"/></default>
  <asset>{asset}</asset>
  <worldbody>
    <body name="object" pos="{_fmt(T[:3, 3])}" quat="{_fmt(_quat_wxyz(T[:3, :3]))}">
      <freejoint name="object"/>{geom}
    </body>
    {"".join(bodies)}
  </worldbody>
  <actuator>{"".join(acts)}</actuator>
</mujoco>"""


@dataclass(frozen=True)
class PhysicsRun:
    """The engine's raw record (K tactile samples, F fingers; NaN where a finger has no contact).

    ``t`` (K,) [s]; ``Ts_palm_object`` (K, 4, 4); ``tip_centres`` (K, F, 3); ``Rs_palm_tip``
    (K, F, 3, 3) (the sensor frames); ``ps_palm`` (K, F, 3) contacts on the tip surfaces;
    ``normals_palm`` (K, F, 3) the object's outward normals; ``forces_on_tip`` (K, F, 3) [N];
    ``in_contact`` (K, F); ``gt_t``/``Ts_gt`` the object at the merged tactile + camera times.
    """

    t: Array
    Ts_palm_object: Array
    tip_centres: Array
    Rs_palm_tip: Array
    ps_palm: Array
    normals_palm: Array
    forces_on_tip: Array
    in_contact: NDArray[np.bool_]
    gt_t: Array
    Ts_gt: Array
    metrics: dict[str, Any]


def _plan(scene: Scene, ph: PhysicsSpec) -> Episode:
    """The fingertip plan (see the module docstring), as a kinematic Episode."""
    if ph.tips == "orbit":
        return _orbit_plan(scene, ph)
    from ..scene import NoiseSpec
    from ..sim import simulate

    motion = replace(scene.motion, tactile_rate=ph.plan_rate)
    plan_scene = replace(
        scene, engine="kinematic", physics=None, camera=None, marker=None, motion=motion,
        noise=NoiseSpec(),
    )  # fmt: skip
    try:
        return simulate(plan_scene)
    except KinematicsError as e:
        m = re.search(r"finger '(\w+)'", str(e))
        key = f"[contacts.{m.group(1)}]" if m else "[contacts]"
        raise SceneError(
            f"{ph.file}: {key}: expected a contact the hand's fingertip can reach along the "
            f"whole [motion]: {e}"
        ) from None


def _orbit_plan(scene: Scene, ph: PhysicsSpec) -> Episode:
    """``tips = "orbit"``: every tip centre stays at its t = 0 place on the object as the object
    follows the planned ``[motion]`` (the tips turn with it: a no-slip grasp carries the object
    exactly along the plan). The Shadow-like hand cannot reach these paths (a balanced pinch over
    the whole turn is out of its reach), so the episode has no hand joints: frames show the
    object alone."""
    from ..sim import SimTruth

    hand = scene.hand.load()  # type: ignore[union-attr]
    fingers = scene.fingers
    t = np.arange(int(np.floor(scene.motion.duration * ph.plan_rate + 1e-9)) + 1) / ph.plan_rate
    Ts = scene.T_palm_object @ scene.motion.relative_poses(t)
    K, F = len(t), len(fingers)
    ps_obj = np.array([scene.contacts[f].p_object for f in fingers])
    ns_obj = np.array([scene.contacts[f].n_object for f in fingers])
    radii = np.array([float(hand.tips[f].radii[0]) for f in fingers])
    cs_obj = ps_obj + radii[:, None] * ns_obj
    Ts_tip = np.zeros((K, F, 4, 4))
    R0 = Ts[0, :3, :3]
    Ts_tip[:, :, :3, :3] = (Ts[:, :3, :3] @ R0.T)[:, None]
    Ts_tip[:, :, :3, 3] = np.einsum("kij,fj->kfi", Ts[:, :3, :3], cs_obj) + Ts[:, None, :3, 3]
    Ts_tip[:, :, 3, 3] = 1.0
    ps_palm = np.einsum("kij,fj->kfi", Ts[:, :3, :3], ps_obj) + Ts[:, None, :3, 3]
    resid = np.full((K, F), np.nan)
    truth = SimTruth(
        t=t,
        fingers=fingers,
        ps_object=np.repeat(ps_obj[None], K, 0),
        normals_object=np.repeat(ns_obj[None], K, 0),
        ps_palm=ps_palm,
        ps_sensor=None,
        Ts_palm_fingertip=Ts_tip,
        ik_residual=resid,
    )
    return Episode(
        name=scene.name,
        surface=scene.surface,
        T_palm_object_initial=Ts[0],
        tactile=(),
        gt_t=t,
        Ts_palm_object_gt=Ts,
        joints=None,
        meta={"truth": truth},
    )


def _interp_plan(plan: Episode, fingers: tuple[str, ...], times: Array) -> tuple[Array, list[Any]]:
    """Planned tip centres (N, F, 3) and orientations (per finger, a scipy Rotation of N) at
    ``times`` (clamped)."""
    from scipy.spatial.transform import Rotation, Slerp

    truth = plan.meta["truth"]
    tp = truth.t
    Ts = truth.Ts_palm_fingertip
    tc = np.clip(times, tp[0], tp[-1])
    F = len(fingers)
    cs = np.zeros((len(times), F, 3))
    Rs = []
    for i in range(F):
        for a in range(3):
            cs[:, i, a] = np.interp(tc, tp, Ts[:, i, a, 3])
        Rs.append(Slerp(tp, Rotation.from_matrix(Ts[:, i, :3, :3]))(tc))
    return cs, Rs


def simulate_physics(
    scene: Scene,
    *,
    noise_percent: float | None = None,
    seed: int | None = None,
    progress: bool = False,
    physics: PhysicsSpec | None = None,
    check_contact: bool = True,
) -> Episode:
    """Simulate a ``engine = "mujoco"`` scene (see the module docstring) -> Episode.

    ``noise_percent`` / ``seed`` override the scene's contact noise and seed as in
    :func:`workbench.sim.simulate`; ``physics`` overrides the scene's ``[physics]`` (sweeps);
    ``check_contact=False`` (sweeps) lets an object the grip cannot hold drop instead of raising
    (its samples then have no contacts).
    Raises SceneError naming the file and key for a scene the engine cannot run (tips that
    cannot reach the object or start deep inside it, a mesh MuJoCo rejects).
    """
    from ..sim import _merge_times

    ph = physics if physics is not None else scene.physics
    if ph is None:
        raise SceneError(f"{scene.path}: engine: a [physics] table for engine = 'mujoco'")
    if scene.hand is None:
        raise SceneError(f"{ph.file}: [hand]: expected a hand whose fingertips the engine drives")
    motion = scene.motion
    if seed is not None:
        motion = replace(motion, seed=int(seed))
    noise = scene.noise
    if noise_percent is not None:
        if not (isinstance(noise_percent, int | float) and 0 <= noise_percent <= 100):
            raise ValueError(f"noise_percent must be in [0, 100], got {noise_percent!r}")
        noise = replace(noise, percent=float(noise_percent))
    wall0 = time.perf_counter()
    plan = _plan(scene, ph)
    wall_plan = time.perf_counter() - wall0
    t_tac = motion.tactile_times()
    t_cam = motion.camera_times() if scene.camera is not None else np.zeros(0)
    run = _run_engine(scene, ph, plan, t_tac, t_cam, progress=progress, check_contact=check_contact)
    wall_engine = time.perf_counter() - wall0 - wall_plan
    hand = scene.hand.load()
    rng = np.random.default_rng(motion.seed)
    samples = _measure(scene, noise, hand, run, rng)
    joints = _render_joints(scene, hand, plan, run, t_cam) if plan.joints is not None else None
    times, _ = _merge_times(t_tac, t_cam)
    metrics = dict(run.metrics)
    metrics["tips"] = ph.tips
    if "ik_residual_max" in plan.meta:
        metrics["hand_ik_residual_mm_max"] = 1000 * float(plan.meta["ik_residual_max"])
    metrics["wall_plan_s"] = wall_plan
    metrics["wall_engine_s"] = wall_engine
    metrics["wall_total_s"] = time.perf_counter() - wall0
    metrics["sim_seconds_per_wall_second"] = (
        (motion.duration + ph.settle) / wall_engine if wall_engine > 0 else None
    )
    meta: dict[str, Any] = {
        "engine": "mujoco",
        "physics": metrics,
        "physics_run": run,
        "hand": hand,
        "camera_times": t_cam,
        "seed": int(motion.seed),
        "noise_percent": float(noise.percent),
        "noise_reading": noise.reading,
        "sensor_noise": bool(noise.sensor),
        "contact_model": "physics",
        "scene": str(scene.path) if scene.path is not None else None,
        "camera_noise_std": scene.camera_noise_std,
        "camera_blur_sigma": scene.camera_blur_sigma,
    }
    return Episode(
        name=scene.name,
        surface=scene.surface,
        T_palm_object_initial=run.Ts_gt[0],
        tactile=tuple(samples),
        gt_t=run.gt_t,
        Ts_palm_object_gt=run.Ts_gt,
        camera=scene.camera,
        marker=scene.marker,
        frames=None,
        joints=joints,
        hand_urdf=scene.hand.urdf if joints is not None else None,
        manipulation_axis_object=scene.manipulation_axis_object,
        meta=meta,
    )


def _compile(xml: str, ph: PhysicsSpec) -> Any:
    import mujoco

    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise SceneError(
            f"{ph.file}: [object]: expected an object the engine can use; MuJoCo says: "
            f"{str(e).strip().splitlines()[0]}"
        ) from None


@dataclass(frozen=True)
class _EngineSetup:
    """The compiled model and everything the stepping loop needs (see :func:`_setup`)."""

    model: Any
    data: Any
    fingers: tuple[str, ...]
    radii: Array
    dt: float
    n_settle: int
    n_run: int
    steps_t: Array
    R0: Array
    obj_body: int
    obj_geom: int
    tip_body: NDArray[np.int_]
    tip_geom: dict[int, int]
    tip_index: NDArray[np.int_]
    ctrl: Array
    g_settle: Array
    g_full: Array


def _setup(scene: Scene, ph: PhysicsSpec, plan: Episode) -> _EngineSetup:
    """The MuJoCo model of the scene and the servo targets of every engine step (the plan's tip
    paths pushed ``squeeze`` into the object; the grip and gravity ramps while settling)."""
    import mujoco

    hand = scene.hand.load()  # type: ignore[union-attr]
    fingers = scene.fingers
    F = len(fingers)
    radii = np.array([float(hand.tips[f].radii[0]) for f in fingers])
    for f in fingers:
        if hand.tips[f].shape != "sphere":
            raise SceneError(
                f"{ph.file}: [hand.fingers.{f}] tip: expected a sphere tip for the physics "
                "engine (ellipsoid tips are not simulated)"
            )
    dt = ph.timestep
    n_settle = int(round(ph.settle / dt))
    n_run = int(round(scene.motion.duration / dt))
    steps_t = ((np.arange(n_settle + n_run + 1) - n_settle) * dt).astype(np.float64)
    cs_plan, Rs_plan = _interp_plan(plan, fingers, steps_t)
    truth = plan.meta["truth"]
    # outward contact normals of the plan (tip centre minus contact, over r), interpolated
    u_plan = np.zeros_like(cs_plan)
    tp = truth.t
    tc = np.clip(steps_t, tp[0], tp[-1])
    for i in range(F):
        u = truth.Ts_palm_fingertip[:, i, :3, 3] - truth.ps_palm[:, i]
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        for a in range(3):
            u_plan[:, i, a] = np.interp(tc, tp, u[:, a])
    u_plan /= np.linalg.norm(u_plan, axis=2, keepdims=True)
    c0 = cs_plan[0] + ph.standoff * u_plan[0]
    # the grip closes over the first 20 % of the settling time (minimum-jerk ramp), then
    # gravity ramps in until 60 % of it
    s_ramp = np.clip((steps_t + ph.settle) / max(0.2 * ph.settle, 1e-9), 0.0, 1.0)
    s_ramp = s_ramp**3 * (10 - 15 * s_ramp + 6 * s_ramp * s_ramp)
    depth = ph.standoff - ph.squeeze * s_ramp
    targets = cs_plan + depth[:, None, None] * u_plan - c0[None]
    R0 = np.array([r[0].as_matrix() for r in Rs_plan])
    # the hinge targets: R_plan(t) R_plan(0)^T as intrinsic X-Y-Z angles, composed as rotations
    # (no round trip through matrices)
    ang = np.stack([(r * r[0].inv()).as_euler("XYZ") for r in Rs_plan], axis=1)

    xml = build_mjcf(scene, c0, radii, physics=ph, T_palm_object=plan.T_palm_object_initial)
    model = _compile(xml, ph)
    data = mujoco.MjData(model)
    obj_body = model.body("object").id
    obj_geom = model.geom("object").id
    tip_body = np.array([model.body(f"tip_{f}").id for f in fingers])
    tip_geom = {model.geom(f"tip_{f}").id: i for i, f in enumerate(fingers)}
    # finger index of a geom (-1: not a tip); twice ngeom long so that g1 + g2 - obj_geom of any
    # contact, object or not, indexes it (negative values land in the -1 padding)
    tip_index = np.full(2 * model.ngeom, -1, dtype=int)
    for gid, i in tip_geom.items():
        tip_index[gid] = i
    ctrl = np.concatenate([targets, ang], axis=2).reshape(len(steps_t), model.nu)
    g_full = np.array(ph.gravity, dtype=float)
    g_ramp = np.clip((np.arange(n_settle + 1) / max(n_settle, 1) - 0.2) / 0.4, 0.0, 1.0)
    return _EngineSetup(
        model=model, data=data, fingers=fingers, radii=radii, dt=dt, n_settle=n_settle,
        n_run=n_run, steps_t=steps_t, R0=R0, obj_body=obj_body, obj_geom=obj_geom,
        tip_body=tip_body, tip_geom=tip_geom, tip_index=tip_index, ctrl=ctrl,
        g_settle=g_ramp[:, None] * g_full, g_full=g_full,
    )  # fmt: skip


def bare_step_loop(scene: Scene, physics: PhysicsSpec | None = None) -> tuple[int, float]:
    """The floor of :func:`simulate_physics`'s engine time: the same model stepped with the same
    servo targets and gravity ramp (``mj_step`` and the control writes only, no recording).
    Returns (steps, wall seconds)."""
    import mujoco

    ph = physics if physics is not None else scene.physics
    if ph is None:
        raise SceneError(f"{scene.path}: engine: a [physics] table for engine = 'mujoco'")
    su = _setup(scene, ph, _plan(scene, ph))
    model, data, ctrl, g_settle, n_settle = su.model, su.data, su.ctrl, su.g_settle, su.n_settle
    n = n_settle + su.n_run
    t0 = time.perf_counter()
    for step in range(1, n + 1):
        data.ctrl[:] = ctrl[step]
        if step <= n_settle:
            model.opt.gravity[:] = g_settle[step]
        mujoco.mj_step(model, data)
    return n, time.perf_counter() - t0


def _run_engine(
    scene: Scene,
    ph: PhysicsSpec,
    plan: Episode,
    t_tac: Array,
    t_cam: Array,
    *,
    progress: bool = False,
    check_contact: bool = True,
) -> PhysicsRun:
    import mujoco

    from ..sim import _merge_times

    su = _setup(scene, ph, plan)
    model, data, fingers, radii, dt = su.model, su.data, su.fingers, su.radii, su.dt
    n_settle, n_run, steps_t, R0 = su.n_settle, su.n_run, su.steps_t, su.R0
    obj_body, obj_geom, tip_body, tip_geom = su.obj_body, su.obj_geom, su.tip_body, su.tip_geom
    tip_index, ctrl_all, g_settle, g_full = su.tip_index, su.ctrl, su.g_settle, su.g_full
    F = len(fingers)
    slipper = _SlipIntegrator(tip_index, obj_geom, F, dt, elliptic=ph.cone == "elliptic")
    g_norm = float(np.linalg.norm(g_full))
    g_dir = g_full / g_norm if g_norm > 0 else np.zeros(3)

    times, _ = _merge_times(t_tac, t_cam)
    rec_steps = np.clip(np.round(times / dt).astype(int) + n_settle, 0, n_settle + n_run)
    tac_steps = np.clip(np.round(t_tac / dt).astype(int) + n_settle, 0, n_settle + n_run)
    tac_index = {int(s): k for k, s in enumerate(tac_steps)}
    rec_index: dict[int, list[int]] = {}
    for j, s in enumerate(rec_steps):
        rec_index.setdefault(int(s), []).append(j)
    K = len(t_tac)
    out_T = np.zeros((K, 4, 4))
    out_c = np.zeros((K, F, 3))
    out_R = np.zeros((K, F, 3, 3))
    out_p = np.full((K, F, 3), np.nan)
    out_n = np.full((K, F, 3), np.nan)
    out_f = np.full((K, F, 3), np.nan)
    out_in = np.zeros((K, F), dtype=bool)
    out_depth = np.full((K, F), np.nan)
    Ts_gt = np.zeros((len(times), 4, 4))
    ncon_hist = np.zeros(K, dtype=int)
    tactile = _TactileRecorder()
    tac_args = (
        tip_index,
        obj_geom,
        radii,
        out_c,
        out_in,
        out_p,
        out_n,
        out_f,
        out_depth,
        ncon_hist,
    )
    settle_pos = None

    def obj_T() -> Array:
        T = np.eye(4)
        T[:3, :3] = data.xmat[obj_body].reshape(3, 3)
        T[:3, 3] = data.xpos[obj_body]
        return T

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_settle + n_run, desc=f"physics {scene.name}", unit="step", leave=False)
    mujoco.mj_forward(model, data)
    depth0 = np.zeros(F)
    for c in data.contact[: data.ncon]:
        h1, h2 = int(c.geom1), int(c.geom2)
        i0 = tip_geom.get(h2 if h1 == obj_geom else h1)
        if i0 is not None and obj_geom in (h1, h2):
            depth0[i0] = max(depth0[i0], -float(c.dist))
    _check_start(scene, ph, fingers, np.ones(F, bool), depth0, "at t = -settle (the start)")
    for step in range(n_settle + n_run + 1):
        if step > 0:
            data.ctrl[:] = ctrl_all[step]
            if step <= n_settle:
                model.opt.gravity[:] = g_settle[step]
            mujoco.mj_step(model, data)
            qpos = data.qpos
            if not math.isfinite(qpos @ qpos):  # NaN, inf or overflow anywhere in qpos
                raise SceneError(
                    f"{ph.file}: [physics]: expected a stable simulation; the engine diverged at "
                    f"t={steps_t[step]:.3f} s (try a smaller timestep or softer solref)"
                )
            if bar is not None and step % 200 == 0:
                bar.update(200)
        # slip: the engine's constraint velocities and contact pairs of this step, recorded raw
        # (three array copies); _SlipIntegrator integrates them in bulk every few hundred steps
        if step > n_settle:
            slipper.record(data)
        if step == n_settle:
            settle_pos = data.xpos[obj_body].copy()
        for j in rec_index.get(step, ()):
            Ts_gt[j] = obj_T()
        k = tac_index.get(step)
        if k is None:
            continue
        T = obj_T()
        out_T[k] = T
        out_c[k] = data.xpos[tip_body]
        out_R[k] = data.xmat[tip_body].reshape(F, 3, 3) @ R0
        tactile.record(k, model, data)
        if k == 0 and check_contact:
            tactile.finish(*tac_args, only=0)
            _check_start(scene, ph, fingers, out_in[0], out_depth[0], "after settling")
    if bar is not None:
        bar.close()
    slip, slip_speed_max = slipper.result()
    tactile.finish(*tac_args)
    assert settle_pos is not None
    y = (out_T[:, :3, 3] - out_T[0, :3, 3]) @ g_dir  # drop along gravity [m]
    slip_mm = {f: float(1000 * slip[i]) for i, f in enumerate(fingers)}
    first_pos = plan.T_palm_object_initial[:3, 3]
    from ..geometry import rotation_error_deg

    metrics: dict[str, Any] = {
        "engine": "mujoco",
        "mujoco_version": mujoco.__version__,
        "slip_mm_max": float(max(slip_mm.values())) if slip_mm else 0.0,
        "slip_mm": slip_mm,
        "slip_speed_max_mm_s": {f: float(1000 * slip_speed_max[i]) for i, f in enumerate(fingers)},
        "sink_mm": float(1000 * y[-1]),
        "sink_mm_max": float(1000 * np.max(y)),
        "settle_sink_mm": float(1000 * ((settle_pos - first_pos) @ g_dir)),
        "contacts_mean": float(ncon_hist.mean()) if K else 0.0,
        "contacts_min": int(ncon_hist.min()) if K else 0,
        "contact_fraction": {f: float(out_in[:, i].mean()) for i, f in enumerate(fingers)},
        "penetration_mm_max": float(1000 * np.nanmax(out_depth)) if out_in.any() else None,
        "normal_force_mean_n": float(np.nanmean(np.abs(np.einsum("kfi,kfi->kf", out_f, out_n))))
        if out_in.any()
        else None,
        "object_turn_vs_plan_deg_max": float(
            np.max(
                rotation_error_deg(
                    out_T[:, :3, :3],
                    (plan.Ts_palm_object_gt[_nearest(plan.gt_t, t_tac)])[:, :3, :3],  # type: ignore[index]
                )
            )
        ),
        "friction": ph.friction,
        "cone": ph.cone,
        "impratio": ph.impratio,
        "noslip_iterations": ph.noslip_iterations,
        "solref": list(ph.solref),
        "solimp": list(ph.solimp),
        "squeeze_mm": 1000 * ph.squeeze,
        "grip_force_n": ph.kp * ph.squeeze,
        "timestep_s": dt,
        "steps": n_settle + n_run,
    }
    return PhysicsRun(
        t=t_tac,
        Ts_palm_object=out_T,
        tip_centres=out_c,
        Rs_palm_tip=out_R,
        ps_palm=out_p,
        normals_palm=out_n,
        forces_on_tip=out_f,
        in_contact=out_in,
        gt_t=times,
        Ts_gt=Ts_gt,
        metrics=metrics,
    )


class _TactileRecorder:
    """The engine's contacts at the tactile samples (module docstring, 3), recorded raw at each
    sample (contact pairs, frames, points, distances and ``mj_contactForce`` wrenches) and turned
    into per-finger measurements for all samples at once by :meth:`finish`."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, Array, Array, Array, Array, Array]] = []

    def record(self, k: int, model: Any, data: Any) -> None:
        import mujoco

        ncon = data.ncon
        if ncon == 0:
            return
        con = data.contact
        f6 = np.zeros((ncon, 6))
        for ci in range(ncon):
            mujoco.mj_contactForce(model, data, ci, f6[ci])
        self.rows.append(
            (k, con.geom.copy(), con.frame.copy(), con.pos.copy(), con.dist.copy(), f6)
        )

    def finish(
        self, tip_index: NDArray[np.int_], obj_geom: int, radii: Array, centres: Array,
        in_contact: NDArray[np.bool_], ps: Array, ns: Array, fs: Array, depth: Array,
        ncontacts: NDArray[np.int_], only: int | None = None,
    ) -> None:  # fmt: skip
        """Write every recorded sample (``only``: that one) into the (K, F) rows of the outputs
        (left as they are for a finger without a contact): per finger the summed contact force
        on the tip, the force-weighted contact point projected onto the tip sphere (``radii``,
        ``centres`` (K, F, 3)), the force-weighted outward normal of the object and the deepest
        penetration; ``ncontacts`` (K,) the number of fingers in contact."""
        rows = [r for r in self.rows if only is None or r[0] == only]
        if not rows:
            return
        K, F = in_contact.shape
        ks = np.concatenate([np.full(len(r[1]), r[0]) for r in rows])
        gg = np.concatenate([r[1] for r in rows])
        frame = np.concatenate([r[2] for r in rows]).reshape(-1, 3, 3)
        pos = np.concatenate([r[3] for r in rows])
        dist = np.concatenate([r[4] for r in rows])
        f6 = np.concatenate([r[5] for r in rows])
        fi = tip_index[gg[:, 0] + gg[:, 1] - obj_geom]
        obj_g1 = gg[:, 0] == obj_geom
        m = (fi >= 0) & (obj_g1 | (gg[:, 1] == obj_geom))  # tip-object contacts
        ks, fi, obj_g1, frame, pos, dist, f6 = (
            ks[m],
            fi[m],
            obj_g1[m],
            frame[m],
            pos[m],
            dist[m],
            f6[m],
        )
        sign = np.where(obj_g1, 1.0, -1.0)[:, None]  # the object is geom1: frame[0] points out
        f_on_tip = sign * np.einsum("nji,nj->ni", frame, f6[:, :3])  # frame^T f: on geom2 -> tip
        n_out = sign * frame[:, 0]
        w = np.maximum(f6[:, 0], 0.0)
        g = ks * F + fi  # (sample, finger) group of every contact
        KF = K * F

        def gsum(x: Array) -> Array:
            if x.ndim == 1:
                return np.asarray(np.bincount(g, x, KF), dtype=float).reshape(K, F)
            cols = [np.bincount(g, x[:, a], KF) for a in range(x.shape[1])]
            return np.asarray(np.stack(cols, 1), dtype=float).reshape(K, F, x.shape[1])

        wsum = gsum(w)
        psum = gsum(w[:, None] * pos)
        nsum = gsum(w[:, None] * n_out)
        fsum = gsum(f_on_tip)
        dmin = np.full(KF, np.inf)
        np.minimum.at(dmin, g, dist)
        dmin = dmin.reshape(K, F)
        ok = wsum > 0
        if only is not None:
            ok[np.arange(K) != only] = False
        kk, ii = np.nonzero(ok)
        c = centres[kk, ii]
        d = psum[kk, ii] / wsum[kk, ii, None] - c
        ps[kk, ii] = c + radii[ii, None] * d / np.linalg.norm(d, axis=1, keepdims=True)
        ns[kk, ii] = nsum[kk, ii] / np.linalg.norm(nsum[kk, ii], axis=1, keepdims=True)
        fs[kk, ii] = fsum[kk, ii]
        depth[kk, ii] = -dmin[kk, ii]
        in_contact[kk, ii] = True
        sel = np.unique(ks) if only is None else np.array([only])
        ncontacts[sel] = ok[sel].sum(axis=1)


class _SlipIntegrator:
    """Slip per finger (module docstring, 4) from the engine steps' raw records.

    Every step, :meth:`record` copies the step's contact pairs, their constraint-row addresses
    and the constraint velocities ``efc_vel = J qvel`` (contact frame: row 0 the normal, rows 1-2
    the two tangents with elliptic cones; pyramidal rows ``v_n + mu_k v_k``, ``v_n - mu_k v_k``,
    k = 1, 2) into preallocated buffers; every ``chunk`` steps (or when a step has more contacts
    or constraint rows than the buffers hold) one numpy pass turns them into tangential speeds at
    every tip-object contact and integrates them (``speed * dt``) per finger. Python work per
    step: three array copies, not a dozen numpy calls."""

    def __init__(
        self, tip_index: NDArray[np.int_], obj_geom: int, F: int, dt: float, *, elliptic: bool,
        chunk: int = 500,
    ) -> None:  # fmt: skip
        self.tip_index = tip_index
        self.obj_geom = obj_geom
        self.F = F
        self.dt = dt
        self.elliptic = elliptic
        self.chunk = chunk
        self.slip = np.zeros(F)
        self.speed_max = np.zeros(F)
        self._alloc(max(8, 2 * F), max(32, 8 * F))

    def _alloc(self, ncap: int, ecap: int) -> None:
        c = self.chunk
        self.ncap, self.ecap = ncap, ecap
        self.geom = np.zeros((c, ncap, 2), dtype=np.int32)
        self.adr = np.zeros((c, ncap), dtype=np.int32)
        self.mu = np.ones((c, ncap, 2))
        self.vel = np.zeros((c, ecap + 4))
        self.ncon = np.zeros(c, dtype=int)
        self.n = 0

    def record(self, data: Any) -> None:
        ncon = data.ncon
        nefc = data.nefc
        if ncon > self.ncap or nefc > self.ecap:
            self.flush()
            self._alloc(max(ncon, 2 * self.ncap), max(nefc, 2 * self.ecap))
        n = self.n
        self.ncon[n] = ncon
        if ncon:
            con = data.contact
            self.geom[n, :ncon] = con.geom
            self.adr[n, :ncon] = con.efc_address
            if not self.elliptic:
                self.mu[n, :ncon] = con.friction[:, :2]
            self.vel[n, :nefc] = data.efc_vel
        self.n = n + 1
        if self.n == self.chunk:
            self.flush()

    def flush(self) -> None:
        n = self.n
        self.n = 0
        if n == 0:
            return
        valid = np.arange(self.ncap)[None, :] < self.ncon[:n, None]  # (n, ncap)
        gg = self.geom[:n]
        fi = self.tip_index[gg[..., 0] + gg[..., 1] - self.obj_geom]
        adr = self.adr[:n]
        sel = (
            valid
            & (fi >= 0)
            & (adr >= 0)
            & ((gg[..., 0] == self.obj_geom) | (gg[..., 1] == self.obj_geom))
        )
        k, j = np.nonzero(sel)
        if len(k) == 0:
            return
        a = adr[k, j]
        v = self.vel[:n]
        if self.elliptic:
            v1 = v[k, a + 1]
            v2 = v[k, a + 2]
        else:
            mu = self.mu[k, j]
            v1 = (v[k, a] - v[k, a + 1]) / (2 * mu[:, 0])
            v2 = (v[k, a + 2] - v[k, a + 3]) / (2 * mu[:, 1])
        sp = np.sqrt(v1 * v1 + v2 * v2)
        f = fi[k, j]
        self.slip += np.bincount(f, sp * self.dt, minlength=self.F)
        np.maximum.at(self.speed_max, f, sp)

    def result(self) -> tuple[Array, Array]:
        self.flush()
        return self.slip.copy(), self.speed_max.copy()


def _cross(a: Array, b: Array) -> Array:
    """Row-wise cross product (broadcasting), without np.cross's per-call overhead."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _nearest(ts: Any, q: Array) -> NDArray[np.intp]:
    ts = np.asarray(ts, dtype=float)
    k = np.clip(np.searchsorted(ts, q), 1, len(ts) - 1)
    return np.where(np.abs(q - ts[k - 1]) <= np.abs(ts[k] - q), k - 1, k)


def _check_start(
    scene: Scene,
    ph: PhysicsSpec,
    fingers: tuple[str, ...],
    in_contact: NDArray[np.bool_],
    depth: Array,
    when: str,
) -> None:
    """Every tip touches the object (after settling), none starts deep inside it."""
    missing = [f for i, f in enumerate(fingers) if not in_contact[i]]
    if missing:
        raise SceneError(
            f"{ph.file}: [physics] standoff/squeeze: expected every fingertip of [contacts] to "
            f"touch the object {when} ({ph.settle} s); {', '.join(missing)} cannot reach "
            f"it (standoff {1000 * ph.standoff:.1f} mm, squeeze {1000 * ph.squeeze:.2f} mm)"
        )
    deep = [(f, depth[i]) for i, f in enumerate(fingers) if depth[i] > MAX_START_DEPTH]
    if deep:
        txt = ", ".join(f"{f} {1000 * d:.1f} mm" for f, d in deep)
        raise SceneError(
            f"{ph.file}: [physics] standoff/squeeze: expected the fingertips to start on the "
            f"object's surface (at most {1000 * MAX_START_DEPTH:.0f} mm deep {when}); they start "
            f"inside it: {txt}"
        )


def _measure(
    scene: Scene, noise: Any, hand: Any, run: PhysicsRun, rng: np.random.Generator
) -> list[TactileSample]:
    """Tactile samples from the engine's contacts through the sensor chain (module docstring)."""
    from scipy.spatial.transform import Rotation

    from ..tactile.sensing import SphereTip, _solve_batch

    K, F = run.in_contact.shape
    fingers = scene.fingers
    Rs = run.Rs_palm_tip.copy()
    cs = run.tip_centres.copy()
    # the contact on the tip (tip frame) and the force on the tip (tip frame)
    ps_s = np.einsum("kfji,kfj->kfi", Rs, run.ps_palm - cs)
    F_s = np.einsum("kfji,kfj->kfi", Rs, run.forces_on_tip)
    n_palm = run.normals_palm.copy()
    forces = -run.forces_on_tip.copy()  # the force the tip applies to the object
    if noise.sensor:
        for i, f in enumerate(fingers):
            ok = run.in_contact[:, i]
            if not ok.any():
                continue
            tip = SphereTip(float(hand.tips[f].radii[0]))
            Fi = F_s[ok, i]
            Mi = np.cross(ps_s[ok, i], Fi)  # Eq 18 with no local torque (condim 3)
            Fn = Fi + rng.normal(0.0, noise.force_std, Fi.shape)
            Mn = Mi + rng.normal(0.0, noise.torque_std, Mi.shape)
            s_hat, n_hat, _, _ = _solve_batch(tip, Fn, Mn)
            ps_s[ok, i] = s_hat
            # Eq 17 through the engine fingertip joints, with encoder noise on the hinges
            if noise.joint_std_deg > 0:
                dR = Rotation.from_rotvec(
                    rng.normal(0.0, math.radians(noise.joint_std_deg), (int(ok.sum()), 3))
                ).as_matrix()
                Rs[ok, i] = Rs[ok, i] @ dR
            n_palm[ok, i] = -np.einsum("kij,kj->ki", Rs[ok, i], n_hat)
            forces[ok, i] = -np.einsum("kij,kj->ki", Rs[ok, i], Fn)
    ps_palm = cs + np.einsum("kfij,kfj->kfi", Rs, ps_s)
    if noise.percent > 0:
        scale = noise.percent / 100.0
        v = rng.normal(size=(K, F, 3))
        if noise.reading == "size":
            sigma = np.full((K, F), scale * float(scene.surface.characteristic_size()))
        else:
            sigma = np.zeros((K, F))
            d = np.linalg.norm(np.diff(run.ps_palm, axis=0), axis=2)
            sigma[1:] = scale * np.nan_to_num(d)
        dv = sigma[:, :, None] * v
        ps_palm = ps_palm + dv
        ps_s = ps_s + np.einsum("kfji,kfj->kfi", Rs, dv)
    samples = []
    for k in range(K):
        idx = np.flatnonzero(run.in_contact[k])
        samples.append(
            TactileSample(
                t=float(run.t[k]),
                fingers=tuple(fingers[i] for i in idx),
                ps_palm=ps_palm[k, idx],
                ps_sensor=ps_s[k, idx],
                Rs_palm_sensor=Rs[k, idx],
                normals_palm=n_palm[k, idx],
                forces_palm=forces[k, idx],
            )
        )
    return samples


def _render_joints(
    scene: Scene, hand: Any, plan: Episode, run: PhysicsRun, t_cam: Array
) -> JointTrajectory:
    """Hand joints at the camera times (all tactile times without a camera): the plan's,
    with each contact finger re-solved (IK) so its tip centre sits where the engine put it."""
    times = t_cam if len(t_cam) else run.t
    assert plan.joints is not None
    pj = plan.joints
    q_plan = np.stack([np.interp(times, pj.t, pj.q[:, j]) for j in range(pj.q.shape[1])], 1)
    k_of = _nearest(run.t, times)
    out = q_plan.copy()
    fingers = scene.fingers
    idx = {f: np.array([hand.joint_names.index(j) for j in hand.finger_joints(f)]) for f in fingers}
    prev: dict[str, Array] = {}
    u = np.array([0.0, 0.0, 1.0])  # any unit vector: a sphere tip's centre is what is solved
    for n, k in enumerate(k_of):
        q = out[n]
        for i, f in enumerate(fingers):
            c = run.tip_centres[k, i]
            r = float(hand.tips[f].radii[0])
            q0 = q.copy()
            if f in prev:
                q0[idx[f]] = prev[f]
            try:
                q = hand.ik_finger(f, c - r * u, u, q0, tol=1e-7, null_gain=0.0, reach_tol=np.inf).q
                prev[f] = q[idx[f]].copy()
            except KinematicsError:
                pass  # keep the planned joints for this finger at this frame
        out[n] = q
    return JointTrajectory(names=pj.names, t=times, q=out)
