"""Physics scenes: a MuJoCo engine drives the hand's fingertips and decides contacts and slip.

``mujoco`` is imported only inside the functions that run the engine (and only here: the core in
:mod:`workbench.tactile` never imports it). See :mod:`workbench.physics.engine` for the model and
the sensor chain, :mod:`workbench.physics.spec` for the ``[physics]`` scene keys and
:mod:`workbench.physics.sweep` for the friction / grip study.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .spec import ENGINES, PhysicsSpec, physics_from_table

if TYPE_CHECKING:
    from ..episode import Episode
    from ..scene import Scene

__all__ = ["ENGINES", "PhysicsSpec", "physics_from_table", "simulate_physics"]


def simulate_physics(scene: Scene, **kw: Any) -> Episode:
    """:func:`workbench.physics.engine.simulate_physics` (imported on first use)."""
    from .engine import simulate_physics as _sim

    return _sim(scene, **kw)
