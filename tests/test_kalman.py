"""run_filter's filter_steps hook: the default is the EKF, bit for bit; a bad hook is refused."""

import numpy as np
import pytest

from common import process
from common.kalman import EKF_STEPS, FilterSteps, predict, run_filter, update
from p2 import Q2_solution


def _z():
    rng = np.random.default_rng(0)
    _, z = process.simulate(Q2_solution(), rng, 30, process.INITIAL_MEAN, batch=(3,))
    return z[:, 1:]


def test_default_steps_are_the_ekf_and_a_custom_pair_is_used():
    z = _z()
    plain = run_filter(Q2_solution(), z, process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV)
    explicit = run_filter(Q2_solution(), z, process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV,
                          filter_steps=EKF_STEPS)
    np.testing.assert_array_equal(plain.means, explicit.means)
    calls = []

    def counting_predict(mean, cov, A, Q):
        calls.append(mean.shape)
        return predict(mean, cov, A, Q)

    custom = run_filter(Q2_solution(), z, process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV,
                        filter_steps=FilterSteps(counting_predict, update))
    assert len(calls) == z.shape[1] and calls[0] == (6, 3)
    np.testing.assert_array_equal(plain.covs, custom.covs)


def test_a_bad_hook_is_refused():
    with pytest.raises(ValueError, match="filter_steps: expected a FilterSteps"):
        run_filter(Q2_solution(), _z(), process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV,
                   filter_steps=(predict, update))


def test_an_absurd_measurement_gives_an_infinite_nis_without_an_overflow_warning():
    import warnings

    import p4

    q = p4.Q4_solution()
    z = np.full((5, 3), 1e200) * np.arange(1, 6)[:, None]  # no row repeats: the gate decides
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = q.filter(z, np.r_[0.0, 0.0, 5.0, 0.0, 0.0, 0.0], np.eye(6) * 0.01, True)
    assert np.isinf(result.nis).all() and not result.accepted.any()
    assert np.isfinite(result.means).all()  # gated: the filter only predicted
