"""``workbench markers --out DIR``: marker images and a printable sheet at true scale.

For every marker of the registry (default ``markers/markers.toml``) it writes
``DIR/<name>_<dictionary>_id<id>.png`` (the marker with its white quiet zone, one image pixel
per ``--dpi`` dot, so printed at that resolution it has its true size) and ``DIR/sheet.pdf``
plus ``DIR/sheet.png`` (A4 portrait at ``--dpi``): each marker at true size with its name, id,
dictionary and size printed beside it, a 50 mm scale bar to check the print scale (print at
100 %, "actual size", no fit-to-page), and cut lines around each label.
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


def run(args: argparse.Namespace) -> int:
    from . import check_out_dir

    names = [n.strip() for n in args.names.split(",")] if args.names else None
    check_out_dir(args.out)
    paths = write_markers(args.out, registry=args.registry, dpi=args.dpi, names=names)
    for p in paths:
        print(p)
    dpi_png = min(args.dpi, 300)
    print(
        f"sheet.pdf is A4 at true scale; sheet.png is page 1 at {dpi_png} dpi; "
        f"marker PNGs at {args.dpi} dpi"
    )
    return 0
