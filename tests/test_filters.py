"""The UKF, the iterated EKF, the inverse-depth EKF and the Rao-Blackwellised reference
against independent references (filterpy, finite differences, the exact Kalman posterior of
a linear-Gaussian case, chi-square bounds)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy.stats import chi2

from common import process
from common.filters import (
    InverseDepthModel,
    from_inverse_depth,
    inverse_depth,
    inverse_depth_jacobian,
    run_ekf,
    run_iekf,
    run_inverse_depth,
    run_ukf,
    to_inverse_depth,
)
from common.kalman import run_filter
from common.reference import monte_carlo_fraction, rao_blackwellised_filter
from p2 import Q2_solution
from p3 import Q3_solution

MEAN0, COV0 = process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV


def _runs(model, runs, steps=40, seed=0):
    rng = np.random.default_rng(seed)
    x0 = process.sample_initial_states(rng, runs)
    states, z = process.simulate(model, rng, steps, x0, batch=(runs,))
    return states[:, 1:], z[:, 1:]


@pytest.mark.parametrize("model", [Q2_solution(), Q3_solution()], ids=["mono", "stereo"])
def test_ukf_equals_filterpy_step_by_step(model):
    _, z = _runs(model, 1)
    cov0 = np.diag([0.01, 0.01, 0.01, 0.02, 0.02, 0.02])  # filterpy's predict needs P0 > 0
    ours = run_ukf(model, z[0], MEAN0, cov0, alpha=1.0, beta=2.0, kappa=0.0)
    points = MerweScaledSigmaPoints(6, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(6, z.shape[-1], process.DT, model.observation,
                                lambda x, dt: model.system_matrix() @ x, points)
    ukf.x, ukf.P = MEAN0.copy(), cov0.copy()
    ukf.Q, ukf.R = model.process_noise_covariance(), model.observation_noise_covariance()
    for t, zt in enumerate(z[0]):
        ukf.predict()
        # filterpy's update reuses the propagated sigma points (drawn before Q was added);
        # ours draws them from N(x⁻, P⁻): redraw filterpy's the same way.
        ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)
        ukf.update(zt)
        np.testing.assert_allclose(ours.means[t], ukf.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.covs[t], ukf.P, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(ours.predicted_obs_covs[t], ukf.S, rtol=1e-9, atol=1e-9)


def test_ukf_batch_equals_one_by_one():
    _, z = _runs(Q2_solution(), 3)
    batch = run_ukf(Q2_solution(), z, MEAN0, COV0)
    for b in range(3):
        np.testing.assert_allclose(batch.means[b], run_ukf(Q2_solution(), z[b], MEAN0, COV0).means,
                                   atol=1e-10)


@pytest.mark.parametrize("model", [Q2_solution(), Q3_solution()], ids=["mono", "stereo"])
def test_iekf_with_one_iteration_is_the_ekf(model):
    _, z = _runs(model, 4)
    ekf, iekf = run_ekf(model, z, MEAN0, COV0), run_iekf(model, z, MEAN0, COV0, iterations=1)
    np.testing.assert_array_equal(ekf.means, iekf.means)
    np.testing.assert_array_equal(ekf.covs, iekf.covs)


def test_iekf_update_reaches_the_map_estimate():
    """Iterating converges to the minimiser of the update's MAP cost (scipy's BFGS)."""
    from scipy.optimize import minimize

    from common.filters import iterated_update
    from common.kalman import predict

    model = Q3_solution()
    _, z = _runs(model, 1)
    A, Q = model.system_matrix(), model.process_noise_covariance()
    R = model.observation_noise_covariance()
    ekf = run_filter(model, z[0], MEAN0, COV0)
    x, P = predict(ekf.means[20], ekf.covs[20], A, Q)

    def cost(v):
        d, r = v - x, z[0, 21] - model.observation(v)
        return d @ np.linalg.solve(P, d) + r @ np.linalg.solve(R, r)

    iterate = iterated_update(model, x, P, z[0, 21], None, R, np.inf, iterations=8)[0]
    best = minimize(cost, x, method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(iterate, best, atol=1e-5)


def test_inverse_depth_round_trip_and_jacobian_by_finite_differences():
    rng = np.random.default_rng(3)
    x = np.array([0.5, -0.2, 5.0, 0.3, -0.1, 0.2]) + rng.normal(0, 0.3, (5, 6))
    np.testing.assert_allclose(inverse_depth(inverse_depth(x)), x, rtol=1e-14)
    J = inverse_depth_jacobian(x)
    eps = 1e-6
    for k in range(6):
        step = np.zeros(6)
        step[k] = eps
        numeric = (inverse_depth(x + step) - inverse_depth(x - step)) / (2 * eps)
        np.testing.assert_allclose(J[..., :, k], numeric, rtol=1e-7, atol=1e-10)
    # the covariance round trip: J(y) J(x) = I, so P -> y -> x gives P back
    P = np.diag([0.01, 0.02, 0.03, 0.04, 0.05, 0.06])
    y, Py = to_inverse_depth(x[0], P)
    back, P_back = from_inverse_depth(y, Py)
    np.testing.assert_allclose(back, x[0], rtol=1e-14)
    np.testing.assert_allclose(P_back, P, atol=1e-14)
    with pytest.raises(ValueError, match="positive depth"):
        inverse_depth(np.array([0.0, 0.0, -1.0, 0, 0, 0]))


def test_inverse_depth_model_is_linear_for_the_pinhole():
    """u = f y0 + cx, v = f y1 + cy, d = f b y2: H constant, h(y) = H y + c."""
    model = InverseDepthModel(Q3_solution())
    y = inverse_depth(np.array([[0.5, 0.1, 5.0, 0, 0, 0], [-1.0, 0.3, 7.0, 0.2, 0.1, 0.3]]))
    H = model.observation_state_jacobian(y)
    np.testing.assert_allclose(H[0], H[1], atol=1e-12)
    np.testing.assert_allclose(H[0][:, :3], np.diag([500.0, 500.0, 100.0]), atol=1e-12)
    np.testing.assert_allclose(model.observation(y[1]) - model.observation(y[0]),
                               H[0] @ (y[1] - y[0]), atol=1e-9)


class LinearDepthModel:
    """The fly's process, measurement (px, 2 py, pz) + noise: linear-Gaussian, and affine in
    (px, py) given pz, so both the Kalman filter and the reference are exact on it."""

    system_matrix = staticmethod(process.system_matrix)
    process_noise_covariance = staticmethod(process.process_noise_covariance)

    @staticmethod
    def observation_noise_covariance():
        return np.diag([0.01, 0.02, 0.05])

    @staticmethod
    def observation(x):
        return np.asarray(x)[..., :3] * np.array([1.0, 2.0, 1.0])

    @staticmethod
    def observation_state_jacobian(x):
        H = np.zeros(np.shape(x)[:-1] + (3, 6))
        H[..., :, :3] = np.diag([1.0, 2.0, 1.0])
        return H


def test_reference_matches_the_exact_posterior_of_a_linear_case():
    model = LinearDepthModel()
    cov0 = np.diag([0.01, 0.02, 0.03, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    x0 = process.sample_initial_states(rng, 3, MEAN0, cov0)
    _, z = process.simulate(model, rng, 20, x0, batch=(3,))
    exact = run_filter(model, z[:, 1:], MEAN0, cov0)
    ours = rao_blackwellised_filter(model, z[:, 1:], MEAN0, cov0, 2000, seed=1)
    std = np.sqrt(np.diagonal(exact.covs, axis1=-2, axis2=-1))
    error = np.sqrt((((ours.means - exact.means) / std) ** 2).mean(axis=(0, 1)))
    # (px, py, vx, vy) are exact given pz; pz, vz carry the sampling error of 2000 particles
    assert error[[0, 1, 3, 4]].max() < 1e-9 and error[[2, 5]].max() < 0.15, error
    ratio = np.sqrt(np.diagonal(ours.covs, axis1=-2, axis2=-1)) / std
    assert np.abs(ratio - 1).max() < 0.1


def test_reference_refuses_a_model_without_the_structure():
    class Coupled(LinearDepthModel):
        @staticmethod
        def system_matrix():
            A = process.system_matrix()
            A[0, 2] = 0.1  # px driven by pz
            return A

    with pytest.raises(ValueError, match="coupling"):
        rao_blackwellised_filter(Coupled(), np.zeros((2, 3)), MEAN0, COV0, 10)


def test_reference_monte_carlo_fraction_is_small():
    """Independent replicas on the same measurements: variance <= 5 % of the MSE per axis."""
    states, z = _runs(Q2_solution(), 3, steps=30)
    replicas = np.stack([rao_blackwellised_filter(Q2_solution(), z, MEAN0, COV0, 300,
                                                  seed=np.random.SeedSequence([7, r])).means
                         for r in range(3)])
    fraction = monte_carlo_fraction(replicas, states)
    assert (fraction[:3] <= 0.05).all(), fraction
    # and the replicas are independent: not the same numbers
    assert np.abs(replicas[0] - replicas[1]).max() > 0


def test_monte_carlo_fraction_against_a_hand_computation():
    truth = np.zeros((1, 1, 2))
    replicas = np.array([1.0, 3.0]).reshape(2, 1, 1, 1) * np.ones((2, 1, 1, 2))
    # variance (ddof 1) of (1, 3) = 2; MSE = (1 + 9) / 2 = 5
    np.testing.assert_allclose(monte_carlo_fraction(replicas, truth), [0.4, 0.4])
    with pytest.raises(ValueError, match="K >= 2"):
        monte_carlo_fraction(replicas[:1], truth)


@pytest.mark.parametrize("run", [run_ukf, run_inverse_depth], ids=["ukf", "inverse_depth"])
def test_stereo_nees_within_chi_square_bounds(run):
    """Mean NEES over 100 runs x 39 steps of the stereo filters: chi²(6) within 99.9 %
    bounds of its average widened by 25 % (the filters are approximations)."""
    states, z = _runs(Q3_solution(), 100)
    result = run(Q3_solution(), z, MEAN0, COV0)
    err = states - result.means
    nees = np.einsum("...i,...i->...", err, np.linalg.solve(result.covs, err[..., None])[..., 0])
    count = nees.size
    lo, hi = chi2.ppf([0.0005, 0.9995], 6 * count) / count
    assert 0.75 * lo <= nees.mean() <= 1.25 * hi, nees.mean()


def test_the_comparison_shows_the_mono_ekf_overconfident_and_inverse_depth_not():
    from common.filter_comparison import compare, goal_met

    mono, stereo = compare(Q2_solution(), fast=True), compare(Q3_solution(), fast=True)
    for entry in (mono, stereo):
        assert max(entry["reference_mc_fraction"]) <= 0.05  # the reference is trustworthy
        assert set(entry["filters"]) == {"ekf", "iekf", "ukf", "inverse_depth"}
        for f in entry["filters"].values():
            assert len(f["rmse_over_reference"]) == 3 and f["us_per_step"] > 0
    filters = mono["filters"]
    # Measured on 200 runs: mono EKF 32 % of the steps in band, inverse depth 95 %, stereo
    # EKF 96 %; the fast run's 40 runs widen the band, so only the order and a floor hold.
    assert filters["inverse_depth"]["nees_fraction_in_band"] > filters["ekf"][
        "nees_fraction_in_band"]
    assert filters["inverse_depth"]["nees_fraction_in_band"] >= 0.8
    assert stereo["filters"]["ekf"]["nees_fraction_in_band"] >= 0.8
    assert goal_met(stereo, "ekf", rmse_limit=1.3)
