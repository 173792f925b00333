"""Contact localization accuracy of intrinsic contact sensing (Eq 18) under F/T noise.

Prints the median and 95th-percentile error of the contact point recovered by
``workbench.tactile.sensing.sense_contact`` beside the 266 um the paper quotes for the
method of Liu et al. 2012 on real hardware (Sec. IV-B, ref. [28]).

Noise model (ATI Nano17, calibration SI-25-0.25): the published resolution is 1/320 N
for force and 1/64 N mm for torque; the script adds zero-mean Gaussian noise with those
values as the per-axis standard deviation (a quantization step of that size alone would
give step / sqrt(12), so this is on the pessimistic side of the sensor's resolution; it
leaves out calibration and tip-shape errors, which dominate on real hardware).

Contacts: uniform directions over the exposed half of the tip, forces 0.5-3 N inside a
friction cone of coefficient 0.5, local torques sigma ~ N(0, 0.2 N mm).

Run: ``python scripts/sensing_accuracy.py [--trials 20000] [--seed 0]``
"""

from __future__ import annotations

import argparse

from workbench.tactile.sensing import (
    NANO17_FORCE_RESOLUTION,
    NANO17_TORQUE_RESOLUTION,
    PAPER_ACCURACY_M,
    EllipsoidTip,
    SphereTip,
    accuracy_study,
)

TIPS = {
    # a 10 mm-radius hemispherical tip whose centre sits 12 mm above the sensor origin
    "sphere r=10 mm": SphereTip(0.010, (0.0, 0.0, 0.012)),
    # an elongated fingertip: semi-axes 8 x 8 x 12 mm, centre 12 mm above the sensor
    "ellipsoid 8x8x12 mm": EllipsoidTip((0.008, 0.008, 0.012), (0.0, 0.0, 0.012)),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    print(
        f"noise std: force {NANO17_FORCE_RESOLUTION * 1e3:.3f} mN, "
        f"torque {NANO17_TORQUE_RESOLUTION * 1e6:.2f} uN m per axis (Nano17 SI-25-0.25); "
        f"forces 0.5-3 N; {args.trials} trials"
    )
    print(f"{'tip':24s} {'median [um]':>12s} {'95th pct [um]':>14s} {'max [um]':>10s}")
    for name, tip in TIPS.items():
        s = accuracy_study(tip, n_trials=args.trials, seed=args.seed)
        print(
            f"{name:24s} {s.median_error * 1e6:12.1f} {s.p95_error * 1e6:14.1f} "
            f"{s.max_error * 1e6:10.1f}"
        )
    print(f"{'paper (Liu et al. [28])':24s} {PAPER_ACCURACY_M * 1e6:12.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
