"""A kinematic hand from a URDF: forward kinematics per finger (Eq 17), inverse kinematics that puts
each fingertip surface on its contact, and link geometry for the renderer and the viewer.

Frames: the URDF's root link is the palm frame. ``T_palm_fingertip`` is the pose of a finger's tip
link, whose origin is the centre of the tip surface (a sphere or an ellipsoid, :class:`TipSurface`).
A contact measured on the tip in that frame, ``p_sensor`` (what the Eq 18 contact sensing returns),
maps to the palm frame by Eq 17: ``p_palm = T_palm_fingertip @ p_sensor``.

The URDF is parsed once with ``yourdfpy``; forward kinematics and Jacobians are then computed here
(on Python floats along each finger's chain: yourdfpy's scene graph, and numpy on 3x3 arrays, cost
too much per call in the simulation loop), and a test checks them against ``yourdfpy``'s own
``get_transform``.

Inverse kinematics (:meth:`Hand.ik_finger`) solves, for one finger, the tip-centre position that
makes the tip surface touch a target point ``p`` with the tip's outward normal opposite to the
object's outward normal ``n`` at ``p``. For a sphere tip of radius r that centre is ``p + r n``;
for an ellipsoid it depends on the tip orientation and is re-evaluated at every iteration. It
minimizes ``||c(q) - c*||^2`` by damped least squares (Levenberg-Marquardt steps
``dq = J^T (J J^T + lambda^2 I)^-1 e``) over the finger's free joints with an active set for the
joint limits, optional joint couplings (``follower = ratio * leader``, e.g. the coupled distal
joints J0 = J1 of the real hand) and a small null-space pull towards a preferred posture for
redundant fingers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import KinematicsError

if TYPE_CHECKING:
    import trimesh

Array = NDArray[np.float64]

__all__ = ["FingerIK", "Hand", "TipSurface"]


@dataclass(frozen=True)
class TipSurface:
    """A convex fingertip surface centred at the tip-link origin, in the tip-link frame.

    ``shape`` is ``"sphere"`` (``radii`` all equal) or ``"ellipsoid"`` (semi-axes ``radii`` (3,) [m]
    along the tip frame's x, y, z).
    """

    shape: Literal["sphere", "ellipsoid"]
    radii: Array

    def __post_init__(self) -> None:
        r = np.asarray(self.radii, dtype=float).ravel()
        if r.size == 1:
            r = np.repeat(r, 3)
        if r.shape != (3,) or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"tip radii must be 1 or 3 positive lengths [m], got {self.radii!r}")
        if self.shape not in ("sphere", "ellipsoid"):
            raise ValueError(f"tip shape must be 'sphere' or 'ellipsoid', got {self.shape!r}")
        if self.shape == "sphere" and not np.allclose(r, r[0]):
            raise ValueError(f"a sphere tip has one radius, got {r.tolist()}")
        object.__setattr__(self, "radii", r)

    @classmethod
    def sphere(cls, radius: float) -> TipSurface:
        return cls("sphere", np.array([radius, radius, radius], dtype=float))

    @property
    def radius(self) -> float:
        """The sphere radius, or the largest semi-axis of an ellipsoid [m]."""
        return float(np.max(self.radii))

    def point_with_normal(self, ms_tip: ArrayLike) -> Array:
        """Points (N, 3) on the tip surface whose outward unit normals are ``ms_tip`` (N, 3).

        For the ellipsoid ``sum (x_i / a_i)^2 = 1`` the point with outward normal m is
        ``A^2 m / sqrt(m^T A^2 m)``, ``A = diag(a)`` (a sphere: ``r m``).
        """
        m = np.asarray(ms_tip, dtype=float)
        a2 = self.radii**2
        return m * a2 / np.sqrt(np.sum(m * m * a2, axis=-1, keepdims=True))

    def normals_at(self, ps_tip: ArrayLike) -> Array:
        """Outward unit normals (N, 3) at points ``ps_tip`` (N, 3) on the tip surface."""
        p = np.asarray(ps_tip, dtype=float)
        g = p / self.radii**2
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    def to_trimesh(self, *, subdivisions: int = 3) -> trimesh.Trimesh:
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        m.apply_scale(self.radii)
        return m


@dataclass(frozen=True)
class FingerIK:
    """The result of :meth:`Hand.ik_finger`.

    ``q`` (J,) is the whole hand's joint vector with this finger's joints solved; ``residual``
    [m] the final distance between the tip-surface centre and where it must be (equivalently
    between the tip surface and the contact); ``p_sensor`` (3,) the contact on the tip in the tip
    frame (the tip-surface point whose outward normal is opposite the object's normal: exactly on
    the tip, within ``residual`` of the target); ``T_palm_fingertip`` (4, 4) the tip pose.
    """

    finger: str
    q: Array
    residual: float
    iterations: int
    p_sensor: Array
    T_palm_fingertip: Array


@dataclass(frozen=True)
class _Joint:
    name: str
    kind: str  # "revolute" | "continuous" | "prismatic" | "fixed"
    parent: str
    child: str
    origin: Array  # (4, 4) T_parent_jointframe
    axis: Array  # (3,)
    lower: float
    upper: float
    mimic: tuple[str, float, float] | None  # (joint, multiplier, offset)


@dataclass(frozen=True)
class _Visual:
    kind: str  # "box" | "cylinder" | "sphere" | "mesh"
    T_link_visual: Array
    params: dict[str, Any]
    rgba: tuple[float, ...] | None


def _axis_R(axis: Array, angle: float) -> Array:
    """Rodrigues rotation for a unit axis (fast scalar form)."""
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    if y == 0.0 and z == 0.0:
        s = s if x > 0 else -s
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if x == 0.0 and z == 0.0:
        s = s if y > 0 else -s
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    if x == 0.0 and y == 0.0:
        s = s if z > 0 else -s
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


@dataclass
class _Chain:
    """Joints from the palm to one fingertip, precomputed for fast FK and Jacobians."""

    finger: str
    tip_link: str
    joints: list[_Joint]  # in order palm -> tip
    # for each joint in the chain: index in the hand's joint vector (None for fixed joints)
    q_index: list[int | None]
    free: list[int] = field(default_factory=list)  # IK variables (indices into the joint vector)
    # per joint, as Python floats for :func:`_fk_jac_floats`: (index or -1, prismatic,
    # origin rotation row-major 9-tuple or None when identity, origin translation, axis)
    consts: list[
        tuple[int, bool, tuple[float, ...] | None, tuple[float, ...], tuple[float, ...]]
    ] = field(default_factory=list)


def _chain_consts(
    joints: list[_Joint], q_index: list[int | None]
) -> list[tuple[int, bool, tuple[float, ...] | None, tuple[float, ...], tuple[float, ...]]]:
    out = []
    for j, i in zip(joints, q_index, strict=True):
        Ro = j.origin[:3, :3]
        rot = None if np.array_equal(Ro, np.eye(3)) else tuple(float(x) for x in Ro.ravel())
        out.append(
            (
                -1 if i is None else int(i),
                j.kind == "prismatic",
                rot,
                tuple(float(x) for x in j.origin[:3, 3]),
                tuple(float(x) for x in j.axis),
            )
        )
    return out


def _mat3(A: list[float], B: tuple[float, ...] | list[float]) -> list[float]:
    """Row-major 3x3 product on Python floats."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return [
        a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
        a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
        a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8,
    ]  # fmt: skip


def _fk_jac_floats(
    consts: list[tuple[int, bool, tuple[float, ...] | None, tuple[float, ...], tuple[float, ...]]],
    q: Array,
    n_joints: int,
) -> tuple[Array, Array]:
    """Tip pose (4, 4) and position Jacobian (3, n_joints) of a chain, on Python floats (the
    per-call cost of numpy on 3x3 arrays dominates otherwise). Same result as
    :meth:`Hand._fk_jac` (a test compares them)."""
    R, (px, py, pz), cols = _fk_jac_lists(consts, q.tolist())
    J = np.zeros((3, n_joints))
    for i, (jx, jy, jz) in cols.items():
        J[0, i], J[1, i], J[2, i] = jx, jy, jz
    T = np.array(
        [[R[0], R[1], R[2], px], [R[3], R[4], R[5], py], [R[6], R[7], R[8], pz], [0, 0, 0, 1.0]]
    )
    return T, J


def _fk_jac_lists(
    consts: list[tuple[int, bool, tuple[float, ...] | None, tuple[float, ...], tuple[float, ...]]],
    q: list[float],
) -> tuple[list[float], tuple[float, float, float], dict[int, tuple[float, float, float]]]:
    """:func:`_fk_jac_floats` without numpy: the tip's rotation (row-major 9 floats), its
    position and the Jacobian's column of every joint of the chain ``{joint index: (x, y, z)}``."""
    R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    px = py = pz = 0.0
    cols: list[tuple[int, bool, float, float, float, float, float, float]] = []
    for i, prism, Ro, po, ax in consts:
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
        ox, oy, oz = po
        px += r0 * ox + r1 * oy + r2 * oz
        py += r3 * ox + r4 * oy + r5 * oz
        pz += r6 * ox + r7 * oy + r8 * oz
        if Ro is not None:
            R = _mat3(R, Ro)
        if i < 0:
            continue
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = R
        x, y, z = ax
        aw = (r0 * x + r1 * y + r2 * z, r3 * x + r4 * y + r5 * z, r6 * x + r7 * y + r8 * z)
        cols.append((i, prism, aw[0], aw[1], aw[2], px, py, pz))
        qi = q[i]
        if prism:
            px += aw[0] * qi
            py += aw[1] * qi
            pz += aw[2] * qi
            continue
        c, s_ = math.cos(qi), math.sin(qi)
        C = 1.0 - c
        Rq = (
            c + x * x * C, x * y * C - z * s_, x * z * C + y * s_,
            y * x * C + z * s_, c + y * y * C, y * z * C - x * s_,
            z * x * C - y * s_, z * y * C + x * s_, c + z * z * C,
        )  # fmt: skip
        R = _mat3(R, Rq)
    J: dict[int, tuple[float, float, float]] = {}
    for i, prism, ax_, ay, az, ox, oy, oz in cols:
        if prism:
            J[i] = (ax_, ay, az)
        else:
            dx, dy, dz = px - ox, py - oy, pz - oz
            J[i] = (ay * dz - az * dy, az * dx - ax_ * dz, ax_ * dy - ay * dx)
    return R, (px, py, pz), J


class Hand:
    """A kinematic hand from a URDF, with named fingers ending in tip links.

    ``fingertips`` maps a finger name to its tip link; ``tips`` maps a finger to its
    :class:`TipSurface`; ``couplings`` maps a follower joint to ``(leader, ratio)`` so that
    ``q[follower] = ratio * q[leader]`` (used by :meth:`ik_finger` and enforced by
    :meth:`full_q`); ``preferred`` is a joint posture (name -> rad) that redundant fingers are
    pulled towards in IK's null space (default: the middle of each joint's range).

    Build it with :meth:`from_urdf`.
    """

    def __init__(
        self,
        *,
        name: str,
        root: str,
        joints: Sequence[_Joint],
        visuals: Mapping[str, Sequence[_Visual]],
        fingertips: Mapping[str, str],
        tips: Mapping[str, TipSurface],
        couplings: Mapping[str, tuple[str, float]] | None = None,
        preferred: Mapping[str, float] | None = None,
        source: Path | None = None,
    ) -> None:
        self.name = name
        self.root = root
        self.source = source
        self._joints = list(joints)
        self._visuals = {k: list(v) for k, v in visuals.items()}
        self.joint_names: tuple[str, ...] = tuple(
            j.name for j in self._joints if j.kind != "fixed" and j.mimic is None
        )
        self._jidx = {n: i for i, n in enumerate(self.joint_names)}
        self.lower = np.array(
            [j.lower for j in self._joints if j.kind != "fixed" and j.mimic is None], dtype=float
        )
        self.upper = np.array(
            [j.upper for j in self._joints if j.kind != "fixed" and j.mimic is None], dtype=float
        )
        self.link_names: tuple[str, ...] = tuple([root] + [j.child for j in self._joints])
        self._by_child = {j.child: j for j in self._joints}
        self.fingers: tuple[str, ...] = tuple(fingertips)
        self.fingertips = dict(fingertips)
        for f, link in self.fingertips.items():
            if link not in self.link_names:
                raise KinematicsError(
                    f"fingertip link {link!r} of finger {f!r} is not a link of hand {name!r} "
                    f"(links: {', '.join(self.link_names)})"
                )
        missing = [f for f in self.fingers if f not in tips]
        if missing:
            raise KinematicsError(f"no tip surface for finger(s) {missing} of hand {name!r}")
        self.tips = {f: tips[f] for f in self.fingers}
        self.couplings: dict[str, tuple[str, float]] = {}
        for follower, (leader, ratio) in (couplings or {}).items():
            for jn in (follower, leader):
                if jn not in self._jidx:
                    raise KinematicsError(
                        f"coupling {follower} = {ratio} * {leader}: {jn!r} is not an actuated "
                        f"joint of hand {name!r}"
                    )
            if leader in (couplings or {}):
                raise KinematicsError(f"coupling leader {leader!r} is itself a follower")
            self.couplings[follower] = (leader, float(ratio))
        self.preferred = 0.5 * (self.lower + self.upper)
        for jn, v in (preferred or {}).items():
            if jn not in self._jidx:
                raise KinematicsError(f"preferred posture names unknown joint {jn!r}")
            self.preferred[self._jidx[jn]] = float(v)
        self._chains = {f: self._make_chain(f, link) for f, link in self.fingertips.items()}

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(
        cls,
        path: str | Path,
        *,
        fingertips: Mapping[str, str] | None = None,
        tips: Mapping[str, TipSurface] | None = None,
        couplings: Mapping[str, tuple[str, float]] | None = None,
        preferred: Mapping[str, float] | None = None,
    ) -> Hand:
        """Load a hand from a URDF file.

        ``fingertips`` default: every leaf link whose name ends in ``tip`` (finger = the name
        without ``tip``). ``tips`` default: for each fingertip link, a sphere of the radius of a
        sphere geometry at its origin (raises :class:`KinematicsError` when there is none).
        Raises FileNotFoundError for a missing file, KinematicsError for a URDF that cannot be used.
        """
        import yourdfpy

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"hand URDF not found: {path}")
        try:
            urdf = yourdfpy.URDF.load(
                str(path), build_scene_graph=False, load_meshes=False, load_collision_meshes=False
            )
        except Exception as e:  # yourdfpy raises many kinds on malformed XML
            raise KinematicsError(f"cannot parse hand URDF {path}: {e}") from e
        robot = urdf.robot
        materials = {
            m.name: tuple(m.color.rgba) for m in robot.materials if m.color is not None and m.name
        }
        joints: list[_Joint] = []
        for j in robot.joints:
            kind = j.type
            if kind not in ("revolute", "continuous", "prismatic", "fixed"):
                raise KinematicsError(f"{path}: joint {j.name!r} has unsupported type {kind!r}")
            axis = np.array([1.0, 0, 0]) if j.axis is None else np.asarray(j.axis, dtype=float)
            if kind != "fixed":
                na = np.linalg.norm(axis)
                if not na > 0:
                    raise KinematicsError(f"{path}: joint {j.name!r} has a zero axis")
                axis = axis / na
            lo, hi = -math.pi, math.pi
            if kind in ("revolute", "prismatic"):
                if j.limit is None or j.limit.lower is None or j.limit.upper is None:
                    raise KinematicsError(f"{path}: joint {j.name!r} has no <limit lower upper>")
                lo, hi = float(j.limit.lower), float(j.limit.upper)
                if not lo <= hi:
                    raise KinematicsError(f"{path}: joint {j.name!r} has lower {lo} > upper {hi}")
            mimic = None
            if j.mimic is not None:
                mimic = (
                    j.mimic.joint,
                    float(1.0 if j.mimic.multiplier is None else j.mimic.multiplier),
                    float(0.0 if j.mimic.offset is None else j.mimic.offset),
                )
            origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
            joints.append(_Joint(j.name, kind, j.parent, j.child, origin, axis, lo, hi, mimic))
        roots = [lk.name for lk in robot.links if lk.name not in {j.child for j in joints}]
        if len(roots) != 1:
            raise KinematicsError(f"{path}: expected one root link, found {roots}")
        root = roots[0]
        # Order joints parent-before-child (URDF files may list them in any order).
        ordered: list[_Joint] = []
        known = {root}
        pending = list(joints)
        while pending:
            progressed = False
            for j in list(pending):
                if j.parent in known:
                    ordered.append(j)
                    known.add(j.child)
                    pending.remove(j)
                    progressed = True
            if not progressed:
                raise KinematicsError(f"{path}: joints {[j.name for j in pending]} are not a tree")
        visuals: dict[str, list[_Visual]] = {}
        for link in robot.links:
            vs: list[_Visual] = []
            for v in link.visuals:
                g = v.geometry
                T = np.eye(4) if v.origin is None else np.asarray(v.origin, dtype=float)
                rgba = None
                if v.material is not None:
                    if v.material.color is not None:
                        rgba = tuple(float(c) for c in v.material.color.rgba)
                    elif v.material.name in materials:
                        rgba = tuple(float(c) for c in materials[v.material.name])
                if g.box is not None:
                    vs.append(_Visual("box", T, {"extents": np.asarray(g.box.size, float)}, rgba))
                elif g.cylinder is not None:
                    vs.append(
                        _Visual(
                            "cylinder",
                            T,
                            {
                                "radius": float(g.cylinder.radius),
                                "height": float(g.cylinder.length),
                            },
                            rgba,
                        )
                    )
                elif g.sphere is not None:
                    vs.append(_Visual("sphere", T, {"radius": float(g.sphere.radius)}, rgba))
                elif g.mesh is not None:
                    fn = str(g.mesh.filename)
                    if fn.startswith("package://"):
                        fn = fn[len("package://") :]
                    mesh_path = (path.parent / fn).resolve()
                    scale = 1.0 if g.mesh.scale is None else g.mesh.scale
                    vs.append(_Visual("mesh", T, {"path": mesh_path, "scale": scale}, rgba))
            visuals[link.name] = vs
        children = {j.parent for j in ordered}
        if fingertips is None:
            fingertips = {
                j.child[: -len("tip")]: j.child
                for j in ordered
                if j.child.endswith("tip") and j.child not in children and len(j.child) > 3
            }
            if not fingertips:
                raise KinematicsError(
                    f"{path}: no leaf link named '<finger>tip'; pass fingertips={{finger: link}}"
                )
        if tips is None:
            tips = {}
            for f, link in fingertips.items():
                spheres = [
                    v
                    for v in visuals.get(link, [])
                    if v.kind == "sphere" and np.allclose(v.T_link_visual[:3, 3], 0)
                ]
                if not spheres:
                    raise KinematicsError(
                        f"{path}: fingertip link {link!r} of finger {f!r} has no sphere at its "
                        f"origin; pass tips={{finger: TipSurface}}"
                    )
                tips[f] = TipSurface.sphere(spheres[0].params["radius"])
        return cls(
            name=robot.name,
            root=root,
            joints=ordered,
            visuals=visuals,
            fingertips=fingertips,
            tips=tips,
            couplings=couplings,
            preferred=preferred,
            source=path,
        )

    def _make_chain(self, finger: str, tip_link: str) -> _Chain:
        path: list[_Joint] = []
        link = tip_link
        while link != self.root:
            j = self._by_child[link]
            path.append(j)
            link = j.parent
        path.reverse()
        q_index: list[int | None] = []
        for j in path:
            if j.kind == "fixed":
                q_index.append(None)
            elif j.mimic is not None:
                raise KinematicsError(
                    f"finger {finger!r}: mimic joint {j.name!r} in a finger chain is not "
                    "supported; use couplings= instead"
                )
            else:
                q_index.append(self._jidx[j.name])
        free: list[int] = []
        for i in q_index:
            if i is None:
                continue
            name = self.joint_names[i]
            if name in self.couplings:
                leader = self._jidx[self.couplings[name][0]]
                if leader not in [k for k in q_index if k is not None]:
                    raise KinematicsError(
                        f"finger {finger!r}: joint {name!r} is coupled to "
                        f"{self.couplings[name][0]!r}, which is not in the same finger"
                    )
                continue
            free.append(i)
        return _Chain(finger, tip_link, path, q_index, free, _chain_consts(path, q_index))

    # ------------------------------------------------------------------ joints
    def q_vector(self, q: Mapping[str, float] | ArrayLike | None = None) -> Array:
        """Joint vector (J,) in ``joint_names`` order from a mapping (missing: 0) or an array."""
        if q is None:
            return np.zeros(len(self.joint_names))
        if isinstance(q, Mapping):
            out = np.zeros(len(self.joint_names))
            for k, v in q.items():
                if k not in self._jidx:
                    raise KinematicsError(f"unknown joint {k!r} of hand {self.name!r}")
                out[self._jidx[k]] = float(v)
            return out
        arr = np.asarray(q, dtype=float).ravel()
        if arr.shape != (len(self.joint_names),):
            raise KinematicsError(
                f"joint vector must have {len(self.joint_names)} entries, got {arr.shape}"
            )
        return arr

    def full_q(self, q: ArrayLike) -> Array:
        """Apply the couplings to a joint vector (J,): followers take ``ratio * leader``."""
        q = np.array(q, dtype=float)
        for follower, (leader, ratio) in self.couplings.items():
            q[self._jidx[follower]] = ratio * q[self._jidx[leader]]
        return q

    def finger_joints(self, finger: str) -> tuple[str, ...]:
        """Names of the actuated joints in ``finger``'s chain, palm to tip."""
        ch = self._chain(finger)
        return tuple(self.joint_names[i] for i in ch.q_index if i is not None)

    def _chain(self, finger: str) -> _Chain:
        try:
            return self._chains[finger]
        except KeyError:
            raise KinematicsError(
                f"unknown finger {finger!r}; hand {self.name!r} has {', '.join(self.fingers)}"
            ) from None

    # ------------------------------------------------------------------ forward kinematics
    def _joint_motion(self, j: _Joint, qv: float) -> Array:
        M = np.eye(4)
        if j.kind == "prismatic":
            M[:3, 3] = j.axis * qv
        else:
            M[:3, :3] = _axis_R(j.axis, qv)
        return j.origin @ M

    def _q_of(self, j: _Joint, q: Array) -> float:
        if j.mimic is not None:
            name, mult, off = j.mimic
            return mult * q[self._jidx[name]] + off
        return float(q[self._jidx[j.name]])

    def link_transforms(self, q: Mapping[str, float] | ArrayLike | None = None) -> dict[str, Array]:
        """``{link: T_palm_link}`` (4, 4) for every link at joint angles ``q`` [rad or m]."""
        qv = self.q_vector(q)
        out = {self.root: np.eye(4)}
        for j in self._joints:
            T = j.origin if j.kind == "fixed" else self._joint_motion(j, self._q_of(j, qv))
            out[j.child] = out[j.parent] @ T
        return out

    def fk_finger(self, finger: str, q: Mapping[str, float] | ArrayLike | None = None) -> Array:
        """T_palm_fingertip (4, 4) of one finger (Eq 17's T_s^w) at joint angles ``q``."""
        ch = self._chain(finger)
        qv = self.q_vector(q)
        T = np.eye(4)
        for j, i in zip(ch.joints, ch.q_index, strict=True):
            T = T @ (j.origin if i is None else self._joint_motion(j, qv[i]))
        return T

    def fk(self, q: Mapping[str, float] | ArrayLike | None = None) -> dict[str, Array]:
        """``{finger: T_palm_fingertip}`` (4, 4) for every finger at joint angles ``q`` (Eq 17)."""
        qv = self.q_vector(q)
        return {f: self.fk_finger(f, qv) for f in self.fingers}

    def _fk_jac(self, ch: _Chain, q: Array) -> tuple[Array, Array]:
        """Tip pose (4, 4) and the position Jacobian (3, J) w.r.t. the full joint vector."""
        T = np.eye(4)
        cols: list[int] = []
        axes: list[Array] = []
        origins: list[Array] = []
        prismatic: list[bool] = []
        M = np.eye(4)
        for j, i in zip(ch.joints, ch.q_index, strict=True):
            if i is None:
                T = T @ j.origin
                continue
            Tj = T @ j.origin
            cols.append(i)
            axes.append(Tj[:3, :3] @ j.axis)
            origins.append(Tj[:3, 3])
            if j.kind == "prismatic":
                prismatic.append(True)
                M[:3, :3] = np.eye(3)
                M[:3, 3] = j.axis * q[i]
            else:
                prismatic.append(False)
                M[:3, :3] = _axis_R(j.axis, q[i])
                M[:3, 3] = 0.0
            T = Tj @ M
        J = np.zeros((3, len(self.joint_names)))
        if cols:
            A = np.array(axes)
            D = T[:3, 3] - np.array(origins)
            C = np.empty_like(A)
            C[:, 0] = A[:, 1] * D[:, 2] - A[:, 2] * D[:, 1]
            C[:, 1] = A[:, 2] * D[:, 0] - A[:, 0] * D[:, 2]
            C[:, 2] = A[:, 0] * D[:, 1] - A[:, 1] * D[:, 0]
            pm = np.array(prismatic)
            if pm.any():
                C[pm] = A[pm]
            J[:, cols] = C.T
        return T, J

    # ------------------------------------------------------------------ inverse kinematics
    def ik_finger(
        self,
        finger: str,
        p_palm: ArrayLike,
        n_palm: ArrayLike,
        q_init: ArrayLike | None = None,
        *,
        t: float | None = None,
        tol: float = 1e-8,
        reach_tol: float = 1e-4,
        max_iter: int = 200,
        damping: float = 1e-3,
        null_gain: float = 0.05,
    ) -> FingerIK:
        """Solve ``finger``'s joints so its tip surface touches ``p_palm`` (3,) [m], palm frame,
        with the tip's outward normal at the contact equal to ``-n_palm`` (``n_palm``: the object's
        outward unit normal at the contact).

        Warm-starts from ``q_init`` (J,) (default: the preferred posture); other fingers' joints
        are returned unchanged. Stops when the tip-centre error is below ``tol`` [m]. Raises
        :class:`KinematicsError` naming the finger and ``t`` [s] when the residual stays above
        ``reach_tol`` [m] (the contact is out of reach within the joint limits).
        """
        ch = self._chain(finger)
        p = np.asarray(p_palm, dtype=float).reshape(3)
        n = np.asarray(n_palm, dtype=float).reshape(3)
        nn = np.linalg.norm(n)
        if not (np.all(np.isfinite(p)) and np.isfinite(nn) and nn > 0):
            raise KinematicsError(
                f"finger {finger!r}: contact must be a finite point and a non-zero normal, "
                f"got p={p.tolist()}, n={n.tolist()}"
            )
        n = n / nn
        tip = self.tips[finger]
        q = self.preferred.copy() if q_init is None else self.q_vector(q_init).copy()
        free = np.array(ch.free, dtype=int)
        # Coupled followers in this chain: their Jacobian columns add to their leader's.
        follow = [
            (self._jidx[fo], self._jidx[le], r)
            for fo, (le, r) in self.couplings.items()
            if self._jidx[fo] in ch.q_index
        ]
        lo, hi = self.lower[free], self.upper[free]
        q[free] = np.clip(q[free], lo, hi)
        for fo, le, r in follow:
            q[fo] = r * q[le]
        pref = self.preferred[free]
        sphere = tip.shape == "sphere"
        r_sphere = float(tip.radii[0])
        err = np.inf
        it = 0
        T = np.eye(4)
        converged_T: Array | None = None
        lam2 = damping**2
        # Damped least squares on Python floats: 3 x m Jacobians (m <= 5 free joints), where
        # numpy's per-call cost would be most of the time.
        ql = q.tolist()
        fl = free.tolist()
        lol, hil, prefl = lo.tolist(), hi.tolist(), pref.tolist()
        m = len(fl)
        px, py, pz = p.tolist()
        nx, ny, nz = n.tolist()
        use_null0 = null_gain > 0 and m > 3
        Rl: list[float] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        tl = (0.0, 0.0, 0.0)
        converged = False
        for it in range(1, max_iter + 1):  # noqa: B007
            Rl, tl, cols = _fk_jac_lists(ch.consts, ql)
            if sphere:
                tx, ty, tz = px + r_sphere * nx, py + r_sphere * ny, pz + r_sphere * nz
            else:
                R = np.array(Rl).reshape(3, 3)
                off = R @ tip.point_with_normal((R.T @ -n)[None])[0]
                tx, ty, tz = px - off[0], py - off[1], pz - off[2]
            ex, ey, ez = tx - tl[0], ty - tl[1], tz - tl[2]
            err = math.sqrt(ex * ex + ey * ey + ez * ez)
            if err < tol:
                converged = True
                break
            for fo, le, r in follow:
                a, b = cols[le], cols[fo]
                cols[le] = (a[0] + r * b[0], a[1] + r * b[1], a[2] + r * b[2])
            J = [cols[j] for j in fl]
            active = [True] * m
            dq = [0.0] * m
            # Levenberg-Marquardt damping scaled to the error: fast near the solution.
            lam = lam2 * min(1.0, err / 1e-3)
            # Null-space pull towards the preferred posture (redundant fingers only), dropped
            # in an iteration where a joint limit binds: there it would leak into the task.
            use_null = use_null0
            qf = [ql[j] for j in fl]
            for _ in range(m + 2):
                act = [k for k in range(m) if active[k]]
                # A = Ja Ja^T + lam I (symmetric) and its inverse by cofactors
                a00 = a11 = a22 = lam
                a01 = a02 = a12 = 0.0
                for k in act:
                    cx, cy, cz = J[k]
                    a00 += cx * cx
                    a11 += cy * cy
                    a22 += cz * cz
                    a01 += cx * cy
                    a02 += cx * cz
                    a12 += cy * cz
                i00 = a11 * a22 - a12 * a12
                i01 = a02 * a12 - a01 * a22
                i02 = a01 * a12 - a02 * a11
                i11 = a00 * a22 - a02 * a02
                i12 = a01 * a02 - a00 * a12
                i22 = a00 * a11 - a01 * a01
                det = a00 * i00 + a01 * i01 + a02 * i02
                i00, i01, i02, i11, i12, i22 = (
                    i00 / det,
                    i01 / det,
                    i02 / det,
                    i11 / det,
                    i12 / det,
                    i22 / det,
                )
                xx = i00 * ex + i01 * ey + i02 * ez
                xy = i01 * ex + i11 * ey + i12 * ez
                xz = i02 * ex + i12 * ey + i22 * ez
                step = {k: J[k][0] * xx + J[k][1] * xy + J[k][2] * xz for k in act}
                if use_null and len(act) > 3:
                    # (I - Ja^T A^-1 Ja) v with v the pull towards the preferred posture
                    zx = zy = zz = 0.0
                    v = {}
                    for k in act:
                        vk = null_gain * (prefl[k] - qf[k])
                        v[k] = vk
                        cx, cy, cz = J[k]
                        zx += (i00 * cx + i01 * cy + i02 * cz) * vk
                        zy += (i01 * cx + i11 * cy + i12 * cz) * vk
                        zz += (i02 * cx + i12 * cy + i22 * cz) * vk
                    for k in act:
                        cx, cy, cz = J[k]
                        step[k] += v[k] - (cx * zx + cy * zy + cz * zz)
                dq = [0.0] * m
                viol = []
                for k in act:
                    dq[k] = step[k]
                    qn = qf[k] + step[k]
                    if qn < lol[k] - 1e-12 or qn > hil[k] + 1e-12:
                        viol.append(k)
                if not viol:
                    break
                if use_null:
                    use_null = False
                    continue
                # Fix the violating joints at their limit and solve again for the rest.
                for k in viol:
                    qn = qf[k] + step[k]
                    fixed = min(max(qn, lol[k]), hil[k]) - qf[k]
                    cx, cy, cz = J[k]
                    ex -= cx * fixed
                    ey -= cy * fixed
                    ez -= cz * fixed
                    dq[k] = fixed
                    active[k] = False
                if not any(active):
                    break
            for k in range(m):
                j = fl[k]
                ql[j] = min(max(ql[j] + dq[k], lol[k]), hil[k])
            for fo, le, r in follow:
                ql[fo] = r * ql[le]
        q = np.array(ql)
        if converged:
            converged_T = np.array(
                [
                    [Rl[0], Rl[1], Rl[2], tl[0]],
                    [Rl[3], Rl[4], Rl[5], tl[1]],
                    [Rl[6], Rl[7], Rl[8], tl[2]],
                    [0.0, 0.0, 0.0, 1.0],
                ]
            )
        if err > reach_tol:
            when = "" if t is None else f" at t={t:.3f} s"
            raise KinematicsError(
                f"finger {finger!r} cannot reach its contact{when}: the tip surface stays "
                f"{err * 1000:.2f} mm away within the joint limits (contact at "
                f"{np.round(p, 4).tolist()} m in the palm frame)"
            )
        T = converged_T if converged_T is not None else self.fk_finger(finger, q)
        # The contact on the tip: the tip-surface point whose outward normal is -n (exactly on
        # the tip surface; within the residual of p).
        p_sensor = tip.point_with_normal((T[:3, :3].T @ -n)[None])[0]
        return FingerIK(finger, q, err, it, p_sensor, T)

    def contact_residual(
        self, finger: str, q: ArrayLike, p_palm: ArrayLike, n_palm: ArrayLike
    ) -> float:
        """Distance [m] between where ``finger``'s tip centre is at ``q`` and where it must be for
        its surface to touch ``p_palm`` with normal ``-n_palm`` (what :meth:`ik_finger` reduces)."""
        T = self.fk_finger(finger, q)
        n = np.asarray(n_palm, dtype=float)
        n = n / np.linalg.norm(n)
        R = T[:3, :3]
        p_tip = self.tips[finger].point_with_normal((R.T @ -n)[None])[0]
        return float(np.linalg.norm(T[:3, 3] + R @ p_tip - np.asarray(p_palm, dtype=float)))

    # ------------------------------------------------------------------ geometry
    def link_meshes(
        self, q: Mapping[str, float] | ArrayLike | None = None, *, tip_surfaces: bool = True
    ) -> list[tuple[str, trimesh.Trimesh, Array]]:
        """``[(link, mesh in its link frame, T_palm_link (4, 4)), ...]``, links with geometry.

        Meshes are the URDF's visual geometry (primitives, or mesh files relative to the URDF),
        coloured by their material (``mesh.visual.face_colors``). With ``tip_surfaces`` the tip
        links show the :class:`TipSurface` the simulation uses instead of their URDF geometry.
        Mesh objects are cached: treat them as read-only.
        """
        Ts = self.link_transforms(q)
        out = []
        for link in self.link_names:
            m = self._link_mesh(link, tip_surfaces)
            if m is not None:
                out.append((link, m, Ts[link]))
        return out

    def _link_mesh(self, link: str, tip_surfaces: bool) -> trimesh.Trimesh | None:
        cache = self.__dict__.setdefault("_mesh_cache", {})
        key = (link, tip_surfaces)
        if key in cache:
            return cache[key]
        import trimesh

        parts = []
        tip_of = {v: k for k, v in self.fingertips.items()}
        if tip_surfaces and link in tip_of:
            m = self.tips[tip_of[link]].to_trimesh()
            rgba = next((v.rgba for v in self._visuals.get(link, []) if v.rgba), None)
            m.visual.face_colors = _rgba255(rgba or (0.85, 0.55, 0.2, 1.0))  # type: ignore[union-attr]
            parts.append(m)
        else:
            for v in self._visuals.get(link, []):
                if v.kind == "box":
                    m = trimesh.creation.box(extents=v.params["extents"])
                elif v.kind == "cylinder":
                    m = trimesh.creation.cylinder(
                        radius=v.params["radius"], height=v.params["height"], sections=24
                    )
                elif v.kind == "sphere":
                    m = trimesh.creation.icosphere(subdivisions=2, radius=v.params["radius"])
                else:
                    m = trimesh.load(v.params["path"], force="mesh")  # type: ignore[assignment]
                    m.apply_scale(v.params["scale"])
                m.apply_transform(v.T_link_visual)
                m.visual.face_colors = _rgba255(v.rgba or (0.6, 0.6, 0.6, 1.0))  # type: ignore[union-attr]
                parts.append(m)
        mesh: trimesh.Trimesh | None = None
        if parts:
            mesh = parts[0] if len(parts) == 1 else trimesh.util.concatenate(parts)  # type: ignore[assignment]
        cache[key] = mesh
        return mesh

    def __repr__(self) -> str:
        return (
            f"Hand({self.name!r}, fingers={self.fingers}, joints={len(self.joint_names)}, "
            f"source={str(self.source) if self.source else None!r})"
        )


def _rgba255(rgba: Sequence[float]) -> NDArray[np.uint8]:
    return np.clip(np.round(np.asarray(rgba, dtype=float) * 255), 0, 255).astype(np.uint8)
