"""Fuzzing the inputs a user hands the workbench: session folders, scene files, ROS 2 bags.

Every mutated input (rows deleted, duplicated or reordered; files truncated, emptied, deleted
or filled with random bytes; a cell or a TOML value replaced by the wrong type, a huge number,
NaN or inf; lines inserted) must either load -- and a loaded session must then replay through
the tactile pipeline -- or end in one :class:`workbench.errors.WorkbenchError` whose message
names the input (the file or its folder). Anything else is an *escape*. Each test collects
every escape over all its examples, prints ``fuzz <what>: N inputs tried, L loaded, E clear
errors, X escapes`` and fails when X > 0, listing them.

The default run is derandomized (the same inputs every time) and sized to ~20-30 s in total;
``pytest -m slow tests/test_fuzz.py`` runs ten times more inputs with random draws.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import tempfile
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from workbench.errors import WorkbenchError

REPO = Path(__file__).resolve().parents[1]

#: Cell and TOML values that are of the wrong type, huge, tiny, non-finite or malformed.
BAD_VALUES = [
    "",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e308",
    "1e309",
    "-1e400",
    "1e-320",
    "0",
    "-1",
    "99999999999999999999999",
    "abc",
    "0x1f",
    "true",
    '"text"',
    "[]",
    "[1, 2]",
    "[[1, 2], [3, 4]]",
    "{}",
    '"',
    "1,2",
    "th",
    "../../nowhere",
    "\x00",
    "é",
]


def _settings(examples: int) -> Any:
    return settings(
        max_examples=examples,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


def _slow_settings(examples: int) -> Any:
    return settings(
        max_examples=examples,
        derandomize=False,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


# --------------------------------------------------------------------------- mutations


def _mutate_text(data: st.DataObject, raw: bytes, *, toml: bool) -> bytes | None:
    """One mutation of a file's bytes (None: delete the file)."""
    kinds = [
        "delete_row",
        "duplicate_row",
        "swap_rows",
        "reverse_rows",
        "truncate",
        "empty",
        "random_bytes",
        "set_value",
        "insert_line",
        "delete_file",
        "flip_byte",
        "keep_head",
        "delete_rows",
    ]
    kind = data.draw(st.sampled_from(kinds), label="mutation")
    lines = raw.split(b"\n")
    n = len(lines)
    if kind == "delete_row" and n > 1:
        i = data.draw(st.integers(0, n - 1), label="row")
        del lines[i]
    elif kind == "duplicate_row" and n > 1:
        i = data.draw(st.integers(0, n - 1), label="row")
        lines.insert(i, lines[i])
    elif kind == "swap_rows" and n > 2:
        i = data.draw(st.integers(0, n - 1), label="row")
        j = data.draw(st.integers(0, n - 1), label="row2")
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == "reverse_rows" and n > 2:
        lines = [lines[0], *reversed(lines[1:])]
    elif kind == "keep_head":  # the first k lines: k=1 leaves only a CSV's header
        k = data.draw(st.integers(0, min(n, 4)), label="lines")
        return b"\n".join(lines[:k]) + (b"\n" if k else b"")
    elif kind == "delete_rows" and n > 2:  # a run of rows
        i = data.draw(st.integers(1, n - 1), label="row")
        j = data.draw(st.integers(i, n), label="to")
        del lines[i:j]
    elif kind == "truncate":
        k = data.draw(st.integers(0, max(len(raw) - 1, 0)), label="at")
        return raw[:k]
    elif kind == "empty":
        return b""
    elif kind == "random_bytes":
        return data.draw(st.binary(min_size=1, max_size=200), label="bytes")
    elif kind == "delete_file":
        return None
    elif kind == "flip_byte" and raw:
        k = data.draw(st.integers(0, len(raw) - 1), label="at")
        b = data.draw(st.integers(0, 255), label="byte")
        return raw[:k] + bytes([b]) + raw[k + 1 :]
    elif kind == "insert_line":
        i = data.draw(st.integers(0, n), label="row")
        text = data.draw(st.sampled_from([*BAD_VALUES, "t,finger,x,y,z", "[object]"]))
        lines.insert(i, text.encode())
    elif kind == "set_value":
        i = data.draw(st.integers(0, n - 1), label="row")
        value = data.draw(st.sampled_from(BAD_VALUES), label="value").encode()
        line = lines[i]
        if toml and b"=" in line:
            key = line.split(b"=", 1)[0]
            lines[i] = key + b"= " + value
        elif b"," in line:
            cells = line.split(b",")
            j = data.draw(st.integers(0, len(cells) - 1), label="cell")
            cells[j] = value
            lines[i] = b",".join(cells)
        else:
            lines[i] = value
    return b"\n".join(lines)


def _mutate_binary(data: st.DataObject, raw: bytes) -> bytes | None:
    kind = data.draw(
        st.sampled_from(["truncate", "empty", "random_bytes", "flip_bytes", "delete_file"]),
        label="mutation",
    )
    if kind == "truncate":
        return raw[: data.draw(st.integers(0, max(len(raw) - 1, 0)), label="at")]
    if kind == "empty":
        return b""
    if kind == "random_bytes":
        return data.draw(st.binary(min_size=1, max_size=512), label="bytes")
    if kind == "delete_file":
        return None
    if not raw:  # an earlier mutation emptied the file: nothing to flip
        return raw
    out = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 8), label="flips")):
        k = data.draw(st.integers(0, len(out) - 1), label="at")
        out[k] = data.draw(st.integers(0, 255), label="byte")
    return bytes(out)


def _apply(path: Path, new: bytes | None) -> None:
    if new is None:
        path.unlink()
    else:
        path.write_bytes(new)


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


class Tally:
    """Counts of what the fuzzer tried and every escape it found."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.outcomes: Counter[str] = Counter()
        self.escapes: list[str] = []

    def run(self, fn: Any, names: list[str], note: str) -> None:
        try:
            fn()
        except WorkbenchError as e:
            msg = str(e)
            if "\n" in msg.strip() or not any(n in msg for n in names):
                self.escapes.append(f"{note}: unclear {type(e).__name__}: {msg[:300]}")
            else:
                self.outcomes["error"] += 1
                return
        except Exception as e:
            tb = traceback.extract_tb(e.__traceback__)[-1]
            self.escapes.append(
                f"{note}: {type(e).__name__}: {str(e)[:200]} "
                f"(at {Path(tb.filename).name}:{tb.lineno})"
            )
        else:
            self.outcomes["loaded"] += 1
            return
        self.outcomes["escape"] += 1

    def report(self, capsys: Any) -> None:
        n = sum(self.outcomes.values())
        line = (
            f"fuzz {self.what}: {n} inputs tried, {self.outcomes['loaded']} loaded, "
            f"{self.outcomes['error']} clear errors, {len(self.escapes)} escapes"
        )
        with capsys.disabled():
            print(f"\n{line}")
        assert n > 0
        uniq = sorted(set(re.sub(r"\d+(\.\d+)?", "N", e) for e in self.escapes))
        assert not self.escapes, line + "\n" + "\n".join(uniq[:30])


# --------------------------------------------------------------------------- sessions


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[str, Path]:
    """Two small session folders: every stream (contacts with all optional columns, ground
    truth, joints, frames with images) and touch from wrench.csv + joints.csv with a hand."""
    from test_session import URDF, rich_episode

    from workbench.session import SessionWriter, write_session

    root = tmp_path_factory.mktemp("fuzz_sessions")
    ep = rich_episode()
    ep = dataclasses.replace(ep, tactile=ep.tactile[:12], meta={"seed": 3})
    rich = write_session(ep, root / "rich")

    from workbench.hand import Hand
    from workbench.tactile.sensing import SphereTip, synthesize_wrench

    hand = Hand.from_urdf(URDF)
    rng = np.random.default_rng(7)
    with SessionWriter(
        root / "wrench",
        object_spec={"primitive": "sphere", "radius": 0.03},
        T_palm_object_initial=np.eye(4),
        hand={"urdf": str(URDF)},
    ) as w:
        for k in range(4):
            q = dict(zip(hand.joint_names, 0.5 * (hand.lower + hand.upper) + 0.05 * k, strict=True))
            w.write_joints(0.01 * k, {n: float(v) for n, v in q.items()})
            readings = {}
            for f in ("th", "ff", "mf"):
                r = hand.tips[f].radius
                nrm = rng.normal(size=3)
                nrm /= np.linalg.norm(nrm)
                readings[f] = synthesize_wrench(SphereTip(r), r * nrm, -2.0 * nrm, 1e-4)
            w.write_wrench(0.01 * k, readings)
    return {"rich": Path(rich), "wrench": root / "wrench"}


def _replay(d: Path) -> None:
    """Read a session and run the tactile pipeline over it (what ``workbench replay`` does,
    without vision, the figure or the frames)."""
    from workbench.pipeline import run_episode, write_estimates_csv, write_occlusion_csv
    from workbench.session import read_session

    ep = read_session(d)
    result = run_episode(ep, estimators=("rigid",), vision=False, fused=False)
    write_estimates_csv(result, d / "_estimates.csv")
    write_occlusion_csv(result, d / "_occlusion.csv")


def _fuzz_sessions(sessions: dict[str, Path], tally: Tally, data: st.DataObject) -> None:
    which = data.draw(st.sampled_from(sorted(sessions)), label="session")
    base = sessions[which]
    with tempfile.TemporaryDirectory(prefix="fuzz-session-") as tmp:
        d = Path(tmp) / "s"
        shutil.copytree(base, d)
        files = _files(d)
        for _ in range(data.draw(st.integers(1, 2), label="mutations")):
            files = _files(d)
            if not files:
                break
            f = data.draw(st.sampled_from(files), label="file")
            raw = f.read_bytes()
            if f.suffix in (".png", ".jpg"):
                new = _mutate_binary(data, raw)
            else:
                new = _mutate_text(data, raw, toml=f.suffix == ".toml")
            _apply(f, new)
        tally.run(lambda: _replay(d), [str(d)], f"{which}")


def test_fuzz_session_reader(sessions, capsys):
    tally = Tally("session reader + replay")

    @_settings(120)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        _fuzz_sessions(sessions, tally, data)

    fuzz()
    tally.report(capsys)


@pytest.mark.slow
def test_fuzz_session_reader_long(sessions, capsys):
    tally = Tally("session reader + replay (long)")

    @_slow_settings(2500)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        _fuzz_sessions(sessions, tally, data)

    fuzz()
    tally.report(capsys)


# --------------------------------------------------------------------------- scenes


@pytest.fixture(scope="module")
def scene_tree(tmp_path_factory) -> Path:
    """The shipped Fig. 5 scenes with the files they refer to (hand URDF, marker registry)."""
    root = tmp_path_factory.mktemp("fuzz_scenes")
    (root / "scenes").mkdir()
    for name in ("cylinder_rotate.toml", "box_rotate.toml", "cylinder_slip.toml"):
        shutil.copy(REPO / "scenes" / name, root / "scenes" / name)
    shutil.copytree(REPO / "scenes" / "hands", root / "scenes" / "hands")
    shutil.copytree(REPO / "markers", root / "markers")
    from workbench.scene import load_scene

    load_scene(root / "scenes" / "cylinder_rotate.toml")  # the imports, once
    return root


def _fuzz_scenes(root: Path, tally: Tally, data: st.DataObject) -> None:
    from workbench.scene import load_scene

    name = data.draw(
        st.sampled_from(["cylinder_rotate.toml", "box_rotate.toml", "cylinder_slip.toml"]),
        label="scene",
    )
    with tempfile.TemporaryDirectory(prefix="fuzz-scene-") as tmp:
        t = Path(tmp)
        shutil.copytree(root / "scenes", t / "scenes")
        shutil.copytree(root / "markers", t / "markers")
        target = data.draw(
            st.sampled_from(["scene", "scene", "scene", "markers", "urdf"]), label="target"
        )
        f = {
            "scene": t / "scenes" / name,
            "markers": t / "markers" / "markers.toml",
            "urdf": t / "scenes" / "hands" / "shadow_like.urdf",
        }[target]
        for _ in range(data.draw(st.integers(1, 2), label="mutations")):
            if not f.exists():
                break
            _apply(f, _mutate_text(data, f.read_bytes(), toml=f.suffix == ".toml"))
        scene = t / "scenes" / name
        tally.run(lambda: load_scene(scene), [str(f), str(f.name), str(scene)], f"{name}/{target}")


def test_fuzz_scene_loader(scene_tree, capsys):
    tally = Tally("scene loader")

    @_settings(220)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        _fuzz_scenes(scene_tree, tally, data)

    fuzz()
    tally.report(capsys)


@pytest.mark.slow
def test_fuzz_scene_loader_long(scene_tree, capsys):
    tally = Tally("scene loader (long)")

    @_slow_settings(2000)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        _fuzz_scenes(scene_tree, tally, data)

    fuzz()
    tally.report(capsys)


# --------------------------------------------------------------------------- bags


@pytest.fixture(scope="module")
def bags(sessions, tmp_path_factory) -> dict[str, Path]:
    from workbench.rosbag import export_bag

    root = tmp_path_factory.mktemp("fuzz_bags")
    out = {}
    for storage in ("sqlite3", "mcap"):
        out[storage] = root / storage
        export_bag(sessions["rich"], out[storage], storage=storage)
    return out


def _fuzz_bags(bags: dict[str, Path], tally: Tally, data: st.DataObject) -> None:
    from workbench.rosbag import import_bag

    storage = data.draw(st.sampled_from(sorted(bags)), label="storage")
    with tempfile.TemporaryDirectory(prefix="fuzz-bag-") as tmp:
        bag = Path(tmp) / "bag"
        shutil.copytree(bags[storage], bag)
        f = data.draw(st.sampled_from(_files(bag)), label="file")
        raw = f.read_bytes()
        if f.suffix == ".yaml":
            new = _mutate_text(data, raw, toml=False)
        else:
            new = _mutate_binary(data, raw)
        _apply(f, new)
        out = Path(tmp) / "session"

        def run() -> None:
            try:
                import_bag(bag, out)
            except WorkbenchError:
                assert not out.exists(), f"a failed import left {out} behind"
                raise

        tally.run(run, [str(bag)], f"{storage}/{f.name}")


def test_fuzz_bag_importer(bags, capsys):
    tally = Tally("bag importer")

    @_settings(40)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        _fuzz_bags(bags, tally, data)

    fuzz()
    tally.report(capsys)


@pytest.mark.slow
def test_fuzz_bag_importer_long(bags, capsys):
    tally = Tally("bag importer (long)")

    @_slow_settings(800)
    @given(st.data())
    def fuzz(data: st.DataObject) -> None:
        _fuzz_bags(bags, tally, data)

    fuzz()
    tally.report(capsys)
