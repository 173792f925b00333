"""``workbench bench``: every speed figure of the project, each beside its same-run baseline.

Each part of the workbench contributes a function returning rows
``{"section", "name", "value", "unit", "baseline_name", "baseline_value", "target", "note"}``;
this module runs them and prints one table. A part whose optional dependency is missing (no
OpenGL for rendering, say) prints why it was skipped instead of failing the whole run.
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from typing import Any

#: (section, module, function) in the order printed.
SECTIONS: tuple[tuple[str, str, str], ...] = (
    ("tactile", "workbench.tactile.bench", "bench_tactile"),
    ("estimators", "workbench.tactile.bench", "bench_estimators"),
    ("sweep", "workbench.study", "bench_sweep"),
    ("replay", "workbench.session", "bench_replay"),
    ("vision", "workbench.vision.bench", "bench_vision"),
    ("viewer", "workbench.viewer.bench", "bench_viewer"),
    ("physics", "workbench.physics.bench", "bench_physics"),
)


def collect(
    *, only: set[str] | None = None, quick: bool = False, echo: bool = True
) -> tuple[list[dict[str, Any]], list[str]]:
    rows: list[dict[str, Any]] = []
    skipped: list[str] = []
    for section, module, func in SECTIONS:
        if only and section not in only:
            continue
        try:
            f = getattr(importlib.import_module(module), func)
        except (ImportError, AttributeError) as e:
            skipped.append(f"{section}: not available ({e})")
            continue
        if echo:
            print(f"[bench] {section} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            got = f(quick=quick)
        except Exception as e:  # report and carry on: one part must not hide the others
            skipped.append(f"{section}: failed: {type(e).__name__}: {e}")
            continue
        for r in got:
            r.setdefault("section", section)
        rows.extend(got)
        if echo:
            print(f"[bench] {section} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return rows, skipped


def _fmt(v: Any) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, float):
        if abs(v) >= 100:
            return f"{v:,.0f}"
        if abs(v) >= 1:
            return f"{v:.2f}"
        return f"{v:.3g}"
    return str(v)


def format_table(rows: list[dict[str, Any]]) -> str:
    head = ("section", "figure", "value", "unit", "baseline (same run)", "ratio", "target")
    table = [head]
    for r in rows:
        b = r.get("baseline_value")
        ratio = ""
        if isinstance(b, int | float) and b and isinstance(r.get("value"), int | float):
            ratio = f"{r['value'] / b:.2f}x"
        base = f"{r.get('baseline_name', '')}: {_fmt(b)}" if r.get("baseline_name") else ""
        table.append(
            (
                r.get("section", ""),
                r["name"],
                _fmt(r["value"]),
                r.get("unit", ""),
                base,
                ratio,
                r.get("target", ""),
            )
        )
    widths = [max(len(str(row[i])) for row in table) for i in range(len(head))]
    lines = []
    for k, row in enumerate(table):
        lines.append("  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    notes = [f"  {r['name']}: {r['note']}" for r in rows if r.get("note")]
    if notes:
        lines += ["", "notes:", *notes]
    return "\n".join(lines)


def main(*, only: set[str] | None = None, quick: bool = False, json_out: str | None = None) -> int:
    rows, skipped = collect(only=only, quick=quick)
    print(format_table(rows))
    for s in skipped:
        print(f"skipped {s}")
    if json_out:
        with open(json_out, "w") as fh:
            json.dump({"rows": rows, "skipped": skipped}, fh, indent=2, default=float)
    return 0
