"""Make the small object meshes the physics scenes ship (scenes/meshes/), from the YCB scans.

MuJoCo collides with the convex hull of a mesh geom, so the object model the estimators use must
be that hull too (else touch is scored against a surface the engine never touched). For the
sugar box scan (16k faces, convex-ish) the hull has about 1.7k faces: it is written, centred on
its bounding-box centre (object frame: long axis z), as ``scenes/meshes/ycb_sugar_box_hull.stl``.
The script prints how far the hull is from the scan (the difference between the scanned object
and the surface the engine and the estimators use) and the contact points of
``scenes/physics_ycb.toml`` (on the hull, at the fingers' places).

    python scripts/make_physics_meshes.py [--ycb DIR] [--out scenes/meshes]

The YCB object set (Calli et al. 2015, https://www.ycbbenchmarks.com) is CC BY 4.0; see
scenes/meshes/README.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--ycb", type=Path, default=here.parent / "shared" / "meshes" / "ycb")
    ap.add_argument("--out", type=Path, default=here / "scenes" / "meshes")
    args = ap.parse_args()
    scan = trimesh.load(args.ycb / "004_sugar_box.stl", force="mesh")
    hull = scan.convex_hull
    centre = 0.5 * (hull.bounds[0] + hull.bounds[1])
    hull.apply_translation(-centre)
    scan.apply_translation(-centre)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "ycb_sugar_box_hull.stl"
    hull.export(path)
    _, d, _ = trimesh.proximity.closest_point(scan, hull.sample(5000, seed=0))
    print(
        f"wrote {path}: {len(hull.faces)} faces (scan {len(scan.faces)}), extents "
        f"{np.round(1000 * hull.extents, 1).tolist()} mm"
    )
    print(
        f"hull vs scan: max {1000 * d.max():.2f} mm, mean {1000 * d.mean():.2f} mm "
        "(hull points to the scan's surface)"
    )
    # contacts of scenes/physics_ycb.toml: fingers on the -x side, thumb on +x, along z
    for name, x0, z in (("ff", -1, 0.022), ("mf", -1, 0.0), ("rf", -1, -0.022), ("th", 1, 0.0)):
        start = np.array([[x0 * 0.1, 0.0, z]])
        loc, _, _ = hull.ray.intersects_location(start, np.array([[-x0, 0.0, 0.0]]))
        p = loc[np.argmin(np.abs(loc[:, 0] - start[0, 0]))]
        print(f"[contacts.{name}] point = [{p[0]:.6f}, {p[1]:.6f}, {p[2]:.6f}]")


if __name__ == "__main__":
    main()
