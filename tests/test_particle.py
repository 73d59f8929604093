"""The bootstrap particle filter (common/particle.py) against independent references.

The yardstick test: on a linear-Gaussian special case (the fly's process, measurement =
position + noise) the exact posterior is the Kalman filter's, computed here by filterpy.
With 20,000 particles the particle filter's mean must lie within 0.1 posterior standard
deviations (RMS over runs, steps and axes) of the Kalman mean, its standard deviations
within 10 %, and the error must shrink as the particle count grows (500 -> 20,000).
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from common import process
from common.particle import (
    apply_matrix,
    bootstrap_filter,
    effective_sample_size,
    noise_factor,
    systematic_resample,
    whitened_squared_norm,
)
from p2 import Q2_solution

POSITION_NOISE = 0.01  # m², the linear special case's measurement noise


class LinearPositionModel:
    """The fly's process with a linear measurement z = p + v, v ~ N(0, 0.01 I3) (metres)."""

    system_matrix = staticmethod(process.system_matrix)
    process_noise_covariance = staticmethod(process.process_noise_covariance)

    @staticmethod
    def observation_noise_covariance():
        return POSITION_NOISE * np.eye(3)

    @staticmethod
    def observation(x):
        return np.asarray(x)[..., :3]

    @staticmethod
    def observation_state_jacobian(x):
        H = np.zeros(np.shape(x)[:-1] + (3, 6))
        H[..., :, :3] = np.eye(3)
        return H


def _linear_data(runs=4, steps=25, seed=11):
    rng = np.random.default_rng(seed)
    initial = process.sample_initial_states(rng, runs)
    states, z = process.simulate(LinearPositionModel(), rng, steps + 1, initial, batch=(runs,))
    z = z[:, 1:].copy()
    z[:, 7] = np.nan  # one missing measurement: predict only
    return states[:, 1:], z


def _filterpy_kalman(z):
    """Exact posterior means (runs, N, 6) and covariances (runs, N, 6, 6), by filterpy."""
    model = LinearPositionModel()
    means, covs = [], []
    for run in z:
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = process.INITIAL_MEAN.copy()
        kf.P = process.INITIAL_COV.copy()
        kf.F, kf.Q = model.system_matrix(), model.process_noise_covariance()
        kf.H = model.observation_state_jacobian(np.zeros(6))
        kf.R = model.observation_noise_covariance()
        m, c = [], []
        for row in run:
            kf.predict()
            if not np.isnan(row).all():
                kf.update(row)
            m.append(kf.x.copy())
            c.append(kf.P.copy())
        means.append(m)
        covs.append(c)
    return np.array(means), np.array(covs)


def _normalised_error(result, kf_means, kf_covs):
    std = np.sqrt(np.diagonal(kf_covs, axis1=-2, axis2=-1))[..., :3]
    return float(np.sqrt(np.mean(((result.means[..., :3] - kf_means[..., :3]) / std) ** 2)))


def test_approaches_the_kalman_filter_on_a_linear_gaussian_model():
    _, z = _linear_data()
    kf_means, kf_covs = _filterpy_kalman(z)
    model = LinearPositionModel()
    errors = {}
    for particles in (500, 20_000):
        result = bootstrap_filter(model, z, process.INITIAL_MEAN, process.INITIAL_COV,
                                  particles, seed=5)
        errors[particles] = _normalised_error(result, kf_means, kf_covs)
    assert errors[20_000] < 0.1, errors
    assert errors[20_000] < 0.5 * errors[500], errors  # Monte Carlo error ~ 1/sqrt(P)
    kf_std = np.sqrt(np.diagonal(kf_covs, axis1=-2, axis2=-1))[..., :3]
    pf_std = np.sqrt(np.diagonal(result.covs, axis1=-2, axis2=-1))[..., :3]
    assert np.mean(np.abs(pf_std / kf_std - 1.0)) < 0.1


def test_seeded_and_deterministic_and_independent_of_chunking():
    _, z = _linear_data(runs=3, steps=10)
    model = LinearPositionModel()
    args = (model, z, process.INITIAL_MEAN, process.INITIAL_COV, 3000)
    first = bootstrap_filter(*args, seed=7)
    again = bootstrap_filter(*args, seed=7, chunk_particles=3000)  # one run per chunk
    other = bootstrap_filter(*args, seed=8)
    np.testing.assert_array_equal(first.means, again.means)
    np.testing.assert_array_equal(first.covs, again.covs)
    assert not np.allclose(first.means, other.means)
    assert first.means.shape == (3, 10, 6) and first.covs.shape == (3, 10, 6, 6)
    single = bootstrap_filter(model, z[1], process.INITIAL_MEAN, process.INITIAL_COV, 3000,
                              seed=7)
    assert single.means.shape == (10, 6) and single.effective_sizes.shape == (10,)


def test_systematic_resampling_against_a_search_reference():
    rng = np.random.default_rng(3)
    weights = rng.random((5, 40)) ** 4
    weights /= weights.sum(axis=1, keepdims=True)
    offsets = rng.random(5)
    index = systematic_resample(weights, offsets)
    for row in range(5):
        points = (np.arange(40) + offsets[row]) / 40
        reference = np.searchsorted(np.cumsum(weights[row]), points, side="right")
        np.testing.assert_array_equal(index[row], np.minimum(reference, 39))
        copies = np.bincount(index[row], minlength=40)
        assert np.all(copies >= np.floor(40 * weights[row]) - 1e-9)
        assert np.all(copies <= np.ceil(40 * weights[row]) + 1e-9)


def test_small_helpers_against_numpy():
    rng = np.random.default_rng(4)
    Q = process.process_noise_covariance()
    L = noise_factor(Q)
    assert L.shape == (6, 3)
    np.testing.assert_allclose(L @ L.T, Q, atol=1e-15)
    matrix, components = rng.standard_normal((4, 6)), rng.standard_normal((6, 3, 5))
    matrix[1, 2] = 0.0
    np.testing.assert_allclose(apply_matrix(matrix, components),
                               np.tensordot(matrix, components, axes=1), atol=1e-12)
    R = np.array([[5.0, 0.0, 5.0], [0.0, 5.0, 0.0], [5.0, 0.0, 10.0]])
    r = rng.standard_normal((7, 3))
    expected = np.einsum("ni,ni->n", r, np.linalg.solve(R, r.T).T)
    np.testing.assert_allclose(whitened_squared_norm(r, np.linalg.cholesky(R)), expected)
    w = np.full((2, 8), 1 / 8)
    np.testing.assert_allclose(effective_sample_size(w), [8.0, 8.0])


def test_support_keeps_the_camera_model_away_from_points_behind_it():
    # A prior straddling the camera plane: the mono model raises for z <= 0, so those
    # particles must get zero weight without reaching it.
    mean0 = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
    cov0 = np.diag([0.01, 0.01, 0.04, 0.0, 0.0, 0.0])
    z = np.array([[320.0, 240.0]])
    result = bootstrap_filter(Q2_solution(), z, mean0, cov0, 2000, seed=1,
                              support=lambda x: x[..., 2] > 0)
    assert np.isfinite(result.means).all() and result.means[0, 2] > 0
    with pytest.raises(ValueError, match="in front of the camera"):
        bootstrap_filter(Q2_solution(), z, mean0, cov0, 2000, seed=1)


def test_bad_input():
    model = LinearPositionModel()
    z = np.zeros((5, 3))
    with pytest.raises(ValueError, match="particles"):
        bootstrap_filter(model, z, process.INITIAL_MEAN, process.INITIAL_COV, 0)
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        bootstrap_filter(model, np.zeros((5, 2)), process.INITIAL_MEAN, process.INITIAL_COV, 10)
    with pytest.raises(ValueError, match="mean0"):
        bootstrap_filter(model, z, np.zeros(5), process.INITIAL_COV, 10)
    # The prior is checked like run_filter's: finite, symmetric, positive semi-definite.
    with pytest.raises(ValueError, match=r"mean0: expected finite values"):
        bootstrap_filter(model, z, np.full(6, np.nan), process.INITIAL_COV, 10)
    with pytest.raises(ValueError, match=r"cov0: expected a positive semi-definite matrix"):
        bootstrap_filter(model, z, process.INITIAL_MEAN, -np.eye(6), 10)
    with pytest.raises(ValueError, match=r"cov0: expected a symmetric matrix"):
        bootstrap_filter(model, z, process.INITIAL_MEAN, np.eye(6) + np.eye(6, k=2), 10)
    with pytest.raises(ValueError, match="weights"):
        systematic_resample(np.ones(4) / 4, np.zeros(1))
