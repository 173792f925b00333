"""``workbench study``: spec -> cells (axes applied, seeds, keys), a study on Dask equals the
episodes run directly, it resumes after a kill and recomputes only changed cells, bad input
fails before any cell runs. The full smoke study (1 worker, 2 workers, a `dask` CLI cluster)
is ``slow``."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from workbench.cli import main
from workbench.errors import StudyError
from workbench.studies import load_study, run_study
from workbench.studies.spec import apply_override

REPO = Path(__file__).resolve().parents[1]
SWEEP_SCENE = REPO / "scenes" / "noise_sweep.toml"
CYL_SCENE = REPO / "scenes" / "cylinder_rotate.toml"
SMOKE = REPO / "scenes" / "study_smoke.toml"
PAPER = REPO / "scenes" / "study_paper.toml"
PY = sys.executable


def _tiny(duration: float = 1.0, levels=(0.0, 5.0), seeds: int = 2, est=("paper", "rigid")) -> str:
    return f"""
name = "tiny"
estimators = {list(est)}
seeds = {seeds}
metrics = ["sources.{{source}}.rotation_error_deg.mean",
           "sources.{{source}}.translation_error_mm.mean",
           "sources.tactile_rigid.samples"]
scenes = ["{SWEEP_SCENE}"]
[set]
"motion.duration" = {duration}
[axes]
"noise.percent" = {list(levels)}
"""


def _write(tmp_path: Path, text: str, name: str = "tiny.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _reproducible(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if not k.endswith("_wall_s")} for r in rows]


@pytest.fixture(scope="module")
def client():
    """An in-process Dask cluster (threads): the same scheduler and task path, no spawn cost."""
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        silence_logs=40,
    )
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


# ----------------------------------------------------------------------------- spec


def test_cells_apply_axes_and_derive_seeds(tmp_path):
    from workbench.scene import scene_from_dict

    spec = load_study(_write(tmp_path, _tiny(levels=(0.0, 2.0, 7.0), seeds=3)))
    assert len(spec.cells) == 9
    assert len({c.cell_id for c in spec.cells}) == 9
    for c in spec.cells:
        scene = scene_from_dict(c.scene_data, path=c.scene_path)
        assert scene.noise.percent == c.axis_values["noise.percent"]
        assert scene.motion.duration == 1.0
        assert scene.motion.seed == c.seed
    # seed_from = "replicate": the same draws for one replicate at every noise level
    by_rep: dict[int, set[int]] = {}
    for c in spec.cells:
        by_rep.setdefault(c.replicate, set()).add(c.seed)
    assert all(len(s) == 1 for s in by_rep.values())
    assert len({next(iter(s)) for s in by_rep.values()}) == 3
    # seed_from = "cell": every cell its own seed
    spec2 = load_study(
        _write(tmp_path, 'seed_from = "cell"\n' + _tiny(levels=(0.0, 2.0), seeds=2), "c.toml")
    )
    assert len({c.seed for c in spec2.cells}) == 4
    # an explicit motion.seed axis is used as given
    text = _tiny(levels=(0.0,), seeds=1) + '"motion.seed" = [3, 11]\n'
    spec3 = load_study(_write(tmp_path, text, "s.toml"))
    assert sorted(c.seed for c in spec3.cells) == [3, 11]


def test_keys_change_only_with_their_cell(tmp_path):
    a = load_study(_write(tmp_path, _tiny(levels=(0.0, 5.0)), "a.toml"))
    b = load_study(_write(tmp_path, _tiny(levels=(0.0, 5.0, 9.0)), "b.toml"))
    ka = {c.cell_id for c in a.cells}
    kb = {c.cell_id for c in b.cells}
    assert ka < kb and len(kb - ka) == 2  # the new level's two replicates, nothing else
    c = load_study(_write(tmp_path, _tiny(duration=1.5), "c.toml"))
    assert not ka & {x.cell_id for x in c.cells}  # [set] changed every cell
    # the scene file's content is part of the key
    scene = tmp_path / "scene.toml"
    scene.write_text(SWEEP_SCENE.read_text())
    text = _tiny().replace(str(SWEEP_SCENE), str(scene))
    k1 = {x.cell_id for x in load_study(_write(tmp_path, text, "d.toml")).cells}
    scene.write_text(SWEEP_SCENE.read_text().replace("wobble_deg = 10.0", "wobble_deg = 9.0"))
    k2 = {x.cell_id for x in load_study(_write(tmp_path, text, "d.toml")).cells}
    assert not k1 & k2


def test_apply_override_nested_and_errors():
    d: dict = {"motion": {"seed": 0}}
    apply_override(d, "motion.seed", 4)
    apply_override(d, "camera.noise_std", 2.0)
    assert d == {"motion": {"seed": 4}, "camera": {"noise_std": 2.0}}
    with pytest.raises(StudyError, match="motion.seed is a int"):
        apply_override(d, "motion.seed.x", 1)


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ('"noise.percnt" = [1.0]\n', r"axis 'noise.percnt'.*noise_sweep.toml.*percnt"),
        ('"physics.friction" = [0.5]\n', r"axis 'physics.friction'.*noise_sweep.toml.*physics"),
        ('"run.estimators" = [["nope"]]\n', r"estimator names from .*'nope'"),
        ('"noise.percent" = [200.0]\n', r"noise.percent.*200"),
    ],
)
def test_bad_axis_names_spec_axis_and_scene(tmp_path, extra, match):
    text = _tiny(levels=(0.0,)).replace('"noise.percent" = [0.0]\n', "") + extra
    spec = _write(tmp_path, text)
    with pytest.raises(StudyError, match=match) as e:
        load_study(spec)
    assert str(spec) in str(e.value)


def test_missing_scene_names_spec_and_file(tmp_path):
    text = _tiny().replace(str(SWEEP_SCENE), "no_such_scene.toml")
    spec = _write(tmp_path, text)
    with pytest.raises(StudyError, match=r"tiny.toml: scenes: scene file not found: 'no_such"):
        load_study(spec)


def test_cli_bad_input_one_line_before_any_cell(tmp_path, capsys):
    spec = _write(tmp_path, _tiny() + '"motion.frobnicate" = [1]\n')
    out = tmp_path / "out"
    assert main(["study", str(spec), "--out", str(out), "--workers", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "motion.frobnicate" in err[0] and "StudyError" in err[0]
    assert not out.exists()
    # an unreachable scheduler: a free port nobody listens on
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    spec = _write(tmp_path, _tiny(), "ok.toml")
    t0 = time.perf_counter()
    code = main(
        ["study", str(spec), "--out", str(out), "--scheduler", f"tcp://127.0.0.1:{port}"]
        + ["--timeout", "2", "--quiet"]
    )
    assert code == 2 and time.perf_counter() - t0 < 30
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"127.0.0.1:{port}" in err[0] and "could not reach" in err[0]
    assert not (out / "cells").exists() or not any((out / "cells").iterdir())


def test_shipped_specs_load():
    smoke = load_study(SMOKE)
    assert len(smoke.cells) >= 8
    paper = load_study(PAPER)
    assert len(paper.cells) > len(smoke.cells)


# ----------------------------------------------------------------------------- running


def test_study_equals_episodes_run_directly(tmp_path, client):
    from workbench.pipeline import run_episode
    from workbench.scene import scene_from_dict
    from workbench.sim import simulate

    spec = load_study(_write(tmp_path, _tiny()))
    res = run_study(spec, tmp_path / "out", client=client, progress=False)
    assert (res.cells_total, res.cells_computed, res.cells_cached) == (4, 4, 0)
    info = json.loads((tmp_path / "out" / "study.json").read_text())
    assert (info["cells_total"], info["cells_computed"], info["cells_cached"]) == (4, 4, 0)
    assert (tmp_path / "out" / "summary.png").stat().st_size > 1000
    rows = {r["cell"]: r for r in _rows(tmp_path / "out" / "results.csv")}
    assert list(rows) == [c.cell_id for c in spec.cells]
    for c in spec.cells:
        # the reference: the same scene and seed through the pipeline in this process
        scene = scene_from_dict(c.scene_data, path=c.scene_path)
        m = run_episode(simulate(scene), estimators=("paper", "rigid"), vision=False).metrics
        r = rows[c.cell_id]
        for e in ("paper", "rigid"):
            s = m["sources"][f"tactile_{e}"]
            col = f"sources.tactile_{e}.rotation_error_deg.mean"
            assert float(r[col]) == s["rotation_error_deg"]["mean"]
            col = f"sources.tactile_{e}.translation_error_mm.mean"
            assert float(r[col]) == s["translation_error_mm"]["mean"]
        assert int(r["sources.tactile_rigid.samples"]) == 21  # 1 s at 20 Hz
        assert float(r["noise.percent"]) == c.axis_values["noise.percent"]
        assert r["status"] == "ok" and float(r["cell_wall_s"]) > 0
        if c.axis_values["noise.percent"] == 0.0:  # noise-free contacts: the truth
            assert float(r["sources.tactile_rigid.rotation_error_deg.mean"]) < 1e-6
        else:
            assert float(r["sources.tactile_rigid.rotation_error_deg.mean"]) > 1e-3


def test_rerun_keeps_cells_and_changed_spec_recomputes_only_changes(tmp_path, client):
    out = tmp_path / "out"
    a = load_study(_write(tmp_path, _tiny(levels=(0.0, 5.0)), "a.toml"))
    run_study(a, out, client=client, progress=False, plot=False)
    first = _rows(out / "results.csv")
    res = run_study(a, out, client=None, progress=False, plot=False)  # nothing to compute
    assert (res.cells_computed, res.cells_cached) == (0, 4)
    assert _rows(out / "results.csv") == first  # timings included: the cells were kept
    b = load_study(_write(tmp_path, _tiny(levels=(0.0, 5.0, 9.0)), "b.toml"))
    res = run_study(b, out, client=client, progress=False, plot=False)
    assert (res.cells_total, res.cells_computed, res.cells_cached) == (6, 2, 4)
    rows = _rows(out / "results.csv")
    assert [r["noise.percent"] for r in rows] == ["0.0", "0.0", "5.0", "5.0", "9.0", "9.0"]
    assert rows[:4] == first


def test_results_do_not_depend_on_worker_count(tmp_path, client):
    from dask.distributed import Client, LocalCluster

    spec = load_study(_write(tmp_path, _tiny(levels=(0.0, 3.0, 6.0))))
    run_study(spec, tmp_path / "one", client=client, progress=False, plot=False)
    with (
        LocalCluster(
            n_workers=3,
            threads_per_worker=1,
            processes=False,
            protocol="tcp",
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            silence_logs=40,
        ) as cl,
        Client(cl) as c3,
    ):
        run_study(spec, tmp_path / "three", client=c3, progress=False, plot=False)
    one = _reproducible(_rows(tmp_path / "one" / "results.csv"))
    three = _reproducible(_rows(tmp_path / "three" / "results.csv"))
    assert one == three and len(one) == 6


def test_killed_study_resumes_with_only_missing_cells(tmp_path, client):
    spec_path = _write(
        tmp_path, _tiny(duration=3.0, levels=(2.0, 4.0, 6.0, 8.0), seeds=2, est=("rigid",))
    )
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [PY, "-m", "workbench.cli", "study", str(spec_path), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--workers", "1", "--quiet", "--no-plot"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 90
        while time.time() < deadline:
            cells = list((out / "cells").glob("*.json")) if (out / "cells").is_dir() else []
            if len(cells) >= 2 or proc.poll() is not None:
                break
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    kept = {p.stem for p in (out / "cells").glob("*.json")}
    assert 2 <= len(kept) < 8, f"the kill came too late or too early: {len(kept)} cells done"
    # the killed run's worker process does not outlive it
    pids = {json.loads(p.read_text())["worker"]["pid"] for p in (out / "cells").glob("*.json")}
    deadline = time.time() + 60
    alive = set(pids)
    while alive and time.time() < deadline:
        for pid in list(alive):
            try:
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except (FileNotFoundError, ProcessLookupError):
                state = "gone"
            if state in ("gone", "Z", "X"):  # exited (a zombie only waits for its reaper)
                alive.discard(pid)
        time.sleep(0.2)
    assert not alive, f"worker processes {alive} outlived the killed study"
    spec = load_study(spec_path)
    res = run_study(spec, out, client=client, progress=False, plot=False)
    assert res.cells_cached == len(kept)
    assert res.cells_computed == 8 - len(kept)
    # the same final table as a study nobody interrupted
    ref = tmp_path / "ref"
    run_study(spec, ref, client=client, progress=False, plot=False)
    assert _reproducible(_rows(out / "results.csv")) == _reproducible(_rows(ref / "results.csv"))


# ----------------------------------------------------------------------------- slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.timeout(3600)  # three smoke studies of about a minute of CPU each, on a shared box
def test_smoke_study_same_results_on_1_and_2_workers_and_a_dask_cli_cluster(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    base = [PY, "-m", "workbench.cli", "study", str(SMOKE), "--quiet", "--no-plot"]
    subprocess.run([*base, "--out", str(tmp_path / "w1"), "--workers", "1"], env=env, check=True)
    subprocess.run([*base, "--out", str(tmp_path / "w2"), "--workers", "2"], env=env, check=True)
    port = _free_port()
    dask_bin = Path(PY).parent / "dask"
    sched = subprocess.Popen(
        [str(dask_bin), "scheduler", "--host", "127.0.0.1", "--port", str(port)]
        + ["--no-dashboard"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    worker = None
    try:
        worker = subprocess.Popen(
            [str(dask_bin), "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "2"]
            + ["--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        subprocess.run(
            [*base, "--out", str(tmp_path / "cli"), "--scheduler", f"tcp://127.0.0.1:{port}"]
            + ["--timeout", "30"],
            env=env,
            check=True,
        )
    finally:
        for p in (worker, sched):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    p.kill()
    w1 = _reproducible(_rows(tmp_path / "w1" / "results.csv"))
    assert len(w1) >= 8 and all(r["status"] == "ok" for r in w1)
    assert _reproducible(_rows(tmp_path / "w2" / "results.csv")) == w1
    assert _reproducible(_rows(tmp_path / "cli" / "results.csv")) == w1
    scenes = {r["scene"] for r in w1}
    assert len(scenes) >= 3
    physics = [r for r in w1 if r["physics.friction"]]
    assert len(physics) >= 2 and all(r["physics.slip_mm_max"] for r in physics)
    kinematic = [r for r in w1 if not r["physics.friction"]]
    assert len(kinematic) >= 6


def test_scheduler_without_workers_is_an_error_before_any_cell(tmp_path, capsys):
    from dask.distributed import LocalCluster

    spec = _write(tmp_path, _tiny())
    out = tmp_path / "out"
    with LocalCluster(
        n_workers=0,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        silence_logs=40,
    ) as cl:
        code = main(
            ["study", str(spec), "--out", str(out), "--scheduler", cl.scheduler_address]
            + ["--timeout", "1", "--quiet"]
        )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no workers" in err[0] and cl.scheduler_address in err[0]
    assert not (out / "cells").exists()
