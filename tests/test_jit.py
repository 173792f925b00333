"""The compiled kernels' shared parts against numpy."""

import numpy as np
import pytest

from workbench.vision._jit import solve_small


@pytest.mark.parametrize("n", [1, 3, 7, 9])
def test_solve_small_agrees_with_numpy(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        A = rng.normal(size=(n, n)) * 10.0 ** rng.uniform(-3, 3, size=n)  # badly scaled columns
        b = rng.normal(size=n)
        A0, b0 = A.copy(), b.copy()
        ok, x = solve_small(A, b)
        assert ok
        ref = np.linalg.solve(A, b)
        np.testing.assert_allclose(A @ x, b, atol=1e-9 * np.abs(A).max() * np.abs(x).max())
        np.testing.assert_allclose(x, ref, rtol=1e-6, atol=1e-12)
        np.testing.assert_array_equal(A, A0)  # inputs untouched
        np.testing.assert_array_equal(b, b0)


def test_solve_small_reports_a_singular_matrix():
    ok, _ = solve_small(np.array([[1.0, 2.0], [2.0, 4.0]]), np.ones(2))  # rank 1: pivot 0
    assert not ok
    ok, _ = solve_small(np.zeros((3, 3)), np.ones(3))
    assert not ok
    ok, _ = solve_small(np.array([[0.0, 0.0], [0.0, 1.0]]), np.ones(2))
    assert not ok


def test_remap_points_gives_remaps_own_values():
    """The long-row layout of :func:`remap_points` against ``cv2.remap`` of the map as
    given, for RGB and grey images, counts that are and are not a multiple of 64, and
    points outside the image (OpenCV's constant border)."""
    import cv2

    from workbench.vision.aruco import remap_points

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    for img in (rgb, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)):
        for shape in ((7, 9), (64, 1), (50, 13), (1, 1)):
            grid = rng.uniform(-5, 170, shape + (2,)).astype(np.float32)
            ref = cv2.remap(img, grid, None, cv2.INTER_LINEAR)
            got = remap_points(img, grid)
            assert got.shape == (int(np.prod(shape)), 1 if img.ndim == 2 else 3)
            np.testing.assert_array_equal(got, ref.reshape(got.shape))
        # a grid already padded to whole rows: only the first n points are returned
        grid = rng.uniform(0, 120, (128, 2)).astype(np.float32)
        got = remap_points(img, grid, 100)
        ref = cv2.remap(img, grid[:100].reshape(100, 1, 2), None, cv2.INTER_LINEAR)
        np.testing.assert_array_equal(got, ref.reshape(got.shape))


def test_warm_frame_is_posed_by_the_marker_set():
    """The warm-up's synthetic frame (the frame ``python -m workbench.vision.warm`` runs every
    kernel on) is a real view: the set estimator poses it within 0.2 deg of the pose it was
    drawn at, from all three markers; and the warm-up itself runs through without error."""
    from workbench.geometry import rotation_error_deg
    from workbench.vision.markerset import MarkerSetEstimator
    from workbench.vision.warm import _frame, warm, warm_scene

    cam, markers, T = warm_scene()
    e = MarkerSetEstimator(cam, markers).estimate(_frame(cam, markers, T), 0.0)
    assert e.status == "ok" and e.markers_used == (1, 2, 3)
    assert rotation_error_deg(e.T_palm_object[:3, :3], T[:3, :3]) < 0.2
    warm()


def test_square_homographies_are_opencvs_to_the_bit():
    """The compiled getPerspectiveTransform (the markers' square to their corners) gives
    OpenCV's matrix to the bit on random quadrilaterals (squares seen in perspective, with
    noise; arbitrary ones; near-degenerate: two corners coincident, three collinear), and
    OpenCV's own answer where OpenCV solves another way (a NaN corner, all corners at one
    point); rows not wanted are left alone."""
    import cv2

    from workbench.vision.aruco import square_homographies

    rng = np.random.default_rng(11)
    sq = np.array([[0, 0], [6, 0], [6, 6], [0, 6]], dtype=np.float32)
    quads = []
    for _ in range(3000):
        th = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        s = rng.uniform(5.0, 80.0)
        quads.append(
            (sq - 3) / 6 * s @ R.T + rng.uniform(0, 640, 2) + rng.normal(0, 0.1 * s, (4, 2))
        )
    quads += list(rng.uniform(-100, 100, (500, 4, 2)))
    for _ in range(300):
        q = rng.uniform(0, 100, (4, 2))
        q1, q2 = q.copy(), q.copy()
        q1[1] = q1[0]
        q2[2] = 0.5 * (q2[0] + q2[1])
        quads += [q1, q2]
    q_nan = rng.uniform(0, 100, (4, 2))
    q_nan[2, 1] = np.nan
    quads += [q_nan, np.zeros((4, 2))]
    C = np.array(quads)  # float64, rounded to float32 as OpenCV is given them
    for square in (sq, np.repeat(sq[None], len(C), axis=0)):
        H = square_homographies(square, C)
        for k in range(len(C)):
            ref = cv2.getPerspectiveTransform(sq, C[k].astype(np.float32))
            assert np.array_equal(H[k], ref, equal_nan=True), (k, H[k], ref)
    want = np.zeros(len(C), dtype=bool)
    want[::7] = True
    H = square_homographies(sq, C.astype(np.float32), want)
    for k in np.flatnonzero(want):
        assert np.array_equal(
            H[k], cv2.getPerspectiveTransform(sq, C[k].astype(np.float32)), equal_nan=True
        )
