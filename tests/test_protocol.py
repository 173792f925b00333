"""The estimator protocol and registry, and run_episode as the merge of the sources' timelines.

References: the scripted ground truth of tests/test_pipeline.py (a cylinder turned +-30 deg,
four sticking contacts, no noise) compared with scipy's Rotation; a hand-written estimator
that returns the truth, registered for the test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_pipeline import make_episode

from workbench.cli import main
from workbench.pipeline import run_episode
from workbench.tactile.protocol import STATUSES, SourceUpdate
from workbench.tactile.registry import (
    UnknownEstimator,
    estimator_names,
    make_estimator,
    parse_estimator_names,
    register_estimator,
    unregister_estimator,
)

#: The built-in estimators every checkout registers.
BUILTINS = ("paper", "rigid", "robust", "ekf", "pf", "slip")


def _rot_err_deg(Ra, Rb):
    return np.degrees(Rotation.from_matrix(np.swapaxes(Ra, -1, -2) @ Rb).magnitude())


class _Oracle:
    """Returns the scripted truth with a fixed covariance (a reference, not an estimator)."""

    def __init__(self, surface, T0, *, truth=None, mode="anchored"):
        self.truth = truth
        self.k = 0

    def update(self, sample):
        T = self.truth[self.k]
        self.k += 1
        return SourceUpdate(
            t=sample.t,
            T_palm_object=T,
            status="ok",
            covariance=np.diag([1e-4] * 3 + [1e-6] * 3),
            extras={"answer": 42.0, "not_a_number": "skipped"},
        )


def test_builtins_registered_and_round_trip():
    names = estimator_names()
    for n in BUILTINS:
        assert n in names
    register_estimator("oracle_t", _Oracle)
    try:
        assert "oracle_t" in estimator_names()
        with pytest.raises(ValueError, match="already registered"):
            register_estimator("oracle_t", _Oracle)
        ep = make_episode(camera=False, duration=1.0)
        est = make_estimator(
            "oracle_t", ep.surface, ep.T_palm_object_initial, truth=ep.Ts_palm_object_gt
        )
        u = est.update(ep.tactile[0])
        assert u.status == "ok"
        np.testing.assert_allclose(u.T_palm_object, ep.Ts_palm_object_gt[0])
    finally:
        unregister_estimator("oracle_t")
    assert "oracle_t" not in estimator_names()


def test_unknown_name_one_error_listing_registered():
    with pytest.raises(UnknownEstimator) as e:
        make_estimator("kalman9", None, np.eye(4))
    msg = str(e.value)
    assert "kalman9" in msg and all(n in msg for n in estimator_names())
    with pytest.raises(UnknownEstimator, match="'nope'"):
        parse_estimator_names("rigid,nope")
    ep = make_episode(camera=False, duration=0.5)
    with pytest.raises(UnknownEstimator, match="registered: paper"):
        run_episode(ep, estimators=("rigid", "nope"), vision=False)


def test_cli_unknown_estimator_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "scenes/cylinder_rotate.toml", "--out", str(tmp_path), "--estimators", "xx"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown estimator 'xx'" in err and "rigid" in err and "Traceback" not in err


def test_source_update_validates():
    with pytest.raises(ValueError, match="status"):
        SourceUpdate(t=0.0, T_palm_object=None, status="fine")
    with pytest.raises(ValueError, match="6x6"):
        SourceUpdate(t=0.0, T_palm_object=np.eye(4), status="ok", covariance=np.eye(3))
    assert "ok" in STATUSES and "underdetermined" in STATUSES


def test_pipeline_runs_a_registered_estimator_it_does_not_know():
    ep = make_episode(camera=False, duration=1.0)
    register_estimator(
        "oracle_p", lambda s, T0, **o: _Oracle(s, T0, truth=ep.Ts_palm_object_gt, **o)
    )
    seen: list[tuple[str, int, float]] = []
    try:
        res = run_episode(
            ep,
            estimators=("rigid", "oracle_p"),
            vision=False,
            on_update=lambda src, i, t, u: seen.append((src, i, t)),
        )
    finally:
        unregister_estimator("oracle_p")
    tr = res.tracks["tactile_oracle_p"]
    assert _rot_err_deg(tr.Ts_palm_object[:, :3, :3], ep.Ts_palm_object_gt[:, :3, :3]).max() < 1e-9
    cov = tr.extra["covariance"]
    assert cov.shape == (len(ep.tactile), 6, 6) and cov[0, 0, 0] == pytest.approx(1e-4)
    assert np.all(tr.extra["answer"] == 42.0) and "not_a_number" not in tr.extra
    assert "covariance" not in res.tracks["tactile_rigid"].extra
    # on_update: every source after every update, in timeline order
    K = len(ep.tactile)
    assert [s for s, _, _ in seen[:2]] == ["tactile_rigid", "tactile_oracle_p"]
    assert len(seen) == 2 * K
    assert [i for s, i, _ in seen if s == "tactile_rigid"] == list(range(K))
    ts = [t for _, _, t in seen]
    assert ts == sorted(ts)


@pytest.mark.parametrize("name", BUILTINS)
def test_every_estimator_recovers_noise_free_truth(name):
    """A cylinder turned +-30 deg about its axis by four sticking contacts, no noise."""
    ep = make_episode(camera=False, duration=2.0, rate=50.0)
    res = run_episode(ep, estimators=(name,), vision=False)
    tr = res.tracks[f"tactile_{name}"]
    assert tr.ok.mean() == 1.0
    err = _rot_err_deg(tr.Ts_palm_object[:, :3, :3], ep.Ts_palm_object_gt[:, :3, :3])
    trans = np.linalg.norm(tr.Ts_palm_object[:, :3, 3] - ep.Ts_palm_object_gt[:, :3, 3], axis=1)
    # the fits are exact; a filter's prior lags a 30 deg turn in 1 s by a little; the particle
    # filter is as good as its particles' spread
    tol_deg, tol_m = {"pf": (1.0, 1e-3), "slip": (0.1, 1e-4), "ekf": (0.1, 1e-4)}.get(
        name, (0.05, 1e-4)
    )
    assert err.max() < tol_deg, f"{name}: max rotation error {err.max():.3f} deg"
    assert trans.max() < tol_m, f"{name}: max translation error {1000 * trans.max():.3f} mm"
    if name in ("ekf", "pf", "slip"):
        cov = tr.extra["covariance"]
        assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert math.isfinite(float(np.nanmean(tr.latency_s)))


def test_fused_on_update_streams_fused_source():
    ep = make_episode(camera=False, duration=0.5)
    got = []
    run_episode(ep, estimators=("rigid",), vision=False, on_update=lambda *a: got.append(a[0]))
    assert set(got) == {"tactile_rigid"}
