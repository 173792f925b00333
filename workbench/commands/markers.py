"""``workbench markers --out DIR``: marker images and a printable sheet at true scale.

For every marker of the registry (default ``markers/markers.toml``) it writes
``DIR/<name>_<dictionary>_id<id>.png`` (the marker with its white quiet zone, one image pixel
per ``--dpi`` dot, so printed at that resolution it has its true size) and ``DIR/sheet.pdf``
plus ``DIR/sheet.png`` (A4 portrait at ``--dpi``): each marker at true size with its name, id,
dictionary and size printed beside it, a 50 mm scale bar to check the print scale (print at
100 %, "actual size", no fit-to-page), and cut lines around each label.

With ``--scene SCENE.toml`` it prints the scene's marker set (``[[markers]]``, or its one
``[marker]``) for its object instead: ``DIR/face_<face>.png`` per face of the object that
carries a label and ``DIR/sheets.pdf`` (one page per face), each the face's outline at true
scale with every label drawn where the scene puts it (position and in-plane turn, as seen
from outside the object), its id and dictionary, and a scale bar: print at 100 %, cut along
the outline and stick it on that face. Faces: a box's six; a cylinder's side (unrolled: arc
length from the object's +x, height along its axis) and its two caps; other objects: the six
axis directions the labels face.
"""

from __future__ import annotations

import argparse
from pathlib import Path

A4_MM = (210.0, 297.0)
MARGIN_MM = 15.0
GAP_MM = 12.0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "markers",
        help="write marker PNGs and a printable sheet at true scale",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--scene",
        type=Path,
        default=None,
        help="print this scene's marker set, a sheet per face of its object",
    )
    p.add_argument(
        "--registry",
        type=Path,
        default=None,
        help="marker registry TOML (default: markers/markers.toml of the repository)",
    )
    p.add_argument("--dpi", type=int, default=600, help="print resolution [dots per inch] (600)")
    p.add_argument(
        "--names", default=None, help="comma-separated registry entries to include (default: all)"
    )
    p.set_defaults(func=run)


def default_registry() -> Path:
    """``markers/markers.toml`` next to the package (the repository layout)."""
    return Path(__file__).resolve().parents[2] / "markers" / "markers.toml"


def marker_png(definition, dpi: int):  # -> uint8 image
    """The marker with its quiet zone, sampled at ``dpi`` (true size when printed at it)."""
    import cv2

    from ..markers import marker_image

    # Render with big modules, then resample to the print resolution (nearest: crisp edges).
    img = marker_image(
        definition.dictionary, definition.id, module_px=64, margin_modules=definition.margin_modules
    )
    side_px = max(1, int(round(definition.label_size / 0.0254 * dpi)))
    return cv2.resize(img, (side_px, side_px), interpolation=cv2.INTER_NEAREST)


def write_markers(
    out: Path, *, registry: Path | None = None, dpi: int = 600, names: list[str] | None = None
) -> list[Path]:
    """Write the PNGs and the sheet; return the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages
    from PIL import Image

    from ..markers import load_markers, marker_image

    if dpi < 72 or dpi > 2400:
        raise ValueError(f"--dpi: expected 72..2400 dots per inch, got {dpi}")
    reg_path = registry or default_registry()
    reg = load_markers(reg_path)
    if names:
        missing = [n for n in names if n not in reg]
        if missing:
            raise ValueError(f"--names: {reg_path} has no markers {missing}; it has {sorted(reg)}")
        reg = {n: reg[n] for n in names}
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, d in reg.items():
        p = out / f"{name}_{d.dictionary}_id{d.id}.png"
        # PIL stores the resolution (pHYs), so image viewers print it at true size.
        Image.fromarray(marker_png(d, dpi)).save(p, dpi=(dpi, dpi))
        written.append(p)

    # Sheet: A4 in millimetres, one label per row block, laid out top to bottom in columns.
    W, H = A4_MM
    pages: list[list[tuple[str, object, float, float]]] = [[]]
    x, y, col_w = MARGIN_MM, MARGIN_MM + 25.0, 0.0
    for name, d in reg.items():
        side = d.label_size * 1000.0
        block_w = side + 70.0
        if y + side > H - MARGIN_MM:
            x, y = x + col_w + GAP_MM, MARGIN_MM + 25.0
            col_w = 0.0
        if x + block_w > W - MARGIN_MM:
            pages.append([])
            x, y, col_w = MARGIN_MM, MARGIN_MM + 25.0, 0.0
        pages[-1].append((name, d, x, y))
        y += side + GAP_MM
        col_w = max(col_w, block_w)

    def draw_page(items, page_no: int):
        fig = plt.figure(figsize=(W / 25.4, H / 25.4), dpi=dpi)
        ax = fig.add_axes((0, 0, 1, 1))
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)  # millimetres from the top-left corner
        ax.axis("off")
        ax.text(
            MARGIN_MM,
            MARGIN_MM,
            f"workbench ArUco markers ({reg_path.name}), page {page_no}. Print at 100 % "
            "(actual size, no scaling); check the scale bar.",
            fontsize=8,
            va="top",
        )
        # 50 mm scale bar with 10 mm ticks
        y0 = MARGIN_MM + 10.0
        ax.plot([MARGIN_MM, MARGIN_MM + 50], [y0, y0], color="k", linewidth=1.2)
        for k in range(6):
            xt = MARGIN_MM + 10 * k
            ax.plot([xt, xt], [y0 - 1.5, y0 + 1.5], color="k", linewidth=0.8)
        ax.text(MARGIN_MM + 52, y0, "50 mm", fontsize=7, va="center")
        for name, d, x0, yy in items:
            side = d.label_size * 1000.0
            img = marker_image(d.dictionary, d.id, module_px=32, margin_modules=d.margin_modules)
            ax.imshow(
                img,
                cmap="gray",
                vmin=0,
                vmax=255,
                extent=(x0, x0 + side, yy + side, yy),
                interpolation="nearest",
            )
            # cut line around the quiet zone
            ax.plot(
                [x0, x0 + side, x0 + side, x0, x0],
                [yy, yy, yy + side, yy + side, yy],
                color="0.6",
                linewidth=0.3,
                linestyle="--",
            )
            ax.text(
                x0 + side + 4,
                yy + 2,
                f"{name}\nid {d.id}, {d.dictionary}\nmarker (black square) {d.size * 1000:.1f} mm\n"
                f"label with quiet zone {side:.1f} mm\n{d.description}",
                fontsize=6.5,
                va="top",
                wrap=True,
            )
        return fig

    pdf_path = out / "sheet.pdf"
    with PdfPages(pdf_path) as pdf:
        for i, items in enumerate(pages, 1):
            fig = draw_page(items, i)
            pdf.savefig(fig)
            if i == 1:
                png = out / "sheet.png"
                fig.savefig(png, dpi=min(dpi, 300))
                written.append(png)
            plt.close(fig)
    written.append(pdf_path)
    return written


def _face_layout(surface, markers):  # -> {face: (outline, [(marker, u, v, angle_deg)])}
    """Group the labels by the face they sit on, in that face's 2D frame [m] seen from
    outside; ``outline`` is ("rect", w, h) centred on (0, 0) or ("circle", r)."""
    import math

    import numpy as np

    kind = getattr(surface, "kind", "")
    faces: dict[str, tuple[tuple, list]] = {}
    axes = "xyz"
    lo, hi = np.asarray(surface.to_trimesh().bounds, dtype=float)
    for m in markers:
        T = m.T_object_marker
        p, n, x = T[:3, 3], T[:3, 2], T[:3, 0]
        if kind == "cylinder" and abs(n[2]) < 0.5:
            r, h = float(surface.radius), float(surface.height)
            name = "side"
            outline: tuple = ("rect", 2 * math.pi * r, h)
            phi = math.atan2(p[1], p[0])
            e_u = np.array([-math.sin(phi), math.cos(phi), 0.0])
            e_v = np.array([0.0, 0.0, 1.0])
            u, v = r * phi, float(p[2])
        else:
            a = int(np.argmax(np.abs(n)))
            sign = 1.0 if n[a] > 0 else -1.0
            name = f"{'+' if sign > 0 else '-'}{axes[a]}"
            i, j = [k for k in range(3) if k != a]
            e_u, e_v = np.eye(3)[i], np.eye(3)[j]
            if float(np.cross(e_u, e_v)[a]) * sign < 0:  # seen from outside: keep it unmirrored
                e_u = -e_u
            c = 0.5 * (lo + hi)
            if kind == "cylinder":
                outline = ("circle", float(surface.radius))
            else:
                outline = ("rect", float(hi[i] - lo[i]), float(hi[j] - lo[j]))
            u, v = float((p - c) @ e_u), float((p - c) @ e_v)
        angle = math.degrees(math.atan2(float(x @ e_v), float(x @ e_u)))
        faces.setdefault(name, (outline, []))[1].append((m, u, v, angle))
    return faces


def write_scene_sheets(scene_path: Path, out: Path, *, dpi: int = 600) -> list[Path]:
    """Write a true-scale sheet per labelled face of the scene's object; return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.patches import Circle, Rectangle
    from matplotlib.transforms import Affine2D

    from ..markers import dictionary_bits, marker_image
    from ..scene import load_scene

    if dpi < 72 or dpi > 2400:
        raise ValueError(f"--dpi: expected 72..2400 dots per inch, got {dpi}")
    scene = load_scene(scene_path)
    if not scene.markers:
        raise ValueError(f"--scene: {scene_path} has no [marker] or [[markers]] to print")
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    pdf_path = out / "sheets.pdf"
    margin = 20.0  # mm around the face
    with PdfPages(pdf_path) as pdf:
        for face, (outline, items) in _face_layout(scene.surface, scene.markers).items():
            if outline[0] == "rect":
                w, h = 1000 * outline[1], 1000 * outline[2]
            else:
                w = h = 2000 * outline[1]
            W, H = max(w + 2 * margin, 120.0), h + 2 * margin + 20.0
            fig = plt.figure(figsize=(W / 25.4, H / 25.4), dpi=dpi)
            ax = fig.add_axes((0, 0, 1, 1))
            ax.set_xlim(-W / 2, W / 2)
            ax.set_ylim(-h / 2 - margin, H - h / 2 - margin)  # mm, face centre at the origin
            ax.set_aspect("equal")
            ax.axis("off")
            if outline[0] == "rect":
                ax.add_patch(
                    Rectangle((-w / 2, -h / 2), w, h, fill=False, ec="0.55", lw=0.4, ls="--")
                )
            else:
                ax.add_patch(Circle((0, 0), w / 2, fill=False, ec="0.55", lw=0.4, ls="--"))
            for m, u, v, angle in items:
                bits = dictionary_bits(m.dictionary)
                margin_modules = 1.0
                side = 1000 * m.size * (bits + 2 + 2 * margin_modules) / (bits + 2)
                img = marker_image(m.dictionary, m.id, module_px=32, margin_modules=margin_modules)
                cx, cy = 1000 * u, 1000 * v
                im = ax.imshow(
                    img,
                    cmap="gray",
                    vmin=0,
                    vmax=255,
                    extent=(cx - side / 2, cx + side / 2, cy - side / 2, cy + side / 2),
                    interpolation="nearest",
                )
                im.set_transform(Affine2D().rotate_deg_around(cx, cy, angle) + ax.transData)
                ax.text(
                    cx,
                    cy - side / 2 - 1.0,
                    f"id {m.id}",
                    fontsize=5,
                    color="0.45",
                    ha="center",
                    va="top",
                )
            y_top = h / 2 + 4.0
            ax.text(
                -W / 2 + 5,
                y_top + 12,
                f"{scene.name}: face {face} of the {getattr(scene.surface, 'kind', 'object')}"
                + (" (unrolled: arc length x height)" if face == "side" else "")
                + ". Print at 100 %; cut along the dashed outline.",
                fontsize=6,
                color="0.4",
                va="bottom",
            )
            dicts = sorted({m.dictionary for m, *_ in items})
            ax.text(
                -W / 2 + 5,
                y_top + 8,
                f"{len(items)} labels, {', '.join(dicts)}",
                fontsize=6,
                color="0.4",
                va="bottom",
            )
            bar = 20.0
            ax.plot([-W / 2 + 5, -W / 2 + 5 + bar], [y_top + 3, y_top + 3], color="0.3", lw=1.0)
            ax.text(
                -W / 2 + 7 + bar, y_top + 3, f"{bar:.0f} mm", fontsize=5, color="0.4", va="center"
            )
            png = out / f"face_{face}.png"
            fig.savefig(png, dpi=dpi)
            pdf.savefig(fig)
            plt.close(fig)
            written.append(png)
    written.append(pdf_path)
    return written


def run(args: argparse.Namespace) -> int:
    from . import check_out_dir

    check_out_dir(args.out)
    if args.scene is not None:
        paths = write_scene_sheets(args.scene, args.out, dpi=args.dpi)
        for p in paths:
            print(p)
        print("each face_*.png / sheets.pdf page is true scale: print at 100 % (no fit-to-page)")
        return 0
    names = [n.strip() for n in args.names.split(",")] if args.names else None
    paths = write_markers(args.out, registry=args.registry, dpi=args.dpi, names=names)
    for p in paths:
        print(p)
    dpi_png = min(args.dpi, 300)
    print(
        f"sheet.pdf is A4 at true scale; sheet.png is page 1 at {dpi_png} dpi; "
        f"marker PNGs at {args.dpi} dpi"
    )
    return 0
