"""``DIR/summary.png``: each metric against each axis of the study, one line per source.

A panel per (metric, axis): the x axis is the axis' values (numeric axes to scale, others as
categories; the scene file is an axis when the study has several), the y axis the metric's
mean over every other cell with that value (all other axes, scenes and replicates; only the
cells of grids that have the axis), the bar
one standard deviation of those cells, one line per source (``tactile_<estimator>``,
``vision``, ``fused``) for metrics written with ``{source}``.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from .spec import StudySpec

__all__ = ["plot_summary"]

MAX_METRICS = 4
MAX_AXES = 6


def _num(s: str) -> float | None:
    try:
        v = float(s)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _label(s: str) -> str:
    try:
        v = json.loads(s)
    except json.JSONDecodeError:
        return s
    if isinstance(v, list):
        return "+".join(str(x) for x in v)
    return s


def plot_summary(spec: StudySpec, results_csv: str | Path, path: str | Path) -> Path | None:
    """Write the summary figure of ``results_csv``; returns its path (None: nothing to plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(results_csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("status") == "ok"]
    if not rows:
        return None
    axes = [k for k in spec.axis_keys if len({r[k] for r in rows} - {""}) > 1]
    if len({r["scene"] for r in rows}) > 1:
        axes.append("scene")
    if not axes:
        axes = ["replicate"]
    axes = axes[:MAX_AXES]
    columns = list(rows[0])
    panels: list[tuple[str, list[tuple[str, str]]]] = []  # (metric title, [(label, column)])
    for m in spec.metrics:
        if "{source}" in m:
            pre, post = m.split("{source}", 1)
            lines = [
                (c[len(pre) : len(c) - len(post)] if post else c[len(pre) :], c)
                for c in columns
                if c.startswith(pre) and c.endswith(post) and len(c) > len(pre) + len(post)
            ]
            title = m.replace("sources.{source}.", "")
        else:
            lines = [(m.rsplit(".", 2)[-2] if m.count(".") >= 2 else m, m)] if m in columns else []
            title = m.replace("sources.", "")
        lines = [(lab, c) for lab, c in lines if any(_num(r[c]) is not None for r in rows)]
        if lines:
            panels.append((title, lines))
    panels = panels[:MAX_METRICS]
    if not panels:
        return None
    fig, grid = plt.subplots(
        len(panels),
        len(axes),
        figsize=(3.6 * len(axes) + 1.0, 2.8 * len(panels) + 0.6),
        squeeze=False,
    )
    for i, (title, lines) in enumerate(panels):
        for j, ax_key in enumerate(axes):
            ax = grid[i][j]
            sub = [r for r in rows if r[ax_key] != ""]  # cells of grids with this axis
            values = list(dict.fromkeys(r[ax_key] for r in sub))
            numeric = all(_num(v) is not None for v in values)
            if numeric:
                values.sort(key=lambda v: _num(v))  # type: ignore[arg-type, return-value]
                xs: list[Any] = [_num(v) for v in values]
            else:
                xs = list(range(len(values)))
            for label, col in lines:
                means: list[float] = []
                stds: list[float] = []
                for v in values:
                    got = [_num(r[col]) for r in sub if r[ax_key] == v]
                    ys = [y for y in got if y is not None]
                    if ys:
                        mu = sum(ys) / len(ys)
                        means.append(mu)
                        stds.append(math.sqrt(sum((y - mu) ** 2 for y in ys) / len(ys)))
                    else:
                        means.append(float("nan"))
                        stds.append(0.0)
                ax.errorbar(xs, means, yerr=stds, marker="o", ms=4, capsize=3, label=label)
            if not numeric:
                ax.set_xticks(xs)
                ax.set_xticklabels([_label(v) for v in values], rotation=20, fontsize=7)
            ax.set_xlabel(ax_key, fontsize=8)
            if j == 0:
                ax.set_ylabel(title, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if i == 0 and j == len(axes) - 1:
                ax.legend(fontsize=7, loc="best")
    n = len(rows)
    fig.suptitle(
        f"{spec.name}: {n} cells; mean over the other axes and replicates, bar = 1 std",
        fontsize=10,
    )
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
