"""The viewer's time plots (viser's uPlot) with a playhead, built from a Playback.

uPlot in viser takes aligned columns and no JavaScript callbacks, so the playhead is a series
of its own: two extra samples at the playhead time (NaN in every other series) joined by a
vertical line. A gap in a source (lost, underdetermined, ambiguous, not computed yet) is sent
as ``null`` (numpy NaN becomes JSON-like null on the wire): uPlot breaks the line there instead
of drawing straight through the gap. Occlusion is a shaded band: a series on its own 0..1 scale,
1 where the marker is occluded and null elsewhere, filled down to 0.

Plots are decimated to at most ``max_points`` columns; the y ranges are fixed from the data
(so the playhead does not rescale) and a plot is updated in place (:meth:`PlayheadPlot.update`)
as results stream in or the estimator changes: never removed and rebuilt.
"""

from __future__ import annotations

import math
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
#: Fill of the occlusion band.
OCCLUSION_FILL = "rgba(120,120,120,0.18)"


@dataclass(frozen=True)
class SeriesSpec:
    """One curve: label, values on the plot grid, colour, points-only or line, scale key.

    ``band``: drawn as a filled band on its own 0..1 scale (occlusion), not as a curve.
    """

    label: str
    values: Array
    colour: str
    points_only: bool = False
    scale: str = "y"
    band: bool = False
    points: bool = False


def _series_config(s: SeriesSpec) -> dict[str, Any]:
    if s.band:
        return {
            "label": s.label,
            "stroke": "rgba(0,0,0,0)",
            "fill": s.colour,
            "scale": "band",
            "width": 0,
            "points": {"show": False},
        }
    if s.points_only:
        return {
            "label": s.label,
            "stroke": "rgba(0,0,0,0)",
            "scale": s.scale,
            "points": {"show": True, "size": 4, "stroke": s.colour, "fill": s.colour, "width": 1},
        }
    cfg: dict[str, Any] = {"label": s.label, "stroke": s.colour, "width": 1.5, "scale": s.scale}
    if s.points:
        cfg["points"] = {"show": True, "size": 3, "stroke": s.colour, "fill": s.colour}
    return cfg


def _range(values: list[Array], *, floor: float = 0.0) -> tuple[float, float]:
    finite = [v[np.isfinite(v)] for v in values]
    finite = [v for v in finite if len(v)]
    if not finite:
        return floor, floor + 1.0
    hi = float(max(np.max(v) for v in finite))
    lo = min(floor, float(min(np.min(v) for v in finite)))
    if hi - lo < 1e-9:
        hi = lo + 1.0
    pad = 0.08 * (hi - lo)
    return (lo - pad if lo < floor else lo), hi + pad


def _column(v: Array) -> list[float | None]:
    """A column for uPlot: NaN as None (a gap: uPlot breaks the line at null)."""
    return [None if not math.isfinite(x) else x for x in np.asarray(v, dtype=float).tolist()]


class PlayheadPlot:
    """A uPlot chart of several series over time with a movable vertical playhead.

    Args:
        gui: where to add it (``server.gui`` or a tab's ``client.gui``).
        x: (N,) times [s]; series: curves on ``x``; x_range: the time axis span (the run's,
            also while only part of it is computed).
    """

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
        x_range: tuple[float, float] | None = None,
    ) -> None:
        self.title = title
        self.y_label = y_label
        self.second_axis = second_axis
        self.x_range = x_range
        self.x = np.asarray(x, dtype=float)
        self.series = series
        self.labels = tuple(s.label for s in series)
        self.playhead_t = float(self.x[0]) if len(self.x) else 0.0
        self._fit_ranges()
        configs = [{"label": "t [s]"}] + [_series_config(s) for s in series]
        configs.append(
            {"label": "now", "stroke": PLAYHEAD_COLOUR, "width": 1.5, "scale": self._head_scale}
        )
        self.handle = gui.add_uplot(
            data=tuple(np.zeros(2) for _ in configs),
            series=tuple(configs),  # type: ignore[arg-type]
            title=title,
            scales=self._scales(),  # type: ignore[arg-type]
            axes=tuple(self._axes()),  # type: ignore[arg-type]
            legend={"show": True, "live": False},  # type: ignore[typeddict-unknown-key]
            height=height,
            aspect=2.0,
        )
        self._send(self.playhead_t)

    def _fit_ranges(self) -> None:
        self.ranges: dict[str, tuple[float, float]] = {}
        for key in {s.scale for s in self.series if not s.band}:
            self.ranges[key] = _range([s.values for s in self.series if s.scale == key])
        if not self.ranges:
            self.ranges["y"] = (0.0, 1.0)
        self._head_scale = "y" if "y" in self.ranges else next(iter(self.ranges))

    def _scales(self) -> dict[str, Any]:
        xr = self.x_range or (
            (float(self.x[0]), float(self.x[-1])) if len(self.x) > 1 else (0.0, 1.0)
        )
        scales: dict[str, Any] = {"x": {"time": False, "range": (float(xr[0]), float(xr[1]))}}
        for key, r in self.ranges.items():
            scales[key] = {"range": r, "auto": False}
        scales["band"] = {"range": (0.0, 1.0), "auto": False}
        return scales

    def _axes(self) -> list[dict[str, Any]]:
        axes: list[dict[str, Any]] = [{}, {"label": self.y_label, "scale": "y", "size": 44}]
        if self.second_axis is not None:
            axes.append({"label": self.second_axis, "scale": "eps", "side": 1, "size": 44})
        return axes

    def _prepare(self) -> None:
        """What every playhead move reuses (the data changes only in :meth:`update`): the
        series stacked (K, N), and the wire lists (x, and each series with None for NaN)."""
        self._stack = np.array([np.asarray(s.values, dtype=float) for s in self.series])
        self._stack = self._stack.reshape(len(self.series), len(self.x))
        self._wire_x = self.x.tolist()
        self._wire_series = [_column(v) for v in self._stack]
        self._prepared = (self.x, self.series)

    def _data(self, t: float) -> tuple[Array, ...]:
        """The columns with the playhead at ``t``: x, every series, the playhead (NaN: none)."""
        prep = getattr(self, "_prepared", None)
        if prep is None or prep[0] is not self.x or prep[1] is not self.series:
            self._prepare()
        pos = int(np.searchsorted(self.x, t))
        x = np.insert(self.x, pos, [t, t])
        ys = np.insert(self._stack, [pos, pos], np.nan, axis=1)
        lo, hi = self.ranges[self._head_scale]
        head = np.full(len(x), np.nan)
        head[pos], head[pos + 1] = lo, hi
        return (x, *ys, head)

    def _wire(self, t: float, pos: int) -> tuple[list[Any], ...]:
        """The same columns as lists for the wire, null where NaN (spliced from the lists
        made once per data update: a playhead move costs no per-value conversion)."""
        lo, hi = self.ranges[self._head_scale]
        x = self._wire_x[:pos] + [t, t] + self._wire_x[pos:]
        cols = [v[:pos] + [None, None] + v[pos:] for v in self._wire_series]
        head: list[Any] = [None] * len(x)
        head[pos], head[pos + 1] = float(lo), float(hi)
        return (x, *cols, head)

    def _send(self, t: float) -> None:
        """Send the columns with gaps as null. viser's prop setter casts every column to a
        float64 array (NaN, which uPlot draws straight through), so the state is stored as
        arrays (what ``handle.data`` reads, and what a page gets on connecting) and the update
        goes out with lists (null where NaN)."""
        cols = self._data(t)
        self.handle._impl.props.data = cols
        pos = int(np.searchsorted(self.x, t))
        wire = self._wire(t, pos)
        self.handle._queue_update("data", (cols[0], *wire[1:]))

    def column(self, label: str) -> Array:
        """The values of the series ``label`` on :attr:`x` (NaN in gaps)."""
        return np.asarray(self.series[self.labels.index(label)].values, dtype=float)

    def set_playhead(self, t: float) -> None:
        """Move the playhead to time ``t`` [s] (resends the columns)."""
        if t == self.playhead_t:
            return
        self.playhead_t = t
        self._send(t)

    def update(self, x: Array, series: list[SeriesSpec], *, title: str | None = None) -> None:
        """New data for the same chart, in place (more results, another estimator): the
        series keep their places (same labels and count); ranges follow the data."""
        if tuple(s.label for s in series) != self.labels:
            raise ValueError(
                f"plot {self.title!r} has series {self.labels}, "
                f"got {tuple(s.label for s in series)}"
            )
        self.x = np.asarray(x, dtype=float)
        self.series = series
        old = (self.ranges, self.x_range)
        self._fit_ranges()
        if (self.ranges, self.x_range) != old:
            self.handle.scales = self._scales()  # type: ignore[assignment]
        if title is not None and title != self.title:
            self.title = title
            self.handle.title = title  # type: ignore[assignment]
        self._send(self.playhead_t)

    def remove(self) -> None:
        self.handle.remove()


def plot_grid(playback: Playback, *, max_points: int = 500) -> NDArray[np.int64]:
    """Indices of the playback steps the plots sample (at most ``max_points``, evenly)."""
    S = playback.n_steps
    if S <= max_points:
        return np.arange(S)
    return np.unique(np.linspace(0, S - 1, max_points).round().astype(np.int64))


def _cap(v: Array, playback: Playback, idx: NDArray[np.int64]) -> Array:
    """Values past what is computed are a gap (not the last value held)."""
    out = np.array(v[idx], dtype=float)
    out[playback.t[idx] > playback.available_until + 1e-9] = np.nan
    return out


def occlusion_band(playback: Playback, idx: NDArray[np.int64]) -> SeriesSpec | None:
    """The shaded band where the marker is occluded (visible fraction below the pipeline's
    threshold, as fig5 shades it), or None without occlusion data."""
    from ..pipeline import OCCLUDED_BELOW

    vis = playback.visible_fraction[idx]
    if not np.isfinite(vis).any():
        return None
    band = np.where(np.isfinite(vis) & (vis < OCCLUDED_BELOW), 1.0, np.nan)
    return SeriesSpec("occluded", band, OCCLUSION_FILL, band=True)


def angle_series(playback: Playback, idx: NDArray[np.int64]) -> list[SeriesSpec]:
    """Fig. 5a/b: the angle about the manipulation axis since the initial pose [deg] of every
    source (truth, every tactile estimator, fused, vision), with the occlusion band."""
    out: list[SeriesSpec] = []
    band = occlusion_band(playback, idx)
    if band is not None:
        out.append(band)
    for name, view in playback.tracks.items():
        out.append(
            SeriesSpec(
                name,
                _cap(view.angle_deg, playback, idx),
                hex_colour(name),
                points=name == "vision",
            )  # fmt: skip
        )
    return out


def rotation_series(
    playback: Playback, estimator: str, idx: NDArray[np.int64]
) -> tuple[str, list[SeriesSpec]]:
    """Title and curves of the error plot: the signed error of the angle about the axis
    (estimate minus truth) [deg] of the chosen estimator, fused and vision (Fig. 5 c/d's
    companion); without ground truth, the angle itself (the angle plot then says it all)."""
    est = playback.tracks.get(estimator)
    has_gt = "ground_truth" in playback.tracks or (
        est is not None and bool(np.isfinite(est.axis_err_deg).any())
    )
    key = "axis_err_deg" if has_gt else "angle_deg"
    title = "Error about the axis [deg]" if has_gt else "Rotation about the axis [deg]"
    out: list[SeriesSpec] = []
    band = occlusion_band(playback, idx)
    if band is not None:
        out.append(band)
    names = ["estimator"] + [s for s in ("fused", "vision") if s in playback.tracks]
    for name in names:
        src = estimator if name == "estimator" else name
        v = playback.series(src, key)
        if v is None:
            continue
        out.append(
            SeriesSpec(name, _cap(v, playback, idx), hex_colour(src), points=name == "vision")
        )
    return title, out


def fit_series(playback: Playback, estimator: str, idx: NDArray[np.int64]) -> list[SeriesSpec]:
    """Fitting error [mm] (Eq 13) and eps (Eq 9 correction) of the chosen estimator."""
    out: list[SeriesSpec] = []
    fit = playback.series(estimator, "fitting_error_mm")
    if fit is not None:
        out.append(SeriesSpec("fit err [mm]", _cap(fit, playback, idx), hex_colour(estimator)))
    eps = playback.series(estimator, "eps")
    if out or eps is not None:
        # always the same two series (eps empty for an estimator without it), so switching
        # estimators updates the chart in place
        v = _cap(eps, playback, idx) if eps is not None else np.full(len(idx), np.nan)
        out.append(SeriesSpec("eps", v, "#7a4fbf", scale="eps"))
    return out
