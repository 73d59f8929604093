"""common.checks: the input checks name the argument, the expected and the actual value."""

import numpy as np
import pytest

from common.checks import check_shape


def test_check_shape_names_expected_and_actual():
    with pytest.raises(ValueError, match=r"img: expected shape \(N, 3\), got \(4, 2\)"):
        check_shape("img", np.zeros((4, 2)), (None, 3))
    assert check_shape("x", np.zeros((2, 5, 6)), (6,), allow_batch=True).shape == (2, 5, 6)


def test_check_covariance_names_what_is_wrong():
    from common.checks import check_covariance

    good = np.diag([1.0, 2.0, 0.0])  # singular is fine: PSD
    np.testing.assert_array_equal(check_covariance("P", good, 3), good)
    with pytest.raises(ValueError, match=r"P: expected shape \(3, 3\), got \(2, 2\)"):
        check_covariance("P", np.eye(2), 3)
    with pytest.raises(ValueError, match=r"P: expected finite values, got nan at index \(1, 1\)"):
        check_covariance("P", np.diag([1.0, np.nan, 1.0]), 3)
    asymmetric = good.copy()
    asymmetric[0, 1] = 0.5
    with pytest.raises(ValueError, match=r"P: expected a symmetric matrix .* got \|C - Cᵀ\| = 0.5"):
        check_covariance("P", asymmetric, 3)
    with pytest.raises(ValueError, match=r"P: expected a positive semi-definite matrix "
                                         r"\(eigenvalues >= 0\), got smallest eigenvalue -1"):
        check_covariance("P", np.diag([1.0, -1.0, 2.0]), 3)
    batch = np.stack([good, np.diag([1.0, -1.0, 2.0])])
    with pytest.raises(ValueError, match=r"at batch index \(1,\)"):
        check_covariance("P", batch, 3, allow_batch=True)


def test_check_in_front_refuses_non_finite_coordinates():
    from common.checks import check_in_front

    check_in_front("x", np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 3.0]]))
    for index in range(3):
        for bad in (np.nan, np.inf):
            points = np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 3.0]])
            points[1, index] = bad
            with pytest.raises(ValueError, match=rf"x: expected finite positions \(x, y, z\), "
                                                 rf"got {bad} at index \(1, {index}\)"):
                check_in_front("x", points)

