"""Tactile estimators by name: register a factory, list the names, build one.

Every estimator follows :mod:`workbench.tactile.protocol`. The built-in ones:

- ``paper``, ``rigid``, ``robust``: the :class:`~workbench.tactile.tracker.Tracker` with the
  paper's fit (Eq 5-14), the least-squares rigid fit, or the rigid fit with one-outlier
  rejection (options: ``mode``, ``lift``, ``refine_iterations``, ``robust_threshold``; for
  ``rigid`` also the contact normals' weighting, ``normal_sigma_p`` (``"adaptive"``, the
  default: Eq 18 normal variances and the anchors' error by covariance matching; a fixed
  anchor error [m]; 0: off), ``normal_sigma_deg``, ``force_std``, ``torque_std``,
  ``anchor_sigma_min``, ``normal_window_s``, ``slip_test_sigmas``);
- ``ekf``: an extended Kalman filter on the pose with contact-on-surface measurements
  (:mod:`workbench.tactile.ekf`, in the spirit of Pfanne et al. 2018);
- ``pf``: a particle filter on SE(3) with contact-to-surface likelihoods
  (:mod:`workbench.tactile.pf`, in the spirit of MUPF, Vezzani et al. 2017);
- ``slip``: the slip-aware tracker (:mod:`workbench.tactile.slip`): per contact stick / roll /
  slip, anchors for what sticks, point-to-plane for what slips, filtered with a covariance.

Other code adds its own with :func:`register_estimator`; ``workbench run``, ``replay``,
``view`` and ``sweep`` accept any registered name.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from numpy.typing import ArrayLike

from ..errors import WorkbenchError
from .protocol import Estimator, EstimatorFactory

__all__ = [
    "DEFAULT_ESTIMATOR",
    "UnknownEstimator",
    "estimator_description",
    "estimator_names",
    "make_estimator",
    "parse_estimator_names",
    "register_estimator",
]

#: The estimator run/replay/view default to and fusion uses (``fused_from``).
DEFAULT_ESTIMATOR = "rigid"


class UnknownEstimator(WorkbenchError, ValueError):
    """An estimator name that is not registered (the message lists the registered ones)."""


_REGISTRY: dict[str, tuple[EstimatorFactory, str]] = {}


def register_estimator(
    name: str, factory: EstimatorFactory, *, description: str = "", replace: bool = False
) -> None:
    """Register ``factory(surface, T_palm_object_initial, **options) -> Estimator`` as ``name``.

    Names are identifiers (letters, digits, ``_``); the pipeline's source is ``tactile_<name>``.
    Registering a taken name raises ValueError unless ``replace``.
    """
    if not (isinstance(name, str) and name.isidentifier()):
        raise ValueError(f"estimator name must be an identifier such as 'rigid', got {name!r}")
    if not callable(factory):
        raise ValueError(f"estimator {name!r}: factory must be callable, got {factory!r}")
    _builtins()
    if name in _REGISTRY and not replace:
        raise ValueError(f"estimator {name!r} is already registered (pass replace=True)")
    _REGISTRY[name] = (factory, description)


def unregister_estimator(name: str) -> None:
    """Remove ``name`` (for tests and plugins); unknown names raise :class:`UnknownEstimator`."""
    _builtins()
    if name not in _REGISTRY:
        raise UnknownEstimator(_unknown_message([name]))
    del _REGISTRY[name]


def estimator_names() -> tuple[str, ...]:
    """Registered names, built-ins first, in registration order."""
    _builtins()
    return tuple(_REGISTRY)


def estimator_description(name: str) -> str:
    _builtins()
    if name not in _REGISTRY:
        raise UnknownEstimator(_unknown_message([name]))
    return _REGISTRY[name][1]


def _unknown_message(bad: Iterable[str]) -> str:
    bad = list(bad)
    what = "estimator" if len(bad) == 1 else "estimators"
    return (
        f"unknown {what} {', '.join(repr(b) for b in bad)}; registered: "
        f"{', '.join(estimator_names())}"
    )


def check_estimator_names(names: Iterable[str]) -> tuple[str, ...]:
    """``names`` as a tuple, or one :class:`UnknownEstimator` naming every unknown one."""
    names = tuple(names)
    known = set(estimator_names())
    bad = [n for n in names if n not in known]
    if bad:
        raise UnknownEstimator(_unknown_message(bad))
    return names


def parse_estimator_names(text: str) -> tuple[str, ...]:
    """A comma-separated list of registered names (the CLI's ``--estimators``)."""
    names = tuple(dict.fromkeys(s.strip() for s in str(text).split(",") if s.strip()))
    if not names:
        raise UnknownEstimator(
            f"expected a comma-separated list of estimators from {', '.join(estimator_names())},"
            f" got {text!r}"
        )
    return check_estimator_names(names)


def make_estimator(
    name: str, surface: Any, T_palm_object_initial: ArrayLike, **options: Any
) -> Estimator:
    """Build the estimator registered as ``name`` on ``surface`` from the initial pose."""
    _builtins()
    if name not in _REGISTRY:
        raise UnknownEstimator(_unknown_message([name]))
    return _REGISTRY[name][0](surface, T_palm_object_initial, **options)


# --------------------------------------------------------------------------- built-ins

_LOADED = False


def _tracker_factory(estimator: str) -> EstimatorFactory:
    def factory(surface: Any, T_palm_object_initial: ArrayLike, **options: Any) -> Estimator:
        from .protocol import check_options
        from .tracker import TrackerEstimator

        allowed: tuple[str, ...] = (
            "mode",
            "lift",
            "refine_iterations",
            "robust_threshold",
            "perturb_object",
        )
        if estimator == "rigid":
            allowed += (
                "normal_sigma_p",
                "normal_sigma_deg",
                "force_std",
                "torque_std",
                "anchor_sigma_min",
                "normal_window_s",
                "slip_test_sigmas",
            )
        check_options(estimator, options, allowed)
        return TrackerEstimator(surface, T_palm_object_initial, estimator=estimator, **options)

    factory.__name__ = f"{estimator}_factory"
    return factory


def _builtins() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    _REGISTRY["paper"] = (_tracker_factory("paper"), "the paper's fit, Eq 5-14, in the tracker")
    _REGISTRY["rigid"] = (
        _tracker_factory("rigid"),
        "least-squares rigid fit in the tracker, with the contact normals when measured",
    )
    _REGISTRY["robust"] = (
        _tracker_factory("robust"),
        "rigid fit rejecting one slipped contact, in the tracker",
    )
    for module, name in (("ekf", "ekf"), ("pf", "pf"), ("slip", "slip")):
        try:
            mod = __import__(f"workbench.tactile.{module}", fromlist=["register"])
        except ModuleNotFoundError as e:
            if e.name != f"workbench.tactile.{module}":
                raise
            continue
        _REGISTRY[name] = (mod.make, mod.DESCRIPTION)
