"""Simulate a scene: the hand holds and turns the object; ground truth and noisy measurements.

:func:`simulate` turns a :class:`workbench.scene.Scene` into an :class:`workbench.episode.Episode`:

1. Ground truth ``T_palm_object(t) = T_palm_object(0) @ T_motion(t)`` on the union of the
   tactile and camera times (the scene's ``[motion]``).
2. The hand follows the object (when the scene has a ``[hand]``): at every time each finger in
   contact is solved by inverse kinematics (:meth:`workbench.hand.Hand.ik_finger`, warm-started
   from the previous solution) so that its tip surface touches its contact with the tip normal
   opposite the object's. Fingers not in contact hold the scene's ``rest`` posture.
3. Contacts obey A2 (no slip). With ``[contacts] model = "rolling"`` (default) the tip rolls on
   the object: between two tactile samples the contact moves on the object by the displacement
   it makes on the fingertip (expressed through the prior object pose and the current fingertip
   orientation) and stays on the surface,
   ``p_object(k) = closest(p_object(k-1) + R_palm_object(k-1)^T R_palm_tip(k) (s(k) - s(k-1)))``
   where ``s`` is the contact on the tip (tip frame, Eq 17's ``p_s``). ``s(k)`` itself depends on
   where the finger ends up, so each step is a fixed point, iterated to 1e-9 m; the recorded
   contact is the rule's output for the recorded ``s(k)``, so the rule holds exactly. This is the
   discrete rolling rule of the anchored tracker (Fig. 2), so a noise-free tracker follows the
   contacts exactly. With ``model = "fixed"`` the object-frame contacts never move (the tip
   slides over them); the samples still carry the contact sensed on the tip, whose motion the
   anchored tracker takes for rolling: that is what slip looks like to it.
4. Measurements per tactile sample: the contact on the fingertip ``ps_sensor`` and the
   fingertip orientation ``Rs_palm_sensor``, and the palm-frame contact ``ps_palm`` (Eq 17).
   Noise (``[noise]``): the sensor-level chain (F/T noise -> Eq 18 contact sensing ->
   Eq 17 with joint-encoder noise) and/or contact-level noise (Eq 15, ``percent`` of the step
   size or of the object size, on the fingertip contact and so on its palm position).

Ground-truth extras in ``episode.meta`` (documented keys):

- ``"truth"``: a :class:`SimTruth` (true object/palm/sensor contacts per tactile sample, the
  fingertip poses, IK residuals);
- ``"ik_residual_max"`` [m]; ``"hand"``: the :class:`workbench.hand.Hand`; ``"camera_times"``
  (F,) [s]; ``"seed"``, ``"noise_percent"``, ``"noise_reading"``, ``"contact_model"``,
  ``"scene"`` (path), ``"camera_noise_std"``, ``"camera_blur_sigma"``, ``"camera_realcam"``
  (a :class:`workbench.render.realcam.RealCameraModel` or None).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .episode import Episode, JointTrajectory, TactileSample
from .errors import KinematicsError

if TYPE_CHECKING:
    from .hand import Hand
    from .scene import Scene
    from .tactile.surfaces import Surface

Array = NDArray[np.float64]

__all__ = ["SimTruth", "simulate"]

ROLL_TOL = 1e-9  # [m] fixed-point tolerance of the rolling step
IK_TOL = 1e-10  # [m] tip-centre tolerance of the simulation's IK
ROLL_MAX_ITER = 60


@dataclass(frozen=True)
class SimTruth:
    """What really happened at each tactile sample (K samples, F fingers in ``fingers`` order).

    ``t`` (K,) [s]; ``ps_object`` (K, F, 3) and ``normals_object`` (K, F, 3): contacts on the
    object, object frame [m]; ``ps_palm`` (K, F, 3): the same points in the palm frame;
    ``ps_sensor`` (K, F, 3): the contacts on the fingertips, tip frames (None without a hand);
    ``Ts_palm_fingertip`` (K, F, 4, 4) (None without a hand); ``ik_residual`` (K, F) [m].
    """

    t: Array
    fingers: tuple[str, ...]
    ps_object: Array
    normals_object: Array
    ps_palm: Array
    ps_sensor: Array | None
    Ts_palm_fingertip: Array | None
    ik_residual: Array


def _merge_times(a: Array, b: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Sorted union of two time grids (equal within 1e-9 s merged) and a mask of ``a``'s."""
    allt = np.concatenate([a, b])
    tag = np.concatenate([np.ones(len(a), bool), np.zeros(len(b), bool)])
    order = np.argsort(allt, kind="stable")
    allt, tag = allt[order], tag[order]
    keep_t: list[float] = []
    keep_tag: list[bool] = []
    for t, g in zip(allt, tag, strict=True):
        if keep_t and abs(t - keep_t[-1]) < 1e-9:
            keep_tag[-1] = keep_tag[-1] or bool(g)
            if g:
                keep_t[-1] = float(t)
            continue
        keep_t.append(float(t))
        keep_tag.append(bool(g))
    return np.array(keep_t), np.array(keep_tag, dtype=bool)


class _FingerState:
    __slots__ = ("c", "n", "s", "R_obj", "R_tip", "c_prev")

    def __init__(self, c: Array, n: Array) -> None:
        self.c = c
        self.n = n
        self.s: Array | None = None
        self.R_obj: Array | None = None
        self.R_tip: Array | None = None
        self.c_prev: Array | None = None


def _solve_ik(
    hand: Hand,
    finger: str,
    p: Array,
    n: Array,
    q: Array,
    t: float,
    seeds: list[Array],
    null_gain: float = 0.05,
) -> Any:
    try:
        return hand.ik_finger(finger, p, n, q, t=t, tol=IK_TOL, null_gain=null_gain)
    except KinematicsError as first:
        for s in seeds:
            q0 = q.copy()
            idx = [hand.joint_names.index(j) for j in hand.finger_joints(finger)]
            q0[idx] = s[idx]
            try:
                return hand.ik_finger(finger, p, n, q0, t=t, tol=IK_TOL)
            except KinematicsError:
                continue
        raise first


def _step_finger(
    hand: Hand,
    surface: Surface,
    finger: str,
    st: _FingerState,
    T: Array,
    q: Array,
    t: float,
    rolling: bool,
    seeds: list[Array],
) -> tuple[Array, Array, Any, int]:
    """Solve one finger at object pose T: returns (c, n, ik result, fixed-point iterations)."""
    R, d = T[:3, :3], T[:3, 3]
    if not rolling or st.s is None:
        ik = _solve_ik(hand, finger, R @ st.c + d, R @ st.n, q, t, seeds)
        return st.c, st.n, ik, 1
    assert st.R_obj is not None and st.R_tip is not None
    base = st.c
    # extrapolate the contact's rolling from the last step for a close first guess
    c = base if st.c_prev is None else base + (base - st.c_prev)
    c, n = surface.closest_points(c[None])
    c, n = c[0], n[0]
    RoT = st.R_obj.T
    it = 0
    ik = None
    hist_x: list[Array] = []
    hist_g: list[Array] = []
    for it in range(1, ROLL_MAX_ITER + 1):  # noqa: B007
        # The null-space posture pull acts once per step; the fixed-point iterations then only
        # correct the position (min-norm), so the map c -> g(c) is a plain contraction.
        if ik is None:
            ik = _solve_ik(hand, finger, R @ c + d, R @ n, q, t, seeds)
        else:
            ik = _solve_ik(hand, finger, R @ c + d, R @ n, ik.q, t, seeds, null_gain=0.0)
        guess = base + RoT @ (ik.T_palm_fingertip[:3, :3] @ (ik.p_sensor - st.s))
        cg, ng = surface.closest_points(guess[None])
        cg, ng = cg[0], ng[0]
        step = float(np.linalg.norm(cg - c))
        if step < ROLL_TOL:
            return cg, ng, ik, it
        # Anderson acceleration (memory 2) of the fixed point c = g(c).
        hist_x.append(c)
        hist_g.append(cg)
        if len(hist_x) >= 2:
            F = np.array([g - x for g, x in zip(hist_g[-3:], hist_x[-3:], strict=True)])
            dF = np.diff(F, axis=0)
            G = np.array(hist_g[-3:])
            dG = np.diff(G, axis=0)
            gamma, *_ = np.linalg.lstsq(dF.T, F[-1], rcond=None)
            nxt = cg - gamma @ dG
            c2, n2 = surface.closest_points(nxt[None])
            c, n = c2[0], n2[0]
        else:
            c, n = cg, ng
    raise KinematicsError(
        f"finger {finger!r}: the rolling contact did not settle at t={t:.3f} s "
        f"(last step {step * 1000:.2g} mm after {it} iterations)"
    )


def simulate(
    scene: Scene,
    *,
    noise_percent: float | None = None,
    seed: int | None = None,
    progress: bool = False,
    on_start: Callable[[Episode], None] | None = None,
    on_step: Callable[[int, Array], None] | None = None,
) -> Episode:
    """Simulate ``scene`` (see the module docstring) and return the Episode.

    ``on_start(episode)`` is called once before the first step with what is known before
    simulating (the ground-truth timeline ``gt_t``/``Ts_palm_object_gt``, camera, markers,
    ``meta`` with the hand and ``camera_times``; no tactile samples, no joints), and
    ``on_step(k, q)`` after step ``k`` of ``gt_t`` with the hand's joint vector then (hand
    scenes only): :mod:`workbench.render.ahead` renders the frames while the steps run.

    ``noise_percent`` overrides the scene's contact-level noise [%]; ``seed`` its random seed
    (``[motion] seed``), which draws the noise (and a ``"random"`` trajectory).
    Raises :class:`KinematicsError` (naming the finger and the time) when a contact is out of
    the hand's reach. A scene with ``engine = "mujoco"`` is simulated by
    :func:`workbench.physics.simulate_physics` instead (the engine decides the object's motion).
    """
    from dataclasses import replace

    if scene.engine == "mujoco":  # the one place scenes are dispatched on their engine
        from .physics import simulate_physics

        return simulate_physics(scene, noise_percent=noise_percent, seed=seed, progress=progress)
    motion = scene.motion
    if seed is not None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        motion = replace(motion, seed=int(seed))
    noise = scene.noise
    if noise_percent is not None:
        if not (isinstance(noise_percent, int | float) and 0 <= noise_percent <= 100):
            raise ValueError(f"noise_percent must be in [0, 100], got {noise_percent!r}")
        noise = replace(noise, percent=float(noise_percent))
    t_tac = motion.tactile_times()
    t_cam = motion.camera_times() if scene.camera is not None else np.zeros(0)
    times, is_tac = _merge_times(t_tac, t_cam)
    Ts = scene.T_palm_object @ motion.relative_poses(times)
    fingers = scene.fingers
    F = len(fingers)
    surface = scene.surface
    rng = np.random.default_rng(motion.seed)

    hand = scene.hand.load() if scene.hand is not None else None
    K = int(is_tac.sum())
    ps_obj = np.zeros((K, F, 3))
    ns_obj = np.zeros((K, F, 3))
    ps_palm = np.zeros((K, F, 3))
    ps_sensor = np.zeros((K, F, 3)) if hand is not None else None
    Ts_tip = np.zeros((K, F, 4, 4)) if hand is not None else None
    residual = np.zeros((K, F))
    joints_q = None
    if hand is None:
        for i, f in enumerate(fingers):
            spec = scene.contacts[f]
            ps_obj[:, i] = spec.p_object
            ns_obj[:, i] = spec.n_object
        Tt = Ts[is_tac]
        ps_palm = np.einsum("kij,fj->kfi", Tt[:, :3, :3], ps_obj[0]) + Tt[:, None, :3, 3]
    else:
        assert scene.hand is not None and ps_sensor is not None and Ts_tip is not None
        q = hand.preferred.copy()
        q = hand.full_q(q)
        for j, v in scene.hand.rest.items():
            q[hand.joint_names.index(j)] = v
        seed_rng = np.random.default_rng(12345)
        seeds = [hand.preferred.copy()] + [
            seed_rng.uniform(hand.lower, hand.upper) for _ in range(8)
        ]
        states = {
            f: _FingerState(scene.contacts[f].p_object, scene.contacts[f].n_object) for f in fingers
        }
        joints_q = np.zeros((len(times), len(hand.joint_names)))
        rolling = scene.contact_model == "rolling"
        if on_start is not None:
            on_start(
                Episode(
                    name=scene.name,
                    surface=surface,
                    T_palm_object_initial=Ts[0],
                    tactile=(),
                    gt_t=times,
                    Ts_palm_object_gt=Ts,
                    camera=scene.camera,
                    marker=scene.marker,
                    markers=scene.markers,
                    hand_urdf=scene.hand.urdf,
                    manipulation_axis_object=scene.manipulation_axis_object,
                    meta={"hand": hand, **_frame_meta(scene, motion.seed, t_cam)},
                )
            )
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(times), desc=f"simulate {scene.name}", unit="step")
        k_tac = -1
        for k, t in enumerate(times):
            T = Ts[k]
            tactile = bool(is_tac[k])
            if tactile:
                k_tac += 1
            for i, f in enumerate(fingers):
                st = states[f]
                try:
                    c, n, ik, _ = _step_finger(hand, surface, f, st, T, q, float(t), rolling, seeds)
                except KinematicsError as e:
                    where = f" in scene {scene.path}" if scene.path else ""
                    raise KinematicsError(f"{e}{where}") from None
                q = ik.q
                if tactile:
                    ps_obj[k_tac, i] = c
                    ns_obj[k_tac, i] = n
                    ps_palm[k_tac, i] = T[:3, :3] @ c + T[:3, 3]
                    ps_sensor[k_tac, i] = ik.p_sensor
                    Ts_tip[k_tac, i] = ik.T_palm_fingertip
                    residual[k_tac, i] = ik.residual
                    st.c_prev = st.c if st.s is not None else None
                    st.c, st.n = c, n
                    st.s = ik.p_sensor.copy()
                    st.R_obj = T[:3, :3].copy()
                    st.R_tip = ik.T_palm_fingertip[:3, :3].copy()
            joints_q[k] = q
            if on_step is not None:
                on_step(k, q)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()

    t_k = times[is_tac]
    truth = SimTruth(
        t=t_k,
        fingers=fingers,
        ps_object=ps_obj,
        normals_object=ns_obj,
        ps_palm=ps_palm,
        ps_sensor=ps_sensor,
        Ts_palm_fingertip=Ts_tip,
        ik_residual=residual,
    )
    samples = _measure(
        scene, noise, truth, hand, rng, joints_q[is_tac] if joints_q is not None else None
    )
    meta: dict[str, Any] = {
        "truth": truth,
        "ik_residual_max": float(residual.max()) if residual.size else 0.0,
        **_frame_meta(scene, motion.seed, t_cam),
        "noise_percent": float(noise.percent),
        "noise_reading": noise.reading,
        "sensor_noise": bool(noise.sensor),
        "contact_model": scene.contact_model,
        "scene": str(scene.path) if scene.path is not None else None,
    }
    joints = None
    if hand is not None:
        meta["hand"] = hand
        assert joints_q is not None
        joints = JointTrajectory(names=hand.joint_names, t=times, q=joints_q)
    return Episode(
        name=scene.name,
        surface=surface,
        T_palm_object_initial=Ts[0],
        tactile=tuple(samples),
        gt_t=times,
        Ts_palm_object_gt=Ts,
        camera=scene.camera,
        marker=scene.marker,
        markers=scene.markers,
        frames=None,
        joints=joints,
        hand_urdf=scene.hand.urdf if scene.hand is not None else None,
        manipulation_axis_object=scene.manipulation_axis_object,
        meta=meta,
    )


def _frame_meta(scene: Scene, seed: int, t_cam: Array) -> dict[str, Any]:
    """The Episode.meta keys the camera frames are rendered from."""
    return {
        "camera_times": t_cam,
        "seed": int(seed),
        "camera_noise_std": scene.camera_noise_std,
        "camera_blur_sigma": scene.camera_blur_sigma,
        "camera_realcam": scene.camera_realcam,
    }


def _measure(
    scene: Scene,
    noise: Any,
    truth: SimTruth,
    hand: Hand | None,
    rng: np.random.Generator,
    q_tac: Array | None,
) -> list[TactileSample]:
    """Noisy tactile samples from the truth (see :class:`workbench.scene.NoiseSpec`)."""
    K, F = truth.ps_palm.shape[:2]
    ps_palm = truth.ps_palm.copy()
    ps_sensor = None if truth.ps_sensor is None else truth.ps_sensor.copy()
    Rs = None if truth.Ts_palm_fingertip is None else truth.Ts_palm_fingertip[:, :, :3, :3].copy()
    normals = np.einsum(
        "kij,kfj->kfi",
        scene.T_palm_object[None, :3, :3] @ scene.motion.relative_poses(truth.t)[:, :3, :3],
        truth.normals_object,
    )
    forces = None
    if noise.sensor and hand is not None:
        assert ps_sensor is not None and Rs is not None and q_tac is not None
        from .tactile.sensing import EllipsoidTip, SphereTip, _solve_batch, synthesize_wrench

        qn = q_tac + rng.normal(0.0, math.radians(noise.joint_std_deg), q_tac.shape)
        forces = np.zeros((K, F, 3))
        tdirs = rng.normal(size=(F, 3))
        for i, f in enumerate(truth.fingers):
            tipsurf = hand.tips[f]
            tip = (
                SphereTip(float(tipsurf.radii[0]))
                if tipsurf.shape == "sphere"
                else EllipsoidTip(tuple(float(r) for r in tipsurf.radii))  # type: ignore[arg-type]
            )
            Fs = np.zeros((K, 3))
            Ms = np.zeros((K, 3))
            for k in range(K):
                n = normals[k, i]
                tang = tdirs[i] - (tdirs[i] @ n) * n
                tang /= max(np.linalg.norm(tang), 1e-12)
                F_palm = noise.grip_force * (n + noise.tangential_ratio * tang)
                F_tip = Rs[k, i].T @ F_palm
                Fs[k], Ms[k] = synthesize_wrench(
                    tip, ps_sensor[k, i], F_tip, noise.local_torque, tol=1e-7
                )
            Fs_n = Fs + rng.normal(0.0, noise.force_std, Fs.shape)
            Ms_n = Ms + rng.normal(0.0, noise.torque_std, Ms.shape)
            s_hat, n_hat, _, _ = _solve_batch(tip, Fs_n, Ms_n)
            ps_sensor[:, i] = s_hat
            for k in range(K):
                T_hat = hand.fk_finger(f, qn[k])
                Rs[k, i] = T_hat[:3, :3]
                ps_palm[k, i] = T_hat[:3, :3] @ s_hat[k] + T_hat[:3, 3]
                normals[k, i] = -(T_hat[:3, :3] @ n_hat[k])
                forces[k, i] = -(T_hat[:3, :3] @ Fs_n[k])
    if noise.percent > 0:
        scale = noise.percent / 100.0
        v = rng.normal(size=(K, F, 3))
        if noise.reading == "size":
            sigma = np.full((K, F), scale * float(scene.surface.characteristic_size()))
        else:
            step = np.zeros((K, F))
            step[1:] = np.linalg.norm(np.diff(truth.ps_palm, axis=0), axis=2)
            sigma = scale * step
        dv = sigma[:, :, None] * v
        ps_palm = ps_palm + dv
        if ps_sensor is not None and Rs is not None:
            ps_sensor = ps_sensor + np.einsum("kfji,kfj->kfi", Rs, dv)
    samples = []
    for k in range(K):
        samples.append(
            TactileSample(
                t=float(truth.t[k]),
                fingers=truth.fingers,
                ps_palm=ps_palm[k],
                ps_sensor=None if ps_sensor is None else ps_sensor[k],
                normals_palm=normals[k],
                forces_palm=None if forces is None else forces[k],
                Rs_palm_sensor=None if Rs is None else Rs[k],
            )
        )
    return samples
