"""Problem 4 Kalman filter: filterpy as the reference, NEES consistency, outlier gating."""

from __future__ import annotations

import os

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

import p4
from ball import dataset as ball_dataset
from ball.evaluation import occlusion_bound
from common import observation_noise, process
from common.consistency import consistency_summary, normalized_squared
from common.kalman import run_filter
from common.observation_noise import GATE_MARGIN, GATE_PROBABILITY, repeated_rows
from stages import p4_ball as p4_stage

R_TEST = np.diag([0.03**2, 0.02**2, 0.08**2])
#: The chi-square gate of Gaussian errors, in place of the detector's calibrated one.
GATE_TEST = chi2.ppf(GATE_PROBABILITY, 3)


class FixedR(p4.Q4_solution):
    """The Q4 model with a known R, independent of the trained detector's file."""

    @staticmethod
    def observation_noise_covariance():
        return R_TEST.copy()

    @staticmethod
    def outlier_gate():
        return GATE_TEST


@pytest.fixture
def known_noise(monkeypatch):
    """Q4_solution with the tests' R and gate instead of a trained detector's files."""
    monkeypatch.setattr(p4.Q4_solution, "observation_noise_covariance",
                        staticmethod(lambda: R_TEST.copy()))
    monkeypatch.setattr(p4.Q4_solution, "outlier_gate", staticmethod(lambda: GATE_TEST))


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


def test_default_r_said_when_there_is_nothing_to_fit(tmp_path):
    noise = p4.Q4_solution(tmp_path).noise()
    assert np.array_equal(noise.R, observation_noise.DEFAULT_R)
    assert noise.gate == pytest.approx(GATE_TEST)
    assert "default R" in noise.source and "pset4 train" in noise.source


def test_tracking_metrics_score_the_rejection_against_blank_frames(known_noise):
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

    m = p4_stage.tracking_metrics(p4.Q4_solution(), run(z, False), run(corrupted, False),
                                  run(corrupted, True), blank)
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


def test_gate_is_calibrated_on_the_detectors_largest_error():
    rng = np.random.default_rng(7)
    truth = rng.uniform(-1, 1, (500, 3))
    residuals = rng.normal(size=(500, 3)) * np.sqrt(np.diag(R_TEST))
    residuals[17] = [0.3, 0.0, 0.0]  # one heavy-tailed error: 100 standard deviations in x
    gate = p4_stage.calibrate_gate(truth + residuals, truth, R_TEST)
    largest = 0.3**2 / R_TEST[0, 0]
    assert gate["max_normalized_error"] == pytest.approx(largest)
    assert gate["nis"] == pytest.approx(GATE_MARGIN * largest)
    # Without a heavy tail the chi-square level is the floor.
    light = p4_stage.calibrate_gate(truth + 0.1 * residuals, truth, R_TEST)
    assert light["nis"] == pytest.approx(GATE_TEST)


def test_stored_gate_is_used_while_it_belongs_to_the_predictions(tmp_path):
    from ball.noise import save_noise

    path = tmp_path / observation_noise.NOISE_FILE
    predictions = tmp_path / "Q4B_predictions.npy"
    np.save(predictions, np.zeros((4, 3), np.float32))
    save_noise(R_TEST, path, model="x.pt", gate={"nis": 123.0},
               extra={"predictions_sha256": {"B": observation_noise.sha256(predictions)}})
    tracker = p4.Q4_solution(tmp_path)
    assert tracker.outlier_gate() == 123.0 and str(path) in tracker.noise().source
    np.testing.assert_allclose(tracker.observation_noise_covariance(), R_TEST)


def test_r_is_refitted_from_q4b_when_the_noise_file_is_of_other_predictions(tmp_path):
    from ball.noise import save_noise

    rng = np.random.default_rng(4)
    truth = rng.uniform(-1, 1, (1000, 3)) + [0, 0, 6]
    errors = rng.normal(size=(1000, 3)) * [0.1, 0.3, 0.2] + [0.0, -0.3, 0.1]
    (tmp_path / "Q4B_data").mkdir()
    np.save(tmp_path / "Q4B_data" / "Q4B_positions_gt.npy", truth)
    np.save(tmp_path / "Q4B_predictions.npy", (truth + errors).astype(np.float32))
    save_noise(R_TEST, tmp_path / observation_noise.NOISE_FILE, model="x.pt",
               gate={"nis": 123.0}, extra={"predictions_sha256": {"B": "0" * 64}})
    noise = p4.Q4_solution(tmp_path).noise()
    detections = np.load(tmp_path / "Q4B_predictions.npy").astype(float)
    expected = np.mean((detections - truth) ** 2, axis=0)  # the mean square, bias included
    np.testing.assert_allclose(np.diag(noise.R), expected, rtol=1e-12)
    assert np.count_nonzero(noise.R - np.diag(np.diag(noise.R))) == 0
    largest = np.max(np.sum((detections - truth) ** 2 / expected, axis=1))
    assert noise.gate == pytest.approx(max(GATE_TEST, GATE_MARGIN * largest))
    assert "refitted" in noise.source and "other predictions" in noise.source


# ------------------------------------------------------------ batches and blank frames


def test_kf_refuses_a_batch_before_filtering(monkeypatch):
    calls = []
    monkeypatch.setattr(FixedR, "filter", lambda self, *a, **k: calls.append(1))
    z = np.zeros((2, 5, 3)) + [0.5, 0.0, 5.0]
    with pytest.raises(ValueError, match=r"observations: expected shape \(N, 3\) \(one "
                                         r"trajectory\), got \(2, 5, 3\)"):
        FixedR().KF(z, process.INITIAL_MEAN, process.INITIAL_COV, False)
    assert not calls


def test_repeated_rows_are_those_that_occur_three_times_or_more_exactly():
    z = np.arange(21.0).reshape(7, 3)
    z[[1, 4, 6]] = [0.5, 0.0, 6.0]  # a detector's answer without a ball, three times
    z[2] = np.nan  # missing rows are never repeated detections
    z[5] = np.nan
    z[3] = z[0] + [0.0, 0.0, 1e-12]  # near is not equal
    assert repeated_rows(z).tolist() == [False, True, False, False, True, False, True]
    assert not repeated_rows(np.full((3, 3), np.nan)).any()
    assert not repeated_rows(np.zeros((2, 3))).any()


def test_a_ball_at_rest_from_t0_to_t1_keeps_its_two_equal_detections():
    """The process moves the position only through the velocity: frames 0 and 1 show one
    image (the course's Q4B predictions repeat there), a real detection, kept."""
    rng = np.random.default_rng(12)
    states, z = process.simulate(FixedR(), rng, 50, process.INITIAL_MEAN)
    assert np.array_equal(states[0, :3], states[1, :3])
    detections = z.copy()
    detections[1] = detections[0]  # one image, one detection
    assert not repeated_rows(detections).any()
    result = FixedR().filter(detections, *p4.starter_prior(states[0, :3]), True)
    assert result.accepted[:2].all()


def test_repeated_detections_and_the_gate_find_the_blank_frames(known_noise):
    rng = np.random.default_rng(11)
    states, z = process.simulate(FixedR(), rng, 400, process.INITIAL_MEAN)
    truth = states[:, :3]
    blank = np.zeros(400, bool)
    blank[50:64] = blank[200:201] = blank[300:310] = True  # runs, as in the course's D
    corrupted = z.copy()
    corrupted[blank] = [0.3, -0.2, 6.0]  # a white frame's output: one row, a plausible place
    corrupted[120] = truth[120] + [2.0, 0.0, 0.0]  # a visible but wrong detection
    mu_0, sigma_0 = p4.starter_prior(truth[0])

    def run(detections, remove, gate_only=False):
        tracker = FixedR()
        if gate_only:
            result = run_filter(tracker, detections[1:], mu_0, sigma_0, nis_gate=GATE_TEST)
        else:
            result = tracker.filter(detections[1:], mu_0, sigma_0, remove)
        means, covs = p4.with_initial_state(result, mu_0, sigma_0)
        missing = repeated_rows(detections[1:]) if remove and not gate_only else None
        return {"truth": truth, "detections": detections, "means": means, "covs": covs,
                "accepted": result.accepted, "nis": result.nis,
                "missing": np.zeros(399, bool) if missing is None else missing}

    m = p4_stage.tracking_metrics(p4.Q4_solution(), run(z, False), run(corrupted, False),
                                  run(corrupted, True), blank)
    assert m["D_frames_repeated"] == blank.sum()
    assert m["D_frames_over_gate"] == 1  # the wrong detection at t = 120
    assert m["rejection_recall"] == 1.0
    assert m["rejection_precision"] == pytest.approx(blank.sum() / (blank.sum() + 1))
    assert m["D_with_rejection_filtered_rmse"] < 0.5 * m["D_no_rejection_filtered_rmse"]
    # The graded call gives the same: KF(z[1:], mu_0, sigma_0, True) is filter's work.
    means, *_ = FixedR().KF(corrupted[1:], mu_0, sigma_0, True)
    np.testing.assert_array_equal(means, run(corrupted, True)["means"])
    # The gate alone lets the plausible white guess in whenever the ball passes near it.
    alone = ~run(corrupted, True, gate_only=True)["accepted"]
    assert np.mean(alone[blank[1:]]) < 1.0


# ----------------------------------------------------------------------------- checkpoints


def _fake_checkpoint(path, config, data_key=None):
    from ball.detector import BallNet, save_detector

    camera = {"fx": 500.0, "cx": 320.0, "fy": -500.0, "cy": 240.0, "k": 100.0}
    locator = {"radius": 0.2, "lower": [-3.0, -3.0, 4.0], "upper": [3.0, 3.0, 9.0],
               "white_guess": [0.0, 0.0, 6.5]}
    save_detector(path, BallNet(config.width, camera=camera, locator=locator), config,
                  {"epoch": []}, extra=None if data_key is None else {"data_sha256": data_key})


def _tiny_sets(seed=13):
    """A training and a test set of a few random images (for the checkpoint's data key)."""
    from ball.detector import BallImageDataset

    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (6, 8, 10, 3), dtype=np.uint8)
    positions = rng.uniform(-1, 1, (6, 3)) + [0, 0, 6]
    return BallImageDataset(images, positions), BallImageDataset(images[:2], positions[:2])


@pytest.mark.parametrize("present", ["none", "fast", "full", "both"])
@pytest.mark.parametrize("fast", [True, False])
def test_one_function_decides_where_each_checkpoint_lives(tmp_path, monkeypatch, present, fast):
    monkeypatch.setattr("pset4.paths.DATA_DIR", tmp_path)
    full_path, fast_path = tmp_path / "Q4_detector.pt", tmp_path / "Q4_detector_fast.pt"
    train_set, test_set = _tiny_sets()
    key = p4_stage.training_data_key(train_set, test_set)
    if present in ("fast", "both"):
        _fake_checkpoint(fast_path, p4_stage.config_for(True), key)
    if present in ("full", "both"):
        _fake_checkpoint(full_path, p4_stage.config_for(False), key)
    before = {p: p.read_bytes() for p in (full_path, fast_path) if p.exists()}
    trained = []

    def fake_fit(config, train_set, test_set, progress=True):
        trained.append(config)
        return None, {"epoch": []}

    def fake_save(path, model, config, history, extra=None):
        trained[-1] = (config, path)
        _fake_checkpoint(path, config, extra["data_sha256"])

    monkeypatch.setattr(p4_stage, "fit_detector", fake_fit)
    monkeypatch.setattr(p4_stage, "save_detector", fake_save)
    own = fast_path if fast else full_path
    assert p4_stage.checkpoint_path(fast) == own
    listed = [path for path, _ in p4_stage.missing_inputs(fast)]
    other = full_path if fast else fast_path
    assert (own in listed) == (not own.exists()) and other not in listed
    for _ in range(2):  # a second run reuses what the first trained: never trains twice
        model, info, reused, _ = p4_stage.train_or_reuse(fast, False, train_set, test_set)
        assert model is not None or trained
    own_existed = present == "both" or present == ("fast" if fast else "full")
    assert trained == ([] if own_existed else [(p4_stage.config_for(fast), own)])
    if other in before:  # the other configuration's checkpoint is never written
        assert other.read_bytes() == before[other]
    else:
        assert not other.exists()


def _scratch_outputs(monkeypatch, folder):
    monkeypatch.setattr("pset4.paths.DATA_DIR", folder)


def test_train_checks_writability_before_training(tmp_path, monkeypatch):
    _scratch_outputs(monkeypatch, tmp_path)
    (tmp_path / "Q4B_predictions.npy").mkdir()  # a folder where a file must be written
    from pset4.errors import UnwritableError

    with pytest.raises(UnwritableError, match="Q4B_predictions.npy"):
        p4_stage.validate_training_inputs(fast=False)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root may write into a read-only folder")
def test_train_refuses_a_read_only_data_folder(tmp_path, monkeypatch):
    from pset4.errors import UnwritableError

    data = tmp_path / "data"
    data.mkdir()
    _scratch_outputs(monkeypatch, data)
    data.chmod(0o555)
    try:
        with pytest.raises(UnwritableError):
            p4_stage.validate_training_inputs(fast=False)
    finally:
        data.chmod(0o755)


# ------------------------------------------------------------------------- inputs of the figures


@pytest.fixture
def data_root(tmp_path, monkeypatch):
    """A complete, valid set of make_figures' inputs in tmp_path (white 640 x 480 PNGs)."""
    from ball import dataset as ball_dataset
    from ball import render as ball_render
    from ball.noise import save_noise

    white = ball_dataset.encode_png(ball_render.blank_image())
    layout = ball_dataset.dataset_layout(tmp_path)
    for name in ("test", "B", "D"):
        paths, positions_path, _ = layout[name]
        positions_path.parent.mkdir(parents=True, exist_ok=True)
        for path in paths:
            path.write_bytes(white)
        np.save(positions_path, np.ones((len(paths), 3)))
    monkeypatch.setattr("pset4.paths.DATA_DIR", tmp_path)
    _fake_checkpoint(p4_stage.checkpoint_path(False), p4_stage.config_for(False))
    save_noise(R_TEST, p4_stage.noise_path(), model="Q4_detector.pt", gate={"nis": 40.0})
    for k in "BD":
        np.save(p4_stage.prediction_path(k), np.ones((1000, 3), np.float32))
    p4_stage.validate_inputs(False)  # the fixture itself is valid
    return tmp_path


@pytest.mark.parametrize("case, error, match", [
    ("ten_rows", "BadInputError", r"expected shape \(1000, 3\), got \(10, 3\)"),
    ("strings", "BadInputError", "expected a real-valued detections"),
    ("inf", "BadInputError", "expected finite values"),
    ("R_two", "BadInputError", "R_diagonal_m2: expected 3 variances in"),
    ("R_nan", "BadInputError", "R_diagonal_m2"),
    ("R_negative", "BadInputError", "R_diagonal_m2"),
    ("gate_low", "BadInputError", "gate.nis"),
    ("gate_nan", "BadInputError", "gate.nis"),
    ("other_model", "BadInputError", "not of Q4_detector.pt"),
    ("no_noise", "MissingInputError", "Q4_observation_noise.json"),
    ("no_checkpoint", "MissingInputError", "Q4_detector.pt"),
    ("planted_checkpoint", "BadInputError", "refused: not a weights-only checkpoint"),
    ("positions", "BadInputError", r"expected shape \(1000, 3\)"),
    ("image", "MissingInputError", "img_"),
])
def test_validate_inputs_refuses_each_bad_input(data_root, case, error, match):
    import json

    from pset4 import errors

    noise = json.loads(p4_stage.noise_path().read_text())
    D = p4_stage.prediction_path("D")
    if case == "ten_rows":
        np.save(D, np.ones((10, 3), np.float32))
    elif case == "strings":
        np.save(D, np.full((1000, 3), "a"))
    elif case == "inf":
        bad = np.ones((1000, 3))
        bad[5, 1] = np.inf
        np.save(D, bad)
    elif case.startswith("R_") or case.startswith("gate_") or case == "other_model":
        value = {"R_two": ("R_diagonal_m2", [0.1, 0.1]), "R_nan": ("R_diagonal_m2", [0.1, None, 1]),
                 "R_negative": ("R_diagonal_m2", [0.1, -0.1, 0.1]),
                 "gate_low": ("gate", {"nis": 0.5}), "gate_nan": ("gate", {"nis": float("nan")}),
                 "other_model": ("model", "Q4_detector_fast.pt")}[case]
        noise[value[0]] = value[1]
        p4_stage.noise_path().write_text(json.dumps(noise))
    elif case == "no_noise":
        p4_stage.noise_path().unlink()
    elif case == "no_checkpoint":
        p4_stage.checkpoint_path(False).unlink()
    elif case == "planted_checkpoint":
        import torch

        torch.save({"format": 2, "x": _Hook()}, p4_stage.checkpoint_path(False))
    elif case == "positions":
        np.save(ball_dataset.dataset_layout(data_root)["B"][1], np.ones((999, 3)))
    elif case == "image":
        ball_dataset.dataset_layout(data_root)["D"][0][17].unlink()
    with pytest.raises(getattr(errors, error), match=match):
        p4_stage.validate_inputs(False)


class _Hook:
    def __reduce__(self):
        return (pytest.fail, ("the planted checkpoint ran",))


def test_occlusion_bound_is_filterpy_fed_exact_positions(known_noise):
    rng = np.random.default_rng(12)
    states, _ = process.simulate(FixedR(), rng, 120, process.INITIAL_MEAN)
    truth = states[:, :3]
    blank = np.zeros(120, bool)
    blank[30:44] = blank[80:83] = True
    kf = KalmanFilter(dim_x=6, dim_z=3)
    # The course main's prior: the first true position at rest, 0.01 m² per axis.
    kf.x = np.concatenate([truth[0], np.zeros(3)])
    kf.P = np.diag([0.01, 0.01, 0.01, 0.0, 0.0, 0.0])
    kf.F, kf.Q = process.system_matrix(), process.process_noise_covariance()
    kf.H, kf.R = np.eye(3, 6), R_TEST
    estimates = []
    for t in range(1, 120):
        kf.predict()
        kf.update(None if blank[t] else truth[t])
        estimates.append(kf.x[:3].copy())
    expected = np.sqrt(np.mean(np.sum((np.array(estimates) - truth[1:]) ** 2, axis=1)))
    assert occlusion_bound(p4.Q4_solution(), truth, blank) == pytest.approx(expected, rel=1e-9)
    # Occlusions cost accuracy: the bound exceeds the same filter without them.
    seen = np.zeros(120, bool)
    assert occlusion_bound(p4.Q4_solution(), truth, blank) > 2 * occlusion_bound(
        p4.Q4_solution(), truth, seen)


def test_train_checks_its_inputs_before_training(data_root, monkeypatch):
    from pset4 import errors

    with pytest.raises(errors.MissingInputError, match="Q4A_positions_train.npy"):
        p4_stage.validate_training_inputs(fast=False)
    paths, positions, _ = ball_dataset.dataset_layout(data_root)["train"]
    positions.parent.mkdir(parents=True)
    np.save(positions, np.ones((len(paths), 3)))
    with pytest.raises(errors.MissingInputError, match="img_000_train.png"):
        p4_stage.validate_training_inputs(fast=False)


def test_a_corrupt_checkpoint_is_retrained_with_a_word(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("pset4.paths.DATA_DIR", tmp_path)
    path = p4_stage.checkpoint_path(True)
    path.write_bytes(b"not a checkpoint")
    assert p4_stage.reusable_detector(path, p4_stage.config_for(True), "0" * 64) is None
    assert "is not a usable detector checkpoint" in capsys.readouterr().out


def test_a_checkpoint_is_reused_only_for_the_data_it_was_trained_on(tmp_path, monkeypatch,
                                                                  capsys):
    """The reuse test keys on the data as well as the configuration: a consistent new data
    set (every image mirrored, its x negated) is trained anew, with a word."""
    from ball.detector import BallImageDataset

    monkeypatch.setattr("pset4.paths.DATA_DIR", tmp_path)
    train, test = _tiny_sets()
    key = p4_stage.training_data_key(train, test)
    images = train.images.permute(0, 2, 3, 1).numpy()
    mirrored = BallImageDataset(images[:, :, ::-1].copy(),
                                train.positions.numpy().astype(float) * [-1, 1, 1])
    assert p4_stage.training_data_key(mirrored, test) != key
    config, path = p4_stage.config_for(True), p4_stage.checkpoint_path(True)
    _fake_checkpoint(path, config)  # a checkpoint without a data key: trained anew
    assert p4_stage.reusable_detector(path, config, key) is None
    _fake_checkpoint(path, config, key)
    assert p4_stage.reusable_detector(path, config, key) is not None
    capsys.readouterr()
    assert p4_stage.reusable_detector(path, config,
                                      p4_stage.training_data_key(mirrored, test)) is None
    assert "trained on other images" in capsys.readouterr().out


def test_normalized_errors_are_r_transpose_r_inverse_r_row_by_row():
    from common.observation_noise import normalized_errors

    rng = np.random.default_rng(8)
    predictions, truth = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    A = rng.normal(size=(3, 3))
    R = A @ A.T + 0.1 * np.eye(3)
    expected = [r @ np.linalg.inv(R) @ r for r in predictions - truth]
    assert np.allclose(normalized_errors(predictions, truth, R), expected, rtol=1e-10)


def test_the_starter_prior_is_the_course_mains():
    """The course's p4 main: state_0 = (the first ground-truth position, zero velocity),
    sigma_0 = np.eye(6) * 0.01 with the velocity block set to 0."""
    first = np.array([0.3, -0.2, 6.1])
    mu_0, sigma_0 = p4.starter_prior(first)
    course_sigma = np.eye(6) * 0.01
    course_sigma[3:, 3:] = 0.0
    np.testing.assert_array_equal(mu_0, np.concatenate([first, np.zeros(3)]))
    np.testing.assert_array_equal(sigma_0, course_sigma)


def test_kf_of_no_steps_and_an_explicit_folder_that_does_not_exist(tmp_path):
    means, covs, obs_means, obs_covs = FixedR().KF(np.zeros((0, 3)), np.r_[0, 0, 5.0, 0, 0, 0],
                                                   np.eye(6) * 0.01, True)
    assert means.shape == (1, 6) and obs_means.shape == (0, 3)
    with pytest.raises(ValueError, match=r"data_dir: expected the folder .* \(missing\)"):
        p4.Q4_solution(tmp_path / "nowhere")
