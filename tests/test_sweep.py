"""The noise study (Fig. 3): batched solvers equal the single ones, the batched tracker equals the
Tracker, the CSV has its columns, and the workbench beats the paper under the step reading."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from workbench.cli import main
from workbench.episode import TactileSample
from workbench.scene import load_scene
from workbench.study import (
    CSV_COLUMNS,
    SweepRow,
    _polar_batch,
    estimate_trial,
    paper_batch,
    robust_batch,
    run_sweep,
    simulate_trial,
    write_sweep_csv,
)
from workbench.tactile import Tracker, polar_rotation, solve_paper, solve_robust

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "noise_sweep.toml"


@pytest.fixture(scope="module")
def scene():
    s = load_scene(SCENE)
    return dataclasses.replace(s, motion=dataclasses.replace(s.motion, duration=4.0))


def _problems(n: int, noise: float, seed: int):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 4, 3)) * 0.03
    R = Rotation.random(n, random_state=seed).as_matrix()
    d = rng.normal(size=(n, 3)) * 0.1
    Q = np.einsum("bij,bnj->bni", R, P) + d[:, None] + rng.normal(size=P.shape) * noise
    return P, Q, R, d


def test_polar_batch_is_the_svd_polar_factor():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(500, 3, 3))
    A[:50] = -A[:50] @ np.diag([1.0, 1.0, -1.0])  # det < 0 too: the det fix
    R = _polar_batch(A)
    ref = np.array([polar_rotation(a)[0] for a in A])
    np.testing.assert_allclose(R, ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_paper_batch_equals_solve_paper():
    P, Q, R, d = _problems(400, 0.002, 1)
    Tb = paper_batch(P, Q)
    for i in range(len(P)):
        e = solve_paper(P[i], Q[i])
        if e.iterations < 80:  # Eq 12 converged: the same fixed point to rounding
            np.testing.assert_allclose(Tb[i], e.T_palm_object, atol=1e-9)
    # noise-free: the exact pose, and coplanar contacts go through solve_paper's Eq 14 path
    P0, Q0, R0, d0 = _problems(50, 0.0, 2)
    P0[:5, :, 2] = 0.0
    Q0[:5] = np.einsum("bij,bnj->bni", R0[:5], P0[:5]) + d0[:5, None]
    T0 = paper_batch(P0, Q0)
    np.testing.assert_allclose(T0[:, :3, :3], R0, atol=1e-9)
    np.testing.assert_allclose(T0[:, :3, 3], d0, atol=1e-9)


def test_robust_batch_equals_solve_robust():
    P, Q, _, _ = _problems(300, 0.0005, 3)
    Q[::3, 1] += np.array([0.0, 0.02, 0.0])  # a slipped contact in every third problem
    Tb = robust_batch(P, Q)
    for i in range(len(P)):
        np.testing.assert_allclose(Tb[i], solve_robust(P[i], Q[i]).T_palm_object, atol=1e-9)


@pytest.mark.parametrize("reading", ["step", "size"])
@pytest.mark.parametrize("estimator", ["paper", "rigid", "robust"])
def test_the_batched_tracker_is_the_tracker(scene, reading, estimator):
    """The sweep's 'tracker' loop reproduces Tracker(mode='anchored'), sample by sample, with
    the Eq 16 noise of its touch-down projection through the perturb_object hook."""
    trial = simulate_trial(scene, 3.0, reading, 0)
    fingers = tuple(scene.contacts)
    anchored: set[str] = set()
    now = [0]

    def eq16(f: str, p: np.ndarray) -> np.ndarray:  # the noise of each projection
        i = fingers.index(f)
        if f not in anchored:
            anchored.add(f)
            return p + trial.anchor_noise[i]
        return p + trial.reanchor_noise[now[0], i]  # a robust re-anchoring

    tk = Tracker(scene.surface, trial.Ts_true[0], estimator=estimator, perturb_object=eq16)
    ref = []
    drops = 0
    for k in range(len(trial.ps_palm)):
        now[0] = k
        u = tk.update(TactileSample(t=0.05 * k, fingers=fingers, ps_palm=trial.ps_palm[k]))
        ref.append(u.T_palm_object)
        drops += len(u.dropped_fingers)
    ref = np.array(ref)
    if estimator == "robust" and reading == "size":
        assert drops > 0  # the re-anchoring path is exercised
    got = estimate_trial(scene.surface, [trial], estimator, "tracker")[0]
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_paper_loop_carries_its_contacts_as_a_random_walk(scene):
    t0 = simulate_trial(scene, 0.0, "step", 0)
    np.testing.assert_allclose(
        t0.ps_object_loop, np.broadcast_to(t0.contacts, t0.ps_object_loop.shape)
    )
    t = simulate_trial(scene, 10.0, "step", 0)
    drift = np.linalg.norm(t.ps_object_loop - t.contacts, axis=2)
    q, _ = scene.surface.closest_points(t.ps_object_loop.reshape(-1, 3))
    np.testing.assert_allclose(q, t.ps_object_loop.reshape(-1, 3), atol=1e-12)  # on the surface
    half = len(drift) // 2
    assert drift[-1].mean() > drift[half // 4].mean()  # errors accumulate
    s = simulate_trial(scene, 10.0, "size", 0)
    size = 0.1 * scene.surface.characteristic_size()
    err = np.linalg.norm(
        s.ps_palm
        - np.einsum("kij,fj->kfi", s.Ts_true[:, :3, :3], s.contacts)
        - s.Ts_true[:, None, :3, 3],
        axis=2,
    )
    assert 0.5 * size < np.median(err) < 3 * size  # |N(0, I3)| ~ 1.5 sigma


def test_workbench_beats_the_paper_under_the_step_reading(scene):
    res = run_sweep(scene, levels=[0.0, 5.0, 10.0, 20.0], trajectories=3)
    by = {(r.estimator, r.noise_percent): r for r in res.rows}
    assert by[("paper", 0.0)].rot_err_mean_deg < 1e-6  # exact without noise
    for level in (5.0, 10.0, 20.0):
        paper = by[("paper", level)]
        for est in ("rigid", "robust"):
            r = by[(est, level)]
            assert r.rot_err_mean_deg <= 0.5 * paper.rot_err_mean_deg
            assert r.trans_err_mean_cm <= 0.5 * paper.trans_err_mean_cm
    # and the solver alone does not do it: rigid in the paper's loop stays near the paper
    abl = {(r.estimator, r.noise_percent): r for r in res.ablation}
    assert abl[("rigid@paper", 10.0)].rot_err_mean_deg > 0.5 * by[("paper", 10.0)].rot_err_mean_deg


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["paper", "rigid", "robust", "x@y"]),
            st.floats(0, 100, allow_nan=False),
            *[finite] * 6,
        ),
        min_size=0,
        max_size=6,
    )
)
def test_a_written_sweep_csv_has_exactly_the_columns(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("csv") / "sweep.csv"
    write_sweep_csv([SweepRow(*r) for r in rows], path)
    with path.open(newline="") as fh:
        got = list(csv.reader(fh))
    assert tuple(got[0]) == CSV_COLUMNS
    assert len(got) == len(rows) + 1
    for line, r in zip(got[1:], rows, strict=True):
        assert line[0] == r[0]
        np.testing.assert_allclose([float(x) for x in line[1:]], r[1:], rtol=1e-5, atol=1e-300)


def test_cli_writes_csv_and_figure(tmp_path, scene):
    small = tmp_path / "small.toml"
    text = SCENE.read_text()
    text = text.replace("duration = 20.0", "duration = 3.0")
    text = text.replace(
        "levels = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 18, 20]", "levels = [0, 10]"
    )
    small.write_text(text)
    out = tmp_path / "out"
    assert (
        main(
            [
                "sweep",
                str(small),
                "--out",
                str(out),
                "--trajectories",
                "2",
                "--quiet",
                "--reading",
                "both",
            ]
        )
        == 0
    )
    for name in ("sweep.csv", "sweep_ablation.csv", "sweep_size.csv"):
        with (out / name).open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert tuple(rows[0].keys()) == CSV_COLUMNS
    with (out / "sweep.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["estimator"] for r in rows} == {"paper", "rigid", "robust"} and len(rows) == 6
    for png in ("sweep.png", "sweep_size.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (
        main(
            [
                "sweep",
                str(REPO / "scenes" / "cylinder_rotate.toml"),
                "--out",
                str(tmp_path / "x"),
                "--quiet",
            ]
        )
        == 2
    )  # no [sweep]: one clear error
