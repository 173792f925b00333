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
