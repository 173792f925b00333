"""Touch-only sessions written by "another tool": a standalone MuJoCo script, no workbench code.

Four fingertip spheres (radius 10 mm) on three slide joints each (position servos, kp = 2000 N/m;
the tips translate, they never rotate) squeeze an object in two antipodal pairs and carry it
round its own z axis 0 / +25 / 0 / -25 / 0 deg (minimum-jerk moves, pauses between), under
gravity along -y. MuJoCo decides the contacts: the cylinder rolls between the non-rotating tips
(it turns more than the tips orbit), the box and the scanned object creep and slip. Objects:
``box`` (40 x 40 x 100 mm), ``cylinder`` (r 30 mm, h 100 mm), ``mesh`` (the shipped convex hull
of the YCB sugar box scan, scenes/meshes/ycb_sugar_box_hull.stl).

Each session folder (docs/session-format.md) has ``session.toml``, ``contacts.csv`` with every
optional column (``sx,sy,sz``: the contact on the tip sphere in the tip frame;
``sqw..sqz``: the tip frame's orientation, identity here; ``nx,ny,nz``: the object's outward
normal; ``fx,fy,fz``: the force the tip applies to the object, palm frame) and
``ground_truth.csv`` (the engine's object pose). Replay them with
``workbench replay OUT/box --out DIR --estimators paper,rigid,robust``.

    python scripts/foreign_sessions.py --out DIR [--objects box,cylinder,mesh] [--small]

``--small``: a 3 s protocol at 50 Hz (a test makes one in a few seconds).
"""

from __future__ import annotations

import argparse
import math
import shutil
from pathlib import Path

import mujoco
import numpy as np

HERE = Path(__file__).resolve().parents[1]
MESH = HERE / "scenes" / "meshes" / "ycb_sugar_box_hull.stl"
TIP_R = 0.01
KP = 2000.0
SQUEEZE = 0.0015  # [m]: 3 N per tip


def _quat_from_R(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).ravel())
    return q if q[0] >= 0 else -q


def _angle(t: np.ndarray, small: bool) -> np.ndarray:
    start, move, pause = (0.3, 0.5, 0.2) if small else (1.0, 1.5, 1.5)
    out = np.zeros_like(t)
    prev, t0 = 0.0, start
    for target in (25.0, 0.0, -25.0, 0.0):
        s = np.clip((t - t0) / move, 0.0, 1.0)
        out = np.where(t >= t0, prev + (target - prev) * s**3 * (10 - 15 * s + 6 * s * s), out)
        prev, t0 = target, t0 + move + pause
    return np.radians(out), t0


def _object(kind: str, folder: Path) -> tuple[str, str, str, float]:
    """(asset xml, geom xml, session [object] toml, half width along x [m])."""
    if kind == "box":
        return ("", '<geom name="obj" type="box" size="0.02 0.02 0.05" mass="0.1"/>',
                'primitive = "box"\nextents = [0.04, 0.04, 0.10]', 0.02)  # fmt: skip
    if kind == "cylinder":
        return ("", '<geom name="obj" type="cylinder" size="0.03 0.05" mass="0.1"/>',
                'primitive = "cylinder"\nradius = 0.03\nheight = 0.10', 0.03)  # fmt: skip
    shutil.copy(MESH, folder / "object.stl")
    asset = f'<mesh name="m" file="{MESH}"/>'
    return asset, '<geom name="obj" type="mesh" mesh="m" mass="0.2"/>', 'mesh = "object.stl"', 0.0


def record(kind: str, out: Path, *, small: bool = False) -> Path:
    folder = out / kind
    folder.mkdir(parents=True, exist_ok=True)
    asset, geom, obj_toml, half = _object(kind, folder)
    T0 = np.eye(4)
    T0[:3, 3] = (0.0, -0.06, 0.10)
    # tips: two pairs facing each other along palm x, at z = +-25 mm on the object's axis
    zs = (0.025, -0.025)
    fingers = ("ff", "mf", "th", "rf")
    sides = (1.0, 1.0, -1.0, -1.0)
    if kind == "mesh":
        m0 = mujoco.MjModel.from_xml_string(
            f"<mujoco><asset>{asset}</asset><worldbody><body>{geom}</body></worldbody></mujoco>"
        )
        # find the surface along x by a ray at each tip height
        d0 = mujoco.MjData(m0)
        mujoco.mj_forward(m0, d0)
        halves = []
        for sgn, z in zip(sides, zs + zs, strict=True):
            gid = np.zeros(1, dtype=np.int32)
            dist = mujoco.mj_ray(m0, d0, np.array([sgn * 0.2, 0.0, z]),
                                 np.array([-sgn, 0.0, 0.0]), None, 1, -1, gid)  # fmt: skip
            halves.append(0.2 - dist)
    else:
        halves = [half] * 4
    c_obj = np.array(
        [[s * (h + TIP_R), 0.0, z] for s, h, z in zip(sides, halves, zs + zs, strict=True)]
    )
    c0 = c_obj + T0[:3, 3]
    bodies, acts = [], []
    for f, c in zip(fingers, c0, strict=True):
        j = "".join(f'<joint name="{f}{a}" type="slide" axis="{ax}" damping="15"/>'
                    for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1")))  # fmt: skip
        bodies.append(f'<body name="{f}" pos="{c[0]} {c[1]} {c[2]}" gravcomp="1">{j}'
                      f'<geom name="{f}" type="sphere" size="{TIP_R}" mass="0.03"/>'
                      "</body>")  # fmt: skip
        acts += [f'<position joint="{f}{a}" kp="{KP}"/>' for a in "xyz"]
    xml = f"""<mujoco><option timestep="0.001" gravity="0 -9.81 0" cone="elliptic" impratio="10"/>
<default><geom friction="1 0.005 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"/></default>
<asset>{asset}</asset><worldbody>
<body name="object" pos="{T0[0, 3]} {T0[1, 3]} {T0[2, 3]}"><freejoint/>{geom}</body>
{"".join(bodies)}</worldbody><actuator>{"".join(acts)}</actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    obj_g = model.geom("obj").id
    tip_g = {model.geom(f).id: i for i, f in enumerate(fingers)}
    tip_b = [model.body(f).id for f in fingers]
    rate = 50.0 if small else 100.0
    _, end = _angle(np.zeros(1), small)
    duration = end + (0.0 if small else 0.5)
    dt = model.opt.timestep
    n_settle = 300
    n = n_settle + int(round(duration / dt))
    every = int(round(1.0 / (rate * dt)))
    inward = -np.sign(c_obj[:, :1]) * np.array([[1.0, 0.0, 0.0]])  # towards the axis
    f6 = np.zeros(6)
    rows_c, rows_g = [], []
    T_first = None
    for step in range(n + 1):
        t = (step - n_settle) * dt
        th = _angle(np.array([max(t, 0.0)]), small)[0][0]
        Rz = np.array(
            [[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1]]
        )
        ramp = min(1.0, step / 100.0)
        model.opt.gravity[:] = (0.0, -9.81 * min(1.0, max(0.0, (step - 100) / 100.0)), 0.0)
        target = (c_obj + ramp * SQUEEZE * inward) @ Rz.T + T0[:3, 3] - c0
        data.ctrl[:] = target.ravel()
        mujoco.mj_step(model, data)
        if step < n_settle or (step - n_settle) % every:
            continue
        T = np.eye(4)
        T[:3, :3] = data.xmat[model.body("object").id].reshape(3, 3)
        T[:3, 3] = data.xpos[model.body("object").id]
        if T_first is None:
            T_first = T
        rows_g.append((t, *T[:3, 3], *_quat_from_R(T[:3, :3])))
        acc: dict[int, list[np.ndarray]] = {}
        for ci in range(data.ncon):
            c = data.contact[ci]
            g1, g2 = int(c.geom1), int(c.geom2)
            if obj_g not in (g1, g2):
                continue
            i = tip_g.get(g2 if g1 == obj_g else g1)
            if i is None:
                continue
            mujoco.mj_contactForce(model, data, ci, f6)
            fr = c.frame.reshape(3, 3)
            f_on_g2 = fr.T @ f6[:3]
            n_out = fr[0] if g1 == obj_g else -fr[0]  # the object's outward normal
            f_on_obj = f_on_g2 if g2 == obj_g else -f_on_g2  # the force on the object
            acc.setdefault(i, []).append(np.concatenate([c.pos, n_out, f_on_obj, [f6[0]]]))
        for i in sorted(acc):
            a = np.array(acc[i])
            w = np.maximum(a[:, 9], 0.0)
            if w.sum() <= 0:
                continue
            p = (a[:, :3] * w[:, None]).sum(0) / w.sum()
            nrm = a[:, 3:6].sum(0)
            nrm /= np.linalg.norm(nrm)
            f = a[:, 6:9].sum(0)
            centre = data.xpos[tip_b[i]]
            s = TIP_R * (p - centre) / np.linalg.norm(p - centre)
            rows_c.append((t, fingers[i], *(centre + s), *s, 1.0, 0.0, 0.0, 0.0, *nrm, *f))
    assert T_first is not None
    Tm = (
        "[\n"
        + ",\n".join("    [" + ", ".join(f"{v:.9g}" for v in r) + "]" for r in T_first)
        + "\n]"
    )
    (folder / "session.toml").write_text(
        f'format = "workbench-session"\nversion = 1\nname = "foreign_{kind}"\n'
        f"manipulation_axis = [0, 0, 1]\n\n[object]\n{obj_toml}\n\n[initial]\n"
        f"T_palm_object = {Tm}\n\n[tactile]\nrate_hz = {rate}\n\n[meta]\n"
        f'tool = "scripts/foreign_sessions.py: standalone MuJoCo {mujoco.__version__}, '
        f'four slide-joint sphere tips, no workbench code"\nsmall = {str(small).lower()}\n'
    )
    with open(folder / "contacts.csv", "w") as fh:
        fh.write("t,finger,x,y,z,sx,sy,sz,sqw,sqx,sqy,sqz,nx,ny,nz,fx,fy,fz\n")
        for r in rows_c:
            fh.write(f"{r[0]:.6f},{r[1]}," + ",".join(f"{v:.9g}" for v in r[2:]) + "\n")
    with open(folder / "ground_truth.csv", "w") as fh:
        fh.write("t,x,y,z,qw,qx,qy,qz\n")
        for r in rows_g:
            fh.write(f"{r[0]:.6f}," + ",".join(f"{v:.9g}" for v in r[1:]) + "\n")
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--objects", default="box,cylinder,mesh")
    ap.add_argument("--small", action="store_true", help="a 3 s protocol at 50 Hz")
    args = ap.parse_args()
    for kind in args.objects.split(","):
        if kind not in ("box", "cylinder", "mesh"):
            raise SystemExit(f"--objects: expected names from box,cylinder,mesh, got {kind!r}")
        print(f"wrote {record(kind, args.out, small=args.small)}")


if __name__ == "__main__":
    main()
