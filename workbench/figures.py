"""Figures of a run: :func:`fig5`, drawn like the paper's Fig. 5 (matplotlib, Agg backend).

Fig. 5 (a, b) plots the rotation angle about the manipulation axis over time: ground truth as
green dots, vision as blue stars, the tactile estimate as a red line; (c, d) the correction
factor ``eps = ||R - R~||_F`` (how far the paper's linear solution was from a rotation, Eq 9).
Here one figure holds, for one run:

1. the angle [deg] of every source, with the frames where the marker is partly hidden shaded
   (darker where vision has lost it) and the paper's loss angle (25 deg) marked;
2. the angle error [deg] of every source against ground truth, with the +-1 deg band and the
   paper's tactile range (-3.5..+1.4 deg);
3. the correction factor eps of the ``paper`` estimator (when it ran) and the marker's visible
   fraction.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .episode import RunResult

__all__ = ["fig5"]

_STYLE = {
    "vision_single": dict(
        color="tab:cyan",
        marker="x",
        linestyle="none",
        markersize=4,
        label="vision, the paper's single marker",
    ),
    "vision": dict(
        color="tab:blue", marker="*", linestyle="none", markersize=5, label="vision (ArUco)"
    ),
    "tactile_paper": dict(color="tab:red", linewidth=1.4, label="tactile, paper (Eq 5-14)"),
    "tactile_rigid": dict(color="tab:orange", linewidth=1.2, label="tactile, rigid (Kabsch)"),
    "tactile_robust": dict(color="tab:brown", linewidth=1.0, label="tactile, robust"),
    "fused": dict(
        color="tab:purple", linewidth=1.0, linestyle="--", label="fused (touch + vision)"
    ),
}


def _spans(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    """Time spans [t0, t1] where ``mask`` holds (frame k covers [t_k, t_k+1])."""
    if len(t) == 0:
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out = []
    k = 0
    n = len(t)
    while k < n:
        if mask[k]:
            j = k
            while j + 1 < n and mask[j + 1]:
                j += 1
            out.append((float(t[k]), float(t[j] + dt)))
            k = j + 1
        else:
            k += 1
    return out


def fig5(result: RunResult, path: str | Path, *, gt_dot_period_s: float = 0.2) -> None:
    """Draw the run's Fig. 5 to ``path`` (PNG). Ground truth dots every ``gt_dot_period_s``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .pipeline import OCCLUDED_BELOW, PAPER_REFERENCE, _gt_at, _wrap_deg, angle_about_axis_deg

    ep = result.episode
    axis = np.asarray(ep.manipulation_axis_object, dtype=float)
    T0 = ep.T_palm_object_initial
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True, height_ratios=[3, 2, 1.6])
    ax_a, ax_e, ax_c = axes
    # Occlusion shading (per camera frame)
    vt = result.tracks.get("vision")
    if result.occlusion_t is not None and result.marker_visible_fraction is not None:
        ft = np.asarray(result.occlusion_t)
        v = np.asarray(result.marker_visible_fraction, dtype=float)
        hidden = np.isfinite(v) & (v < OCCLUDED_BELOW)
        lost = ~vt.ok if vt is not None else np.zeros(len(ft), dtype=bool)
        for ax in axes:
            for t0, t1 in _spans(ft, hidden & ~lost):
                ax.axvspan(t0, t1, color="0.85", zorder=0, linewidth=0)
            for t0, t1 in _spans(ft, lost & (hidden | ~np.isfinite(v))):
                ax.axvspan(t0, t1, color="0.7", zorder=0, linewidth=0)
        ax_a.plot([], [], color="0.85", linewidth=8, label="marker partly hidden")
        ax_a.plot([], [], color="0.7", linewidth=8, label="marker hidden, vision lost")
    elif vt is not None:
        for t0, t1 in _spans(vt.t, ~vt.ok):
            for ax in axes:
                ax.axvspan(t0, t1, color="0.8", zorder=0, linewidth=0)
        ax_a.plot([], [], color="0.8", linewidth=8, label="vision lost")
    # Angles
    gt = result.tracks.get("ground_truth")
    if gt is not None and len(gt.t):
        a = angle_about_axis_deg(gt.Ts_palm_object, T0, axis)
        step = (
            max(1, int(round(gt_dot_period_s / max(np.median(np.diff(gt.t)), 1e-9))))
            if len(gt.t) > 1
            else 1
        )
        ax_a.plot(
            gt.t[::step], a[::step], "o", color="tab:green", markersize=3, label="ground truth"
        )
    for name, style in _STYLE.items():
        tr = result.tracks.get(name)
        if tr is None:
            continue
        a = angle_about_axis_deg(tr.Ts_palm_object, T0, axis)
        if name == "vision" and "vision_single" in result.tracks:
            style = {**style, "label": f"vision, the set of {len(ep.markers)} markers"}
        ax_a.plot(tr.t, a, **style)
        g = _gt_at(ep, tr.t)
        if g is not None:
            err = _wrap_deg(a - angle_about_axis_deg(g, T0, axis))
            ax_e.plot(tr.t, err, **{k: v for k, v in style.items() if k != "label"})
    lost_at = PAPER_REFERENCE["vision_lost_at_rotation_deg"]
    for s in (1, -1):
        ax_a.axhline(s * lost_at, color="tab:blue", linewidth=0.6, linestyle=":")
    ax_a.plot(
        [], [], color="tab:blue", linewidth=0.6, linestyle=":", label="paper: vision lost at 25 deg"
    )
    ax_a.set_ylabel("rotation about the\nmanipulation axis [deg]")
    ax_a.legend(loc="upper right", fontsize=7, ncol=2)
    ax_a.set_title(f"{ep.name}: vision vs touch (like Fig. 5 of the paper)")
    ax_a.grid(alpha=0.3)
    lo, hi = PAPER_REFERENCE["tactile_error_range_deg"]
    ax_e.axhspan(-1, 1, color="tab:green", alpha=0.12, zorder=0, label="+-1 deg")
    ax_e.axhline(lo, color="tab:red", linewidth=0.6, linestyle=":")
    ax_e.axhline(hi, color="tab:red", linewidth=0.6, linestyle=":", label="paper tactile range")
    ax_e.set_ylabel("angle error [deg]\n(estimate - truth)")
    ax_e.legend(loc="upper right", fontsize=7)
    ax_e.grid(alpha=0.3)
    tp = result.tracks.get("tactile_paper")
    if tp is not None and tp.correction is not None:
        ax_c.plot(
            tp.t, tp.correction, color="tab:blue", linewidth=1.0, label="eps = ||R - R~||_F (paper)"
        )
        ax_c.set_ylabel("correction eps")
    else:
        ax_c.set_ylabel("correction eps\n(paper estimator not run)")
    if result.occlusion_t is not None and result.marker_visible_fraction is not None:
        ax_v = ax_c.twinx()
        ax_v.plot(
            result.occlusion_t,
            result.marker_visible_fraction,
            color="0.3",
            linewidth=0.8,
            label="marker visible fraction",
        )
        ax_v.set_ylim(-0.05, 1.05)
        ax_v.set_ylabel("marker visible")
        ax_v.legend(loc="lower right", fontsize=7)
    if ax_c.get_legend_handles_labels()[0]:
        ax_c.legend(loc="upper left", fontsize=7)
    ax_c.set_xlabel("t [s]")
    ax_c.grid(alpha=0.3)
    comp = (result.metrics or {}).get("marker_set_comparison")
    if comp and comp.get("sources"):
        _comparison_box(ax_a, comp)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)


def _comparison_box(ax, comp: dict) -> None:
    """The marker-set comparison (``metrics["marker_set_comparison"]``) as a small table in
    the angle plot: fraction lost, error while seen and overall (geodesic, deg)."""
    lines = [f"{'':14s} lost   seen mean/max   overall mean/max [deg]"]
    for name, m in comp["sources"].items():
        s, o = m["error_while_seen_deg"], m["error_overall_deg"]
        seen = "  -  " if s["mean"] is None else f"{s['mean']:5.2f}/{s['max']:5.2f}"
        lines.append(
            f"{name:14s} {100 * m['fraction_lost']:4.1f}%  {seen}     "
            f"{o['mean']:5.2f}/{o['max']:5.2f}"
        )
    if "markers" in comp:
        lines.append(
            f"vision: {comp['markers']} markers, lost in {len(comp.get('lost_frames', []))}"
            f" frames, every marker hidden in {len(comp.get('all_hidden_frames', []))}"
        )
    ax.text(
        0.01,
        0.02,
        "\n".join(lines),
        transform=ax.transAxes,
        fontsize=6,
        family="monospace",
        va="bottom",
        ha="left",
        bbox=dict(facecolor="white", alpha=0.8, edgecolor="0.7"),
    )
