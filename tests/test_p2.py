"""Problem 2: the mono model and EKF against independent references; the 2e data files."""

import hashlib

import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

import p2
import pset4.paths
from common import process
from common.fly_figures import plot_predicted_measurements
from common.kalman import run_filter
from stages import p2_mono as p2_stage

Q2 = p2.Q2_solution


def random_states(rng, n):
    """States in front of the camera: |x|, |y| < 2 m, 1 m < z < 10 m, any velocity."""
    x = rng.uniform(-2, 2, (n, 6))
    x[:, 2] = rng.uniform(1, 10, n)
    return x


def test_model_matrices_exact():
    dt = 0.1
    A = np.eye(6)
    A[0, 3] = A[1, 4] = A[2, 5] = dt
    A[3, 3] = A[4, 4] = A[5, 5] = 0.8
    np.testing.assert_array_equal(Q2.system_matrix(), A)
    np.testing.assert_array_equal(Q2.process_noise_covariance(), np.diag([0, 0, 0, .05, .05, .05]))
    np.testing.assert_array_equal(Q2.observation_noise_covariance(), np.diag([5.0, 5.0]))


def test_observation_is_the_pinhole_projection():
    x = np.array([0.5, -0.2, 5.0, 1, 2, 3])
    np.testing.assert_allclose(Q2.observation(x), [320 + 500 * 0.1, 240 - 500 * 0.04])


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(0)
    for x in random_states(rng, 20):
        step = 1e-6
        h = Q2.observation
        numeric = np.stack([(h(x + step * e) - h(x - step * e)) / (2 * step) for e in np.eye(6)],
                           axis=1)
        # Central differences are exact to O(step²·h''') ~ 1e-6 px per metre here.
        np.testing.assert_allclose(Q2.observation_state_jacobian(x), numeric, rtol=1e-6, atol=1e-5)


def test_jacobian_matches_autograd():
    rng = np.random.default_rng(1)
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=torch.float64)

    def h(x):
        p = K @ x[:3]
        return p[:2] / p[2]

    for x in random_states(rng, 20):
        expected = torch.func.jacrev(h)(torch.tensor(x)).numpy()
        np.testing.assert_allclose(Q2.observation_state_jacobian(x), expected, rtol=1e-12)


def test_model_functions_accept_a_batch():
    x = random_states(np.random.default_rng(2), 12).reshape(3, 4, 6)
    assert Q2.observation(x).shape == (3, 4, 2)
    H = Q2.observation_state_jacobian(x)
    assert H.shape == (3, 4, 2, 6)
    np.testing.assert_array_equal(H[1, 2], Q2.observation_state_jacobian(x[1, 2]))


def test_simulation_statistics():
    states, observations = Q2(np.random.default_rng(3)).simulation(2000)
    assert states.shape == (2000, 6) and observations.shape == (2000, 2)
    np.testing.assert_array_equal(states[0], [0.5, 0, 5, 0, 0, 0])
    # Position increments are dt·velocity (rounding only: no noise enters the position).
    np.testing.assert_allclose(np.diff(states[:, :3], axis=0), 0.1 * states[:-1, 3:], rtol=0,
                               atol=1e-12)
    # Velocity noise w_t = v_{t+1} - 0.8 v_t: sum of wᵀ(0.05 I)⁻¹w is chi²(3·1999).
    w = states[1:, 3:] - 0.8 * states[:-1, 3:]
    statistic, dof = np.sum(w**2) / 0.05, w.size
    assert chi2.ppf(0.001, dof) < statistic < chi2.ppf(0.999, dof)
    v = observations - Q2.observation(states)
    statistic, dof = np.sum(v**2) / 5.0, v.size
    assert chi2.ppf(0.001, dof) < statistic < chi2.ppf(0.999, dof)
    assert abs(np.mean(v[:, 0] * v[:, 1])) < 4 * 5.0 / np.sqrt(len(v))  # uncorrelated


def test_simulation_is_seeded():
    a = Q2(7).simulation(50)
    b = Q2(np.random.default_rng(7)).simulation(50)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[1], Q2(8).simulation(50)[1])


def filterpy_ekf(observations, model=Q2, cov0=None):
    """filterpy's EKF from x_0 ~ N((p0, 0), cov0); cov0 defaults to the starter's 0.01 I3."""
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=model.observation_noise_covariance().shape[0])
    ekf.x = process.INITIAL_MEAN.copy()
    ekf.P = np.diag([0.01] * 3 + [0.0] * 3) if cov0 is None else cov0.copy()
    ekf.F = model.system_matrix()
    ekf.Q = model.process_noise_covariance()
    ekf.R = model.observation_noise_covariance()
    out = {"means": [], "covs": []}
    for z in observations:
        ekf.predict()
        ekf.update(z, model.observation_state_jacobian, model.observation)
        out["means"].append(ekf.x.copy())
        out["covs"].append(ekf.P.copy())
    return np.array(out["means"]), np.array(out["covs"])


def test_ekf_equals_filterpy_step_by_step():
    _, observations = Q2(11).simulation(100)
    means, covs, obs_means, obs_covs = Q2().EKF(observations[1:])
    ref_means, ref_covs = filterpy_ekf(observations[1:])
    assert means.shape == (99, 6) and covs.shape == (99, 6, 6)
    assert obs_means.shape == (99, 2) and obs_covs.shape == (99, 2, 2)
    # Same algebra in a different order (solve vs inverse): agreement to ~1e-12 relative.
    np.testing.assert_allclose(means, ref_means, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(covs, np.swapaxes(covs, -1, -2), atol=0)


def test_ekf_defaults_to_the_starters_prior_and_takes_the_handouts():
    # The starter's EKF hard-codes sigma_0 = blockdiag(0.01 I3, 0); the handout says 0.1.
    _, observations = Q2(17).simulation(30)
    handout = np.diag([0.1] * 3 + [0.0] * 3)
    means, covs, _, _ = Q2().EKF(observations[1:])
    ref_means, ref_covs = filterpy_ekf(observations[1:])
    np.testing.assert_allclose(means, ref_means, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-8, atol=1e-12)
    means, covs, _, _ = Q2().EKF(observations[1:], sigma_0=p2.HANDOUT_INITIAL_COV)
    ref_means, ref_covs = filterpy_ekf(observations[1:], cov0=handout)
    np.testing.assert_allclose(means, ref_means, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-8, atol=1e-12)
    np.testing.assert_array_equal(p2.HANDOUT_INITIAL_COV, handout)


def test_monte_carlo_draws_x0_from_the_prior_the_filter_assumes():
    # x_0 ~ N((p0, 0), sigma_0): the first state of each run minus its one process step.
    for cov0, variance in ((None, 0.01), (p2.HANDOUT_INITIAL_COV, 0.1)):
        states, _ = p2_stage.monte_carlo(Q2, runs=400, steps=3, seed=4, sigma_0=cov0)
        # x_1 = A x_0 + w with w only in the velocity and v_0 = 0: p_1 = p_0 exactly.
        p0 = states[:, 0, :3]
        deviation = p0 - process.INITIAL_MEAN[:3]
        statistic, dof = np.sum(deviation**2) / variance, deviation.size
        assert chi2.ppf(0.001, dof) < statistic < chi2.ppf(0.999, dof), (variance, statistic)


def test_covariance_stays_symmetric_over_a_long_run():
    # The update's rank-m evaluation of the Joseph form must not amplify rounding
    # asymmetry (an expansion P - K Mᵀ + (K S - M) Kᵀ does: ~2.5x per step, diverging by
    # t = 50). Rounding alone keeps it near 1e-15 of the covariance's scale.
    _, observations = Q2(16).simulation(200)
    _, covs, _, _ = Q2().EKF(observations[1:])
    scale = np.abs(covs).max(axis=(1, 2))
    asymmetry = np.abs(covs - np.swapaxes(covs, 1, 2)).max(axis=(1, 2))
    assert np.all(asymmetry <= 1e-12 * scale)
    assert np.all(np.linalg.eigvalsh(covs[:, :3, :3]) > 0)


@pytest.mark.parametrize("runs", [5, 40])  # LAPACK's batched solve, then the vectorised one
def test_batched_filter_equals_loop(runs):
    rng = np.random.default_rng(12)
    x0 = process.sample_initial_states(rng, runs)
    _, observations = process.simulate(Q2, rng, 40, x0, batch=(runs,))
    z = observations[:, 1:].copy()
    z[::3, 7] = np.nan  # some trajectories miss a measurement at t = 8, the others do not
    batched = run_filter(Q2, z, process.INITIAL_MEAN, process.HANDOUT_INITIAL_COV)
    for b in range(runs):
        single = run_filter(Q2, z[b], process.INITIAL_MEAN, process.HANDOUT_INITIAL_COV)
        for name in ("means", "covs", "predicted_obs_means", "predicted_obs_covs", "nis",
                     "accepted"):
            # Only the summation order of the small products differs between the layouts.
            np.testing.assert_allclose(getattr(batched, name)[b], getattr(single, name),
                                       rtol=1e-10, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("runs", [None, 3, 50])  # LAPACK's one system, then vectorised batches
def test_solve_spd_matches_lapack_and_rejects_indefinite(runs):
    from common.kalman import solve_spd

    rng = np.random.default_rng(15)
    m, k = 3, 4
    shape = () if runs is None else (runs,)
    root = rng.standard_normal(shape + (m, m))
    S = root @ np.swapaxes(root, -1, -2) + 0.1 * np.eye(m)
    rhs = rng.standard_normal(shape + (m, k))
    expected = np.linalg.solve(S, rhs)

    def batch_last(x):
        return x if runs is None else np.moveaxis(x, 0, -1)

    # Well-conditioned systems (eigenvalues >= 0.1): agreement to rounding, ~1e-13.
    np.testing.assert_allclose(solve_spd(batch_last(S), batch_last(rhs)), batch_last(expected),
                               rtol=1e-9, atol=1e-11)
    indefinite = S.copy()
    indefinite[(0, 0) if runs is None else (-1, 0, 0)] = -1.0  # the last trajectory's S
    message = "positive definite" if runs is None else f"trajectory {runs - 1}"
    with pytest.raises(np.linalg.LinAlgError, match=message):
        solve_spd(batch_last(indefinite), batch_last(rhs))


@pytest.mark.parametrize("gate", [0.999, 0.0, np.nan])
def test_a_gate_that_is_not_an_nis_threshold_raises(gate):
    z = Q2(1).simulation(5)[1][1:]
    with pytest.raises(ValueError, match="NIS threshold"):
        run_filter(Q2, z, process.INITIAL_MEAN, process.INITIAL_COV, nis_gate=gate)


def test_consistency_over_monte_carlo_runs():
    states, result = p2_stage.monte_carlo(Q2, runs=150, seed=5)
    nees, nis = p2_stage.consistency(states, result)
    # A correct filter: NIS mean 2 within sampling error and the linearisation (measured ~2.04).
    assert abs(nis["mean"] - 2) < 0.2
    assert nis["fraction_in_band"] >= 0.85
    # Depth is weakly observable, so NEES runs above 6 (measured ~7); a wrong Q or R gives > 9.
    assert nees["mean"] < 1.5 * 6


def test_consistency_test_detects_a_wrong_noise_model():
    class Overconfident(Q2):
        @staticmethod
        def observation_noise_covariance():
            return 0.5 * np.eye(2)

    rng = np.random.default_rng(6)
    x0 = process.sample_initial_states(rng, 150)
    states, observations = process.simulate(Q2, rng, 100, x0, batch=(150,))
    result = run_filter(Overconfident, observations[:, 1:], process.INITIAL_MEAN,
                        process.INITIAL_COV)
    _, nis = p2_stage.consistency(states[:, 1:], result)
    assert nis["mean"] > 1.5 * 2


def test_missing_measurement_only_predicts():
    _, observations = Q2(13).simulation(10)
    z = observations[1:].copy()
    z[4] = np.nan
    means, covs, _, _ = Q2().EKF(z)
    A, Q = Q2.system_matrix(), Q2.process_noise_covariance()
    np.testing.assert_allclose(means[4], A @ means[3])
    np.testing.assert_allclose(covs[4], A @ covs[3] @ A.T + Q)
    assert np.all(np.isfinite(means))


def test_state_behind_the_camera_raises():
    with pytest.raises(ValueError, match="z > 0"):
        Q2.observation(np.array([0, 0, -1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="z > 0"):
        Q2.observation_state_jacobian(np.zeros(6))


@pytest.mark.parametrize("shape", [(10,), (10, 3), (2, 3, 10, 2), (10, 2, 1)])
def test_observations_of_the_wrong_shape_raise(shape):
    with pytest.raises(ValueError, match=r"expected shape \(N, 2\)"):
        Q2().EKF(np.ones(shape))


def test_model_rejects_wrong_state_shape():
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\), got \(3,\)"):
        Q2.observation(np.ones(3))


@pytest.mark.parametrize("bad", [np.inf, -np.inf])
def test_non_finite_measurement_raises(bad):
    z = Q2(1).simulation(5)[1][1:].copy()
    z[2, 0] = bad
    with pytest.raises(ValueError, match="finite"):
        Q2().EKF(z)


def test_partly_missing_row_raises():
    z = Q2(1).simulation(5)[1][1:].copy()
    z[2, 1] = np.nan
    with pytest.raises(ValueError, match="whole row of NaN"):
        Q2().EKF(z)


def test_prior_comparison_reports_both_priors_against_filterpy():
    states, observations = p2_stage.course_simulation(Q2, p2.DATA_SEED, 100)
    states, z = states[1:], observations[1:]
    numbers = p2_stage.prior_comparison(Q2(), states, z)
    starter, _ = filterpy_ekf(z)
    handout, _ = filterpy_ekf(z, cov0=np.diag([0.1] * 3 + [0.0] * 3))
    gap = np.linalg.norm(starter[:, :3] - handout[:, :3], axis=1)
    assert numbers["max_position_difference_m"] == pytest.approx(gap.max(), rel=1e-8)
    assert numbers["rms_position_difference_m"] == pytest.approx(np.sqrt(np.mean(gap**2)),
                                                                 rel=1e-8)
    for name, means in (("starter", starter), ("handout", handout)):
        rmse = np.sqrt(np.mean((means[:, :3] - states[:, :3]) ** 2))
        assert numbers[f"position_rmse_{name}_m"] == pytest.approx(rmse, rel=1e-8)
    assert numbers["max_position_difference_m"] > 0


def test_validate_inputs_checks_the_files_and_writes_nothing(tmp_path, monkeypatch):
    from pset4.errors import BadInputError, MissingInputError

    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    with pytest.raises(MissingInputError, match=r"Q2E_state.npy: Q2E state file is missing "
                                                r"\(run `pset4 data"):
        p2_stage.validate_inputs()
    state_path, measurement_path = p2_stage.DATA.paths()
    for states, measurements, message in (
            (np.zeros((99, 3)), np.zeros((99, 2)), r"expected shape \(N, 6\), got \(99, 3\)"),
            (np.zeros((99, 6)), np.full((99, 2), "x"), r"expected a real-valued"),
            (np.zeros((99, 6)), np.zeros((98, 2)), r"Q2E_state.npy: expected one state per "
                                                   r"measurement .* got 99 rows here and 98"),
            (np.full((99, 6), np.nan), np.zeros((99, 2)), r"expected finite values")):
        np.save(state_path, states)
        np.save(measurement_path, measurements)
        with pytest.raises(BadInputError, match=message):
            p2_stage.validate_inputs()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Q2E_measurement.npy",
                                                         "Q2E_state.npy"]


def test_a_data_file_with_missing_measurements_filters_and_plots(tmp_path):
    # A row of NaN in Q2E_measurement.npy is a missing measurement (the README's rule for the
    # filters): the data loads, the EKF predicts across it, the 2e figure draws the rest.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states, observations = p2.Q2_solution(402).simulation()
    observations = observations[1:].copy()
    observations[3::10] = np.nan
    state_path, measurement_path = p2_stage.DATA.paths(tmp_path)
    np.save(state_path, states[1:])
    np.save(measurement_path, observations)
    loaded_states, loaded = p2_stage.DATA.load(tmp_path)
    assert np.isnan(loaded[3]).all() and np.isfinite(loaded[4]).all()
    means, covs, obs_means, obs_covs = p2.Q2_solution().EKF(loaded)
    assert np.isfinite(means).all()
    # Predicting across a gap widens the covariance: the step after it is the widest nearby.
    assert np.trace(covs[3, :3, :3]) > np.trace(covs[2, :3, :3])
    fig, ax = plt.subplots()
    plot_predicted_measurements(ax, loaded, obs_means, obs_covs)
    plt.close(fig)


def digest(paths):
    return [hashlib.sha256(p.read_bytes()).hexdigest() for p in paths]


def test_p2_data_is_byte_identical_and_kept(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    p2_stage.generate_data()
    paths = p2_stage.DATA.paths()
    first = digest(paths)
    states, measurements = p2_stage.DATA.load()
    assert states.shape == (99, 6) and measurements.shape == (99, 2)
    assert states.dtype == measurements.dtype == np.float64
    edited = measurements + 1.0  # a user's own, valid measurements: kept
    np.save(paths[1], edited)
    paths[0].unlink()
    p2_stage.generate_data()
    assert "kept" in capsys.readouterr().out
    assert np.array_equal(np.load(paths[1]), edited)  # kept although its sibling was missing
    assert digest(paths[:1]) == first[:1]
    paths[1].write_bytes(b"user data")  # not a data file: refused, kept, nothing written
    paths[0].unlink()
    from pset4.errors import BadInputError

    with pytest.raises(BadInputError, match="--force"):
        p2_stage.generate_data()
    assert paths[1].read_bytes() == b"user data" and not paths[0].exists()
    p2_stage.generate_data(force=True)
    assert digest(paths) == first


def test_missing_data_names_the_command(tmp_path, monkeypatch):
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="pset4 data"):
        p2_stage.DATA.load()


def test_pset4_data_refuses_a_kept_file_it_would_not_read_before_writing(tmp_path, monkeypatch):
    from pset4.errors import BadInputError

    monkeypatch.setattr("pset4.paths.DATA_DIR", tmp_path)
    states_path, measurements_path = p2_stage.DATA.paths()
    np.save(measurements_path, np.zeros((2, 99)))  # transposed
    with pytest.raises(BadInputError, match="pset4 data --force --only p2"):
        p2_stage.generate_data()
    assert not states_path.exists()  # nothing written before the refusal
    p2_stage.generate_data(force=True)  # what the message names works
    assert np.load(measurements_path).shape == (99, 2)


def test_the_stage_refuses_implausible_measurements_and_names_the_file(tmp_path):
    from pset4.errors import BadInputError

    states, observations = p2.Q2_solution(402).simulation()
    state_path, measurement_path = p2_stage.DATA.paths(tmp_path)
    np.save(state_path, states[1:])
    bad = observations[1:].copy()
    bad[[4, 9]] = [1e12, 10.0]
    np.save(measurement_path, bad)
    with pytest.raises(BadInputError, match=r"2 of 99 rows lie more than 5 sigma") as caught:
        p2_stage.DATA.load(tmp_path)
    assert caught.value.path == measurement_path
    assert caught.value.command == "pset4 data --force --only p2"
    np.save(measurement_path, observations[1:])
    np.save(state_path, states[1:-1])
    with pytest.raises(BadInputError, match="got 98 rows here and 99 in") as caught:
        p2_stage.DATA.load(tmp_path)
    assert caught.value.path == state_path  # the short file is named, not the intact one


def test_a_pipe_in_place_of_a_data_file_is_refused_without_blocking(tmp_path):
    import os

    from pset4.errors import BadInputError
    from pset4.reads import load_array

    pipe = tmp_path / "Q2E_state.npy"
    os.mkfifo(pipe)
    with pytest.raises(BadInputError, match="expected a regular .npy file, got a pipe"):
        load_array(pipe, (None, 6), command="pset4 data --force --only p2")
