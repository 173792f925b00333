"""workbench.geometry's quaternion input: scipy's Rotation for good ones, one clear error on one
line for bad ones."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.geometry import describe, quat_wxyz_to_R


def test_quaternions_are_normalized_as_scipy_does():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(20, 4)) * rng.uniform(0.01, 100.0, size=(20, 1))  # w, x, y, z
    want = Rotation.from_quat(np.roll(q, -1, axis=1)).as_matrix()
    np.testing.assert_allclose(quat_wxyz_to_R(q), want, atol=1e-12)


@pytest.mark.parametrize(
    ("q", "shown"),
    [
        ([0.0, 0.0, 0.0, 0.0], "[0., 0., 0., 0.]"),
        ([1e-13, 0.0, 0.0, 0.0], "1.e-13"),
        ([np.nan, 0.0, 0.0, 1.0], "[nan, 0., 0., 1.]"),
        ([np.inf, 0.0, 0.0, 1.0], "[inf, 0., 0., 1.]"),
        # finite, but its squares overflow: a fuzzed bag's ground truth (corrupt, refused)
        ([0.70710412, 0.70710412, -1.93851994e-3, 7.00724143e218], "7.007241e+218]"),
        ([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], "[[1., 0., 0., 0.], [0., 0., 0., 0.]]"),
    ],
)
def test_a_bad_quaternion_is_one_error_on_one_line(q, shown):
    """numpy's repr of the quaternion wrapped the message over two lines (the fuzzer's
    "unclear" error); now one line that shows the values."""
    with pytest.raises(ValueError, match="quaternion must have a finite non-zero norm") as e:
        quat_wxyz_to_R(q)
    assert "\n" not in str(e.value)
    assert shown in str(e.value)


def test_describe_is_one_line_and_shows_the_values():
    text = describe(np.arange(12.0).reshape(3, 4) * 1e5)
    assert text == (
        "[[ 0., 100000., 200000., 300000.], [ 400000., 500000., 600000., 700000.],"
        " [ 800000., 900000., 1000000., 1100000.]]"
    )
