"""Monte-Carlo accuracy of the estimators on a cylinder grasp (the NOTES.md study).

Setup: four contacts drawn on the lateral surface of a cylinder of radius 3 cm and height 10 cm
(uniform angle, uniform height), a random object pose, and palm-frame contacts perturbed by
isotropic Gaussian noise of standard deviation ``noise_m`` per axis (1 mm). The object-frame
contacts are exact. For each trial: the rotation error (geodesic, degrees) of ``solve_paper``
with and without the Eq 12 refinement, and of ``solve_rigid``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DegenerateContacts
from ..geometry import rotation_error_deg
from .paper import solve_paper
from .rigid import solve_rigid


def accuracy_study(
    *,
    trials: int = 5000,
    n_contacts: int = 4,
    radius: float = 0.03,
    height: float = 0.10,
    noise_m: float = 1e-3,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """Median and 95th-percentile rotation error [deg] per estimator.

    Returns:
        ``{name: {"median_deg", "p95_deg", "mean_deg", "failed"}}`` for ``paper``,
        ``paper_unrefined`` and ``rigid``; ``failed`` counts trials an estimator refused.
    """
    rng = np.random.default_rng(seed)
    methods = {
        "paper": lambda P, Q: solve_paper(P, Q),
        "paper_unrefined": lambda P, Q: solve_paper(P, Q, refine_iterations=0),
        "rigid": solve_rigid,
    }
    errs: dict[str, list[float]] = {k: [] for k in methods}
    failed = dict.fromkeys(methods, 0)
    Rs = Rotation.random(trials, random_state=seed).as_matrix()
    for k in range(trials):
        ang = rng.uniform(0, 2 * np.pi, n_contacts)
        z = rng.uniform(-height / 2, height / 2, n_contacts)
        P = np.c_[radius * np.cos(ang), radius * np.sin(ang), z]
        d = rng.normal(scale=0.05, size=3)
        Q = P @ Rs[k].T + d + rng.normal(scale=noise_m, size=P.shape)
        for name, f in methods.items():
            try:
                est = f(P, Q)
            except DegenerateContacts:
                failed[name] += 1
                continue
            errs[name].append(float(rotation_error_deg(est.R, Rs[k])))
    out: dict[str, dict[str, Any]] = {}
    for name, e in errs.items():
        a = np.asarray(e)
        out[name] = {
            "median_deg": float(np.median(a)),
            "p95_deg": float(np.percentile(a, 95)),
            "mean_deg": float(np.mean(a)),
            "failed": failed[name],
        }
    return out


def format_study(res: dict[str, dict[str, Any]], **setup: Any) -> str:
    lines = [
        "Rotation error, 4 contacts on a 3 cm-radius cylinder, 1 mm palm noise "
        + (", ".join(f"{k}={v}" for k, v in setup.items()) if setup else ""),
        f"{'estimator':<18}{'median [deg]':>14}{'p95 [deg]':>12}{'mean [deg]':>12}{'refused':>9}",
    ]
    for name, r in res.items():
        lines.append(
            f"{name:<18}{r['median_deg']:>14.2f}{r['p95_deg']:>12.2f}"
            f"{r['mean_deg']:>12.2f}{r['failed']:>9d}"
        )
    return "\n".join(lines)
