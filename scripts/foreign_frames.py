"""Frames of a marked box rendered by "another engine": MuJoCo's own renderer, no workbench code.

A box (40 x 40 x 100 mm) carries an ArUco label (DICT_4X4_50 id 2, 24 mm black square, one
module of white quiet zone: the box scene's ``box_side`` marker, markers/markers.toml) on its
-y face, 30 mm off centre along the long axis. It turns about its long axis (world x)
0 / +25 / 0 / -25 / 0 deg (minimum-jerk moves with pauses, the Fig. 5 protocol), seen by a fixed
640 x 480 pinhole camera with the box scene's intrinsics (fx = fy = 525 px, principal point
(319.5, 239.5), no distortion) 0.40 m away, 20 deg above the label's normal at rest, so the
label is seen at 20 deg at rest, 45 deg at +25 and nearly head-on at -25. Two "fingers" (a
capsule with a round tip, radius 8 mm, and a fingertip sphere, radius 9 mm) ride with the box
a few millimetres off its face: the capsule crosses the label twice, the sphere dips onto
its top border and a corner and otherwise hovers just above the label, in view. The light
over the box dims and brightens (+-35 %) and the fingers cast shadows.

The pose is set kinematically (``mj_forward``: the engine is a scene graph here, nothing is
simulated); MuJoCo's offscreen renderer (OpenGL via EGL or OSMesa, 4x multisampling, its own
lighting, shadows and texture filtering) draws the frames. Ground truth comes from the engine:
``T_camera_marker`` from the label's site and the camera (OpenCV axes), and the label's
visibility from a segmentation render: ``hidden_fraction`` of the label's pixels covered by a
finger, ``full_view`` when no finger pixel lies on the label or within 2 px of it.

Output folder:

- ``frames/NNNNNN.png`` (RGB) and ``frames/frames.csv`` (``t,file``);
- ``camera.yml``: OpenCV ``cv::FileStorage`` calibration (``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``);
- ``marker.json``: dictionary, id, size [m] (black square), margin in modules;
- ``ground_truth.csv``: per frame ``frame,t,file,angle_deg,x,y,z,qw,qx,qy,qz`` (T_camera_marker,
  metres, OpenCV camera axes, ArUco marker axes), ``hidden_fraction,full_view,view_angle_deg,
  light``;
- ``marker.png``: the label texture.

    MUJOCO_GL=egl python scripts/foreign_frames.py --out DIR [--small] [--fps 30]

Without ``MUJOCO_GL`` set, the script tries ``egl`` then ``osmesa`` (each in a child process, so
a backend that fails to load cannot poison this one) and uses the first that renders.
``--small``: a 3.8 s protocol (0.5 s moves, 0.3 s pauses; 115 frames at 30 Hz) for tests.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

W, H = 640, 480
FX = FY = 525.0
CX, CY = 319.5, 239.5
DICTIONARY, MARKER_ID, SIZE, BITS, MARGIN = "DICT_4X4_50", 2, 0.024, 4, 1
MODULE = SIZE / (BITS + 2)
HALF_LABEL = 0.5 * SIZE + MARGIN * MODULE  # 16 mm
BOX_HALF = (0.05, 0.02, 0.02)  # long axis along world x
LABEL_U = 0.03  # label centre along the long axis [m]
GAP = 0.0002  # label lifted off the face [m]
DISTANCE, ELEVATION_DEG, AZIMUTH_DEG = 0.40, 20.0, 4.0
FINGER_R, TIP_R = 0.008, 0.009

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 1"/>'
    '<geom type="sphere" size=".1"/></worldbody></mujoco>')
d = mujoco.MjData(m); mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 32, 32); r.update_scene(d); img = r.render()
assert img.shape == (32, 32, 3) and img.max() > 0
print("ok")
"""


def pick_backend() -> str | None:
    """The MuJoCo GL backend to use: $MUJOCO_GL when set, else the first of egl, osmesa that
    renders in a child process; None when none does."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    for gl in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": gl, "PYOPENGL_PLATFORM": gl}
        try:
            r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True,
                               text=True, timeout=120)  # fmt: skip
        except subprocess.TimeoutExpired:
            continue
        if r.returncode == 0 and r.stdout.strip().endswith("ok"):
            return gl
    return None


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def protocol(t: np.ndarray, small: bool) -> tuple[np.ndarray, float]:
    """The box's turn [deg] at times ``t`` [s]: 0 / +25 / 0 / -25 / 0 (Fig. 5), and the end."""
    start, move, pause = (0.4, 0.5, 0.3) if small else (1.0, 2.0, 2.5)
    out = np.zeros_like(t)
    prev, t0 = 0.0, start
    for target in (25.0, 0.0, -25.0, 0.0):
        out = np.where(t >= t0, prev + (target - prev) * _min_jerk((t - t0) / move), out)
        prev, t0 = target, t0 + move + pause
    return out, t0


def _bump(s: float, a: float, b: float) -> float:
    """0 outside [a, b], rising to 1 and back (minimum jerk) over the window's first and last
    thirds."""
    if s <= a or s >= b:
        return 0.0
    k = (s - a) / (b - a)
    return float(_min_jerk(np.array(3.0 * min(k, 1.0 - k)))) if k < 1 / 3 or k > 2 / 3 else 1.0


def fingers(s: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the capsule finger's tip and the fingertip sphere are at run fraction ``s`` in
    [0, 1], in label coordinates (u along the marker's x, v along its y, w off the face) [m]."""
    hl = HALF_LABEL
    # the capsule: parked beside the label (out of it), crossing it twice
    cap = np.array([-0.045, -0.002, FINGER_R + 0.003])
    for a, b, v, sign in ((0.12, 0.30, -0.004, 1.0), (0.58, 0.76, 0.006, -1.0)):
        if a < s < b:
            k = (s - a) / (b - a)
            cap = np.array([sign * (-0.045 + 0.09 * float(_min_jerk(np.array(k)))), v,
                            FINGER_R + 0.003])  # fmt: skip
    # the sphere: hovering over the face above the label (seen beside its top edge, whatever
    # the view: 7 mm plus its height beyond the edge); dips onto the top border, later onto
    # the top-right corner
    w_rest = TIP_R + 0.004
    rest = np.array([0.002, hl + TIP_R + 0.007 + w_rest, w_rest])
    dip1 = np.array([-0.002, hl - 0.6 * TIP_R, TIP_R + 0.002])
    dip2 = np.array([hl - 0.4 * TIP_R, hl - 0.4 * TIP_R, TIP_R + 0.002])
    tip = rest.copy()
    for a, b, p in ((0.40, 0.50, dip1), (0.84, 0.93, dip2)):
        f = _bump(s, a, b)
        if f > 0:
            tip = rest + f * (p - rest)
    return cap, tip


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R_world_camera with OpenCV axes (x right, y down, z forward)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def build_xml(
    texture_png: Path, *, samples: int = 4, distance: float = DISTANCE
) -> tuple[str, np.ndarray, np.ndarray]:
    """The MJCF model (``samples``: multisampling, 0 for aliased edges; the camera
    ``distance`` [m] from the label), the camera's position and R_world_camera (OpenCV axes)."""
    hb = BOX_HALF
    y_face = -hb[1]
    hl = HALF_LABEL
    # label slab in the box body's coordinates: top face at y_face - GAP, 8 vertices
    xs = (LABEL_U - hl, LABEL_U + hl)
    zs = (-hl, hl)
    verts, tex = [], []
    for yy in (y_face - GAP, y_face + 0.0005):  # top (outside), bottom (inside the box)
        for zz, vv in ((zs[1], 0.0), (zs[0], 1.0)):  # texture row 0 (v = 0) at the top
            for xx, uu in ((xs[0], 0.0), (xs[1], 1.0)):
                verts.append((xx, yy, zz))
                tex.append((uu, vv))
    # vertices: 0 TL, 1 TR, 2 BL, 3 BR (outside), 4-7 the same inside; faces outward (ccw)
    faces = [(0, 2, 3), (0, 3, 1), (4, 5, 7), (4, 7, 6), (0, 1, 5), (0, 5, 4),
             (2, 6, 7), (2, 7, 3), (0, 4, 6), (0, 6, 2), (1, 3, 7), (1, 7, 5)]  # fmt: skip
    vstr = " ".join(f"{v:.6f}" for p in verts for v in p)
    tstr = " ".join(f"{v:.6f}" for p in tex for v in p)
    fstr = " ".join(str(i) for f in faces for i in f)
    # camera: 0.40 m from the label's centre, ELEVATION above its normal (-y), AZIMUTH aside
    c = np.array([LABEL_U, y_face, 0.0])
    el, az = math.radians(ELEVATION_DEG), math.radians(AZIMUTH_DEG)
    d = np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
    eye = c + distance * d
    target = c + np.array([-0.01, 0.0, 0.012])  # the label a little off the image centre
    R = _look_at(eye, target, np.array([0.0, 0.0, 1.0]))
    x_axis, up_axis = R[:, 0], -R[:, 1]
    fovy = math.degrees(2.0 * math.atan(0.5 * H / FY))
    xml = f"""<mujoco model="foreign_frames">
<visual><global offwidth="{W}" offheight="{H}"/>
<quality shadowsize="2048" offsamples="{int(samples)}"/>
<headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/></visual>
<asset>
<texture name="aruco" type="2d" file="{texture_png}"/>
<material name="label" texture="aruco" specular="0.15" shininess="0.3"/>
<material name="card" rgba="0.72 0.6 0.42 1" specular="0.1"/>
<material name="skin" rgba="0.85 0.68 0.58 1" specular="0.2"/>
<texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.3 0.3 0.33"
 width="256" height="256"/>
<material name="floor" texture="grid" texrepeat="8 8"/>
<mesh name="label" vertex="{vstr}" texcoord="{tstr}" face="{fstr}"/>
</asset>
<worldbody>
<light name="key" pos="0.05 -0.45 0.55" dir="0 0.55 -0.6" directional="false" diffuse="0.7 0.7 0.7"
 specular="0.2 0.2 0.2" castshadow="true" cutoff="60" exponent="2"/>
<geom name="floor" type="plane" pos="0 0.25 -0.12" size="1 1 0.01" material="floor"
 contype="0" conaffinity="0"/>
<camera name="cam" pos="{eye[0]:.6f} {eye[1]:.6f} {eye[2]:.6f}"
 xyaxes="{" ".join(f"{v:.9f}" for v in (*x_axis, *up_axis))}"
 fovy="{fovy:.9f}"/>
<body name="box">
<joint name="turn" type="hinge" axis="1 0 0"/>
<geom name="box" type="box" size="{hb[0]} {hb[1]} {hb[2]}" material="card" contype="0"
 conaffinity="0"/>
<geom name="label" type="mesh" mesh="label" material="label" contype="0" conaffinity="0"
 mass="0.001"/>
<site name="marker" group="5" pos="{LABEL_U} {y_face - GAP} 0"
 quat="0.7071067811865476 0.7071067811865476 0 0"/>
</body>
<body name="capsule" mocap="true">
<geom name="capsule" type="capsule" fromto="0 0 0 0 0.07 0" size="{FINGER_R}" material="skin"
 group="2" contype="0" conaffinity="0"/>
</body>
<body name="tip" mocap="true">
<geom name="tip" type="sphere" size="{TIP_R}" material="skin" group="2" contype="0"
 conaffinity="0"/>
<geom name="tip_link" type="capsule" fromto="0 0 0 0 0.035 0" size="{TIP_R * 0.85}"
 material="skin" group="2" contype="0" conaffinity="0"/>
</body>
</worldbody>
</mujoco>"""
    return xml, eye, R


def marker_texture(path: Path, px_per_module: int = 64) -> None:
    import cv2

    dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    inner = cv2.aruco.generateImageMarker(dic, MARKER_ID, (BITS + 2) * px_per_module, borderBits=1)
    img = cv2.copyMakeBorder(inner, *([MARGIN * px_per_module] * 4), cv2.BORDER_CONSTANT,
                             value=255)  # fmt: skip
    cv2.imwrite(str(path), img)


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q if q[0] >= 0 else -q


def record(
    out: Path,
    *,
    small: bool = False,
    fps: float = 30.0,
    lighting: bool = True,
    samples: int = 4,
    distance: float = DISTANCE,
) -> Path:
    """Render the corpus into ``out`` (see the module docstring); returns ``out``."""
    import cv2
    import mujoco

    out.mkdir(parents=True, exist_ok=True)
    (out / "frames").mkdir(exist_ok=True)
    tex = out / "marker.png"
    marker_texture(tex)
    xml, _, _ = build_xml(tex.resolve(), samples=samples, distance=distance)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, H, W)
    opt_all = mujoco.MjvOption()
    opt_bare = mujoco.MjvOption()
    opt_bare.geomgroup[2] = 0  # the fingers hidden: the label's unoccluded footprint
    label_g = model.geom("label").id
    box_g = model.geom("box").id
    finger_g = {model.geom(n).id for n in ("capsule", "tip", "tip_link")}
    site = model.site("marker").id
    cam = model.camera("cam").id
    key = model.light("key").id
    diffuse0 = model.light_diffuse[key].copy()
    cap_mocap = model.body_mocapid[model.body("capsule").id]
    tip_mocap = model.body_mocapid[model.body("tip").id]
    _, end = protocol(np.zeros(1), small)
    duration = end + (0.2 if small else 0.5)
    n = int(math.floor(duration * fps)) + 1
    ts = np.arange(n) / fps
    angles, _ = protocol(ts, small)
    flip = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera axes (y up, looking along -z) -> OpenCV
    kernel = np.ones((5, 5), np.uint8)
    rows = []
    frames_csv = ["t,file"]
    for i, (t, ang) in enumerate(zip(ts, angles, strict=True)):
        s = float(t / duration)
        data.qpos[model.joint("turn").qposadr[0]] = math.radians(float(ang))
        mujoco.mj_kinematics(model, data)
        # fingers in label coordinates (u, v, w) -> world, riding with the label
        R_site = data.site_xmat[site].reshape(3, 3)
        p_site = data.site_xpos[site]
        cap, tip = fingers(s)
        data.mocap_pos[cap_mocap] = p_site + R_site @ cap
        # the capsule runs from its tip along the label's +y (the finger comes from above)
        data.mocap_quat[cap_mocap] = _quat_wxyz(_rot_to(R_site, np.array([0.0, 1.0, 0.35])))
        data.mocap_pos[tip_mocap] = p_site + R_site @ tip
        data.mocap_quat[tip_mocap] = _quat_wxyz(_rot_to(R_site, np.array([0.0, 1.0, 0.6])))
        light = 1.0
        if lighting:
            light = 1.0 + 0.35 * math.sin(2.0 * math.pi * t / (0.45 * duration) + 0.7)
            model.light_diffuse[key] = diffuse0 * light
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=cam, scene_option=opt_all)
        rgb = renderer.render().copy()
        renderer.enable_segmentation_rendering()
        seg = renderer.render()[:, :, 0].copy()
        # ground truth: T_camera_marker (OpenCV camera axes)
        R_wc = data.cam_xmat[cam].reshape(3, 3) @ flip
        p_wc = data.cam_xpos[cam]
        R_cm = R_wc.T @ R_site
        p_cm = R_wc.T @ (p_site - p_wc)
        # the label's box in the image (its corners projected, + 4 px): no finger pixel in it
        # means the label is in full view; else the fingers-hidden segmentation gives the
        # label's whole footprint, to count what they cover
        hl = HALF_LABEL
        sq = np.array([[-hl, hl, 0], [hl, hl, 0], [hl, -hl, 0], [-hl, -hl, 0]])
        pc = sq @ R_cm.T + p_cm
        uv = np.column_stack([FX * pc[:, 0] / pc[:, 2] + CX, FY * pc[:, 1] / pc[:, 2] + CY])
        x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - 4, 0)
        x1, y1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int) + 5, (W, H))
        finger_px = np.isin(seg, list(finger_g))
        if not finger_px[y0:y1, x0:x1].any():
            full, hidden = True, 0.0
            foot_n = int(np.count_nonzero(seg[y0:y1, x0:x1] == label_g))
        else:
            renderer.update_scene(data, camera=cam, scene_option=opt_bare)
            seg0 = renderer.render()[:, :, 0].copy()
            foot = (seg0 == label_g).astype(np.uint8)
            covered = int(np.count_nonzero(foot.astype(bool) & (seg != label_g)))
            near = cv2.dilate(foot, kernel).astype(bool)  # 2 px around the label
            full = not bool(np.any(near & finger_px))
            foot_n = int(foot.sum())
            hidden = covered / max(foot_n, 1)
        renderer.disable_segmentation_rendering()
        if foot_n == 0 or not np.any(seg == box_g):
            raise RuntimeError(f"frame {i}: the box or its label is not in the segmentation")
        view = math.degrees(
            math.acos(min(1.0, abs(float(R_cm[:, 2] @ p_cm)) / np.linalg.norm(p_cm)))
        )
        name = f"{i:06d}.png"
        cv2.imwrite(str(out / "frames" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        frames_csv.append(f"{t:.6f},{name}")
        q = _quat_wxyz(R_cm)
        rows.append([i, f"{t:.6f}", f"frames/{name}", f"{ang:.6f}",
                     *(f"{v:.9f}" for v in p_cm), *(f"{v:.9f}" for v in q),
                     f"{hidden:.6f}", int(full), f"{view:.4f}", f"{light:.4f}"])  # fmt: skip
    renderer.close()
    (out / "frames" / "frames.csv").write_text("\n".join(frames_csv) + "\n")
    with open(out / "ground_truth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "t", "file", "angle_deg", "x", "y", "z", "qw", "qx", "qy", "qz",
                    "hidden_fraction", "full_view", "view_angle_deg", "light"])  # fmt: skip
        w.writerows(rows)
    fs = cv2.FileStorage(str(out / "camera.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("camera_matrix", np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]]))
    fs.write("distortion_coefficients", np.zeros((1, 5)))
    fs.release()
    (out / "marker.json").write_text(json.dumps(
        {"dictionary": DICTIONARY, "id": MARKER_ID, "size": SIZE, "margin_modules": MARGIN,
         "renderer": f"MuJoCo {mujoco.__version__} offscreen ({os.environ.get('MUJOCO_GL')})",
         "fps": fps, "samples": samples, "distance_m": distance, "lighting": lighting,
         "small": small}, indent=2) + "\n")  # fmt: skip
    return out


def _rot_to(R_site: np.ndarray, axis_label: np.ndarray) -> np.ndarray:
    """A world rotation whose +y axis is ``axis_label`` (label coordinates) and whose z is as
    near the label's normal as that allows."""
    y = R_site @ (axis_label / np.linalg.norm(axis_label))
    z = R_site[:, 2] - (R_site[:, 2] @ y) * y
    z /= np.linalg.norm(z)
    return np.column_stack([np.cross(y, z), y, z])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--small", action="store_true", help="a 3.8 s protocol (tests)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--no-lighting", action="store_true", help="keep the light constant")
    ap.add_argument("--samples", type=int, default=4, help="multisampling (0: aliased edges)")
    ap.add_argument("--distance", type=float, default=DISTANCE, help="camera to label [m]")
    args = ap.parse_args(argv)
    gl = pick_backend()
    if gl is None:
        print("no MuJoCo GL backend renders here (tried egl, osmesa)", file=sys.stderr)
        return 3
    if os.environ.get("MUJOCO_GL") != gl:
        # the backend is chosen when mujoco's renderer is first imported: run in a child
        env = {**os.environ, "MUJOCO_GL": gl, "PYOPENGL_PLATFORM": gl}
        return subprocess.call([sys.executable, __file__, *sys.argv[1:]], env=env)
    if gl in ("egl", "osmesa"):
        os.environ["PYOPENGL_PLATFORM"] = gl  # mujoco's backend and PyOpenGL's must agree
    out = record(
        args.out,
        small=args.small,
        fps=args.fps,
        lighting=not args.no_lighting,
        samples=args.samples,
        distance=args.distance,
    )
    print(f"{out}: frames rendered by MuJoCo ({gl})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
