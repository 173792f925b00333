"""record -> (bag) -> replay: same estimates, killed recordings, hand-written and touch-only
sessions, malformed sessions through the CLI, the sensor-level chain."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.cli import main
from workbench.commands.replay import replay_session
from workbench.geometry import make_T
from workbench.rosbag import export_bag, import_bag
from workbench.session import SessionWriter, read_session, synthetic_episode, write_session
from workbench.testing import assert_poses_close

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "cylinder_rotate.toml"
URDF = REPO / "scenes" / "hands" / "shadow_like.urdf"


def _have_sim() -> bool:
    try:
        import workbench.scene  # noqa: F401
        import workbench.sim  # noqa: F401
    except ImportError:
        return False
    return SCENE.is_file()


needs_sim = pytest.mark.skipif(not _have_sim(), reason="scene/sim modules or scene file missing")


def read_estimates(path: Path) -> dict[str, list[list[str]]]:
    """estimates.csv rows grouped by source."""
    out: dict[str, list[list[str]]] = {}
    with open(path, newline="") as f:
        r = csv.reader(f)
        assert next(r) == ["t", "source", "x", "y", "z", "qw", "qx", "qy", "qz", "status"]
        for row in r:
            out.setdefault(row[1], []).append(row)
    return out


def assert_same_estimates(a, b) -> None:
    """Two RunResults carry the same tactile tracks (times to 1 ns, poses to 1e-12)."""
    names = sorted(k for k in a.tracks if k.startswith("tactile_"))
    assert names and names == sorted(k for k in b.tracks if k.startswith("tactile_"))
    for k in names:
        ta, tb = a.tracks[k], b.tracks[k]
        assert ta.status == tb.status
        np.testing.assert_allclose(ta.t, tb.t, atol=1e-9, rtol=0)
        np.testing.assert_allclose(ta.Ts_palm_object, tb.Ts_palm_object, atol=1e-12, rtol=0)


def assert_same_estimates_csv(pa: Path, pb: Path) -> None:
    ea, eb = read_estimates(pa), read_estimates(pb)
    assert sorted(ea) == sorted(eb)
    for src in ea:
        assert len(ea[src]) == len(eb[src])
        for ra, rb in zip(ea[src], eb[src], strict=True):
            assert ra[9] == rb[9]  # status
            va = np.array([float(v) if v else np.nan for v in ra[2:9]])
            vb = np.array([float(v) if v else np.nan for v in rb[2:9]])
            np.testing.assert_allclose(va, vb, atol=1e-8, rtol=0, equal_nan=True)


# ------------------------------------------------------------------ round trips


@pytest.fixture(scope="module")
def synthetic_session(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("syn") / "session"
    write_session(synthetic_episode(duration_s=4.0, rate_hz=50.0), d)
    return d


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_round_trip_replays_to_the_same_estimates(synthetic_session, tmp_path, storage):
    export_bag(synthetic_session, tmp_path / "bag", storage=storage)
    import_bag(tmp_path / "bag", tmp_path / "back")
    est = ("paper", "rigid", "robust")
    a = replay_session(synthetic_session, tmp_path / "out_a", estimators=est)
    b = replay_session(tmp_path / "back", tmp_path / "out_b", estimators=est)
    assert_same_estimates(a, b)
    assert_same_estimates_csv(
        tmp_path / "out_a" / "estimates.csv", tmp_path / "out_b" / "estimates.csv"
    )
    # and the estimates are right (exact contacts): an independent check, not a self-comparison
    ep = read_session(synthetic_session)
    for T, Tgt in zip(a.tracks["tactile_rigid"].Ts_palm_object, ep.Ts_palm_object_gt, strict=True):
        assert_poses_close(T, Tgt, atol_m=1e-9, atol_rad=1e-8)


@needs_sim
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_record_export_import_replay_same_estimates(tmp_path, storage):
    rec = tmp_path / "rec"
    assert main(["record", str(SCENE), "--out", str(rec), "--no-frames", "--quiet"]) == 0
    assert (
        main(["bag", "export", str(rec), "--out", str(tmp_path / "bag"), "--storage", storage]) == 0
    )
    assert main(["bag", "import", str(tmp_path / "bag"), "--out", str(tmp_path / "back")]) == 0
    a = replay_session(rec, tmp_path / "out_a", estimators=("paper", "rigid"))
    b = replay_session(tmp_path / "back", tmp_path / "out_b", estimators=("paper", "rigid"))
    assert_same_estimates(a, b)
    assert_same_estimates_csv(
        tmp_path / "out_a" / "estimates.csv", tmp_path / "out_b" / "estimates.csv"
    )


@needs_sim
def test_record_then_replay_matches_the_simulated_run(tmp_path):
    """Replaying the recorded session gives what running the simulated episode directly gives."""
    from workbench import pipeline
    from workbench.scene import load_scene
    from workbench.sim import simulate

    rec = tmp_path / "rec"
    assert (
        main(["record", str(SCENE), "--out", str(rec), "--no-frames", "--quiet", "--seed", "4"])
        == 0
    )
    direct = pipeline.run_episode(
        simulate(load_scene(SCENE), seed=4), estimators=("rigid",), vision=False, fused=False
    )
    replayed = replay_session(rec, None, estimators=("rigid",))
    assert_same_estimates(direct, replayed)


# ------------------------------------------------------------------ killed recordings

_KILLED_RECORDER = (
    "import sys\n"
    "from workbench.session import synthetic_episode, write_session\n"
    "write_session(synthetic_episode(duration_s=20.0, rate_hz=100.0), sys.argv[1], realtime=4.0,"
    " fsync_interval_s=0.05)\n"
)


def _kill_when(proc: subprocess.Popen, path: Path, size: int) -> None:
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if path.is_file() and path.stat().st_size > size:
                break
            if proc.poll() is not None:
                pytest.fail(f"the recorder ended early: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.02)
        else:
            pytest.fail("the recorder did not get going")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


def test_recording_killed_with_sigkill_replays_cleanly(tmp_path):
    d = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_RECORDER, str(d)],
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stderr=subprocess.PIPE,
    )
    _kill_when(proc, d / "contacts.csv", 30_000)
    out = tmp_path / "out"
    assert main(["replay", str(d), "--out", str(out), "--estimators", "rigid"]) == 0
    ep = read_session(d)
    n = len(ep.tactile)
    assert 20 < n < 2001  # killed mid-run
    est = read_estimates(out / "estimates.csv")["tactile_rigid"]
    assert len(est) == n and all(r[9] == "ok" for r in est)
    # every sample read back is whole and exact: the kill lost no part of one
    full = synthetic_episode(duration_s=20.0, rate_hz=100.0)
    for k, s in enumerate(ep.tactile):
        assert s.t == full.tactile[k].t and s.fingers == full.tactile[k].fingers
        np.testing.assert_array_equal(s.ps_palm, full.tactile[k].ps_palm)
    m = json.loads((out / "metrics.json").read_text())
    assert m["session"]["samples"] == n
    assert m["sources"]["tactile_rigid"]["rotation_error_deg"]["max"] < 1e-5


@needs_sim
def test_workbench_record_killed_with_sigkill_replays_cleanly(tmp_path):
    d = tmp_path / "killed"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "workbench.cli",
            "record",
            str(SCENE),
            "--out",
            str(d),
            "--no-frames",
            "--realtime",
            "2",
            "--quiet",
        ],
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stderr=subprocess.PIPE,
    )
    _kill_when(proc, d / "contacts.csv", 20_000)
    result = replay_session(d, tmp_path / "out", estimators=("rigid",))
    n = len(read_session(d).tactile)
    assert len(result.tracks["tactile_rigid"].t) == n > 0


# ------------------------------------------------------------------ sessions not from us


def _hand_written_session(d: Path, *, with_truth: bool = True) -> list[np.ndarray]:
    """A session written as plain text, as a lab script would: a box turned about z and
    shifted, four fixed contacts on its faces. Truth from scipy's Rotation."""
    d.mkdir(parents=True)
    (d / "session.toml").write_text(
        "# written by hand\n"
        "[object]\n"
        'primitive = "box"\n'
        "extents = [0.04, 0.04, 0.06]\n"
        "[initial]\n"
        "T_palm_object = [[1, 0, 0, 0.01], [0, 1, 0, 0.02], [0, 0, 1, 0.1], [0, 0, 0, 1]]\n"
    )
    ps_obj = np.array(
        [[0.02, 0.005, 0.01], [-0.02, -0.004, 0.0], [0.003, 0.02, -0.02], [-0.006, -0.02, 0.015]]
    )
    truth = []
    lines = ["t,finger,x,y,z"]
    gt = ["t,x,y,z,qw,qx,qy,qz"]
    for k in range(60):
        t = k / 30
        rot = Rotation.from_euler("z", 20 * np.sin(t), degrees=True)
        p = np.array([0.01, 0.02, 0.1]) + [0.002 * t, 0.0, -0.001 * t]
        truth.append(make_T(rot.as_matrix(), p))
        for f, q in zip(("th", "ff", "mf", "rf"), rot.apply(ps_obj) + p, strict=True):
            lines.append(f"{t:.6f},{f},{q[0]:.9f},{q[1]:.9f},{q[2]:.9f}")
        x, y, z, w = rot.as_quat()
        gt.append(f"{t:.6f},{p[0]:.9f},{p[1]:.9f},{p[2]:.9f},{w:.9f},{x:.9f},{y:.9f},{z:.9f}")
    (d / "contacts.csv").write_text("\n".join(lines) + "\n")
    if with_truth:
        (d / "ground_truth.csv").write_text("\n".join(gt) + "\n")
    return truth


def test_hand_written_session_replays_to_the_truth(tmp_path, capsys):
    truth = _hand_written_session(tmp_path / "lab")
    out = tmp_path / "out"
    assert (
        main(["replay", str(tmp_path / "lab"), "--out", str(out), "--estimators", "rigid,paper"])
        == 0
    )
    assert "replayed" in capsys.readouterr().out
    for name in ("estimates.csv", "metrics.json", "fig5.png"):  # the same outputs as `run`
        assert (out / name).is_file()
    est = read_estimates(out / "estimates.csv")
    assert "vision" not in est and "fused" not in est  # no camera: touch only
    for src in ("tactile_rigid", "tactile_paper"):
        assert len(est[src]) == len(truth)
        for row, T in zip(est[src], truth, strict=True):
            T_est = make_T(
                Rotation.from_quat(
                    [float(v) for v in (row[6], row[7], row[8], row[5])]
                ).as_matrix(),
                [float(v) for v in row[2:5]],
            )
            assert_poses_close(T_est, T, atol_m=1e-6, atol_rad=1e-5)
    m = json.loads((out / "metrics.json").read_text())
    assert m["session"]["contacts_source"] == "contacts.csv"
    assert m["sources"]["tactile_rigid"]["rotation_error_deg"]["max"] < 1e-3


def test_touch_only_session_replays(tmp_path):
    """session.toml + contacts.csv only: no truth, no camera; estimates still come out."""
    truth = _hand_written_session(tmp_path / "touch", with_truth=False)
    assert sorted(p.name for p in (tmp_path / "touch").iterdir()) == [
        "contacts.csv",
        "session.toml",
    ]
    result = replay_session(tmp_path / "touch", tmp_path / "out", estimators=("rigid",))
    assert "ground_truth" not in result.tracks and "vision" not in result.tracks
    tr = result.tracks["tactile_rigid"]
    assert len(tr.t) == len(truth)
    assert_poses_close(tr.Ts_palm_object[-1], truth[-1], atol_m=1e-6, atol_rad=1e-5)
    assert (tmp_path / "out" / "estimates.csv").is_file()


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (
            lambda d: (d / "contacts.csv").write_text("t,finger,x,z\n"),
            "contacts.csv, line 1: expected a header",
        ),
        (
            lambda d: (d / "contacts.csv").write_text(
                (d / "contacts.csv").read_text().replace("0.033333,th,", "0.033333,th,nan,", 1)
            ),
            "contacts.csv, line 6:",
        ),
        (
            lambda d: (d / "contacts.csv").write_text(
                (d / "contacts.csv").read_text() + "0.5,th,0,0,0\n"
            ),
            "time goes back",
        ),
        (lambda d: (d / "session.toml").unlink(), "session.toml not found"),
    ],
    ids=["bad-header", "nan", "time-back", "missing-file"],
)
def test_malformed_session_replay_is_one_line_exit_2(tmp_path, capsys, edit, expected):
    _hand_written_session(tmp_path / "bad")
    edit(tmp_path / "bad")
    code = main(["replay", str(tmp_path / "bad"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert "\n" not in err and err.startswith("workbench replay: SessionError:")
    assert expected in err
    assert not (tmp_path / "out").exists()  # nothing half-written


# ------------------------------------------------------------------ frames and the sensor chain


class _NoMarkerFrames:
    """Camera frames that show no marker (vision loses it on every frame)."""

    def __init__(self, n: int) -> None:
        self.times = np.arange(n) / 10.0
        self.visible_fraction = np.zeros(n)

    def __len__(self) -> int:
        return len(self.times)

    def get(self, i: int) -> np.ndarray:
        return np.full((48, 64, 3), 90 + i, np.uint8)


def test_missing_frame_is_skipped_and_counted_in_metrics(tmp_path):
    import dataclasses

    from workbench.episode import CameraSpec, MarkerSpec

    ep = dataclasses.replace(
        synthetic_episode(duration_s=1.0, rate_hz=20.0),
        camera=CameraSpec.kinect_like(
            make_T(np.eye(3), [0.0, 0.0, -0.3]), width=64, height=48, f=60
        ),
        marker=MarkerSpec("DICT_4X4_50", 1, 0.02, make_T(np.eye(3), [0.0, 0.0, 0.04])),
        frames=_NoMarkerFrames(8),
    )
    write_session(ep, tmp_path / "s")
    (tmp_path / "s" / "frames" / "000002.png").unlink()
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "s"), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["session"]["frames_missing"] == 1 and m["session"]["frames_listed"] == 8
    est = read_estimates(out / "estimates.csv")
    assert len(est["vision"]) == 7  # the missing frame is not there, the others are
    assert all(r[9] != "ok" for r in est["vision"])  # no marker in these frames


def _circumsphere(ps: np.ndarray) -> tuple[np.ndarray, float]:
    A = 2 * (ps[1:] - ps[0])
    b = np.sum(ps[1:] ** 2 - ps[0] ** 2, axis=1)
    c = np.linalg.solve(A, b)
    return c, float(np.linalg.norm(ps[0] - c))


def test_sensor_level_session_replays(tmp_path):
    """wrench.csv + joints.csv + [hand], no contacts.csv: replay goes through Eq 18 and FK.

    The object is the sphere through the four fingertip contacts (so they lie exactly on it),
    held still: every estimate must be the initial pose."""
    from workbench.hand import Hand
    from workbench.tactile.sensing import SphereTip, synthesize_wrench

    hand = Hand.from_urdf(URDF)
    q = dict(zip(hand.joint_names, 0.5 * (hand.lower + hand.upper), strict=True))
    Ts = hand.fk(q)
    fingers = ("th", "ff", "mf", "lf")
    dirs = {
        "th": [0.3, 1.0, 0.2],
        "ff": [0.0, -1.0, 0.3],
        "mf": [0.2, -1.0, -0.2],
        "lf": [-0.4, -1.0, 0.0],
    }
    wr, ps = {}, []
    for f in fingers:
        n = np.asarray(dirs[f]) / np.linalg.norm(dirs[f])
        r = hand.tips[f].radius
        wr[f] = synthesize_wrench(SphereTip(r), r * n, -1.5 * n)
        ps.append(Ts[f][:3, :3] @ (r * n) + Ts[f][:3, 3])
    c, radius = _circumsphere(np.array(ps))
    T0 = make_T(np.eye(3), c)
    with SessionWriter(
        tmp_path / "s",
        object_spec={"primitive": "sphere", "radius": radius},
        T_palm_object_initial=T0,
        hand={"urdf": str(URDF)},
    ) as w:
        for k in range(10):
            w.write_joints(0.01 * k, q)
            w.write_wrench(0.01 * k, wr)
    result = replay_session(tmp_path / "s", tmp_path / "out", estimators=("rigid", "paper"))
    for name in ("tactile_rigid", "tactile_paper"):
        tr = result.tracks[name]
        assert len(tr.t) == 10 and all(s == "ok" for s in tr.status)
        for T in tr.Ts_palm_object:
            assert_poses_close(T, T0, atol_m=1e-9, atol_rad=1e-7)
    assert result.metrics["session"]["contacts_source"] == "wrench.csv+joints.csv"
