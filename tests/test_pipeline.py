"""run_episode / write_outputs on scripted episodes (touch-only, rendered, recorded frames).

References: the scripted ground truth; metrics recomputed here with scipy's Rotation; the CSV
read back with the csv module.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.episode import CameraSpec, Episode, EstimateTrack, RunResult, TactileSample
from workbench.geometry import make_T, rot_z, transform_points
from workbench.pipeline import compute_metrics, run_episode, write_outputs
from workbench.tactile.surfaces import Cylinder

REGISTRY = Path(__file__).resolve().parents[1] / "markers" / "markers.toml"
R_PALM_CAMERA = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
CONTACTS = np.array([[0.03, 0, 0.02], [-0.03, 0, 0.02], [0, 0.03, -0.02], [0.0, 0.03, 0.03]])


def make_episode(*, duration=3.0, rate=100.0, camera=True, gap=None) -> Episode:
    """A cylinder turned +-30 deg about its axis, four fixed contacts (no slip, no noise);
    ``gap = (t0, t1)``: only two fingers touch in that interval (underdetermined)."""
    from workbench.markers import load_markers, place_marker

    surf = Cylinder(0.03, 0.1)
    T0 = make_T(np.eye(3), [0.0, -0.05, 0.15])
    ts = np.arange(int(duration * rate) + 1) / rate
    ang = np.radians(30) * np.sin(2 * np.pi * ts / duration)
    Ts = np.array([T0 @ make_T(rot_z(a), [0, 0, 0]) for a in ang])
    samples = []
    for t, T in zip(ts, Ts, strict=True):
        k = 2 if gap is not None and gap[0] <= t <= gap[1] else 4
        fingers = ("th", "ff", "mf", "rf")[:k]
        samples.append(
            TactileSample(t=float(t), fingers=fingers, ps_palm=transform_points(T, CONTACTS[:k]))
        )
    cam = mk = None
    if camera:
        mk = place_marker(load_markers(REGISTRY)["cylinder_label"], surf)
        cam = CameraSpec.kinect_like(make_T(R_PALM_CAMERA, [0.0, -0.45, 0.15]))
    return Episode(
        name="scripted",
        surface=surf,
        T_palm_object_initial=T0,
        tactile=tuple(samples),
        gt_t=ts,
        Ts_palm_object_gt=Ts,
        camera=cam,
        marker=mk,
    )


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_touch_only_episode_and_outputs(tmp_path):
    ep = make_episode(camera=False, gap=(1.0, 1.2))
    res = run_episode(ep)
    assert set(res.tracks) == {"ground_truth", "tactile_paper", "tactile_rigid"}
    assert res.occlusion_t is None
    write_outputs(res, tmp_path)
    for name in ("estimates.csv", "occlusion.csv", "metrics.json", "fig5.png"):
        assert (tmp_path / name).stat().st_size > 0
    rows = _read_csv(tmp_path / "estimates.csv")
    assert list(rows[0]) == ["t", "source", "x", "y", "z", "qw", "qx", "qy", "qz", "status"]
    assert [float(r["t"]) for r in rows] == sorted(float(r["t"]) for r in rows)
    under = [r for r in rows if r["status"] == "underdetermined"]
    assert under and all(r["x"] == "" and r["qw"] == "" for r in under)
    assert {r["source"] for r in under} == {"tactile_paper", "tactile_rigid"}
    assert all(1.0 <= float(r["t"]) <= 1.2 for r in under)
    # poses read back equal the tracks (quaternion wxyz, metres)
    ok = [r for r in rows if r["source"] == "tactile_rigid" and r["status"] == "ok"]
    tr = res.tracks["tactile_rigid"]
    for r in ok[::25]:
        k = int(np.argmin(np.abs(tr.t - float(r["t"]))))
        q = [float(r[c]) for c in ("qx", "qy", "qz", "qw")]
        np.testing.assert_allclose(
            Rotation.from_quat(q).as_matrix(), tr.Ts_palm_object[k, :3, :3], atol=1e-8
        )
        np.testing.assert_allclose(
            [float(r[c]) for c in "xyz"], tr.Ts_palm_object[k, :3, 3], atol=1e-8
        )
    m = json.loads((tmp_path / "metrics.json").read_text())
    # noise-free: exact until the gap (then the tracker could not see the turn while it had two
    # fingers, and re-anchors at the pose it kept)
    before = tr.t < 1.0
    np.testing.assert_allclose(tr.Ts_palm_object[before], ep.Ts_palm_object_gt[before], atol=1e-9)
    assert m["sources"]["tactile_rigid"]["rotation_about_axis_deg"]["n"] == 301 - 21
    assert m["sources"]["tactile_rigid"]["fraction_lost"] == pytest.approx(21 / 301, abs=1e-9)
    assert (tmp_path / "occlusion.csv").read_text().strip() == "t,marker_visible_fraction"


def test_metrics_against_an_independent_computation():
    """A fake track offset from the truth by known angles about the manipulation axis and a
    known translation: the metrics must report exactly those."""
    ep = make_episode(camera=False)
    n = len(ep.gt_t)
    offsets = np.where(np.arange(n) < n // 2, 2.0, -1.0)
    Ts = np.array(
        [
            T @ make_T(rot_z(np.radians(o)), [0.003, 0, 0])
            for T, o in zip(ep.Ts_palm_object_gt, offsets, strict=True)
        ]
    )
    track = EstimateTrack(source="tactile_rigid", t=ep.gt_t, Ts_palm_object=Ts, status=("ok",) * n)
    m = compute_metrics(RunResult(episode=ep, tracks={"tactile_rigid": track}))["sources"][
        "tactile_rigid"
    ]
    r = m["rotation_about_axis_deg"]
    assert r["min"] == pytest.approx(-1.0, abs=1e-9) and r["max"] == pytest.approx(2.0, abs=1e-9)
    assert r["mean"] == pytest.approx(offsets.mean(), abs=1e-9)
    # geodesic error via scipy, independently
    geo = Rotation.from_matrix(
        np.swapaxes(ep.Ts_palm_object_gt[:, :3, :3], 1, 2) @ Ts[:, :3, :3]
    ).magnitude()
    assert m["rotation_error_deg"]["mean"] == pytest.approx(np.degrees(geo).mean(), abs=1e-9)
    # translation: the 3 mm object-frame offset, rotated into the palm, is still 3 mm
    assert m["translation_error_mm"]["mean"] == pytest.approx(3.0, abs=1e-9)


@pytest.mark.render
def test_rendered_episode_runs_all_sources_and_recorded_frames_match(tmp_path):
    ep = make_episode(duration=1.0)
    res = run_episode(ep)
    assert set(res.tracks) == {"ground_truth", "vision", "tactile_paper", "tactile_rigid", "fused"}
    v = res.tracks["vision"]
    assert len(v.t) == 31 and np.allclose(np.diff(v.t), 1 / 30)
    assert res.marker_visible_fraction is not None and np.all(res.marker_visible_fraction > 0.99)
    mv = res.metrics["sources"]["vision"]
    assert mv["fraction_lost"] < 0.2
    assert mv["rotation_about_axis_deg"]["mean_abs"] < 5.0
    assert res.metrics["sources"]["fused"]["rotation_about_axis_deg"]["mean_abs"] < 1.0
    write_outputs(res, tmp_path / "out", save_frames=True)
    assert len(list((tmp_path / "out" / "frames").glob("*.png"))) == 31
    occ = _read_csv(tmp_path / "out" / "occlusion.csv")
    assert len(occ) == 31 and float(occ[0]["marker_visible_fraction"]) == pytest.approx(1.0)
    # The same frames written to a folder and read back as a recorded stream
    import cv2

    from workbench.vision import ImageFolderSource

    folder = tmp_path / "rec"
    folder.mkdir()
    frames = res.episode.frames
    with open(folder / "frames.csv", "w") as f:
        f.write("t,file\n")
        for i, t in enumerate(frames.times):
            cv2.imwrite(
                str(folder / f"{i:04d}.png"), cv2.cvtColor(frames.get(i), cv2.COLOR_RGB2BGR)
            )
            f.write(f"{t:.9f},{i:04d}.png\n")
    rec = run_episode(dataclasses.replace(ep, frames=ImageFolderSource(folder)))
    v2 = rec.tracks["vision"]
    assert v2.status == v.status
    ok = v.ok
    np.testing.assert_allclose(v2.Ts_palm_object[ok], v.Ts_palm_object[ok], atol=1e-9)
    assert np.all(np.isnan(rec.marker_visible_fraction))  # a recorded folder has no occlusion


def test_vision_skipped_without_marker_or_frames():
    ep = dataclasses.replace(make_episode(camera=True), marker=None)
    res = run_episode(ep)
    assert "vision" not in res.tracks and "fused" not in res.tracks
    assert res.metrics["run"]["vision_skipped"] == "no camera or no marker"
