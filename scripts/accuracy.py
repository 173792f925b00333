"""Print the estimators' rotation accuracy on a noisy cylinder grasp (5000 trials).

Run: python scripts/accuracy.py [--trials N] [--noise-mm X]
"""

from __future__ import annotations

import argparse

from workbench.tactile.accuracy import accuracy_study, format_study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=5000)
    ap.add_argument("--noise-mm", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    res = accuracy_study(trials=a.trials, noise_m=a.noise_mm * 1e-3, seed=a.seed)
    print(format_study(res, trials=a.trials, seed=a.seed))


if __name__ == "__main__":
    main()
