"""The viewer's time plots (viser's uPlot) with a playhead, built from a Playback.

uPlot in viser takes aligned numpy columns and no JavaScript callbacks, so the playhead is a
series of its own: two extra samples at the playhead time (NaN in every other series) joined
by a vertical line. Vision errors are drawn as points only: NaN where vision is lost leaves a
visible hole instead of a line bridging the occlusion. Plots are decimated to at most
``max_points`` columns; the y ranges are fixed from the data so the playhead does not rescale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .layers import hex_colour
from .playback import Playback

if TYPE_CHECKING:
    import viser

Array = NDArray[np.float64]

PLAYHEAD_COLOUR = "#d02020"


@dataclass(frozen=True)
class SeriesSpec:
    """One curve: label, values on the plot grid, colour, points-only or line, scale key."""

    label: str
    values: Array
    colour: str
    points_only: bool = False
    scale: str = "y"


def _series_config(s: SeriesSpec) -> dict[str, Any]:
    if s.points_only:
        return {
            "label": s.label,
            "stroke": "rgba(0,0,0,0)",
            "scale": s.scale,
            "points": {"show": True, "size": 4, "stroke": s.colour, "fill": s.colour, "width": 1},
        }
    return {"label": s.label, "stroke": s.colour, "width": 1.5, "scale": s.scale}


def _range(values: list[Array], *, floor: float = 0.0) -> tuple[float, float]:
    finite = [v[np.isfinite(v)] for v in values]
    finite = [v for v in finite if len(v)]
    if not finite:
        return floor, floor + 1.0
    hi = float(max(np.max(v) for v in finite))
    lo = min(floor, float(min(np.min(v) for v in finite)))
    if hi - lo < 1e-9:
        hi = lo + 1.0
    return lo, lo + 1.08 * (hi - lo)


class PlayheadPlot:
    """A uPlot chart of several series over time with a movable vertical playhead."""

    def __init__(
        self,
        gui: viser.GuiApi,
        title: str,
        x: Array,
        series: list[SeriesSpec],
        *,
        y_label: str,
        second_axis: str | None = None,
        height: int = 150,
    ) -> None:
        self.x = np.asarray(x, dtype=float)
        self.series = series
        self.ranges: dict[str, tuple[float, float]] = {}
        for key in {s.scale for s in series}:
            self.ranges[key] = _range([s.values for s in series if s.scale == key])
        self._playhead_scale = "y" if any(s.scale == "y" for s in series) else series[0].scale
        scales: dict[str, Any] = {"x": {"time": False, "range": (float(x[0]), float(x[-1]))}}
        for key, r in self.ranges.items():
            scales[key] = {"range": r, "auto": False}
        axes: list[dict[str, Any]] = [{}, {"label": y_label, "scale": "y", "size": 44}]
        if second_axis is not None:
            axes.append({"label": second_axis, "scale": "eps", "side": 1, "size": 44})
        configs = [{"label": "t [s]"}] + [_series_config(s) for s in series]
        configs.append(
            {
                "label": "now",
                "stroke": PLAYHEAD_COLOUR,
                "width": 1.5,
                "scale": self._playhead_scale,
            }
        )
        self.playhead_t = float(x[0])
        self.handle = gui.add_uplot(
            data=self._data(self.playhead_t),
            series=tuple(configs),  # type: ignore[arg-type]
            title=title,
            scales=scales,  # type: ignore[arg-type]
            axes=tuple(axes),  # type: ignore[arg-type]
            legend={"show": True, "live": False},  # type: ignore[typeddict-unknown-key]
            height=height,
            aspect=2.0,
        )

    def _data(self, t: float) -> tuple[Array, ...]:
        pos = int(np.searchsorted(self.x, t))
        x = np.insert(self.x, pos, [t, t])
        cols = [x]
        for s in self.series:
            cols.append(np.insert(np.asarray(s.values, dtype=float), pos, [np.nan, np.nan]))
        lo, hi = self.ranges[self._playhead_scale]
        head = np.full(len(x), np.nan)
        head[pos], head[pos + 1] = lo, hi
        cols.append(head)
        return tuple(cols)

    def set_playhead(self, t: float) -> None:
        """Move the playhead to time ``t`` [s] (resends the columns)."""
        if t == self.playhead_t:
            return
        self.playhead_t = t
        self.handle.data = self._data(t)

    def remove(self) -> None:
        self.handle.remove()


def plot_grid(playback: Playback, *, max_points: int = 500) -> NDArray[np.int64]:
    """Indices of the playback steps the plots sample (at most ``max_points``, evenly)."""
    S = playback.n_steps
    if S <= max_points:
        return np.arange(S)
    return np.unique(np.linspace(0, S - 1, max_points).round().astype(np.int64))


def rotation_series(
    playback: Playback, estimator: str, idx: NDArray[np.int64]
) -> tuple[str, list[SeriesSpec]]:
    """Title and curves of the rotation plot (Fig. 5a/b): the chosen estimator, fused, vision.

    With ground truth: the signed error of the angle about the manipulation axis
    (estimate minus truth) [deg]; without: the angle itself since the initial pose [deg].
    """
    est = playback.tracks.get(estimator)
    has_gt = est is not None and bool(np.isfinite(est.axis_err_deg).any())
    key = "axis_err_deg" if has_gt else "angle_deg"
    title = "Rotation error about the axis [deg]" if has_gt else "Rotation about the axis [deg]"
    out: list[SeriesSpec] = []
    if not has_gt and "ground_truth" in playback.tracks:
        v = playback.series("ground_truth", key)
        if v is not None:
            out.append(SeriesSpec("truth", v[idx], hex_colour("ground_truth")))
    names = [estimator] + [s for s in ("fused",) if s != estimator and s in playback.tracks]
    for name in names:
        v = playback.series(name, key)
        if v is not None:
            out.append(
                SeriesSpec(name, v[idx], hex_colour("fused" if name == "fused" else "tactile"))
            )
    v = playback.series("vision", key)
    if v is not None:
        out.append(SeriesSpec("vision", v[idx], hex_colour("vision"), points_only=True))
    return title, out


def fit_series(playback: Playback, estimator: str, idx: NDArray[np.int64]) -> list[SeriesSpec]:
    """Fitting error [mm] (Eq 13) and eps (Eq 9 correction) of the chosen estimator."""
    out: list[SeriesSpec] = []
    fit = playback.series(estimator, "fitting_error_mm")
    if fit is not None:
        out.append(SeriesSpec("fit err [mm]", fit[idx], hex_colour("tactile")))
    eps = playback.series(estimator, "eps")
    if eps is not None:
        scale = "eps" if out else "y"
        out.append(SeriesSpec("eps", eps[idx], "#7a4fbf", scale=scale))
    return out
