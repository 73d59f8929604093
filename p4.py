"""Problem 4: a linear Kalman filter whose measurements come from a learned ball detector.

Camera frame (x right, y down, z forward), metres. The state x = (p, v) follows the
problem-2 process model (A, Q of ``common.process``); the *measurement* is the
detector's estimate of the ball centre, z_t = H x_t + v_t with H = [I3 | 0] and
v_t ~ N(0, R), R the diagonal covariance of the detector's residuals on the test
set (``common.ball_detector.residual_covariance``, stored by ``pset4 train`` in
``data/Q4_observation_noise.json``).

Outlier rejection (part d): a detection whose normalised innovation squared
rᵀ S⁻¹ r (r = z - H x̂⁻, S = H P⁻ Hᵀ + R) exceeds a gate is rejected and the step
keeps the prediction; a missing detection (a row of NaN) is a predict-only step too.
Both are done by the shared loop ``common.kalman.run_filter``. The gate is calibrated
by ``pset4 train`` on the detector's errors on the Q4A test images (``calibrate_gate``),
never on the sequences it is used on.

Stages of ``pset4``: ``generate_data`` renders the images (``common.ball_render``),
``train`` trains the detector and writes data/Q4B_predictions.npy and
data/Q4D_predictions.npy, ``make_figures`` filters them and draws the figures.

``--fast`` renders the same, full data (identical bytes, so a later full run never
meets a partial data set) but trains only 2 epochs on 300 images, into its own
checkpoint data/Q4_detector_fast.pt; the predictions and R it writes are those of
that small model. For a notebook: ``train_and_save(TrainConfig(...))`` trains with a
progress bar and returns the per-epoch history; ``show_test_examples()`` draws test
images with the predictions.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict

import matplotlib.pyplot as plt
import numpy as np

from common import process
from common.ball_detector import (
    CHECKPOINT_PATH,
    NOISE_PATH,
    BallImageDataset,
    TrainConfig,
    classical_detect_files,
    evaluate,
    load_checkpoint,
    load_gate,
    load_noise,
    noise_model,
    normalized_errors,
    residual_covariance,
    save_checkpoint,
    save_noise,
    train_detector,
)
from common.ball_render import (
    blank_mask_path,
    dataset_layout,
    generate_datasets,
    read_png,
)
from common.camera import project
from common.checks import check_shape
from common.device import choose_device
from common.io import save_npy
from common.kalman import gate_threshold, run_filter
from common.paths import DATA_DIR
from common.plotting import new_3d_axes, save_figure, set_equal_3d

#: The gate: a detection is rejected when its NIS exceeds GATE_MARGIN times the largest
#: normalised error rᵀ R⁻¹ r of the detector on the 100 test images of Q4A (held out
#: from its training, like R, and from the sequences it filters), and at least
#: chi2.ppf(GATE_PROBABILITY, 3) = 30.7, the level that Gaussian errors would exceed
#: once in 10⁶ frames. The detector's errors are heavier-tailed than Gaussian (occluding
#: stripes): the largest of the 100 is several times the 11.3 that Gaussian errors
#: would reach, and the 1,000 frames of a sequence reach further into that tail (about
#: twice as far here). A blank frame's detection (the CNN sees no ball: tiny area, so
#: z ~ 70 m) has an NIS of 10⁵ or more. A gate an order of magnitude above the largest
#: calibration error leaves a wide gap on both sides.
GATE_PROBABILITY = 0.999999
GATE_MARGIN = 10.0
#: Used, with a warning, only when no trained detector has stored its R yet: the
#: residual variances of the accuracy goal (0.05 m in x, y; 0.10 m in z), m².
DEFAULT_R = np.diag([0.05**2, 0.05**2, 0.10**2])
#: Where the detector's predictions of the trajectories are written (CONVENTIONS.md).
PREDICTION_PATHS = {"B": DATA_DIR / "Q4B_predictions.npy", "D": DATA_DIR / "Q4D_predictions.npy"}
#: The small training configuration of ``--fast`` (CI, the notebooks' tests). Its
#: checkpoint has its own file, so that a fast run never replaces the full detector.
FAST_CONFIG = TrainConfig(epochs=2, train_limit=300)
FAST_CHECKPOINT_PATH = CHECKPOINT_PATH.with_name("Q4_detector_fast.pt")


def checkpoint_path(fast: bool = False):
    """The checkpoint to use: the fast one with ``fast``, else the full one; either falls
    back to the other when it does not exist (the one ``pset4 train`` last wrote)."""
    first, second = ((FAST_CHECKPOINT_PATH, CHECKPOINT_PATH) if fast
                     else (CHECKPOINT_PATH, FAST_CHECKPOINT_PATH))
    return first if first.exists() or not second.exists() else second


def observation_noise_from_detector() -> np.ndarray:
    """R (3, 3) m² stored by ``pset4 train``; ``DEFAULT_R`` with a warning when absent."""
    R = load_noise(NOISE_PATH)
    if R is None:
        diagonal = ", ".join(f"{v:.4g}" for v in np.diag(DEFAULT_R))
        warnings.warn(f"{NOISE_PATH} not found (run `pset4 train`); using the default R = "
                      f"diag({diagonal}) m²", stacklevel=2)
        return DEFAULT_R.copy()
    return R


def calibrate_gate(predictions, truth, R) -> dict:
    """The NIS gate from detections (N, 3) of known positions ``truth`` (N, 3) m and R.

    Returns ``{"nis": threshold, "max_normalized_error": ..., "images": N, "margin":
    GATE_MARGIN, "chi2_floor": ..., "gaussian_largest": ...}`` (see ``GATE_MARGIN``).
    """
    largest = float(normalized_errors(predictions, truth, R).max())
    floor = gate_threshold(3, GATE_PROBABILITY)
    return {"nis": max(floor, GATE_MARGIN * largest), "max_normalized_error": largest,
            "images": len(truth), "margin": GATE_MARGIN, "chi2_floor": floor,
            # About where the largest of N Gaussian errors would lie, for comparison.
            "gaussian_largest": gate_threshold(3, 1 - 1 / len(truth))}


def gate_from_detector() -> float:
    """The NIS gate stored by ``pset4 train``; the chi-square floor with a warning when absent."""
    gate = load_gate(NOISE_PATH)
    if gate is None:
        floor = gate_threshold(3, GATE_PROBABILITY)
        warnings.warn(f"no calibrated gate in {NOISE_PATH} (run `pset4 train`); using "
                      f"chi2.ppf({GATE_PROBABILITY}, 3) = {floor:.1f}", stacklevel=2)
        return floor
    return float(gate["nis"])


class Q4_solution:
    """The ball tracker: linear Kalman filter on 3D detections (model functions batch over x)."""

    #: A (6, 6) = [[I3, dt I3], [0, 0.8 I3]], dt = 0.1 s.
    system_matrix = staticmethod(process.system_matrix)
    #: Q (6, 6) = blockdiag(0 I3, 0.05 I3) (m²/s²; the noise enters the velocity).
    process_noise_covariance = staticmethod(process.process_noise_covariance)

    @staticmethod
    def observation_noise_covariance() -> np.ndarray:
        """R (3, 3) m²: the detector's test-set residual covariance (``pset4 train``)."""
        return observation_noise_from_detector()

    @staticmethod
    def observation(x) -> np.ndarray:
        """h(x) = H x = the position (..., 3) m of states x (..., 6)."""
        return check_shape("x", x, (6,), allow_batch=True)[..., :3]

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H (..., 3, 6) = [I3 | 0] for states x (..., 6)."""
        x = check_shape("x", x, (6,), allow_batch=True)
        return np.broadcast_to(np.eye(3, 6), x.shape[:-1] + (3, 6))

    @staticmethod
    def outlier_gate() -> float:
        """The NIS above which a detection is rejected (``pset4 train`` calibrates it)."""
        return gate_from_detector()

    def filter(self, observations, mu_0, sigma_0, remove_outliers: bool):
        """The ``common.kalman.FilterResult`` of observations (N, 3) of t = 1..N (see ``KF``)."""
        gate = self.outlier_gate() if remove_outliers else None
        return run_filter(self, observations, mu_0, sigma_0, nis_gate=gate)

    def KF(self, observations, mu_0, sigma_0, remove_outliers):
        """Kalman filter over detections (N, 3) m of t = 1..N from x_0 ~ N(mu_0 (6,), sigma_0).

        With ``remove_outliers`` a detection failing the NIS gate is not used. A row of
        NaN is a missing detection (predict only). Returns ``(state_means (N+1, 6),
        state_covs (N+1, 6, 6), predicted_obs_means (N, 3), predicted_obs_covs (N, 3,
        3))``, the state arrays starting with mu_0 / sigma_0 (t = 0).
        """
        mu_0 = check_shape("mu_0", mu_0, (6,))
        sigma_0 = check_shape("sigma_0", sigma_0, (6, 6))
        result = self.filter(observations, mu_0, sigma_0, remove_outliers)
        means, covs = with_initial_state(result, mu_0, sigma_0)
        return means, covs, result.predicted_obs_means, result.predicted_obs_covs


def with_initial_state(result, mu_0, sigma_0):
    """Posterior means (N+1, 6) and covariances (N+1, 6, 6) of a FilterResult, t = 0 first."""
    return (np.concatenate([np.asarray(mu_0)[None], result.means]),
            np.concatenate([np.asarray(sigma_0)[None], result.covs]))


# ----------------------------------------------------------------------------- stage: data


def generate_data(force: bool = False, fast: bool = False) -> None:
    """Render data/Q4A_data, Q4B_data, Q4D_data (~2100 PNGs; kept when present).

    ``fast`` renders the same files: the layout of CONVENTIONS.md is fixed and the
    data are byte-identical either way, so a later full run never sees a smaller set.
    """
    del fast
    generate_datasets(force=force)


# ----------------------------------------------------------------------------- stage: train


def _checkpoint_matches(path, config: TrainConfig) -> bool:
    if not path.exists():
        return False
    _, info = load_checkpoint(path)
    return info.get("config") == asdict(config)


def train_and_save(config: TrainConfig, progress: bool = True, path=CHECKPOINT_PATH) -> dict:
    """Train the detector with ``config`` on Q4A_data and save the checkpoint at ``path``.

    Returns the history (per-epoch ``train_mse``, ``test_mse`` in m², ``seconds``)
    with ``device`` added. For the notebook: shows a tqdm bar.
    """
    train_set = BallImageDataset.from_folder("train", progress=progress)
    test_set = BallImageDataset.from_folder("test", progress=progress)
    device = choose_device()
    print(f"  training the ball detector on {device} ({config.epochs} epochs, "
          f"{config.train_limit or len(train_set)} images)", flush=True)
    model, history = train_detector(train_set, test_set, config, device=device, progress=progress)
    history["device"] = str(device)
    save_checkpoint(path, model, config, history)
    return history


def _pixel_rmse(predictions, truth) -> np.ndarray:
    """RMS (u, v) pixel error (2,) of predicted positions (N, 3) m, missed ones (NaN) left out."""
    errors = project(np.asarray(predictions, dtype=float)) - project(truth)
    return np.sqrt(np.nanmean(errors**2, axis=0))


def train(force: bool = False, fast: bool = False) -> dict:
    """``pset4 train``: train (or reuse) the detector, estimate R, write the predictions.

    A checkpoint trained with the same configuration is reused unless ``force``.
    Writes data/Q4_observation_noise.json (R and the outlier gate, both from the test
    residuals: ``residual_covariance``, ``calibrate_gate``) and the (1000, 3) float32
    predictions of Q4B_data and Q4D_data (derived files, rewritten each time).
    Returns the metrics of part a (MSE in m², averaged over x, y, z).
    """
    config = FAST_CONFIG if fast else TrainConfig()
    path = FAST_CHECKPOINT_PATH if fast else CHECKPOINT_PATH
    reused = not force and _checkpoint_matches(path, config)
    start = time.perf_counter()
    if reused:
        print(f"  {path} was trained with this configuration; reusing it "
              "(pass --force to retrain)", flush=True)
    else:
        train_and_save(config, path=path)
    train_seconds = time.perf_counter() - start
    model, info = load_checkpoint(path)
    train_set = BallImageDataset.from_folder("train")
    test_set = BallImageDataset.from_folder("test")
    train_pred, train_mse = evaluate(model, *train_set.tensors())
    test_pred, test_mse = evaluate(model, *test_set.tensors())
    test_truth = test_set.positions.numpy().astype(float)
    R = residual_covariance(test_pred, test_truth)
    gate = calibrate_gate(test_pred, test_truth, R)
    save_noise(R, note="diagonal mean squared residual of the detector on the 100 test images",
               model=path.name, gate=gate)
    test_paths = dataset_layout()["test"][0]
    baseline = classical_detect_files(test_paths)
    baseline_error = baseline - test_truth
    for name, prediction_path in PREDICTION_PATHS.items():
        images = BallImageDataset.from_folder(name).images
        save_npy(prediction_path, evaluate(model, images).astype(np.float32), force=True)
        print(f"  wrote {prediction_path}", flush=True)
    test_error = test_pred - test_truth
    history = info["history"]
    save_checkpoint(path, model, TrainConfig(**info["config"]), history,
                    extra={"baseline_test_mse": float(np.nanmean(baseline_error**2)),
                           "test_mse": test_mse, "train_mse": train_mse})
    return {
        "train_mse": train_mse,
        "test_mse": test_mse,
        "train_mse_per_epoch": history["train_mse"],
        "test_mse_per_epoch": history["test_mse"],
        "detector_test_rmse_xyz": np.sqrt(np.mean(test_error**2, axis=0)),
        "detector_test_bias_xyz": np.mean(test_error, axis=0),
        "baseline_test_mse": float(np.nanmean(baseline_error**2)),
        "baseline_test_rmse_xyz": np.sqrt(np.nanmean(baseline_error**2, axis=0)),
        "baseline_test_missed": int(np.isnan(baseline).any(axis=1).sum()),
        # Where each finds the ball in the image: RMS pixel error of the projection (u, v).
        "detector_test_pixel_rmse_uv": _pixel_rmse(test_pred, test_truth),
        "baseline_test_pixel_rmse_uv": _pixel_rmse(baseline, test_truth),
        "R_diagonal_m2": np.diag(R),
        "gate_calibration": gate,
        "epochs": len(history["epoch"]),
        "train_images": min(len(train_set), info["config"].get("train_limit") or len(train_set)),
        "training_seconds": history["seconds"][-1] if history["seconds"] else 0.0,
        "train_step_seconds": train_seconds,
        "training_device": history.get("device", "?"),
        "reused_checkpoint": reused,
        "fast": fast,
    }


# ----------------------------------------------------------------------------- evaluation


def missing_inputs(fast: bool = False) -> list[str]:
    """(path, command that makes it) of each input of ``make_figures`` that is missing."""
    train = f"pset4 train{' --fast' if fast else ''}"
    needed = [(dataset_layout()[name][1], "pset4 data") for name in ("B", "D")]
    # The checkpoint that `train` writes, unless the other one is there to fall back on.
    detector = checkpoint_path(fast)
    if not detector.exists():
        detector = FAST_CHECKPOINT_PATH if fast else CHECKPOINT_PATH
    needed += [(blank_mask_path(), "pset4 data"), (detector, train)]
    needed += [(path, train) for path in PREDICTION_PATHS.values()]
    return [(path, command) for path, command in needed if not path.exists()]


def load_trajectory_inputs(name: str):
    """(truth (1000, 3) m, detections (1000, 3) m) of data set "B" or "D"; row 0 is t = 0."""
    _, positions_path, _ = dataset_layout()[name]
    for path in (positions_path, PREDICTION_PATHS[name]):
        if not path.exists():
            command = "pset4 data" if path == positions_path else "pset4 train"
            raise FileNotFoundError(f"{path} is missing; run `{command}`")
    return np.load(positions_path), np.load(PREDICTION_PATHS[name]).astype(float)


def rmse(errors: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-axis RMSE (3,) and 3D RMSE sqrt(mean |e|²) of errors (N, 3) (NaN rows skipped)."""
    e = errors[np.isfinite(errors).all(axis=1)]
    return np.sqrt(np.mean(e**2, axis=0)), float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def autocorrelation(errors: np.ndarray, lags=(1, 2, 5, 10)) -> dict:
    """Per-axis sample autocorrelation {lag: (3,)} of errors (N, 3) of a time series."""
    e = errors - errors.mean(axis=0)
    variance = np.mean(e**2, axis=0)
    return {int(k): np.mean(e[k:] * e[:-k], axis=0) / variance for k in lags}


def track(name: str, remove_outliers: bool) -> dict:
    """Filter data set ``name``'s detections from t = 1 on; return arrays for figures/metrics.

    Keys: truth (1000, 3), detections (1000, 3), means (1000, 6), covs (1000, 6, 6)
    (row 0 = mu_0, sigma_0), accepted (999,), nis (999,).
    """
    truth, detections = load_trajectory_inputs(name)
    solution = Q4_solution()
    mu_0, sigma_0 = process.INITIAL_MEAN, process.INITIAL_COV
    result = solution.filter(detections[1:], mu_0, sigma_0, remove_outliers)
    means, covs = with_initial_state(result, mu_0, sigma_0)
    return {"truth": truth, "detections": detections, "means": means, "covs": covs,
            "accepted": result.accepted, "nis": result.nis}


def tracking_metrics(B: dict, D_plain: dict, D_gated: dict, blank: np.ndarray) -> dict:
    """Numbers of parts b–d (metres; frames t = 1..999 unless said otherwise)."""
    out = {}
    for key, run in (("B", B), ("D_no_rejection", D_plain), ("D_with_rejection", D_gated)):
        axes, total = rmse(run["means"][1:, :3] - run["truth"][1:])
        out[f"{key}_filtered_rmse_xyz"], out[f"{key}_filtered_rmse"] = axes, total
    axes, total = rmse(B["detections"][1:] - B["truth"][1:])
    out["B_detection_rmse_xyz"], out["B_detection_rmse"] = axes, total
    visible = ~blank[1:]
    axes, total = rmse(D_plain["detections"][1:][visible] - D_plain["truth"][1:][visible])
    out["D_detection_rmse_visible_xyz"], out["D_detection_rmse_visible"] = axes, total
    axes, total = rmse(D_plain["detections"][1:] - D_plain["truth"][1:])
    out["D_detection_rmse_all_xyz"], out["D_detection_rmse_all"] = axes, total
    out["B_filtered_to_detection_ratio"] = out["B_filtered_rmse"] / out["B_detection_rmse"]
    out["D_with_rejection_to_B_ratio"] = out["D_with_rejection_filtered_rmse"] / out[
        "B_filtered_rmse"]
    # Consistency: the filter's own predicted standard deviation against its error.
    std = np.sqrt(np.diagonal(B["covs"][1:, :3, :3], axis1=1, axis2=2))
    out["B_predicted_std_xyz"] = np.sqrt(np.mean(std**2, axis=0))
    out["B_actual_to_predicted_std_ratio_xyz"] = (out["B_filtered_rmse_xyz"]
                                                  / out["B_predicted_std_xyz"])
    out["B_mean_nis"] = float(np.nanmean(B["nis"]))
    gate = Q4_solution.outlier_gate()
    out["B_frames_failing_gate"] = int(np.sum(B["nis"] > gate))
    out["B_max_nis"] = float(np.nanmax(B["nis"]))
    out["B_detection_error_autocorrelation"] = {
        f"lag_{k}": v for k, v in autocorrelation(B["detections"][1:] - B["truth"][1:]).items()}
    rejected, is_blank = ~D_gated["accepted"], blank[1:]
    hits = int(np.sum(rejected & is_blank))
    out["rejection_precision"] = hits / max(int(rejected.sum()), 1)
    out["rejection_recall"] = hits / max(int(is_blank.sum()), 1)
    out["rejected_frames"] = int(rejected.sum())
    out["blank_frames"] = int(is_blank.sum())
    out["gate_threshold_nis"] = gate
    out["gate_chi2_floor"] = gate_threshold(3, GATE_PROBABILITY)
    out["D_max_visible_nis"] = float(np.nanmax(D_gated["nis"][~is_blank]))
    out["D_min_blank_nis"] = float(np.nanmin(D_gated["nis"][is_blank])) if is_blank.any() else None
    out["R_diagonal_m2"] = np.diag(Q4_solution.observation_noise_covariance())
    return out


# ----------------------------------------------------------------------------- figures


def plot_learning_curve(ax, history: dict, baseline_mse: float | None = None):
    """Per-epoch train and test MSE (m²) on ``ax`` (log scale); return the lines."""
    epochs = history["epoch"]
    lines = [ax.plot(epochs, history["train_mse"], "o-", ms=3, label="train (mini-batch mean)")[0],
             ax.plot(epochs, history["test_mse"], "s-", ms=3, label="test (100 images)")[0]]
    if baseline_mse is not None:
        lines.append(ax.axhline(baseline_mse, color="gray", ls="--",
                                label=f"classical baseline, test ({baseline_mse:.2g})"))
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (m², mean over x, y, z)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small")
    return lines


def plot_test_examples(axes, images, truth, predictions, half: int = 60):
    """Crops of test images (N, 480, 640, 3) around the ball with the true (N, 3) and
    predicted (N, 3) centres projected through K; one ax per image; return the axes."""
    for ax, image, p_true, p_pred in zip(axes, images, truth, predictions):
        u, v = project(p_true)
        u0 = int(np.clip(u - half, 0, image.shape[1] - 2 * half))
        v0 = int(np.clip(v - half, 0, image.shape[0] - 2 * half))
        ax.imshow(image[v0:v0 + 2 * half, u0:u0 + 2 * half],
                  extent=(u0 - 0.5, u0 + 2 * half - 0.5, v0 + 2 * half - 0.5, v0 - 0.5))
        pu, pv = project(p_pred)
        ax.plot(u, v, "+", color="lime", ms=14, mew=2, label="true centre")
        ax.plot(pu, pv, "x", color="blue", ms=10, mew=2, label="CNN")
        e = (p_pred - p_true) * 100
        ax.set_title(f"z = {p_true[2]:.2f} m; error (cm)\n"
                     f"x {e[0]:+.1f}, y {e[1]:+.1f}, z {e[2]:+.1f}", fontsize=9)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
    axes[0].legend(loc="lower left", fontsize="x-small")
    return axes


def show_test_examples(count: int = 6, start: int = 0, fast: bool = False):
    """A figure of ``count`` test images with the detector's predictions (for the notebook)."""
    model, _ = load_checkpoint(checkpoint_path(fast))
    test_set = BallImageDataset.from_folder("test", progress=False)
    index = np.arange(start, start + count)
    predictions = evaluate(model, test_set.images[index])
    paths = dataset_layout()["test"][0]
    images = np.stack([read_png(paths[i]) for i in index])
    columns = min(count, 3)
    rows = -(-count // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 4.1 * rows), squeeze=False)
    plot_test_examples(axes.ravel()[:count], images, test_set.positions.numpy()[index],
                       predictions)
    fig.suptitle("Test images (crops) with the true centre and the CNN's estimate")
    fig.tight_layout()
    return fig


def _plot_tracks(fig, run: dict, title: str, rejected: np.ndarray | None = None,
                 blank: np.ndarray | None = None, zoom: bool = False):
    """3D view and x–z, y–z views of truth, detections and the filtered estimate.

    ``zoom``: limit the views to the true trajectory and the estimate (with equal metres
    in 3D) and say how many detections lie outside; otherwise the axes span everything.
    """
    truth, det, est = run["truth"], run["detections"], run["means"][:, :3]
    lo = np.minimum(truth.min(axis=0), est.min(axis=0)) - 0.3
    hi = np.maximum(truth.max(axis=0), est.max(axis=0)) + 0.3
    outside = ~np.all((det >= lo) & (det <= hi), axis=1)
    ax3 = new_3d_axes(fig, 131)
    ax3.plot(*truth.T, color="black", lw=1.0, label="ground truth")
    shown = det[1:][~outside[1:]] if zoom else det[1:]
    ax3.scatter(*shown.T, s=2, color="tab:orange", alpha=0.4, label="detections")
    ax3.plot(*est.T, color="tab:blue", lw=1.0, label="Kalman filter")
    if zoom:
        set_equal_3d(ax3, truth, est)
    ax3.set_title(title, fontsize=10)
    ax3.legend(fontsize="x-small", loc="upper left")
    for position, (k, name) in zip((132, 133), ((0, "x"), (1, "y"))):
        ax = fig.add_subplot(position)
        ax.plot(truth[:, 2], truth[:, k], color="black", lw=1.0, label="ground truth")
        ax.scatter(det[1:, 2], det[1:, k], s=3, color="tab:orange", alpha=0.5, label="detections")
        if blank is not None and rejected is None:
            b = np.flatnonzero(blank[1:]) + 1
            ax.scatter(det[b, 2], det[b, k], s=12, marker="s", facecolor="none",
                       edgecolor="tab:red", lw=0.6, label="blank frames' detections")
        if rejected is not None:
            r = np.flatnonzero(rejected) + 1
            ax.scatter(det[r, 2], det[r, k], s=18, marker="x", color="tab:red", lw=0.8,
                       label=f"rejected ({len(r)})")
        ax.plot(est[:, 2], est[:, k], color="tab:blue", lw=1.0, label="Kalman filter")
        if zoom:
            ax.set_xlim(lo[2], hi[2])
            ax.set_ylim(lo[k], hi[k])
            far = np.flatnonzero(outside[1:]) + 1
            if len(far):
                note = f"{len(far)} detections outside the axes (e.g. z = {det[far[0], 2]:.0f} m)"
                if rejected is not None:
                    note += f", {int(rejected[far - 1].sum())} of them rejected"
                ax.text(0.02, 0.02, note, transform=ax.transAxes, fontsize="x-small",
                        color="tab:red")
        ax.set_xlabel("z (m, forward)")
        ax.set_ylabel(f"{name} (m, {'right' if k == 0 else 'down'})")
        if k == 1:
            ax.invert_yaxis()
        ax.set_title(f"{name}–z view", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", loc="best")
    return fig


def plot_trajectory_b(run: dict, metrics: dict):
    """Figure 4b: 3D trajectory and per-axis time series of truth, detections, estimate."""
    fig = plt.figure(figsize=(15, 5.5))
    ax3 = new_3d_axes(fig, 121)
    truth, det, est = run["truth"], run["detections"], run["means"][:, :3]
    ax3.plot(*truth.T, color="black", lw=1.0, label="ground truth")
    ax3.scatter(*det[1:].T, s=2, color="tab:orange", alpha=0.4, label="detections (CNN)")
    ax3.plot(*est.T, color="tab:blue", lw=1.0, label="Kalman filter")
    set_equal_3d(ax3, truth, est)
    ax3.legend(fontsize="small", loc="upper left")
    ax3.set_title(f"Q4B: RMSE detections {metrics['B_detection_rmse']:.3f} m, "
                  f"filtered {metrics['B_filtered_rmse']:.3f} m (3D)", fontsize=10)
    times = np.arange(len(truth)) * process.DT
    std = np.sqrt(np.diagonal(run["covs"][:, :3, :3], axis1=1, axis2=2))
    for k, name in enumerate("xyz"):
        ax = fig.add_subplot(3, 2, 2 * k + 2)
        ax.plot(times[1:], det[1:, k], ".", ms=1.5, color="tab:orange", label="detections")
        ax.plot(times, truth[:, k], color="black", lw=0.9, label="ground truth")
        ax.plot(times, est[:, k], color="tab:blue", lw=0.8, label="Kalman filter")
        ax.fill_between(times, est[:, k] - 2 * std[:, k], est[:, k] + 2 * std[:, k],
                        color="tab:blue", alpha=0.25, label="±2σ")
        ax.set_ylabel(f"{name} (m)")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize="x-small", ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def make_figures(fast: bool = False) -> dict:
    """``pset4 figures``: filter Q4B and Q4D, draw 4a–4d, return the numbers of parts b–d."""
    expected = checkpoint_path(fast).name
    if noise_model() != expected:
        # The predictions and R are derived files that the last `pset4 train` rewrote.
        raise FileNotFoundError(f"the detections in data/ are not those of {expected}: run "
                                f"`pset4 train{' --fast' if fast else ''}` first")
    _, info = load_checkpoint(checkpoint_path(fast))
    blank = np.load(blank_mask_path())
    B = track("B", remove_outliers=False)
    D_plain = track("D", remove_outliers=False)
    D_gated = track("D", remove_outliers=True)
    metrics = tracking_metrics(B, D_plain, D_gated, blank)

    baseline = info.get("baseline_test_mse")
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    plot_learning_curve(ax, info["history"], baseline)
    ax.set_title("Q4A: ball detector learning curve")
    save_figure(fig, "4a_learning_curve")
    save_figure(show_test_examples(6, fast=fast), "4a_test_examples")
    save_figure(plot_trajectory_b(B, metrics), "4b_trajectory")

    fig = plt.figure(figsize=(16, 5))
    _plot_tracks(fig, D_plain, "Q4D without outlier rejection: RMSE "
                 f"{metrics['D_no_rejection_filtered_rmse']:.1f} m", blank=blank)
    fig.tight_layout()
    save_figure(fig, "4c_no_rejection")
    fig = plt.figure(figsize=(16, 5))
    _plot_tracks(fig, D_gated, f"Q4D with NIS gate {metrics['gate_threshold_nis']:.0f}: RMSE "
                 f"{metrics['D_with_rejection_filtered_rmse']:.3f} m",
                 rejected=~D_gated["accepted"], zoom=True)
    fig.tight_layout()
    save_figure(fig, "4d_with_rejection")
    return metrics


if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    from common.io import update_metrics
    from common.notebook import print_metrics

    generate_data()
    update_metrics("p4", train())
    print_metrics(update_metrics("p4", make_figures())["p4"])
