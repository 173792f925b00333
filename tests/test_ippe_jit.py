"""The compiled IPPE (workbench/vision/_ippe_jit.py) against OpenCV's own: the reference is
``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` followed by ``cv2.Rodrigues``, with
``ippe_candidates``' ordering (lowest pixel error first), on random poses, and OpenCV's
failures (no solution) and NaN results on degenerate corners."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.markers import marker_corners_marker
from workbench.vision.aruco import ippe_candidates

KS = [
    np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]),
    np.array([[1234.5, 0.0, 960.2], [0.0, 1230.1, 540.7], [0.0, 0.0, 1.0]]),
    np.array([[380.0, 0.0, 161.3], [0.0, 385.0, 119.9], [0.0, 0.0, 1.0]]),
]


def _opencv(obj, c, K, dist=None):
    """OpenCV's two poses, lowest pixel error first (the reference)."""
    n, rv, tv, e = cv2.solvePnPGeneric(obj, c, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n < 1:
        return np.zeros((0, 4, 4)), np.zeros(0)
    e = np.asarray(e, dtype=float).reshape(-1)[:n]
    order = [1, 0] if n == 2 and e[1] < e[0] else list(range(n))
    Ts = np.zeros((n, 4, 4))
    for j, k in enumerate(order):
        Ts[j, :3, :3] = cv2.Rodrigues(rv[k])[0]
        Ts[j, :3, 3] = np.asarray(tv[k]).ravel()
        Ts[j, 3, 3] = 1.0
    return Ts, e[order]


def _view(rng, kind):
    """A marker orientation in the camera frame (its normal towards the camera)."""
    flip = Rotation.from_euler("xz", [np.pi, rng.uniform(-np.pi, np.pi)])
    if kind == "head_on":  # the two solutions near-equal
        ax = rng.normal(size=3)
        return (
            Rotation.from_rotvec(ax / np.linalg.norm(ax) * rng.uniform(0, 0.05)) * flip
        ).as_matrix()
    if kind == "steep":
        a = rng.uniform(-np.pi, np.pi)
        tilt = Rotation.from_rotvec(
            np.array([np.cos(a), np.sin(a), 0.0]) * np.radians(rng.uniform(55, 85))
        )
        return (tilt * flip).as_matrix()
    if kind == "moderate":
        return (Rotation.from_rotvec(rng.normal(size=3) * rng.uniform(0, 0.8)) * flip).as_matrix()
    return Rotation.random(random_state=rng).as_matrix()


def _case(rng, kind, K, noise_px):
    """(obj, corners) of a random marker 1-10 cm at 0.1-2 m inside the image, facing the
    camera, with Gaussian corner noise; None when a corner falls behind the camera."""
    obj = marker_corners_marker(rng.uniform(0.01, 0.10))
    for _ in range(100):
        R = _view(rng, kind)
        ray = np.linalg.solve(
            K, [rng.uniform(0.1, 0.9) * 2 * K[0, 2], rng.uniform(0.1, 0.9) * 2 * K[1, 2], 1.0]
        )
        t = rng.uniform(0.1, 2.0) * ray / np.linalg.norm(ray)
        if R[:, 2] @ t / np.linalg.norm(t) < -0.05:  # the front faces the camera
            break
    X = obj @ R.T + t
    if np.any(X[:, 2] < 0.02):
        return None
    uv = X @ K.T
    c = uv[:, :2] / uv[:, 2:] + rng.normal(0.0, noise_px, (4, 2))
    return obj, c


def _assert_same(Ta, ea, Tb, eb, *, tol=1e-9):
    """Both solutions' R (abs), t (relative) and errors [px] within ``tol``, in the same order
    (the order may differ only where the two errors are equal within ``tol``)."""
    assert Ta.shape == Tb.shape and ea.shape == eb.shape
    if len(ea) == 2 and abs(ea[0] - ea[1]) <= tol and np.abs(Ta[0] - Tb[0]).max() > tol:
        Tb, eb = Tb[::-1], eb[::-1]
    for k in range(len(ea)):
        np.testing.assert_allclose(Tb[k, :3, :3], Ta[k, :3, :3], rtol=0, atol=tol)
        dt = np.abs(Tb[k, :3, 3] - Ta[k, :3, 3]).max() / np.linalg.norm(Ta[k, :3, 3])
        assert dt <= tol, (k, dt)
        assert abs(eb[k] - ea[k]) <= tol or (np.isnan(ea[k]) and np.isnan(eb[k])), (k, ea, eb)
    np.testing.assert_array_equal(Tb[:, 3], Ta[:, 3])


@pytest.mark.parametrize("kind", ["random", "head_on", "steep", "moderate"])
def test_random_poses_match_opencv(kind):
    rng = np.random.default_rng({"random": 1, "head_on": 2, "steep": 3, "moderate": 4}[kind])
    n_two = n_close = 0
    for i in range(1500):
        K = KS[i % 3]
        case = _case(rng, kind, K, [0.0, 0.02, 0.1, 0.4][i % 4])
        if case is None:
            continue
        obj, c = case
        Ta, ea = _opencv(obj, c, K)
        Tb, eb = ippe_candidates(obj, c, K)
        assert len(ea) == len(eb)
        _assert_same(Ta, ea, Tb, eb)
        n_two += len(ea) == 2
        n_close += len(ea) == 2 and ea[1] < 3 * max(ea[0], 0.05)
    assert n_two > 1000  # the cases were solved, not skipped
    if kind == "head_on":
        assert n_close > 300  # and head-on, many had near-equal errors


def test_near_half_turn_matches_opencv():
    """Rotations within 1e-7 to 1e-4 of a half turn, across OpenCV 5.1's switch of rot2vec
    to ``cv2.Rodrigues`` at 1e-5 (on the wrong side of it the rotation would be off by up to
    1e-2 here; ``cv2.Rodrigues``' half-turn formula takes square roots of its SVD's entries,
    so the SVD must be OpenCV's to the bit)."""
    rng = np.random.default_rng(7)
    K = KS[0]
    obj = marker_corners_marker(0.05)
    checked = 0
    for _ in range(600):
        phi = rng.uniform(-np.pi, np.pi)
        nz = rng.uniform(0.15, 0.5) * rng.choice([-1, 1])
        n = np.array([np.cos(phi) * np.sqrt(1 - nz * nz), np.sin(phi) * np.sqrt(1 - nz * nz), nz])
        R = 2.0 * np.outer(n, n) - np.eye(3)  # a half turn about n
        ax = rng.normal(size=3)
        R = (
            Rotation.from_rotvec(ax / np.linalg.norm(ax) * 10 ** rng.uniform(-7, -4)).as_matrix()
            @ R
        )
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.3, 1.0)])
        X = obj @ R.T + t
        uv = X @ K.T
        c = uv[:, :2] / uv[:, 2:]
        Ta, ea = _opencv(obj, c, K)
        Tb, eb = ippe_candidates(obj, c, K)
        _assert_same(Ta, ea, Tb, eb)
        s = np.linalg.norm(Rotation.from_matrix(Tb[0, :3, :3]).as_rotvec())
        checked += abs(np.pi - s) < 1e-5
    assert checked > 100


def test_exactly_head_on_matches_opencv():
    """Noise-free corners of a marker seen exactly head-on (tilt <= 1e-9 rad: the two
    solutions coincide, OpenCV's rotation vector comes from ``cv2.Rodrigues``' half-turn
    branch, square roots of values at rounding level): the same to 1e-9."""
    rng = np.random.default_rng(8)
    K = KS[0]
    obj = marker_corners_marker(0.05)
    for _ in range(300):
        R = (
            Rotation.from_rotvec(rng.normal(size=3) * 1e-9)
            * Rotation.from_euler("xz", [np.pi, rng.uniform(-np.pi, np.pi)])
        ).as_matrix()
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.3, 1.0)])
        uv = (obj @ R.T + t) @ K.T
        c = uv[:, :2] / uv[:, 2:]
        Ta, ea = _opencv(obj, c, K)
        Tb, eb = ippe_candidates(obj, c, K)
        assert len(ea) == len(eb) == 2
        _assert_same(Ta, ea, Tb, eb)


def _good():
    return np.array([[300.0, 220.0], [340.0, 221.0], [339.0, 260.0], [301.0, 259.0]])


@pytest.mark.parametrize(
    "name",
    ["duplicate", "collinear", "all_equal", "zeros", "tiny", "mirrored", "two_pairs"],
)
def test_degenerate_corners_as_opencv(name):
    """Corners OpenCV finds no pose for (its homography's determinant below 1e-9 throws; the
    solver catches it) give none here either; those it solves, the same poses."""
    c = _good()
    if name == "duplicate":
        c[1] = c[0]
    elif name == "collinear":
        c = np.array([[300.0, 220.0], [310.0, 220.0], [320.0, 220.0], [330.0, 220.0]])
    elif name == "all_equal":
        c[:] = c[0]
    elif name == "zeros":
        c = np.zeros((4, 2))
    elif name == "tiny":  # a 1 mm marker across 0.01 px
        c = 320.0 + 0.01 * (c - c.mean(axis=0)) / 40.0
    elif name == "mirrored":  # the marker seen from behind: solved
        c = c[[0, 3, 2, 1]]
    elif name == "two_pairs":
        c[1] = c[0]
        c[3] = c[2]
    for K in KS:
        for size in (0.001, 0.05):
            obj = marker_corners_marker(size)
            Ta, ea = _opencv(obj, c, K)
            Tb, eb = ippe_candidates(obj, c, K)
            assert len(eb) == len(ea), (name, size)
            if len(ea):
                _assert_same(Ta, ea, Tb, eb)
    if name in ("duplicate", "collinear", "all_equal", "zeros", "two_pairs"):
        assert len(ippe_candidates(marker_corners_marker(0.05), c, KS[0])[1]) == 0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_corners_as_opencv(bad):
    """A NaN or infinite corner passes OpenCV's checks (comparisons with NaN are false): two
    all-NaN solutions with NaN errors, here as there."""
    obj = marker_corners_marker(0.05)
    for k in range(4):
        c = _good()
        c[k, k % 2] = bad
        Ta, ea = _opencv(obj, c, KS[0])
        Tb, eb = ippe_candidates(obj, c, KS[0])
        assert len(ea) == len(eb) == 2
        assert np.isnan(ea).all() and np.isnan(eb).all()
        assert np.isnan(Ta[:, :3, :]).all() and np.isnan(Tb[:, :3, :]).all()
        np.testing.assert_array_equal(Tb[:, 3], Ta[:, 3])


def test_opencv_path_kept():
    """With ``dist`` given, a skewed ``K`` or points OpenCV accepts in other shapes or types,
    ``ippe_candidates`` is OpenCV's own result."""
    rng = np.random.default_rng(9)
    obj, c = None, None
    while c is None or obj is None:
        case = _case(rng, "moderate", KS[0], 0.1)
        if case is not None:
            obj, c = case
    dist = np.array([0.05, -0.1, 0.001, 0.001, 0.02])
    for args in (
        (obj, c, KS[0], dist),
        (obj, c, KS[0] + np.array([[0, 2.5, 0], [0, 0, 0], [0, 0, 0]]), None),
        (obj.astype(np.float32), c, KS[0], None),
        (obj, c.reshape(1, 4, 2), KS[0], None),
    ):
        Ta, ea = _opencv(*args)
        Tb, eb = ippe_candidates(*args)
        np.testing.assert_array_equal(Tb, Ta)
        np.testing.assert_array_equal(eb, ea)
    # the kernel's own check: a K it does not reproduce is handed back (n = -1)
    from workbench.vision._ippe_jit import ippe_square

    K_skew = KS[0] + np.array([[0, 2.5, 0], [0, 0, 0], [0, 0, 0]])
    assert ippe_square(obj, c, K_skew)[0] == -1


def test_svd_and_rodrigues_bit_for_bit():
    """The kernel's SVD and rotation vector are OpenCV's, to the bit: ``cv2.SVDecomp`` and
    ``cv2.Rodrigues`` (matrix to vector and back) on random near-rotations (perturbed by
    1e-16 to 1e-10) and on rotations within 1e-12 to 1e-5 of a half turn."""
    from workbench.vision._ippe_jit import cv_rodrigues, cv_rodrigues_vector, cv_svd3

    rng = np.random.default_rng(10)
    for _ in range(1000):
        R = Rotation.random(random_state=rng).as_matrix()
        R = R + rng.normal(size=(3, 3)) * 10 ** rng.uniform(-16, -10)
        w, u, vt = cv2.SVDecomp(R)
        U, W, Vt = cv_svd3(R)
        np.testing.assert_array_equal(U, u)
        np.testing.assert_array_equal(Vt, vt)
        np.testing.assert_array_equal(W, w.ravel())
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        ax = rng.normal(size=3)
        half = Rotation.from_rotvec(ax / np.linalg.norm(ax) * 10 ** rng.uniform(-12, -5))
        for M in (R, half.as_matrix() @ (2.0 * np.outer(n, n) - np.eye(3))):
            v = np.array(cv_rodrigues_vector(M))
            np.testing.assert_array_equal(v, cv2.Rodrigues(M)[0].ravel())
            np.testing.assert_array_equal(cv_rodrigues(*v), cv2.Rodrigues(v.reshape(3, 1))[0])
