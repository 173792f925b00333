"""The paper's Fig. 5 experiment on the shipped scenes, offscreen, through ``workbench run``.

What it must show (paper Sec. VI): vision loses the marker while the fingers turn the object
(the paper: at 25 deg), never reporting a pose for a mostly hidden marker; the tactile default
estimator stays within +-1 deg of the truth throughout; vision's error while the marker is
visible is reported beside the paper's 4-5 deg. Ground truth is the simulation's.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.render

SCENES = Path(__file__).resolve().parents[1] / "scenes"


@pytest.fixture(scope="module", params=["cylinder_rotate.toml", "box_rotate.toml"])
def run_dir(request, tmp_path_factory):
    from workbench.cli import main

    out = tmp_path_factory.mktemp(request.param.split(".")[0])
    assert main(["run", str(SCENES / request.param), "--out", str(out), "--quiet"]) == 0
    return out


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_outputs_have_every_source(run_dir):
    rows = _rows(run_dir / "estimates.csv")
    assert {r["source"] for r in rows} == {
        "ground_truth",
        "vision",
        "tactile_paper",
        "tactile_rigid",
        "fused",
    }
    for r in rows:
        assert (r["status"] == "ok") == (r["x"] != ""), r
    occ = _rows(run_dir / "occlusion.csv")
    vision = [r for r in rows if r["source"] == "vision"]
    assert len(occ) == len(vision) > 0
    # camera at 30 fps on the same timeline as the tactile samples
    t = np.array([float(r["t"]) for r in vision])
    np.testing.assert_allclose(np.diff(t), 1 / 30, atol=1e-6)
    assert (run_dir / "fig5.png").stat().st_size > 10_000


def test_vision_loses_the_marker_during_the_rotation(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    v = m["sources"]["vision"]
    assert v["ok"] > 0.2 * v["samples"], "the marker must be seen at rest"
    assert v["fraction_lost"] > 0.1, "the fingers must hide the marker during the turns"
    # lost while the object is turned, not at rest (the paper: at 25 deg)
    assert abs(v["first_lost_at_gt_angle_deg"]) > 8.0
    occ = m["occlusion"]
    assert occ["visible_fraction_min"] < 0.99  # a finger over the marker
    assert occ["vision_lost_while_occluded"] > 0.8  # lost because of the fingers
    # never a pose while more than 5 % of the marker is hidden (a finger on its border is enough
    # to make ArUco miss it or its corners untrustworthy)
    assert occ["vision_pose_while_partly_hidden"] == 0
    # vision's error while visible is reported beside the paper's 4-5 deg
    assert v["rotation_about_axis_deg"]["n"] > 0
    assert m["paper_reference"]["vision_mean_error_deg"] == {"cylinder": 5.0, "box": 4.0}


def test_tactile_default_estimator_within_one_degree(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    r = m["sources"]["tactile_rigid"]["rotation_about_axis_deg"]
    assert -1.0 <= r["min"] and r["max"] <= 1.0, r
    assert m["sources"]["tactile_rigid"]["fraction_lost"] == 0.0
    # at the camera frames too (both estimators on the same moments)
    at = m["sources"]["tactile_rigid"]["at_camera_frames"]["rotation_about_axis_deg"]
    assert -1.0 <= at["min"] and at["max"] <= 1.0


def test_fused_pulls_out_the_drift_slip_puts_into_touch(tmp_path_factory):
    """cylinder_slip: the fingertips slide over the object, which the anchored tracker reads
    as rolling (A2), so touch drifts by ~20 deg; whenever the marker is trusted the fused
    estimate is pulled back to the truth, and while it is hidden touch carries it."""
    from workbench.cli import main

    out = tmp_path_factory.mktemp("cylinder_slip")
    assert main(["run", str(SCENES / "cylinder_slip.toml"), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())["sources"]
    touch = m["tactile_rigid"]["rotation_about_axis_deg"]
    fused = m["fused"]["rotation_about_axis_deg"]
    assert max(abs(touch["min"]), abs(touch["max"])) > 10.0  # touch alone has drifted
    assert fused["mean_abs"] < 0.6 * touch["mean_abs"]
    assert fused["rms"] < 0.7 * touch["rms"]
    # during the pause at -30 deg the marker is in view: touch is ~20 deg off, fused is pulled
    # back to the truth within a second of trusted vision
    rows = _rows(out / "estimates.csv")
    q = {
        (r["source"], r["t"]): np.array([float(r[k]) for k in ("qw", "qx", "qy", "qz")])
        for r in rows
        if r["status"] == "ok"
    }
    hold = [r["t"] for r in rows if r["source"] == "fused" and 12.5 <= float(r["t"]) <= 14.5]
    assert len(hold) > 150

    def err(src, t):
        c = min(1.0, abs(float(q[(src, t)] @ q[("ground_truth", t)])))
        return np.degrees(2 * np.arccos(c))

    assert min(err("tactile_rigid", t) for t in hold) > 15.0
    assert max(err("fused", t) for t in hold) < 2.0
