"""common.metrics: the one RMSE, error norm and posterior std of problems 2 to 4.

References: explicit loops over the entries, the identity rms_norm² = sum of the per-axis
MSEs, and a chi-square bound on the RMSE of Gaussian errors of known std.
"""

import numpy as np
import pytest
from scipy.stats import chi2

from common.metrics import STATE_NAMES, by_axis, posterior_std, rms_norm, rmse


def _loop_rmse(errors):
    rows = [row for row in errors.reshape(-1, errors.shape[-1]) if np.all(np.isfinite(row))]
    return np.array([np.sqrt(sum(r[k] ** 2 for r in rows) / len(rows))
                     for k in range(errors.shape[-1])])


def test_rmse_per_axis_against_a_loop_and_the_norm_identity():
    e = np.random.default_rng(0).normal(size=(4, 50, 6)) * [1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(rmse(e), _loop_rmse(e))
    assert rms_norm(e) == pytest.approx(np.sqrt(np.sum(rmse(e) ** 2)))
    np.testing.assert_allclose(rmse(e, axis=0), np.sqrt(np.mean(e**2, axis=0)))
    assert rmse(e, axis=0).shape == (50, 6)


def test_rows_holding_a_nan_are_missing_estimates():
    e = np.random.default_rng(1).normal(size=(100, 3))
    missed = e.copy()
    missed[[3, 40], 1] = np.nan
    missed[7] = np.inf
    kept = np.delete(e, [3, 7, 40], axis=0)
    np.testing.assert_allclose(rmse(missed), _loop_rmse(kept))
    assert rms_norm(missed) == pytest.approx(np.sqrt(np.mean(np.sum(kept**2, axis=1))))


def test_rmse_of_gaussian_errors_within_a_chi_square_bound():
    n, sigma = 2000, np.array([0.5, 1.0, 2.0])
    e = np.random.default_rng(2).normal(size=(n, 3)) * sigma
    statistic = n * rmse(e) ** 2 / sigma**2  # chi2(n) per axis
    lo, hi = chi2.ppf([0.0005, 0.9995], n)
    assert np.all((statistic > lo) & (statistic < hi))


def test_posterior_std_is_the_root_of_the_diagonal_and_by_axis_names_it():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 6, 6))
    covs = a @ a.transpose(0, 2, 1)
    std = posterior_std(covs)
    for i in range(5):
        np.testing.assert_allclose(std[i] ** 2, [covs[i, k, k] for k in range(6)])
    named = by_axis(std[0])
    assert list(named) == list(STATE_NAMES) and all(type(v) is float for v in named.values())
    assert by_axis([1.0, 2.0, 3.0]) == {"x": 1.0, "y": 2.0, "z": 3.0}
