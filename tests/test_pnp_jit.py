"""The marker set's compiled joint fit (workbench/vision/_pnp_jit.py) against the numpy fit it
replaced (tests/_ref_joint.py, the reference) and against OpenCV's own iterative PnP."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _ref_joint import RefMarkerSetEstimator
from test_markerset import _box_set, _camera, _project

from workbench.geometry import inv_T, make_T, rot_x, rot_y, rot_z, rotation_error_deg
from workbench.vision.markerset import MarkerSetEstimator

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _pair(**kw):
    surf, ms = _box_set()
    cam = _camera()
    return cam, ms, MarkerSetEstimator(cam, ms, **kw), RefMarkerSetEstimator(cam, ms, **kw)


def _random_pose(rng):
    return make_T(
        rot_z(np.radians(rng.uniform(-50, 50)))
        @ rot_x(np.radians(rng.uniform(-25, 25)))
        @ rot_y(np.radians(rng.uniform(-15, 15))),
        rng.uniform(-0.02, 0.02, 3),
    )


def _perturbed(T, rng, deg, m):
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    from scipy.spatial.transform import Rotation

    dR = Rotation.from_rotvec(np.radians(deg) * ax).as_matrix()
    return make_T(dR @ T[:3, :3], T[:3, 3] + rng.uniform(-m, m, 3))


def _corners(cam, est, T, used, rng, noise_px, shrink_px):
    """Projected corners of markers ``used`` at ``T``, every square ``shrink_px`` smaller
    (an edge offset) and Gaussian noise."""
    uv = _project(cam, T, est._X[used])
    centre = uv.mean(axis=1, keepdims=True)
    d = (uv - centre) / np.linalg.norm(uv - centre, axis=2, keepdims=True)
    return uv - shrink_px * d + rng.normal(0.0, noise_px, uv.shape)


def _same_fit(f, g, *, tol=1e-9):
    assert (f is None) == (g is None)
    if f is None:
        return
    np.testing.assert_allclose(f.T_palm_object, g.T_palm_object, rtol=0, atol=tol)
    assert abs(f.ssr - g.ssr) <= tol * max(g.ssr, 1e-6)
    assert abs(f.rms_px - g.rms_px) <= tol
    np.testing.assert_allclose(f.per_marker_rms_px, g.per_marker_rms_px, rtol=0, atol=tol)
    assert abs(f.edge_offset_m - g.edge_offset_m) <= tol * 1e-3
    assert f.n_par == g.n_par and f.w2 == g.w2
    np.testing.assert_allclose(f.J, g.J, rtol=tol, atol=tol * np.abs(g.J).max())


@pytest.mark.parametrize("edge_offset", [True, False])
def test_compiled_solve_is_the_numpy_solve_on_random_poses(edge_offset):
    """``_solve`` (one compiled call) gives the numpy loop's pose, SSR, per-marker RMS, edge
    offset and final Jacobian within 1e-9, from seeds a few degrees off, for one marker (6
    parameters), two and three (with the edge offset), corners that lack one (``counts``)
    and a seed behind the camera (None from both)."""
    cam, ms, est, ref = _pair(edge_offset=edge_offset)
    rng = np.random.default_rng(1)
    n = 0
    for _ in range(40):
        T = _random_pose(rng)
        for used in ([0], [0, 1], [0, 1, 2], [0, 2, 3]):
            x = _corners(cam, est, T, used, rng, 0.2, rng.uniform(-0.1, 0.1)).reshape(-1, 2)
            X, D = est._X[used].reshape(-1, 3), est._D[used].reshape(-1, 3)
            T0 = _perturbed(T, rng, rng.uniform(0.0, 8.0), 0.005)
            f = est._solve(X, D, x, T0, n_markers=len(used))
            g = ref._solve(X, D, x, T0, n_markers=len(used))
            _same_fit(f, g)
            n += f is not None
            if len(used) > 1:  # the last marker with three corners only
                keep = np.r_[0 : 4 * (len(used) - 1), 4 * len(used) - 3 : 4 * len(used)]
                counts = [4] * (len(used) - 1) + [3]
                f = est._solve(X[keep], D[keep], x[keep], T0, n_markers=len(used), counts=counts)
                g = ref._solve(X[keep], D[keep], x[keep], T0, n_markers=len(used), counts=counts)
                _same_fit(f, g)
    assert n > 100
    behind = make_T(np.eye(3), [0.0, -0.5, 0.0])  # 15 cm behind the camera
    x = _corners(cam, est, _random_pose(rng), [0, 1], rng, 0.2, 0.0).reshape(-1, 2)
    X, D = est._X[[0, 1]].reshape(-1, 3), est._D[[0, 1]].reshape(-1, 3)
    assert est._solve(X, D, x, behind, n_markers=2) is None
    assert ref._solve(X, D, x, behind, n_markers=2) is None


def test_compiled_joint_fit_and_covariance_are_the_numpy_ones():
    """``_joint`` from several seeds (the compiled seed pre-check and solve; the best and the
    second minimum), ``_cov_of`` and ``_covariance`` against the numpy code, within 1e-9
    (the covariance relative to its largest entry)."""
    cam, ms, est, ref = _pair()
    rng = np.random.default_rng(2)
    from workbench.vision.aruco import ippe_candidates

    alts = 0
    for j in range(40):
        head_on = j % 2 == 0  # the two labels of the -y face seen near head-on: two minima
        if head_on:
            T = make_T(
                rot_x(np.radians(rng.uniform(-4, 4))) @ rot_z(np.radians(rng.uniform(-4, 4))),
                rng.uniform(-0.01, 0.01, 3),
            )
        else:
            T = _random_pose(rng)
        used = [0, 1] if (head_on or rng.uniform() < 0.5) else [0, 1, 2]
        c = _corners(cam, est, T, used, rng, 0.3, 0.05)
        found = {k: c[i] for i, k in enumerate(used)}
        seeds = [_perturbed(T, rng, d, 0.003) for d in (0.5, 3.0, 20.0)]
        seeds.append(_perturbed(T, rng, 0.2, 0.0))  # within 1 deg of the first: skipped
        Ts, _ = ippe_candidates(est._per[0]._obj, c[0], cam.K)  # both IPPE branches
        seeds += [cam.T_palm_camera @ Tc @ est._T_marker_object[0] for Tc in Ts]
        f = est._joint(used, seeds, found_c=found, second=True)
        g = ref._joint(used, seeds, found_c=found, second=True)
        _same_fit(f, g)
        _same_fit(f.alt, g.alt)
        alts += f.alt is not None
        for a, b in ((f, g), (f.alt, g.alt)):
            if a is None:
                continue
            C, Cr = est._cov_of(a), ref._cov_of(b)
            np.testing.assert_allclose(C, Cr, rtol=0, atol=1e-9 * np.abs(Cr).max())
        X1 = est._X[used[0]]
        ssr = rng.uniform(0.001, 1.0)
        C, Cr = est._covariance(T, X1, ssr), ref._covariance(T, X1, ssr)
        np.testing.assert_allclose(C, Cr, rtol=0, atol=1e-9 * np.abs(Cr).max())
    assert alts > 0
    # a fit whose J^T J is singular: no covariance (inf), as numpy's inv raising
    f = est._joint([0, 1], [T], found_c={0: c[0], 1: c[1]})
    import dataclasses

    zero = dataclasses.replace(f, J=np.zeros_like(f.J), w2=0.0)
    assert np.all(np.isinf(est._cov_of(zero))) and np.all(np.isinf(ref._cov_of(zero)))


def test_compiled_residuals_are_the_numpy_residuals():
    cam, ms, est, ref = _pair()
    rng = np.random.default_rng(3)
    for _ in range(20):
        T = _random_pose(rng)
        T_co = inv_T(cam.T_palm_camera) @ T
        X, D = est._X[:3].reshape(-1, 3), est._D[:3].reshape(-1, 3)
        x = _project(cam, T, est._X[:3]).reshape(-1, 2) + rng.normal(0, 0.5, (12, 2))
        for n_par in (6, 7):
            b = rng.uniform(-3e-4, 3e-4)
            r, J = est._residuals(T_co[:3, :3], T_co[:3, 3], b, X, D, x, n_par)
            rr, Jr = ref._residuals(T_co[:3, :3], T_co[:3, 3], b, X, D, x, n_par)
            np.testing.assert_allclose(r, rr, rtol=0, atol=1e-10)
            np.testing.assert_allclose(J, Jr, rtol=1e-12, atol=1e-12 * np.abs(Jr).max())
    assert est._residuals(np.eye(3), np.array([0.0, 0.0, -1.0]), 0.0, X, D, x, 6) is None


def test_compiled_solve_matches_opencvs_iterative_pnp():
    """Without the edge offset (one marker, or the offset off) the fit minimises the plain
    reprojection error, as ``cv2.solvePnP(SOLVEPNP_ITERATIVE)`` (OpenCV's own LM) refined by
    ``cv2.solvePnPRefineLM`` to a tight tolerance: from the same seed the fit's squared error
    is never above OpenCV's (relative 1e-8) and the poses agree (within 0.005 deg and 2 um:
    one small marker's minimum is flat in its tilt, where 1e-8 of the error is 0.001 deg)."""
    import cv2

    cam, ms, est, _ = _pair(edge_offset=False)
    rng = np.random.default_rng(4)
    T_cp = inv_T(cam.T_palm_camera)
    worst_deg = worst_m = 0.0
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-15)
    for _ in range(30):
        T = _random_pose(rng)
        for used in ([0], [0, 1, 2]):
            x = _corners(cam, est, T, used, rng, 0.3, 0.0).reshape(-1, 2)
            X, D = est._X[used].reshape(-1, 3), est._D[used].reshape(-1, 3)
            T0 = _perturbed(T, rng, 3.0, 0.003)
            f = est._solve(X, D, x, T0, n_markers=len(used))
            assert f is not None and f.n_par == 6
            T0_co = T_cp @ T0
            ok, rv, tv = cv2.solvePnP(
                X,
                x,
                cam.K,
                None,
                rvec=cv2.Rodrigues(T0_co[:3, :3])[0],
                tvec=T0_co[:3, 3].copy().reshape(3, 1),
                useExtrinsicGuess=True,
                flags=cv2.SOLVEPNP_ITERATIVE,
            )
            assert ok
            rv, tv = cv2.solvePnPRefineLM(X, x, cam.K, None, rv, tv, criteria=crit)
            uv, _ = cv2.projectPoints(X, rv, tv, cam.K, None)
            ssr_cv = float(((uv.reshape(-1, 2) - x) ** 2).sum())
            assert f.ssr <= ssr_cv * (1.0 + 1e-8) + 1e-12, (f.ssr, ssr_cv)
            T_cv = cam.T_palm_camera @ make_T(cv2.Rodrigues(rv)[0], tv.ravel())
            worst_deg = max(worst_deg, rotation_error_deg(f.T_palm_object[:3, :3], T_cv[:3, :3]))
            worst_m = max(worst_m, float(np.linalg.norm(f.T_palm_object[:3, 3] - T_cv[:3, 3])))
    assert worst_deg < 5e-3 and worst_m < 2e-6, (worst_deg, worst_m)


@pytest.mark.render
@pytest.mark.parametrize("name", ["box_markers", "cylinder_markers"])
def test_compiled_fit_decides_as_the_numpy_fit_on_the_shipped_scenes(name):
    """Every 6th frame of the shipped marker-set scenes, each estimator with its own state:
    the compiled fit's estimates have the numpy fit's status, reason, markers and ambiguity,
    and its pose and covariance within 1e-9."""
    from workbench.render import RenderedFrameSource
    from workbench.scene import load_scene
    from workbench.sim import simulate

    ep = simulate(load_scene(SCENES / f"{name}.toml"))
    src = RenderedFrameSource(ep)
    step = 6
    est = MarkerSetEstimator(ep.camera, ep.markers, prior=ep.T_palm_object_initial)
    ref = RefMarkerSetEstimator(ep.camera, ep.markers, prior=ep.T_palm_object_initial)
    n_ok = n_joint = 0
    try:
        for i in range(0, len(src), step):
            img = src.render(i).rgb
            t = i / ep.camera.fps
            a, b = est.estimate(img, t), ref.estimate(img, t)
            for f in ("status", "reason", "ambiguous", "markers_used", "markers_dropped"):
                assert getattr(a, f) == getattr(b, f), (i, f)
            assert a.markers_partial == b.markers_partial
            if a.T_palm_object is not None:
                np.testing.assert_allclose(a.T_palm_object, b.T_palm_object, rtol=0, atol=1e-9)
                C = b.covariance
                np.testing.assert_allclose(a.covariance, C, rtol=0, atol=1e-9 * np.abs(C).max())
                n_ok += 1
                n_joint += len(a.markers_used) > 1
            for f in ("reprojection_error_px", "ambiguity_ratio"):
                u, v = getattr(a, f), getattr(b, f)
                same = u == v or (math.isnan(u) and math.isnan(v))
                assert same or abs(u - v) <= 1e-9 * max(1.0, abs(v)), (i, f, u, v)
    finally:
        src.close()
    assert n_ok > 0.8 * len(range(0, len(src), step)) and n_joint > 0.5 * n_ok


def test_compiled_view_box_is_the_numpy_one():
    """The detection window around the labels facing the camera (``_view_box``) at random
    poses, on the box set and the shipped cylinder set, is the numpy code's box (or None:
    nothing faces the camera, or a label at the camera), also for poses near and behind it,
    with and without a pose before it (the motion term) and one or three frames ahead; and so
    is the smallest facing marker's side (the window's smallest candidate)."""
    from workbench.scene import load_scene

    sc = load_scene(SCENES / "cylinder_markers.toml")
    cams = [(_camera(), _box_set()[1]), (sc.camera, sc.markers)]
    rng = np.random.default_rng(5)
    n_box = n_none = n_moved = 0
    for cam, ms in cams:
        est, ref = MarkerSetEstimator(cam, ms), RefMarkerSetEstimator(cam, ms)
        for j in range(300):
            T = make_T(
                rot_z(rng.uniform(-np.pi, np.pi)) @ rot_x(rng.uniform(-np.pi, np.pi)),
                rng.uniform(-0.05, 0.05, 3),
            )
            if j % 10 == 0:  # the object at (or behind) the camera
                T[:3, 3] = cam.T_palm_camera[:3, 3] + rng.uniform(-0.02, 0.02, 3)
            est._last_T = ref._last_T = T
            est._last_t = ref._last_t = 1.0
            # half the time a pose before it, moved a little, for the window's motion term
            prev = None
            if j % 2:
                prev = make_T(rot_z(rng.normal(0, 0.05)), rng.normal(0, 0.005, 3)) @ T
            est._prev_T = ref._prev_T = prev
            est._prev_t = ref._prev_t = 1.0 - 1 / 30
            for shape in ((480, 640, 3), (120, 160)):
                for t in (1.0 + 1 / 30, 1.0 + 3 / 30, math.nan):
                    a, b = est._view_box(shape, t), ref._view_box(shape, t)
                    assert a == b, (j, a, b)
                    if a is not None:
                        assert est._side_min_px == pytest.approx(ref._side_min_px, rel=1e-12)
                        n_moved += prev is not None
                    n_box += a is not None
                    n_none += a is None
    assert n_box > 900 and n_none > 60 and n_moved > 400


def test_position_variance_max_is_numpys_eigvalsh():
    """The set's "uncertain" test takes the largest eigenvalue of the covariance's position
    block: the compiled one equals ``numpy.linalg.eigvalsh``'s (same LAPACK routine) on
    random covariances, and is inf for a covariance that is not finite (no covariance)."""
    from workbench.vision._pnp_jit import position_variance_max

    rng = np.random.default_rng(6)
    for _ in range(2000):
        A = rng.normal(size=(6, 6)) * 10.0 ** rng.uniform(-6, -2)
        C = A @ A.T
        ref = float(np.linalg.eigvalsh(C[3:, 3:]).max())
        assert abs(position_variance_max(C) - ref) <= 1e-14 * ref
    assert position_variance_max(np.full((6, 6), np.inf)) == math.inf
