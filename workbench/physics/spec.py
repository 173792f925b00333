"""The ``[physics]`` table of a scene with ``engine = "mujoco"`` (parsing only; no mujoco here).

Keys (units: metres, seconds, newtons, kilograms; palm frame for vectors)::

    engine = "mujoco"              # top level: the scene is simulated by MuJoCo
    [physics]
    friction = 1.0                 # sliding friction coefficient mu of the tip-object contacts
    grip_force = 3.0               # [N] squeeze of every tip: its target is pushed grip_force/kp
                                   #     into the object along the contact normal, or
    # squeeze = 0.0015             # [m] the same as a depth (one of grip_force / squeeze)
    mass = 0.1                     # [kg] the object's mass, or
    # density = 500.0              # [kg/m^3]
    solref = [0.004, 1.0]          # contact softness (MuJoCo solref: time constant, damping ratio)
    solimp = [0.95, 0.99, 0.001, 0.5, 2.0]  # (MuJoCo solimp)
    timestep = 0.001               # [s] engine step
    gravity = [0.0, -9.81, 0.0]    # [m/s^2] palm frame (the shipped camera's "up" is palm +y)
    kp = 2000.0                    # [N/m] fingertip position servos (slide joints)
    kp_rot = 2.0                   # [N m/rad] fingertip orientation servos (hinge joints)
    tip_mass = 0.03                # [kg] each fingertip body (gravity-compensated)
    cone = "pyramidal"             # or "elliptic" friction cones (MuJoCo option)
    impratio = 1.0                 # MuJoCo option (> 1 with elliptic cones: stiffer friction)
    noslip_iterations = 10         # MuJoCo option: iterations of the noslip post-solver, which
                                   # removes the soft contacts' creep inside the friction cone
                                   # (0: off, MuJoCo's own default: contacts creep under load)
    settle = 0.5                   # [s] the grip closes (gravity ramped in) before t = 0
    plan_rate = 25.0               # [Hz] rate of the kinematic fingertip plan (interpolated)
    standoff = 0.0                 # [m] tips start this far outside the surface (negative: inside)
    tips = "hand"                  # fingertip paths: "hand" (the hand's IK, contacts per
                                   # [contacts] model) or "orbit" (each tip turns with the planned
                                   # object: a no-slip grasp; the hand is drawn by best-effort IK)

The turning protocol is the scene's ``[motion]`` (e.g. ``kind = "steps"``) and the fingertips and
where they touch are the scene's ``[hand]`` and ``[contacts]``: see :mod:`workbench.physics.engine`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..scene import _Table

__all__ = ["ENGINES", "PhysicsSpec", "physics_from_table"]

#: Engine names a scene's top-level ``engine`` key may take.
ENGINES = ("kinematic", "mujoco")


@dataclass(frozen=True)
class PhysicsSpec:
    """``[physics]``: the MuJoCo scene's parameters (see the module docstring for units).

    ``squeeze`` [m] is the grip as a depth (``grip_force / kp`` when the grip was given as a
    force); ``mass`` [kg] or ``density`` [kg/m^3] (exactly one is not None).
    """

    friction: float = 1.0
    squeeze: float = 0.0015
    grip_force: float | None = 3.0
    mass: float | None = 0.1
    density: float | None = None
    solref: tuple[float, float] = (0.004, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    timestep: float = 0.001
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)
    kp: float = 2000.0
    kp_rot: float = 2.0
    tip_mass: float = 0.03
    cone: str = "pyramidal"
    impratio: float = 1.0
    noslip_iterations: int = 10
    settle: float = 0.5
    plan_rate: float = 25.0
    standoff: float = 0.0
    tips: str = "hand"
    file: str = "<scene>"

    def replace(self, **kw: Any) -> PhysicsSpec:
        """A copy with some keys changed; ``grip_force`` re-derives ``squeeze``."""
        from dataclasses import replace

        if "grip_force" in kw and kw["grip_force"] is not None and "squeeze" not in kw:
            kw["squeeze"] = float(kw["grip_force"]) / float(kw.get("kp", self.kp))
        return replace(self, **kw)


def _noslip(t: _Table) -> int:
    n = t.integer("noslip_iterations", 10, lo=0)
    if n > 1000:
        t.fail("noslip_iterations", f"an iteration count in [0, 1000], got {n}")
    return n


def physics_from_table(t: _Table | None, file: str) -> PhysicsSpec:
    """Validate a ``[physics]`` table (None: every default). Raises SceneError naming the key."""
    if t is None:
        return PhysicsSpec(file=file)
    kp = t.number("kp", 2000.0, lo=0.0, lo_open=True, hi=1e6, unit="N/m")
    if t.has("grip_force") and t.has("squeeze"):
        t.fail("grip_force", "one of grip_force [N] or squeeze [m], not both")
    if t.has("squeeze"):
        squeeze = t.number("squeeze", lo=0.0, lo_open=True, hi=0.01, unit="m")
        grip: float | None = None
    else:
        grip = t.number("grip_force", 3.0, lo=0.0, lo_open=True, hi=200.0, unit="N")
        squeeze = grip / kp
        if squeeze > 0.01:
            t.fail(
                "grip_force", f"a grip of at most 10 mm of squeeze at kp={kp:g} N/m, got {grip} N"
            )
    if t.has("mass") and t.has("density"):
        t.fail("mass", "one of mass [kg] or density [kg/m^3], not both")
    mass: float | None = None
    density: float | None = None
    if t.has("density"):
        density = t.number("density", lo=0.0, lo_open=True, hi=30000.0, unit="kg/m^3")
    else:
        mass = t.number("mass", 0.1, lo=0.0, lo_open=True, hi=100.0, unit="kg")
    solref = t.vector("solref", 2, [0.004, 1.0])
    if solref[0] <= 0 or solref[1] <= 0:
        t.fail("solref", f"[time constant > 0 s, damping ratio > 0], got {solref.tolist()}")
    solimp = t.vector("solimp", 5, [0.95, 0.99, 0.001, 0.5, 2.0])
    if not (0 < solimp[0] < 1 and 0 < solimp[1] < 1 and solimp[2] > 0):
        t.fail(
            "solimp", f"[dmin, dmax in (0, 1), width > 0, midpoint, power], got {solimp.tolist()}"
        )
    timestep = t.number("timestep", 0.001, lo=0.0, lo_open=True, hi=0.01, unit="s")
    gravity = t.vector("gravity", 3, [0.0, -9.81, 0.0], unit="m/s^2")
    spec = PhysicsSpec(
        friction=t.number("friction", 1.0, lo=0.0, lo_open=True, hi=10.0),
        squeeze=squeeze,
        grip_force=grip,
        mass=mass,
        density=density,
        solref=(float(solref[0]), float(solref[1])),
        solimp=tuple(float(x) for x in solimp),  # type: ignore[arg-type]
        timestep=timestep,
        gravity=(float(gravity[0]), float(gravity[1]), float(gravity[2])),
        kp=kp,
        kp_rot=t.number("kp_rot", 2.0, lo=0.0, lo_open=True, hi=1e4, unit="N m/rad"),
        tip_mass=t.number("tip_mass", 0.03, lo=0.0, lo_open=True, hi=10.0, unit="kg"),
        cone=t.string("cone", "pyramidal", choices=("pyramidal", "elliptic")),
        impratio=t.number("impratio", 1.0, lo=1.0, hi=1000.0),
        noslip_iterations=_noslip(t),
        settle=t.number("settle", 0.5, lo=0.0, hi=10.0, unit="s"),
        plan_rate=t.number("plan_rate", 25.0, lo=1.0, hi=1000.0, unit="Hz"),
        standoff=t.number("standoff", 0.0, lo=-0.05, hi=0.05, unit="m"),
        tips=t.string("tips", "hand", choices=("hand", "orbit")),
        file=file,
    )
    t.finish()
    return spec
