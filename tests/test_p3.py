"""Problem 3, the stereo EKF, against independent references.

R against the linear map of independent pixel noise (exact and by Monte Carlo); h against
projecting through two pinhole cameras; H against finite differences and torch autograd;
the EKF against filterpy step by step; consistency against chi-square bands; the
right-image covariance against a Monte Carlo of the linear map.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter

import p3
from common import process
from common.camera import BASELINE, FOCAL, K
from common.consistency import consistency_summary, normalized_squared
from common.fly_figures import figure_consistency
from common.kalman import run_filter
from common.metrics import rmse
from p3 import Q3_solution, to_right_image
from stages import p3_stereo as p3_stage

EXPECTED_R = np.array([[5.0, 0.0, 5.0], [0.0, 5.0, 0.0], [5.0, 0.0, 10.0]])


def _states(count=16, seed=0):
    rng = np.random.default_rng(seed)
    positions = np.column_stack([rng.uniform(-2, 2, count), rng.uniform(-2, 2, count),
                                 rng.uniform(1.0, 12.0, count)])
    return np.concatenate([positions, rng.normal(0.0, 0.5, (count, 3))], axis=1)


# --------------------------------------------------------------------------- R


def test_noise_covariance_exact():
    np.testing.assert_array_equal(Q3_solution.observation_noise_covariance(), EXPECTED_R)
    np.testing.assert_array_equal(Q3_solution().observation_noise_covariance(), EXPECTED_R)


def test_noise_covariance_matches_monte_carlo_of_independent_pixel_noise():
    rng = np.random.default_rng(1)
    n = 400_000
    u_l, v_l, u_r, _v_r = np.sqrt(5.0) * rng.standard_normal((4, n))
    samples = np.stack([u_l, v_l, u_l - u_r])
    # Standard error of a sample (co)variance of size ~10 is ~10 sqrt(2 / n) = 0.02.
    np.testing.assert_allclose(np.cov(samples), Q3_solution.observation_noise_covariance(),
                               atol=0.12)


# --------------------------------------------------------------------------- h and H


def test_observation_is_two_pinhole_projections():
    x = _states()
    p = x[:, :3]
    left = (K @ p.T).T
    right = (K @ (p - [BASELINE, 0.0, 0.0]).T).T  # the right camera sits at +b along x
    u_l, v_l = left[:, 0] / left[:, 2], left[:, 1] / left[:, 2]
    u_r, v_r = right[:, 0] / right[:, 2], right[:, 1] / right[:, 2]
    z = Q3_solution.observation(x)
    assert z.shape == (16, 3)
    np.testing.assert_allclose(z[:, 0], u_l)
    np.testing.assert_allclose(z[:, 1], v_l)
    np.testing.assert_allclose(z[:, 2], u_l - u_r)
    np.testing.assert_allclose(z[:, 2], FOCAL * BASELINE / p[:, 2])
    assert np.all(z[:, 2] > 0)
    np.testing.assert_allclose(to_right_image(z), np.column_stack([u_r, v_r]))
    for row, state in zip(z, x):  # single states give the batched answer
        np.testing.assert_allclose(Q3_solution.observation(state), row)


def test_jacobian_against_finite_differences():
    step = 1e-6
    for x in _states(8, seed=2):
        H = Q3_solution.observation_state_jacobian(x)
        assert H.shape == (3, 6)
        numeric = np.column_stack([
            (Q3_solution.observation(x + step * e) - Q3_solution.observation(x - step * e))
            / (2 * step) for e in np.eye(6)])
        np.testing.assert_allclose(H, numeric, rtol=1e-6, atol=1e-5)


def _torch_stereo(x):
    """(u_L, v_L, d_L) of a state, written independently in torch."""
    p = x[:3]
    k = torch.tensor(K)
    left = k @ p
    right = k @ (p - torch.tensor([BASELINE, 0.0, 0.0], dtype=x.dtype))
    return torch.stack([left[0] / left[2], left[1] / left[2],
                        left[0] / left[2] - right[0] / right[2]])


def test_jacobian_against_torch_autograd():
    x = _states(8, seed=3)
    H = Q3_solution.observation_state_jacobian(x)
    assert H.shape == (8, 3, 6)
    for state, jac in zip(x, H):
        expected = torch.func.jacrev(_torch_stereo)(torch.tensor(state)).numpy()
        np.testing.assert_allclose(jac, expected, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- the filter


def test_ekf_equals_filterpy_step_by_step():
    states, z = Q3_solution(21).simulation(40)
    z = z[1:]
    means, covs, obs_means, obs_covs = Q3_solution().EKF(z)
    assert means.shape == (39, 6) and covs.shape == (39, 6, 6)
    assert obs_means.shape == (39, 3) and obs_covs.shape == (39, 3, 3)
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=3)
    ekf.x = process.INITIAL_MEAN.copy()
    ekf.P = np.diag([0.01] * 3 + [0.0] * 3)  # the starter's sigma_0, the EKF's default
    ekf.F = process.system_matrix()
    ekf.Q = process.process_noise_covariance()
    R = EXPECTED_R
    for t, row in enumerate(z):
        ekf.predict()
        predicted = p3.stereo_project(ekf.x[:3])
        ekf.update(row, HJacobian=lambda s: Q3_solution.observation_state_jacobian(s),
                   Hx=lambda s: Q3_solution.observation(s), R=R)
        np.testing.assert_allclose(obs_means[t], predicted, rtol=1e-10)
        np.testing.assert_allclose(obs_covs[t], ekf.S, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(means[t], ekf.x, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(covs[t], ekf.P, rtol=1e-8, atol=1e-12)


def test_stereo_ekf_is_consistent_over_monte_carlo_runs(tmp_path):
    states, z = p3_stage.simulate_runs(120, seed=77)  # x_0 drawn from the prior the filter assumes
    result = run_filter(Q3_solution(), z, process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV)
    nees = consistency_summary(normalized_squared(result.means - states, result.covs), 6)
    nis = consistency_summary(result.nis, 3)
    assert abs(nees["mean"] - 6) < 0.6, nees["mean"]
    assert abs(nis["mean"] - 3) < 0.3, nis["mean"]
    assert nees["fraction_in_band"] >= 0.8, nees["fraction_in_band"]
    assert nis["fraction_in_band"] >= 0.8, nis["fraction_in_band"]
    times = process.DT * np.arange(1, states.shape[1] + 1)
    from pset4.atomic import save_figure

    path = save_figure(figure_consistency(nees, nis, times, "t"), "consistency", tmp_path)
    assert path.stat().st_size > 10_000


def test_stereo_beats_mono_in_depth_on_the_same_trajectories():
    states, z = p3_stage.simulate_runs(100, seed=78)
    mono, stereo = p3_stage.run_ekfs(z)
    stereo_rmse, mono_rmse = rmse(stereo.means - states), rmse(mono.means - states)
    # Measured: z RMSE 0.27 m (stereo) vs 0.69 m (mono); x and y also about 2.7x better.
    assert stereo_rmse[2] < 0.6 * mono_rmse[2], (stereo_rmse, mono_rmse)
    assert np.all(stereo_rmse[:3] < mono_rmse[:3])


def test_right_image_covariance_against_monte_carlo():
    rng = np.random.default_rng(5)
    mean = np.array([300.0, 250.0, 20.0])
    a = rng.standard_normal((3, 3))
    cov = a @ a.T + np.diag([5.0, 5.0, 10.0])
    samples = rng.multivariate_normal(mean, cov, size=300_000)
    right = np.column_stack([samples[:, 0] - samples[:, 2], samples[:, 1]])
    mean_r, cov_r = to_right_image(mean, cov)
    assert mean_r.shape == (2,) and cov_r.shape == (2, 2)
    np.testing.assert_allclose(mean_r, right.mean(axis=0), atol=0.05)
    np.testing.assert_allclose(cov_r, np.cov(right.T), rtol=0.02, atol=0.05)
    batched_mean, batched_cov = to_right_image(np.stack([mean, mean]), np.stack([cov, cov]))
    np.testing.assert_allclose(batched_cov[1], cov_r)
    np.testing.assert_allclose(batched_mean[0], mean_r)


def test_nonpositive_measured_disparity_does_not_crash_the_filter():
    # A far fly (z = 60 m: d = 1.7 px against noise of std 3.2 px) gives d <= 0 often.
    rng = np.random.default_rng(9)
    start = np.array([0.5, 0.0, 60.0, 0.0, 0.0, 0.0])
    _, z = process.simulate(Q3_solution(), rng, 60, start)
    z = z[1:]
    z[3, 2], z[4, 2] = 0.0, -4.0
    assert np.sum(z[:, 2] <= 0) >= 5
    means, covs, obs_means, obs_covs = Q3_solution().EKF(z)
    for array in (means, covs, obs_means, obs_covs):
        assert np.isfinite(array).all()
    assert np.all(means[:, 2] > 0)


def test_bad_input():
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\), got \(5,\)"):
        Q3_solution.observation(np.ones(5))
    with pytest.raises(ValueError, match=r"expected shape"):
        Q3_solution.observation_state_jacobian(np.ones((2, 3)))
    with pytest.raises(ValueError, match="in front of the camera"):
        Q3_solution.observation(np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="in front of the camera"):
        Q3_solution.observation_state_jacobian(np.zeros(6))
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        Q3_solution().EKF(np.zeros((10, 2)))  # mono measurements given to the stereo filter
    bad = np.zeros((4, 3)) + 300.0
    bad[2, 1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        Q3_solution().EKF(bad)
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3\)"):
        to_right_image(np.zeros(2))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3, 3\)"):
        to_right_image(np.zeros(3), np.eye(2))


def test_missing_measurement_row_predicts_only():
    _, z = Q3_solution(4).simulation(12)
    z = z[1:].copy()
    z[5] = np.nan
    means, covs, _, _ = Q3_solution().EKF(z)
    A, Q = process.system_matrix(), process.process_noise_covariance()
    np.testing.assert_allclose(means[5], A @ means[4])
    np.testing.assert_allclose(covs[5], A @ covs[4] @ A.T + Q)


# --------------------------------------------------------------------------- data and stage


def test_generate_data_is_deterministic_and_keeps_existing_files(tmp_path, capsys):
    p3_stage.generate_data(force=False, fast=False, directory=tmp_path)
    state_path, meas_path = tmp_path / "Q3D_state.npy", tmp_path / "Q3D_measurement.npy"
    states, z = np.load(state_path), np.load(meas_path)
    assert states.shape == (99, 6) and z.shape == (99, 3)
    assert states.dtype == np.float64 and z.dtype == np.float64
    # The course's recipe: the global generator seeded with 315, then the starter's call.
    state = np.random.get_state()  # noqa: NPY002 (the starter seeds the legacy global)
    try:
        np.random.seed(315)  # noqa: NPY002
        expected_states, expected_z = Q3_solution().simulation(100)
    finally:
        np.random.set_state(state)  # noqa: NPY002
    np.testing.assert_array_equal(states, expected_states[1:])
    np.testing.assert_array_equal(z, expected_z[1:])
    first = (state_path.read_bytes(), meas_path.read_bytes())

    edited = z + 1.0  # a user's own, valid measurements: kept
    np.save(meas_path, edited)
    p3_stage.generate_data(force=False, fast=False, directory=tmp_path)
    assert np.array_equal(np.load(meas_path), edited)
    assert "kept" in capsys.readouterr().out
    meas_path.write_bytes(b"user's file")  # not a data file: refused and kept
    from pset4.errors import BadInputError

    with pytest.raises(BadInputError, match="pset4 data --force --only p3"):
        p3_stage.generate_data(force=False, fast=False, directory=tmp_path)
    assert meas_path.read_bytes() == b"user's file"
    p3_stage.generate_data(force=True, fast=False, directory=tmp_path)
    assert (state_path.read_bytes(), meas_path.read_bytes()) == first
    assert not list(tmp_path.glob(".*tmp"))


def test_make_figures_needs_the_data(tmp_path):
    with pytest.raises(FileNotFoundError, match="pset4 data"):
        p3_stage.make_figures(fast=True, data_dir=tmp_path, figure_dir=tmp_path / "figures")


def test_make_figures_fast(tmp_path):
    p3_stage.generate_data(force=False, fast=True, directory=tmp_path)
    metrics = p3_stage.make_figures(fast=True, data_dir=tmp_path, figure_dir=tmp_path / "figures")
    names = {path.name for path in (tmp_path / "figures").glob("*.png")}
    assert names == {"3d_predicted_measurements.png", "3d_estimated_positions.png",
                     "3_mono_vs_stereo_std.png", "3_consistency.png", "3_pf_rmse.png",
                     "3_filters.png"}
    for key in ("stereo_rmse", "stereo_mean_std", "mono_over_stereo_rmse",
                "mono_over_stereo_mean_std", "ekf_over_pf_rmse_mono", "ekf_over_pf_rmse_stereo"):
        assert set(metrics[key]) == {"x", "y", "z", "vx", "vy", "vz"}
        assert all(np.isfinite(v) and v > 0 for v in metrics[key].values())
    assert metrics["mono_over_stereo_rmse"]["z"] > 1.5


def test_validate_inputs_checks_the_files_and_writes_nothing(tmp_path):
    from pset4.errors import BadInputError, MissingInputError

    with pytest.raises(MissingInputError, match=r"Q3D_state.npy: Q3D state file is missing"):
        p3_stage.validate_inputs(directory=tmp_path)
    np.save(tmp_path / "Q3D_state.npy", np.zeros((99, 6)))
    np.save(tmp_path / "Q3D_measurement.npy", np.zeros((99, 2)))
    with pytest.raises(BadInputError, match=r"Q3D_measurement.npy: expected shape \(N, 3\), "
                                            r"got \(99, 2\) "
                                            r"\(run `pset4 data --force --only p3`\)"):
        p3_stage.validate_inputs(directory=tmp_path)
    np.save(tmp_path / "Q3D_measurement.npy", np.array([["a"] * 3] * 99))
    with pytest.raises(BadInputError, match="expected a real-valued"):
        p3_stage.make_figures(fast=True, data_dir=tmp_path, figure_dir=tmp_path / "figures")
    assert not (tmp_path / "figures").exists()


@pytest.mark.parametrize("rows", [100, 50])
def test_figures_take_data_files_of_another_length_than_the_simulated_runs(tmp_path, rows):
    """Q3D files with t = 0 included (as simulation() returns them) or cut short: the data
    run's figures use its own time axis, the Monte Carlo figures theirs."""
    np.random.seed(315)  # noqa: NPY002
    states, measurements = Q3_solution().simulation(max(rows, 2))
    np.save(tmp_path / "Q3D_state.npy", states[:rows])
    np.save(tmp_path / "Q3D_measurement.npy", measurements[:rows])
    metrics = p3_stage.make_figures(fast=True, data_dir=tmp_path, figure_dir=tmp_path / "f")
    assert (tmp_path / "f" / "3_mono_vs_stereo_std.png").stat().st_size > 10_000
    assert metrics
