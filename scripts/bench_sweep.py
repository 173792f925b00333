"""Print the wall time of the whole noise study (`workbench sweep scenes/noise_sweep.toml`).

Usage: python scripts/bench_sweep.py [--quick]. The same figure is in `workbench bench`.
"""

from __future__ import annotations

import sys

from workbench.study import bench_sweep


def main() -> int:
    for row in bench_sweep(quick="--quick" in sys.argv[1:]):
        ratio = row["value"] / row["baseline_value"] if row["baseline_value"] else float("nan")
        print(
            f"{row['name']}: {row['value']:.2f} {row['unit']} "
            f"(baseline {row['baseline_name']}: {row['baseline_value']:.2f} {row['unit']}, "
            f"ratio {ratio:.2f}x; target {row['target']}; {row['note']})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
