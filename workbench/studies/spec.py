"""Study specs: a TOML file that names scenes, the axes to vary and the metrics to keep.

A study is a union of grids; every grid is the product of its scene files, its axes and the
spec's replicates (``seeds``); every point of that product is one *cell*, one episode. A spec::

    name = "study_smoke"
    estimators = ["paper", "rigid"]          # run_episode's estimators for every cell
    seeds = 2                                # replicates per grid point (or a list of ids)
    metrics = ["sources.{source}.rotation_about_axis_deg.mean_abs"]   # dotted paths in metrics.json

    [run]                                    # run_episode options: mode, vision, fused
    mode = "anchored"

    [set]                                    # dotted scene keys set in every cell
    "motion.pause" = 0.3

    [axes]                                   # shared by every grid: dotted key -> values
    "noise.percent" = [0.0, 5.0]

    [[grid]]
    scenes = ["cylinder_rotate.toml", "box_rotate.toml"]   # relative to the spec's folder
    [grid.set]
    "motion.angles_deg" = [20.0, 0.0]
    [grid.axes]
    "camera.noise_std" = [0.0, 8.0]

Axis and ``set`` keys are dotted paths into the scene TOML (``noise.percent``,
``camera.blur_sigma``, ``motion.seed``, ``physics.friction``); an override is a dict edit before
:func:`workbench.scene.scene_from_dict` validates the scene, so a key the scene loader does not
know is an error (naming the spec, the axis and the scene). Keys under ``run.`` vary the run
instead (``run.estimators`` takes lists of names, ``run.mode``, ``run.vision``, ``run.fused``).
Without ``[[grid]]`` tables, a top-level ``scenes`` list is the one grid.

Seeds: unless a cell sets ``motion.seed`` itself, its seed is derived from the cell: with
``seed_from = "replicate"`` (default) from the scene file's name, the replicate id and the spec's
``seed``, so every axis value of a scene sees the same noise draws for one replicate (common
random numbers: differences along an axis are not differences between draws); with
``seed_from = "cell"`` from everything that defines the cell. Either way a cell's result does
not depend on which worker runs it or when.

Cell identity: ``key`` is a SHA-256 of the resolved scene dict (after every override, seed
included), the contents of every file it refers to (URDF, meshes, marker registry), the run
options, the axis values, the replicate and the code version (a hash of the workbench package's
sources); ``cell_id`` is its first 12 hex digits. A finished cell is stored under that id, so
a rerun keeps it and a changed spec recomputes only the cells whose key changed.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import SceneError, StudyError

__all__ = [
    "Cell",
    "StudySpec",
    "apply_override",
    "code_version",
    "expand_metric",
    "load_study",
    "study_from_dict",
]

_TOP_KEYS = {
    "name",
    "description",
    "scenes",
    "estimators",
    "seeds",
    "seed",
    "seed_from",
    "metrics",
    "run",
    "set",
    "axes",
    "grid",
}
_GRID_KEYS = {"scenes", "set", "axes", "name", "seeds"}
_RUN_KEYS = ("estimators", "mode", "vision", "fused")
_MODES = ("anchored", "reproject")
DEFAULT_METRICS = (
    "sources.{source}.rotation_about_axis_deg.mean_abs",
    "sources.{source}.rotation_error_deg.mean",
    "sources.{source}.translation_error_mm.mean",
    "sources.{source}.fraction_lost",
)


@dataclass(frozen=True)
class Cell:
    """One episode of a study.

    ``index`` its place in the spec's order (grids, scenes, axes in the order written, the
    replicate last); ``cell_id`` 12 hex digits of ``key`` (see the module docstring);
    ``scene_file`` as written in the spec, ``scene_path`` absolute; ``axis_values`` the value of
    each axis of its grid (dotted key -> value, ``run.*`` included); ``scene_data`` the resolved
    scene dict; ``run`` the run_episode options (``estimators`` tuple, ``mode``, ``vision``,
    ``fused``); ``seed`` the scene's ``motion.seed`` in this cell; ``cost`` a rough relative
    estimate of its run time (longest cells are submitted first, which shortens the makespan
    and changes no result).
    """

    index: int
    cell_id: str
    key: str
    grid: int
    scene_file: str
    scene_path: str
    replicate: int
    seed: int
    axis_values: dict[str, Any]
    scene_data: dict[str, Any]
    run: dict[str, Any]
    cost: float = 1.0

    def task(self, code: str) -> dict[str, Any]:
        """What a worker needs to run the cell (plain data, cheap to ship)."""
        return {
            "cell_id": self.cell_id,
            "scene_path": self.scene_path,
            "scene": self.scene_data,
            "run": {**self.run, "estimators": list(self.run["estimators"])},
            "code_version": code,
        }


@dataclass(frozen=True)
class StudySpec:
    """A loaded study: ``cells`` in spec order, ``axis_keys`` the union of every grid's axes
    (first seen first), ``metrics`` the dotted metric paths (``{source}`` templates kept)."""

    path: Path | None
    name: str
    description: str
    metrics: tuple[str, ...]
    axis_keys: tuple[str, ...]
    cells: tuple[Cell, ...]
    code_version: str
    grids: int = 1
    scene_files: tuple[str, ...] = field(default_factory=tuple)


# ----------------------------------------------------------------------------- helpers


def _kind(v: Any) -> str:
    return type(v).__name__


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """12 hex digits of a SHA-256 over the workbench package's Python sources (file names and
    contents): any change of code changes every cell's key."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "c.d": 2}`` -> ``{"a.b": 1, "c.d": 2}`` (TOML dotted keys and quoted
    dotted keys mean the same here)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def apply_override(data: dict[str, Any], key: str, value: Any) -> None:
    """Set the dotted ``key`` of a scene dict in place (tables created where missing).

    Raises StudyError when a part of the path is a value, not a table."""
    parts = key.split(".")
    if not all(parts):
        raise StudyError(f"expected a dotted key like 'noise.percent', got {key!r}")
    d = data
    for i, p in enumerate(parts[:-1]):
        nxt = d.get(p)
        if nxt is None:
            nxt = d[p] = {}
        if not isinstance(nxt, dict):
            where = ".".join(parts[: i + 1])
            raise StudyError(f"{key}: {where} is a {_kind(nxt)} in the scene, not a table")
        d = nxt
    d[parts[-1]] = copy.deepcopy(value)


def _referenced_files(data: Any, base: Path, out: dict[str, str]) -> None:
    """Hash every string value of the scene dict that names an existing file (relative to the
    scene's folder): the resolved scene content includes the files it loads."""
    if isinstance(data, Mapping):
        for v in data.values():
            _referenced_files(v, base, out)
    elif isinstance(data, list):
        for v in data:
            _referenced_files(v, base, out)
    elif isinstance(data, str) and data and len(data) < 4096 and "\n" not in data:
        p = Path(data)
        p = p if p.is_absolute() else base / p
        try:
            ok = p.is_file()
        except OSError:
            ok = False
        if ok:
            out[data] = _file_hash(str(p.resolve()), p.stat().st_mtime_ns, p.stat().st_size)


@functools.lru_cache(maxsize=256)
def _file_hash(path: str, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _digest(obj: Any) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _estimator_names() -> Any:
    """The registered tactile estimator names (the registry when there is one)."""
    try:
        from ..tactile import registry  # type: ignore[attr-defined]

        names = getattr(registry, "names", None)
        if callable(names):
            return tuple(names())
    except ImportError:
        pass
    from ..tactile.tracker import ESTIMATORS

    return ESTIMATORS


def expand_metric(path: str, sources: Sequence[str]) -> list[str]:
    """A metric path with ``{source}`` becomes one path per source; any other path stays."""
    if "{source}" not in path:
        return [path]
    return [path.replace("{source}", s) for s in sources]


# ----------------------------------------------------------------------------- parsing


class _Spec:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, where: str, expected: str) -> None:
        raise StudyError(f"{self.file}: {where}: expected {expected}")


def _run_value(sp: _Spec, where: str, key: str, v: Any, known: Any) -> Any:
    if key == "estimators":
        names = [s.strip() for s in v.split(",")] if isinstance(v, str) else v
        if not isinstance(names, list) or not names or not all(isinstance(s, str) for s in names):
            sp.fail(where, f"a non-empty list of estimator names, got {v!r}")
        bad = [s for s in names if s not in known]
        if bad:
            sp.fail(where, f"estimator names from {list(known)}, got {bad}")
        if len(set(names)) != len(names):
            sp.fail(where, f"distinct estimator names, got {names}")
        return tuple(names)
    if key == "mode":
        if v not in _MODES:
            sp.fail(where, f"one of {list(_MODES)}, got {v!r}")
        return v
    if not isinstance(v, bool):
        sp.fail(where, f"true or false, got {v!r}")
    return v


def _axes(sp: _Spec, raw: Any, where: str) -> dict[str, list[Any]]:
    if not isinstance(raw, Mapping):
        sp.fail(where, f"a table of dotted key = [values], got {_kind(raw)}")
    axes = _flatten(raw)
    for k, vals in axes.items():
        if not isinstance(vals, list) or not vals:
            sp.fail(f"{where} {k!r}", f"a non-empty list of values, got {vals!r}")
        seen = [json.dumps(v, sort_keys=True) for v in vals]
        if len(set(seen)) != len(seen):
            sp.fail(f"{where} {k!r}", f"distinct values, got {vals!r}")
    return axes


def _sets(sp: _Spec, raw: Any, where: str) -> dict[str, Any]:
    if not isinstance(raw, Mapping):
        sp.fail(where, f"a table of dotted key = value, got {_kind(raw)}")
    return _flatten(raw)


def _scenes(sp: _Spec, raw: Any, where: str, base: Path) -> list[tuple[str, Path]]:
    if not isinstance(raw, list) or not raw or not all(isinstance(s, str) for s in raw):
        sp.fail(where, f"a non-empty list of scene file paths, got {raw!r}")
    out = []
    for s in raw:
        p = Path(s)
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            raise StudyError(f"{sp.file}: {where}: scene file not found: {s!r} (looked at {p})")
        out.append((s, p.resolve()))
    return out


def _replicates(sp: _Spec, raw: Any, where: str) -> list[int]:
    if isinstance(raw, int) and not isinstance(raw, bool):
        if raw < 1:
            sp.fail(where, f"a number of replicates >= 1 or a list of ids, got {raw}")
        return list(range(raw))
    ok = (
        isinstance(raw, list)
        and raw
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in raw)
        and len(set(raw)) == len(raw)
    )
    if not ok:
        sp.fail(where, f"a number of replicates >= 1 or a list of distinct ids >= 0, got {raw!r}")
    return list(raw)


def load_study(path: str | Path) -> StudySpec:
    """Read and validate a study spec (TOML), resolving and validating every cell's scene.

    Raises StudyError naming the spec file (and the axis, scene or cell) on any problem,
    FileNotFoundError when the spec itself is missing."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"study spec not found: {p}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise StudyError(f"{p}: not a UTF-8 text file: {e}") from None
    return study_from_dict(data, path=p)


def study_from_dict(data: Mapping[str, Any], *, path: str | Path | None = None) -> StudySpec:
    """Validate a parsed study spec (see the module docstring); scene paths are relative to
    ``path``'s folder (the working directory when None)."""
    p = Path(path) if path is not None else None
    sp = _Spec(str(p) if p is not None else "<study>")
    base = p.parent if p is not None else Path.cwd()
    if not isinstance(data, Mapping):
        sp.fail("top level", f"a table, got {_kind(data)}")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        sp.fail("top level", f"keys from {sorted(_TOP_KEYS)}; unknown key(s) {unknown}")
    name = data.get("name", p.stem if p is not None else "study")
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        sp.fail("name/description", "strings")
    known = _estimator_names()

    run: dict[str, Any] = {"estimators": ("paper", "rigid"), "mode": "anchored"}
    run.update(vision=True, fused=True)
    if "estimators" in data:
        run["estimators"] = _run_value(sp, "estimators", "estimators", data["estimators"], known)
    raw_run = data.get("run", {})
    if not isinstance(raw_run, Mapping):
        sp.fail("[run]", f"a table, got {_kind(raw_run)}")
    for k, v in raw_run.items():
        if k not in _RUN_KEYS:
            sp.fail(f"[run] {k}", f"one of {list(_RUN_KEYS)} (unknown key)")
        if k == "estimators" and "estimators" in data:
            sp.fail("[run] estimators", "estimators given once (top level or [run], not both)")
        run[k] = _run_value(sp, f"[run] {k}", k, v, known)

    replicates = _replicates(sp, data.get("seeds", 1), "seeds")
    seed_base = data.get("seed", 0)
    if isinstance(seed_base, bool) or not isinstance(seed_base, int) or seed_base < 0:
        sp.fail("seed", f"an integer >= 0, got {seed_base!r}")
    seed_from = data.get("seed_from", "replicate")
    if seed_from not in ("replicate", "cell"):
        sp.fail("seed_from", f"'replicate' or 'cell', got {seed_from!r}")

    metrics_raw = data.get("metrics", list(DEFAULT_METRICS))
    if (
        not isinstance(metrics_raw, list)
        or not metrics_raw
        or not all(isinstance(m, str) and m and all(m.split(".")) for m in metrics_raw)
    ):
        sp.fail(
            "metrics", f"a non-empty list of dotted paths into metrics.json, got {metrics_raw!r}"
        )
    metrics = tuple(dict.fromkeys(metrics_raw))

    shared_set = _sets(sp, data.get("set", {}), "[set]")
    shared_axes = _axes(sp, data.get("axes", {}), "[axes]")
    if "grid" in data:
        if "scenes" in data:
            sp.fail("scenes", "scenes inside [[grid]] tables when there are grids (not both)")
        grids_raw = data["grid"]
        if not isinstance(grids_raw, list) or not grids_raw:
            sp.fail("[[grid]]", "one or more [[grid]] tables")
    elif "scenes" in data:
        grids_raw = [{"scenes": data["scenes"]}]
    else:
        sp.fail("scenes", "a scenes = [...] list or [[grid]] tables (missing)")

    code = code_version()
    cells: list[Cell] = []
    axis_keys: dict[str, None] = {}
    scene_files: dict[str, None] = {}
    seen: dict[str, int] = {}
    loaded: dict[str, Any] = {}
    for gi, g in enumerate(grids_raw):
        gw = f"[[grid]] {gi + 1}" if "grid" in data else "top level"
        if not isinstance(g, Mapping):
            sp.fail(gw, f"a table, got {_kind(g)}")
        bad = sorted(set(g) - _GRID_KEYS)
        if bad:
            sp.fail(gw, f"keys from {sorted(_GRID_KEYS)}; unknown key(s) {bad}")
        scenes = _scenes(sp, g.get("scenes"), f"{gw} scenes" if "grid" in data else "scenes", base)
        sets = {**shared_set, **_sets(sp, g.get("set", {}), f"{gw} set")}
        axes = {**shared_axes, **_axes(sp, g.get("axes", {}), f"{gw} axes")}
        reps = _replicates(sp, g["seeds"], f"{gw} seeds") if "seeds" in g else replicates
        for k in axes:
            axis_keys[k] = None
        run_axes = {k: v for k, v in axes.items() if k.startswith("run.")}
        for k, vals in run_axes.items():
            rk = k[4:]
            if rk not in _RUN_KEYS:
                sp.fail(f"axis {k!r}", f"run.<{'|'.join(_RUN_KEYS)}> (unknown run option)")
            axes[k] = [_run_value(sp, f"axis {k!r}", rk, v, known) for v in vals]
        for k in sets:
            if k.startswith("run."):
                sp.fail(f"[set] {k!r}", "scene keys in [set]; run options go in [run]")
        for file, scene_path in scenes:
            scene_files[file] = None
            try:
                raw_scene = tomllib.loads(scene_path.read_text(encoding="utf-8"))
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
                raise StudyError(f"{sp.file}: scene {file}: not a valid TOML file: {e}") from None
            base_scene = copy.deepcopy(raw_scene)
            for k, v in sets.items():
                _override(sp, base_scene, k, v, f"[set] {k!r}", file)
            # each scene-key axis on its own first (so an error names the axis)
            for k, vals in axes.items():
                if k.startswith("run."):
                    continue
                d = copy.deepcopy(base_scene)
                _override(sp, d, k, vals[0], f"axis {k!r}", file)
                _load(sp, d, scene_path, f"axis {k!r} = {vals[0]!r}", file)
            keys = list(axes)
            for combo in itertools.product(*(axes[k] for k in keys)):
                values = dict(zip(keys, combo, strict=True))
                for r in reps:
                    d = copy.deepcopy(base_scene)
                    cell_run = dict(run)
                    for k, v in values.items():
                        if k.startswith("run."):
                            cell_run[k[4:]] = v
                        else:
                            _override(sp, d, k, v, f"axis {k!r}", file)
                    files: dict[str, str] = {}
                    _referenced_files(d, scene_path.parent, files)
                    explicit = "motion.seed" in values or "motion.seed" in sets
                    if explicit:
                        seed = d.get("motion", {}).get("seed")
                    else:
                        if seed_from == "replicate":
                            material: Any = [Path(file).name, r, seed_base]
                        else:
                            material = [d, files, values, r, seed_base]
                        seed = int(_digest(material)[:8], 16) % (2**31)
                        apply_override(d, "motion.seed", seed)
                    what = ", ".join(f"{k} = {v!r}" for k, v in values.items()) or "no axes"
                    # replicates differ in motion.seed alone (an integer): validate once
                    vkey = _digest([str(scene_path), _without_seed(d)])
                    scene = loaded.get(vkey)
                    if scene is None:
                        scene = _load(sp, d, scene_path, f"cell ({what}, replicate {r})", file)
                        loaded[vkey] = scene
                    key = _digest(
                        {
                            "scene": d,
                            "files": files,
                            "run": {**cell_run, "estimators": list(cell_run["estimators"])},
                            "axes": values,
                            "replicate": r,
                            "code": code,
                        }
                    )
                    cid = key[:12]
                    if cid in seen:
                        raise StudyError(
                            f"{sp.file}: cell ({what}, replicate {r}) of {file} is the same "
                            f"episode as cell {seen[cid]}: expected distinct cells (a motion.seed "
                            "set for every replicate?)"
                        )
                    seen[cid] = len(cells)
                    cells.append(
                        Cell(
                            index=len(cells),
                            cell_id=cid,
                            key=key,
                            grid=gi,
                            scene_file=file,
                            scene_path=str(scene_path),
                            replicate=r,
                            seed=int(seed) if isinstance(seed, int) else 0,
                            axis_values=values,
                            scene_data=d,
                            run=cell_run,
                            cost=_cost(scene, cell_run),
                        )
                    )
    return StudySpec(
        path=p,
        name=name,
        description=description,
        metrics=metrics,
        axis_keys=tuple(axis_keys),
        cells=tuple(cells),
        code_version=code,
        grids=len(grids_raw),
        scene_files=tuple(scene_files),
    )


def _override(sp: _Spec, d: dict[str, Any], key: str, value: Any, where: str, file: str) -> None:
    try:
        apply_override(d, key, value)
    except StudyError as e:
        raise StudyError(f"{sp.file}: {where}: scene {file}: {e}") from None


def _without_seed(d: dict[str, Any]) -> dict[str, Any]:
    motion = d.get("motion")
    if not isinstance(motion, dict):
        return d
    return {**d, "motion": {k: v for k, v in motion.items() if k != "seed"}}


def _cost(scene: Any, run: dict[str, Any]) -> float:
    """Relative run time of a cell: per tactile sample and estimator, IK per sample when the
    scene has a hand, a rendered frame per camera frame (weights from a profile of the shipped
    scenes: a frame ~ 60 tracker updates, IK ~ 15)."""
    m = scene.motion
    n_tac = m.duration * m.tactile_rate
    cost = n_tac * len(run["estimators"])
    if scene.hand is not None:
        cost += 15.0 * n_tac
    if scene.camera is not None and scene.marker is not None and run.get("vision", True):
        cost += 60.0 * m.duration * m.camera_rate
    if getattr(scene, "engine", "kinematic") != "kinematic":
        cost += 15.0 * n_tac
    return float(cost)


def _load(sp: _Spec, d: dict[str, Any], scene_path: Path, where: str, file: str) -> Any:
    from ..scene import scene_from_dict

    try:
        return scene_from_dict(d, path=scene_path)
    except SceneError as e:
        msg = str(e)
        prefix = f"{scene_path}: "
        msg = msg[len(prefix) :] if msg.startswith(prefix) else msg
        raise StudyError(f"{sp.file}: {where}: scene {file} rejects it: {msg}") from None
    except (ValueError, FileNotFoundError) as e:
        raise StudyError(f"{sp.file}: {where}: scene {file} rejects it: {e}") from None


def is_finite_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
