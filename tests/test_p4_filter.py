"""Problem 4 Kalman filter: filterpy as the reference, NEES consistency, outlier gating."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

import p4
from common import process
from common.consistency import consistency_summary, normalized_squared

R_TEST = np.diag([0.03**2, 0.02**2, 0.08**2])
#: The chi-square gate of Gaussian errors, in place of the detector's calibrated one.
GATE_TEST = chi2.ppf(p4.GATE_PROBABILITY, 3)


class FixedR(p4.Q4_solution):
    """The Q4 model with a known R, independent of the trained detector's file."""

    @staticmethod
    def observation_noise_covariance():
        return R_TEST.copy()

    @staticmethod
    def outlier_gate():
        return GATE_TEST


def simulate(rng, runs, steps):
    x0 = process.sample_initial_states(rng, runs)
    return process.simulate(FixedR(), rng, steps + 1, x0, batch=(runs,))


def test_kf_equals_filterpy_step_by_step():
    rng = np.random.default_rng(0)
    states, z = process.simulate(FixedR(), rng, 31, process.INITIAL_MEAN)
    z = z[1:]
    z[7] = np.nan  # a missing detection: predict only
    model = FixedR()
    means, covs, obs_means, obs_covs = model.KF(z, process.INITIAL_MEAN, process.INITIAL_COV,
                                                remove_outliers=False)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P = process.INITIAL_MEAN.copy(), process.INITIAL_COV.copy()
    kf.F, kf.Q = model.system_matrix(), model.process_noise_covariance()
    kf.H, kf.R = np.eye(3, 6), R_TEST
    assert np.allclose(means[0], process.INITIAL_MEAN) and np.allclose(covs[0], kf.P)
    for t in range(len(z)):
        kf.predict()
        assert np.allclose(obs_means[t], kf.H @ kf.x)
        assert np.allclose(obs_covs[t], kf.H @ kf.P @ kf.H.T + kf.R)
        kf.update(None if np.isnan(z[t]).any() else z[t])
        assert np.allclose(means[t + 1], kf.x, atol=1e-10)
        assert np.allclose(covs[t + 1], kf.P, atol=1e-12)


def test_shapes_and_jacobian():
    z = np.zeros((5, 3)) + [0.5, 0.0, 5.0]
    means, covs, obs_means, obs_covs = FixedR().KF(z, process.INITIAL_MEAN, process.INITIAL_COV,
                                                   True)
    assert means.shape == (6, 6) and covs.shape == (6, 6, 6)
    assert obs_means.shape == (5, 3) and obs_covs.shape == (5, 3, 3)
    x = np.random.default_rng(1).normal(size=6)
    eps = 1e-6
    numeric = np.stack([(p4.Q4_solution.observation(x + eps * e) - p4.Q4_solution.observation(x))
                        / eps for e in np.eye(6)], axis=1)
    assert np.allclose(p4.Q4_solution.observation_state_jacobian(x), numeric)
    with pytest.raises(ValueError, match=r"mu_0: expected shape \(6,\)"):
        FixedR().KF(z, np.zeros(5), process.INITIAL_COV, False)


def test_nees_consistent_over_monte_carlo_runs():
    rng = np.random.default_rng(2)
    states, z = simulate(rng, runs=300, steps=60)
    result = FixedR().filter(z[:, 1:], process.INITIAL_MEAN, process.INITIAL_COV, False)
    nees = normalized_squared(result.means - states[:, 1:], result.covs)
    summary = consistency_summary(nees, dim=6)
    assert summary["fraction_in_band"] >= 0.85
    assert 5.6 < summary["mean"] < 6.4


def test_gate_rejects_injected_outliers():
    rng = np.random.default_rng(3)
    states, z = simulate(rng, runs=50, steps=200)
    z = z[:, 1:]
    truth = states[:, 1:, :3]
    corrupted = z.copy()
    outlier = rng.random(z.shape[:2]) < 0.2
    # Gross errors like a blank frame's detection: 2 to 4 m away in a random direction
    # (beyond the gate even at t = 1, where P0 = 0.1 m² makes S large).
    direction = rng.normal(size=(outlier.sum(), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    corrupted[outlier] = truth[outlier] + rng.uniform(2, 4, (outlier.sum(), 1)) * direction
    model = FixedR()

    def rmse(observations, gate):
        result = model.filter(observations, process.INITIAL_MEAN, process.INITIAL_COV, gate)
        return np.sqrt(np.mean((result.means[..., :3] - truth) ** 2)), result

    clean, _ = rmse(z, False)
    gated, result = rmse(corrupted, True)
    ungated, _ = rmse(corrupted, False)
    assert gated < 1.3 * clean
    assert ungated > 3 * clean
    rejected = ~result.accepted
    assert np.mean(rejected[outlier]) > 0.95
    assert np.mean(rejected[~outlier]) < 0.01


def test_default_r_with_a_warning_when_no_detector(monkeypatch, tmp_path):
    monkeypatch.setattr(p4, "NOISE_PATH", tmp_path / "missing.json")
    with pytest.warns(UserWarning, match="pset4 train"):
        R = p4.Q4_solution.observation_noise_covariance()
    assert np.array_equal(R, p4.DEFAULT_R)


def test_tracking_metrics_score_the_rejection_against_blank_frames(monkeypatch):
    monkeypatch.setattr(p4.Q4_solution, "observation_noise_covariance",
                        staticmethod(lambda: R_TEST.copy()))
    monkeypatch.setattr(p4.Q4_solution, "outlier_gate", staticmethod(lambda: GATE_TEST))
    rng = np.random.default_rng(5)
    states, z = process.simulate(FixedR(), rng, 400, process.INITIAL_MEAN)
    truth = states[:, :3]
    blank = rng.random(400) < 0.2
    blank[0] = False
    corrupted = z.copy()
    corrupted[blank] = [0.0, 0.0, 70.0]  # what the detector says on a white frame

    def run(detections, gate):
        means, covs, _, _ = FixedR().KF(detections[1:], process.INITIAL_MEAN,
                                        process.INITIAL_COV, gate)
        result = FixedR().filter(detections[1:], process.INITIAL_MEAN, process.INITIAL_COV,
                                 gate)
        return {"truth": truth, "detections": detections, "means": means, "covs": covs,
                "accepted": result.accepted, "nis": result.nis}

    m = p4.tracking_metrics(run(z, False), run(corrupted, False), run(corrupted, True), blank)
    rejected = ~run(corrupted, True)["accepted"]
    hits = np.sum(rejected & blank[1:])
    assert m["rejection_precision"] == pytest.approx(hits / rejected.sum())
    assert m["rejection_recall"] == pytest.approx(hits / blank[1:].sum())
    assert m["rejection_recall"] == 1.0 and m["rejection_precision"] > 0.97
    assert m["D_with_rejection_to_B_ratio"] < 1.3 < m["D_no_rejection_filtered_rmse"]
    error = z[1:] - truth[1:]
    lag1 = [np.corrcoef(error[1:, k], error[:-1, k])[0, 1] for k in range(3)]
    assert np.allclose(m["B_detection_error_autocorrelation"]["lag_1"], lag1, atol=0.02)
    assert np.allclose(m["B_detection_rmse_xyz"], np.sqrt(np.mean(error**2, axis=0)))


def test_figures_refuse_detections_of_another_model(monkeypatch):
    monkeypatch.setattr(p4, "noise_model", lambda: "Q4_detector_fast.pt")
    with pytest.raises(FileNotFoundError, match="pset4 train`"):
        p4.make_figures(fast=False)


def test_gate_is_calibrated_on_the_detectors_largest_error():
    rng = np.random.default_rng(7)
    truth = rng.uniform(-1, 1, (500, 3))
    residuals = rng.normal(size=(500, 3)) * np.sqrt(np.diag(R_TEST))
    residuals[17] = [0.3, 0.0, 0.0]  # one heavy-tailed error: 100 standard deviations in x
    gate = p4.calibrate_gate(truth + residuals, truth, R_TEST)
    largest = 0.3**2 / R_TEST[0, 0]
    assert gate["max_normalized_error"] == pytest.approx(largest)
    assert gate["nis"] == pytest.approx(p4.GATE_MARGIN * largest)
    # Without a heavy tail the chi-square level is the floor.
    light = p4.calibrate_gate(truth + 0.1 * residuals, truth, R_TEST)
    assert light["nis"] == pytest.approx(GATE_TEST)


def test_stored_gate_is_used_and_its_absence_warned(monkeypatch, tmp_path):
    from common.ball_detector import save_noise

    path = tmp_path / "noise.json"
    monkeypatch.setattr(p4, "NOISE_PATH", path)
    with pytest.warns(UserWarning, match="pset4 train"):
        assert p4.Q4_solution.outlier_gate() == pytest.approx(GATE_TEST)
    save_noise(R_TEST, path, model="x.pt", gate={"nis": 123.0})
    assert p4.Q4_solution.outlier_gate() == 123.0
    np.testing.assert_allclose(p4.Q4_solution.observation_noise_covariance(), R_TEST)
