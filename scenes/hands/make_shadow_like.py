"""Write ``shadow_like.urdf``: a Shadow-Dexterous-Hand-like hand from its published kinematics.

Run from the repository root: ``python scenes/hands/make_shadow_like.py``. It writes the same file
to ``scenes/hands/`` and to the package copy ``workbench/data/hands/`` (a test checks they agree).

Palm frame: origin at the wrist end of the palm, z along the fingers, the palmar side (where the
fingers flex to) towards -y, the thumb on +x. Joints are named as in the kinematics table of the
hand (J0 distal ... J3 abduction, J4 little-finger metacarpal / thumb rotation), prefixed by the
finger: ff, mf, rf, lf (fingers) and th (thumb). Every finger ends in a fixed ``<f>tip`` link at the
fingertip frame: the centre of the sensorised tip surface (a sphere of ``TIP_RADIUS``), which is
what the workbench's kinematics calls ``T_palm_fingertip`` (Eq 17).

Geometry is primitives only (boxes, cylinders, spheres), so any URDF loader (yourdfpy, viser's
ViserUrdf) draws it without mesh files.
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

# Finger capsule radii [m]: proximal, middle, distal (thumb distal 9 mm).
R_PROX, R_MID, R_DIST, R_TH_DIST = 0.010, 0.008, 0.007, 0.009
TIP_RADIUS = {"ff": 0.010, "mf": 0.010, "rf": 0.010, "lf": 0.010, "th": 0.011}
L_PROX, L_MID, L_DIST = 0.045, 0.025, 0.026
TH_L_PROX, TH_L_MID, TH_L_DIST = 0.038, 0.032, 0.0275

MATERIALS = {
    "palm": (0.25, 0.25, 0.28, 1.0),
    "link": (0.55, 0.55, 0.6, 1.0),
    "joint": (0.15, 0.15, 0.18, 1.0),
    "tip": (0.85, 0.55, 0.2, 1.0),
}


def _f(x: float) -> str:
    return f"{x:.6g}"


def _xyz(v: tuple[float, float, float]) -> str:
    return " ".join(_f(c) for c in v)


def _geom(kind: str, **kw: float | tuple[float, float, float]) -> str:
    if kind == "box":
        return f'<box size="{_xyz(kw["size"])}"/>'  # type: ignore[arg-type]
    if kind == "cylinder":
        return f'<cylinder radius="{_f(kw["radius"])}" length="{_f(kw["length"])}"/>'  # type: ignore[arg-type]
    return f'<sphere radius="{_f(kw["radius"])}"/>'  # type: ignore[arg-type]


def _shape(
    kind: str,
    xyz: tuple[float, float, float],
    material: str,
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    **kw: float | tuple[float, float, float],
) -> str:
    origin = f'<origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>'
    g = _geom(kind, **kw)
    return (
        f'    <visual>{origin}<geometry>{g}</geometry><material name="{material}"/></visual>\n'
        f"    <collision>{origin}<geometry>{g}</geometry></collision>\n"
    )


def _link(name: str, shapes: list[str]) -> str:
    return f'  <link name="{name}">\n' + "".join(shapes) + "  </link>\n"


def _capsule(length: float, radius: float, material: str = "link") -> list[str]:
    """A capsule along +z from 0 to ``length``: cylinder plus a sphere at the joint."""
    return [
        _shape("sphere", (0, 0, 0), "joint", radius=radius),
        _shape("cylinder", (0, 0, length / 2), material, radius=radius, length=length),
    ]


def _joint(
    name: str,
    parent: str,
    child: str,
    xyz: tuple[float, float, float],
    *,
    axis: tuple[float, float, float] | None = None,
    lower: float = 0.0,
    upper: float = 0.0,
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> str:
    kind = "fixed" if axis is None else "revolute"
    s = f'  <joint name="{name}" type="{kind}">\n'
    s += f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
    s += f'    <origin xyz="{_xyz(xyz)}" rpy="{_xyz(rpy)}"/>\n'
    if axis is not None:
        s += f'    <axis xyz="{_xyz(axis)}"/>\n'
        s += f'    <limit lower="{_f(lower)}" upper="{_f(upper)}" effort="2.0" velocity="2.0"/>\n'
    return s + "  </joint>\n"


def _finger(f: str, parent: str, knuckle_xyz: tuple[float, float, float]) -> str:
    out = ""
    out += _link(f"{f}knuckle", [_shape("sphere", (0, 0, 0), "joint", radius=0.009)])
    out += _joint(
        f"{f}j3", parent, f"{f}knuckle", knuckle_xyz, axis=(0, 1, 0), lower=-0.349, upper=0.349
    )
    out += _link(f"{f}proximal", _capsule(L_PROX, R_PROX))
    out += _joint(
        f"{f}j2", f"{f}knuckle", f"{f}proximal", (0, 0, 0), axis=(1, 0, 0), lower=0.0, upper=1.571
    )
    out += _link(f"{f}middle", _capsule(L_MID, R_MID))
    out += _joint(
        f"{f}j1",
        f"{f}proximal",
        f"{f}middle",
        (0, 0, L_PROX),
        axis=(1, 0, 0),
        lower=0.0,
        upper=1.571,
    )
    out += _link(f"{f}distal", _capsule(L_DIST, R_DIST))
    out += _joint(
        f"{f}j0", f"{f}middle", f"{f}distal", (0, 0, L_MID), axis=(1, 0, 0), lower=0.0, upper=1.571
    )
    out += _link(f"{f}tip", [_shape("sphere", (0, 0, 0), "tip", radius=TIP_RADIUS[f])])
    out += _joint(f"{f}tip_joint", f"{f}distal", f"{f}tip", (0, 0, L_DIST))
    return out


def _thumb() -> str:
    out = ""
    out += _link("thbase", [_shape("sphere", (0, 0, 0), "joint", radius=0.011)])
    out += _joint(
        "thj4",
        "palm",
        "thbase",
        (0.034, -0.009, 0.029),
        rpy=(0, 0.785, 0),
        axis=(0, 0, -1),
        lower=-1.047,
        upper=1.047,
    )
    out += _link("thproximal", _capsule(TH_L_PROX, R_PROX))
    out += _joint("thj3", "thbase", "thproximal", (0, 0, 0), axis=(1, 0, 0), lower=0.0, upper=1.222)
    out += _link("thhub", [_shape("sphere", (0, 0, 0), "joint", radius=0.009)])
    out += _joint(
        "thj2", "thproximal", "thhub", (0, 0, TH_L_PROX), axis=(1, 0, 0), lower=-0.209, upper=0.209
    )
    out += _link("thmiddle", _capsule(TH_L_MID, R_MID))
    out += _joint("thj1", "thhub", "thmiddle", (0, 0, 0), axis=(0, 1, 0), lower=-0.524, upper=0.524)
    out += _link("thdistal", _capsule(TH_L_DIST, R_TH_DIST))
    out += _joint(
        "thj0", "thmiddle", "thdistal", (0, 0, TH_L_MID), axis=(0, 1, 0), lower=-1.571, upper=0.0
    )
    out += _link("thtip", [_shape("sphere", (0, 0, 0), "tip", radius=TIP_RADIUS["th"])])
    out += _joint("thtip_joint", "thdistal", "thtip", (0, 0, TH_L_DIST))
    return out


def urdf_text() -> str:
    out = '<?xml version="1.0"?>\n'
    out += (
        "<!-- Generated by scenes/hands/make_shadow_like.py; edit that script, not this file. -->\n"
    )
    out += '<robot name="shadow_like">\n'
    for name, rgba in MATERIALS.items():
        out += f'  <material name={quoteattr(name)}><color rgba="{_xyz(rgba[:3])} {_f(rgba[3])}"/>'
        out += "</material>\n"
    # Palm: a box from the wrist (z = 0) to just below the knuckles; 90 mm wide, 24 mm thick.
    out += _link("palm", [_shape("box", (0.0, 0.0, 0.045), "palm", size=(0.09, 0.024, 0.09))])
    out += _finger("ff", "palm", (0.033, 0.0, 0.095))
    out += _finger("mf", "palm", (0.011, 0.0, 0.099))
    out += _finger("rf", "palm", (-0.011, 0.0, 0.095))
    out += _link("lfmetacarpal", [_shape("sphere", (0, 0, 0), "joint", radius=0.009)])
    out += _joint(
        "lfj4",
        "palm",
        "lfmetacarpal",
        (-0.017, 0.0, 0.044),
        axis=(0.571, 0, 0.821),
        lower=0.0,
        upper=0.785,
    )
    out += _finger("lf", "lfmetacarpal", (-0.017, 0.0, 0.044))
    out += _thumb()
    return out + "</robot>\n"


def main() -> None:
    root = Path(__file__).resolve().parents[2]
    text = urdf_text()
    for target in (
        root / "scenes" / "hands" / "shadow_like.urdf",
        root / "workbench" / "data" / "hands" / "shadow_like.urdf",
    ):
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
        print(f"wrote {target.relative_to(root)}")


if __name__ == "__main__":
    main()
