"""Problem 4: a linear Kalman filter whose measurements come from a learned ball detector.

Positions are in the frame of the course's ball labels (x right, y *up*, z forward,
metres; see ``ball.detector``: the detector fits the label-to-pixel mapping
from its training labels, so the sign of y is read from the data). The state
x = (p, v) follows the problem-2 process model (A, Q of ``common.process``); the
*measurement* is the detector's estimate of the ball centre, z_t = H x_t + v_t with
H = [I3 | 0] and v_t ~ N(0, R), R the diagonal covariance of the detector's residuals
on the test images whose ball is wholly in view (``residual_covariance``, stored by
``pset4 train`` in ``data/Q4_observation_noise.json``).

Outlier rejection (part d): a frame whose detector says "no ball visible" (the
visibility head, stored beside the detections in ``data/Q4*_visible.npy``) becomes a
missing measurement (a row of NaN: the filter only predicts); a detection whose
normalised innovation squared rᵀ S⁻¹ r (r = z - H x̂⁻, S = H P⁻ Hᵀ + R) exceeds a
gate is rejected too. Without a visibility file (e.g. the course's own predictions
file) the gate alone works. Without rejection (part c) the raw detections are used.
Both are done by the shared loop ``common.kalman.run_filter``. The gate is calibrated
by ``pset4 train`` on the detector's errors on the Q4A test images
(``calibrate_gate``), never on the sequences it is used on.

Stages of ``pset4``: ``generate_data`` renders the images (``ball.render``),
``train`` trains the detector and writes data/Q4B_predictions.npy and
data/Q4D_predictions.npy ((1000, 3) float32, the course's format: the detector's
output on every frame) with data/Q4B_visible.npy and data/Q4D_visible.npy ((1000,)
float32 probability that a ball is visible), ``make_figures`` filters them and draws
the figures; ``validate_inputs`` checks every input of ``make_figures`` first.

``--fast`` renders the same data but trains only 2 epochs on 300 images, into its own
checkpoint data/Q4_detector_fast.pt (``checkpoint_path`` is the one place that says
where a configuration's checkpoint lives). For a notebook:
``train_and_save(config_for(fast), path=checkpoint_path(fast))`` trains with a
progress bar and returns the per-epoch history; ``show_test_examples()`` draws test
images with the predictions.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from common import process
from common.checks import as_real_array, check_shape
from common.consistency import normalized_squared
from common.kalman import gate_threshold, run_filter
from common.metrics import posterior_std, rms_norm, rmse

if TYPE_CHECKING:
    from ball.detector import BallImageDataset, DetectorConfig

#: The gate: a detection is rejected when its NIS exceeds GATE_MARGIN times the largest
#: normalised error rᵀ R⁻¹ r of the detector on the Q4A test images whose ball is in view
#: (held out from its training, like R, and from the sequences it filters), and at least
#: chi2.ppf(GATE_PROBABILITY, 3) = 30.7, the level that Gaussian errors would exceed
#: once in 10⁶ frames. The detector's errors are heavier-tailed than Gaussian, and the
#: 1,000 frames of a sequence reach further into that tail than the test images; a
#: wrong detection is metres away (an NIS of 10⁴ or more). A gate an order of magnitude
#: above the largest calibration error leaves a wide gap on both sides.
GATE_PROBABILITY = 0.999999
GATE_MARGIN = 10.0
#: Used, with a warning, only when no trained detector has stored its R yet: the
#: residual variances of the accuracy goal (0.05 m in x, y; 0.10 m in z), m².
DEFAULT_R = np.diag([0.05**2, 0.05**2, 0.10**2])
#: The files ``pset4 train`` writes, in the data folder (``pset4.paths.DATA_DIR``, read
#: when they are used, so that a test or ``PSET4_ROOT`` can point it elsewhere).
CHECKPOINT_FILES = {False: "Q4_detector.pt", True: "Q4_detector_fast.pt"}
NOISE_FILE = "Q4_observation_noise.json"
#: The trajectories; the detector's (1000, 3) float32 outputs on every frame are
#: ``Q4{name}_predictions.npy``, its (1000,) float32 probability that a ball is visible
#: ``Q4{name}_visible.npy`` (optional).
TRAJECTORIES = ("B", "D")
#: The training configuration (``DetectorConfig`` fields other than its defaults) by
#: ``fast``: the full ``pset4 train``, and ``--fast`` (CI, the notebooks' tests).
TRAINING = {False: {}, True: {"epochs": 2, "train_limit": 300}}
#: Frames in each trajectory (row 0 is t = 0).
TRAJECTORY_FRAMES = 1000


def checkpoint_path(fast: bool = False) -> Path:
    """Where the checkpoint of the fast (``fast``) or the full configuration lives.

    The one place that decides it: ``train`` writes there, ``missing_inputs`` and
    ``make_figures`` read there, the notebook saves there. No fallback to the other
    configuration's file, so a fast run never writes over the full detector and a
    full run never trains into (or twice beside) the fast one.
    """
    return data_dir() / CHECKPOINT_FILES[bool(fast)]


def data_dir() -> Path:
    """The data folder, ``pset4.paths.DATA_DIR`` (read at each call)."""
    from pset4 import paths

    return Path(paths.DATA_DIR)


def noise_path() -> Path:
    """Where ``pset4 train`` stores R and the gate (``ball.noise.save_noise``)."""
    return data_dir() / NOISE_FILE


def prediction_path(name: str) -> Path:
    """The detector's (1000, 3) float32 positions of trajectory ``name`` ("B" or "D")."""
    return data_dir() / f"Q4{name}_predictions.npy"


def visibility_path(name: str) -> Path:
    """The detector's (1000,) float32 probability that a ball is visible, of ``name``."""
    return data_dir() / f"Q4{name}_visible.npy"


def config_for(fast: bool = False) -> DetectorConfig:
    """The training configuration of ``--fast`` or of the full run."""
    from ball.detector import DetectorConfig

    return DetectorConfig(**TRAINING[bool(fast)])


def _noise(command: str = "pset4 train --force") -> dict | None:
    """The checked noise file (``common.noise_file``: every field; parsed once per content),
    or None when (and only when) there is none.

    A file that cannot be used is a ``BadInputError`` naming ``command``, the one that
    rewrites it. In the autograder's archive (the problems and ``common/``, no ``ball/``
    or ``pset4/``) the file is data/Q4_observation_noise.json beside this module, and a
    bad one is a ``common.noise_file.NoiseFileError`` (a ``ValueError``).
    """
    from common.noise_file import NoiseFileError, read_noise_file

    try:
        path = noise_path()
    except ModuleNotFoundError as error:  # no pset4: the autograder's archive
        if error.name != "pset4":
            raise
        return read_noise_file(Path(__file__).resolve().parent / "data" / NOISE_FILE)
    try:
        return read_noise_file(path)
    except NoiseFileError as error:
        from pset4.errors import BadInputError

        raise BadInputError(error.message, path=path, command=command) from None


def observation_noise_from_detector() -> np.ndarray:
    """R (3, 3) m² stored by ``pset4 train``; ``DEFAULT_R`` with a warning when absent."""
    noise = _noise()
    if noise is None:
        diagonal = ", ".join(f"{v:.4g}" for v in np.diag(DEFAULT_R))
        warnings.warn(f"{NOISE_FILE} not found (run `pset4 train`); using the default R = "
                      f"diag({diagonal}) m²", stacklevel=2)
        return DEFAULT_R.copy()
    return noise["R"]


def calibrate_gate(predictions, truth, R) -> dict:
    """The NIS gate from detections (N, 3) of known positions ``truth`` (N, 3) m and R.

    Returns ``{"nis": threshold, "max_normalized_error": ..., "images": N, "margin":
    GATE_MARGIN, "chi2_floor": ..., "gaussian_largest": ...}`` (see ``GATE_MARGIN``).
    """
    from ball.noise import normalized_errors

    largest = float(normalized_errors(predictions, truth, R).max())
    floor = gate_threshold(3, GATE_PROBABILITY)
    return {"nis": max(floor, GATE_MARGIN * largest), "max_normalized_error": largest,
            "images": len(truth), "margin": GATE_MARGIN, "chi2_floor": floor,
            # About where the largest of N Gaussian errors would lie, for comparison.
            "gaussian_largest": gate_threshold(3, 1 - 1 / len(truth))}


def gate_from_detector() -> float:
    """The NIS gate stored by ``pset4 train``; the chi-square floor with a warning when absent."""
    noise = _noise()
    if noise is None or noise["gate"] is None:
        floor = gate_threshold(3, GATE_PROBABILITY)
        warnings.warn(f"no calibrated gate in {NOISE_FILE} (run `pset4 train`); using "
                      f"chi2.ppf({GATE_PROBABILITY}, 3) = {floor:.1f}", stacklevel=2)
        return floor
    return noise["gate"]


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
        if not (isinstance(remove_outliers, (bool, np.bool_)) or (
                isinstance(remove_outliers, (int, np.integer)) and remove_outliers in (0, 1))):
            raise ValueError(f"remove_outliers: expected True or False, got "
                             f"{type(remove_outliers).__name__} {remove_outliers!r}")
        gate = self.outlier_gate() if remove_outliers else None
        return run_filter(self, observations, mu_0, sigma_0, nis_gate=gate,
                          prior_names=("mu_0", "sigma_0"))

    def KF(self, observations, mu_0, sigma_0, remove_outliers):
        """Kalman filter over detections (N, 3) m of t = 1..N from x_0 ~ N(mu_0 (6,), sigma_0).

        With ``remove_outliers`` a detection failing the NIS gate is not used. A row of
        NaN is a missing detection (predict only). Returns ``(state_means (N+1, 6),
        state_covs (N+1, 6, 6), predicted_obs_means (N, 3), predicted_obs_covs (N, 3,
        3))``, the state arrays starting with mu_0 / sigma_0 (t = 0). One trajectory
        only: a batch (B, N, 3) is refused with a ``ValueError`` before filtering.
        """
        observations = as_real_array("observations", observations)
        if observations.ndim != 2 or observations.shape[1] != 3:
            raise ValueError(f"observations: expected shape (N, 3) (one trajectory), got "
                             f"{observations.shape}")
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

    ``fast`` renders the same files: the course's layout (``ball.render.dataset_layout``)
    is fixed and the data are byte-identical either way, so a later full run never sees a
    smaller set.
    """
    from ball.render import generate_datasets

    del fast
    generate_datasets(force=force, data_dir=data_dir())


# ----------------------------------------------------------------------------- stage: train


def train_outputs(fast: bool = False) -> list[Path]:
    """Every file ``train`` writes: the checkpoint, the noise file, detections, visibility."""
    return [checkpoint_path(fast), noise_path(), *map(prediction_path, TRAJECTORIES),
            *map(visibility_path, TRAJECTORIES)]


def check_writable(paths) -> None:
    """Raise ``UnwritableError`` unless each file of ``paths`` can be written: none of them
    is a folder, and their folders take a file (``pset4.io.check_writable``)."""
    from pset4.errors import UnwritableError
    from pset4.io import check_writable as check_folder

    for path in map(Path, paths):
        if path.is_dir():
            raise UnwritableError("is a folder where pset4 train writes a file: move it away",
                                  path=path, command="pset4 train")
    for folder in dict.fromkeys(Path(path).parent for path in paths):
        check_folder(folder, command="pset4 train")


def _checkpoint_matches(path: Path, config: DetectorConfig) -> bool:
    """Whether ``path`` holds a current-format checkpoint trained with ``config``."""
    from ball.detector import CHECKPOINT_FORMAT, read_checkpoint
    from pset4.errors import BadInputError

    if not Path(path).exists():
        return False
    try:
        info = read_checkpoint(path)
    except BadInputError as error:  # a derived file: retrained, but said
        print(f"  {path} is not a usable detector checkpoint ({error.message}); training a new "
              "one in its place", flush=True)
        return False
    return info.get("format") == CHECKPOINT_FORMAT and info.get("config") == asdict(config)


def train_and_save(config: DetectorConfig, progress: bool = True, path=None, train_set=None,
                   test_set=None) -> dict:
    """Train the detector with ``config`` on Q4A_data and save the checkpoint at ``path``.

    ``path`` defaults to ``checkpoint_path(config == config_for(True))``. Returns the
    history (per-epoch ``train_mse``, ``test_mse`` in m², ``seconds``,
    ``epoch_seconds``) with ``device`` and ``load_average`` (1 min, at the end) added.
    For the notebook: shows a tqdm bar. ``train_set``, ``test_set``: the Q4A data sets
    already read (default: read them here).
    """
    from ball.detector import BallImageDataset, save_detector, train_detector
    from pset4.device import choose_device

    path = checkpoint_path(config == config_for(True)) if path is None else Path(path)
    check_writable([path])
    if train_set is None:
        train_set = BallImageDataset.from_folder("train", data_dir=data_dir(), progress=progress)
    if test_set is None:
        test_set = BallImageDataset.from_folder("test", data_dir=data_dir(), progress=progress)
    device = choose_device()
    print(f"  training the ball detector on {device} ({config.epochs} epochs, "
          f"{config.train_limit or len(train_set)} images)", flush=True)
    load_before = os.getloadavg()[0]
    model, history = train_detector(train_set, test_set, config, device=device, progress=progress)
    history["device"] = str(device)
    history["load_average"] = [load_before, os.getloadavg()[0]]
    save_detector(path, model, config, history)
    return history


def fit_or_reuse(fast: bool = False, force: bool = False, train_set=None,
                 test_set=None) -> tuple[Path, bool, float]:
    """Train the configuration's detector unless its checkpoint matches; (path, reused, s).
    ``train_set``, ``test_set``: the data sets already read (default: read them)."""
    config, path = config_for(fast), checkpoint_path(fast)
    start = time.perf_counter()
    reused = not force and _checkpoint_matches(path, config)
    if reused:
        print(f"  {path} was trained with this configuration; reusing it "
              "(pass --force to retrain)", flush=True)
    else:
        train_and_save(config, path=path, train_set=train_set, test_set=test_set)
    return path, reused, time.perf_counter() - start


def _pixel_rmse(camera: dict, predictions, truth) -> np.ndarray:
    """RMS (u, v) pixel error (2,) of predicted positions (N, 3) m, missed ones (NaN) left out."""
    from ball.detector import project_labels

    errors = project_labels(camera, predictions)[0] - project_labels(camera, truth)[0]
    return rmse(errors)


def detector_metrics(model, test_set: BallImageDataset, train_set: BallImageDataset) -> dict:
    """Part a's numbers of ``model`` on every image (``ball.detector.locate``), R and the gate.

    ``train_mse`` and ``test_mse`` are the handout's: the MSE (m², mean over x, y, z) over
    the whole set; beside them ``mse_breakdown``'s parts with their counts (in view,
    partly in view, not in view, the white images' floor). R and the gate come from the
    test images whose ball is wholly in view (the measurements the filter will get); the
    classical baseline and the silhouette fit are measured on those too.
    """
    from ball.detector import (
        VISIBLE_THRESHOLD,
        blob_measurements,
        classical_estimate,
        label_masks,
        locate,
        mse_breakdown,
    )
    from ball.noise import residual_covariance

    camera, guess = model.camera, model.locator["white_guess"]
    out, located = {}, {}
    for name, data in (("train", train_set), ("test", test_set)):
        truth = data.positions.numpy().astype(float)
        blobs = blob_measurements(data.images)
        predicted, visibility = locate(model, data.images, blobs=blobs)
        in_view, visible = label_masks(data.images, truth, camera, blobs)
        located[name] = predicted, truth, in_view, blobs
        out.update(mse_breakdown(name, predicted, truth, data.images, camera, guess))
        out[f"{name}_visibility_accuracy"] = float(np.mean((visibility > VISIBLE_THRESHOLD)
                                                           == visible))
    test_pred, truth_test, in_view, test_blobs = located["test"]
    error = test_pred - truth_test
    R = residual_covariance(test_pred[in_view], truth_test[in_view])
    gate = calibrate_gate(test_pred[in_view], truth_test[in_view], R)
    baseline = classical_estimate(test_blobs, camera)
    baseline_error = (baseline - truth_test)[in_view]
    return {
        **out,
        "detector_test_rmse_xyz": rmse(error[in_view]),
        "detector_test_bias_xyz": np.mean(error[in_view], axis=0),
        "detector_test_pixel_rmse_uv": _pixel_rmse(camera, test_pred[in_view],
                                                   truth_test[in_view]),
        "baseline_test_mse": float(np.nanmean(baseline_error**2)),
        "baseline_test_rmse_xyz": rmse(baseline_error),  # missed rows left out
        "baseline_test_missed": int(np.isnan(baseline[in_view]).any(axis=1).sum()),
        "baseline_test_pixel_rmse_uv": _pixel_rmse(camera, baseline[in_view],
                                                   truth_test[in_view]),
        "camera_fit": dict(camera),
        "locator_fit": dict(model.locator),
        "R_diagonal_m2": np.diag(R),
        "R_images": int(in_view.sum()),
        "R": R,
        "gate_calibration": gate,
    }


MSE_PARTS = (("every image", ""), ("  ball wholly in view", "_in_view"),
             ("  ball partly in view", "_partly_in_view"),
             ("    of which >= 1/4 of the disc in view", "_partly_in_view_quarter"),
             ("  not in view (white image)", "_not_in_view"))


def mse_table(metrics: dict) -> str:
    """Part a's MSE (m², mean over x, y, z) over every training and test image and its parts
    with their counts (``ball.detector.mse_breakdown``'s keys), as a plain-text table."""
    def cell(name, part):
        value = metrics[f"{name}_mse{part}"]
        count = metrics[f"{name}_images" if not part else f"{name}{part}_count"]
        return f"{'-' if value is None else f'{value:.3g}':>10} ({count:4d})"

    lines = [f"{'MSE (m²), (images)':42s} {'train':>17} {'test':>17}"]
    lines += [f"{label:42s} {cell('train', part)} {cell('test', part)}"
              for label, part in MSE_PARTS]
    lines.append(f"{'floor forced by the white images':42s} "
                 f"{metrics['train_mse_floor']:>10.3g} {'':6} {metrics['test_mse_floor']:>10.3g}")
    return "\n".join(lines)


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def foreign_predictions(name: str) -> bool:
    """Whether data set ``name``'s predictions file exists but was not written by ``train``.

    Ours are recorded (sha256) in the noise file; a file there with no noise file at all
    is someone else's (e.g. the course's own predictions dropped into data/). A noise
    file of an older version (no record) counts as ours.
    """
    path = prediction_path(name)
    if not path.exists():
        return False
    noise = _noise()
    if noise is None:
        return True
    recorded = noise["raw"].get("predictions_sha256")
    return recorded is not None and recorded.get(name) != _sha256(path)


def write_detections(model, force: bool = False, images: dict | None = None) -> dict:
    """The detector's (1000, 3) float32 positions and (1000,) visibility of Q4B and Q4D.

    ``images``: {name: uint8 images (1000, 3, h, w)} already read (default: read them).

    A predictions file that ``train`` did not write (``foreign_predictions``) is kept,
    and no visibility is written beside it (the filter then gates alone), unless
    ``force``. Returns {name: sha256} of the predictions files written.
    """
    from ball.detector import BallImageDataset, locate
    from pset4.io import save_npy

    written = {}
    for name in TRAJECTORIES:
        predictions = prediction_path(name)
        if not force and foreign_predictions(name):
            print(f"  kept {predictions}: pset4 train did not write it (the course's own "
                  "detections?); the filter gates them without visibility (pass --force to "
                  "replace it)", flush=True)
            visibility_path(name).unlink(missing_ok=True)  # ours, of other detections
            continue
        frames = (images[name] if images is not None
                  else BallImageDataset.from_folder(name, data_dir=data_dir()).images)
        positions, visible = locate(model, frames)
        save_npy(predictions, positions.astype(np.float32), force=True)
        save_npy(visibility_path(name), visible.astype(np.float32), force=True)
        written[name] = _sha256(predictions)
        print(f"  wrote {predictions} and {visibility_path(name).name}", flush=True)
    return written


def validate_training_inputs(fast: bool = False) -> None:
    """Check what ``train`` needs before it trains (minutes) or writes anything: the outputs
    can be written (``UnwritableError``), every positions file (Q4A, Q4B, Q4D) is (N, 3)
    and finite with z > 0, and every image of Q4A, Q4B and Q4D exists and is an 8-bit RGB PNG of
    640 x 480 by its header (``ball.render.check_image_formats``). A missing file is a
    ``MissingInputError`` naming the command that makes it (``ball.render.data_command``),
    a bad one a ``BadInputError`` naming ``pset4 data --force --only p4``. ``pset4 train``
    calls it first."""
    from ball.render import RERENDER, check_image_formats, data_command, dataset_layout
    from pset4.errors import BadInputError, MissingInputError
    from pset4.io import load_array

    check_writable(train_outputs(fast))
    layout = dataset_layout(data_dir())
    for name in ("train", "test", *TRAJECTORIES):  # every positions file train reads
        paths, positions_path, _ = layout[name]
        if not positions_path.exists():
            raise MissingInputError(f"{name} positions file is missing", path=positions_path,
                                    command=data_command(data_dir()))
        positions = load_array(positions_path, (len(paths), 3), command=RERENDER,
                               what=f"{name} positions")
        behind = np.flatnonzero(positions[:, 2] <= 0)
        if len(behind):
            raise BadInputError(f"expected every ball in front of the camera (z > 0 m), got "
                                f"z = {positions[behind[0], 2]:.3g} at row {behind[0]} "
                                f"({len(behind)} such rows)", path=positions_path,
                                command=RERENDER)
    for name, (paths, _, _) in layout.items():
        missing = next((p for p in paths if not p.exists()), None)
        if missing is not None:
            raise MissingInputError(f"image of the {name} set is missing", path=missing,
                                    command=data_command(data_dir()))
        check_image_formats(paths, name)


def train(force: bool = False, fast: bool = False) -> dict:
    """``pset4 train``: train (or reuse) the detector, estimate R and the gate, write detections.

    Checks first that every output can be written and the inputs are there
    (``validate_training_inputs``). A checkpoint
    trained with the same configuration is reused unless ``force``. Writes
    data/Q4_observation_noise.json (R and the outlier gate from the in-view test
    residuals) and the detections and visibility of Q4B_data and Q4D_data (derived
    files, rewritten each time; a predictions file that train did not write, such as
    the course's own, is kept unless ``force``: ``write_detections``). Returns part a's
    metrics (``detector_metrics``) with ``kept_predictions``, the data sets whose
    predictions file was kept.
    """
    from ball.detector import BallImageDataset, load_detector

    validate_training_inputs(fast)
    # Every image is read (its current cache, or the PNG decoded) before anything is
    # written: a truncated frame stops the command before minutes of training.
    sets = {name: BallImageDataset.from_folder(name, data_dir=data_dir())
            for name in ("train", "test", *TRAJECTORIES)}
    train_set, test_set = sets["train"], sets["test"]
    path, reused, seconds = fit_or_reuse(fast, force, train_set, test_set)
    model, info = load_detector(path)
    metrics = detector_metrics(model, test_set, train_set)
    written = write_detections(model, force, {name: sets[name].images for name in TRAJECTORIES})
    save_calibration(metrics.pop("R"), metrics, path.name, written)
    kept = sorted(set(TRAJECTORIES) - set(written))
    return {**metrics, **training_summary(info, len(train_set)), "train_step_seconds": seconds,
            "reused_checkpoint": reused, "kept_predictions": kept, "fast": fast}


def save_calibration(R, metrics: dict, model: str, written: dict) -> Path:
    """Write R (3, 3) m², the gate and the baseline's MSE of ``detector_metrics`` and the
    sha256 of the predictions ``written`` into the noise file, for checkpoint ``model``."""
    from ball.noise import save_noise

    in_view = metrics["R_images"]
    return save_noise(R, noise_path(), model=model, gate=metrics["gate_calibration"],
                      note="diagonal mean squared residual of the detector on the test images "
                           f"whose ball is wholly in view ({in_view} of {metrics['test_images']})",
                      extra={"baseline_test_mse": metrics["baseline_test_mse"],
                             "predictions_sha256": written})


def training_summary(info: dict, train_images: int) -> dict:
    """Part a's training numbers from a checkpoint's ``info`` (``load_detector``): the
    per-epoch MSEs (m²), epochs, images used, seconds, load average and device."""
    history = info["history"]
    limit = info["config"].get("train_limit") or train_images
    return {
        "train_mse_per_epoch": history["train_mse"],
        "test_mse_per_epoch": history["test_mse"],
        "epoch_seconds": history.get("epoch_seconds", []),
        "epochs": len(history["epoch"]),
        "training_images_used": min(train_images, limit),
        "training_seconds": history["seconds"][-1] if history["seconds"] else 0.0,
        "training_load_average": history.get("load_average"),
        "training_device": history.get("device", "?"),
    }


# ----------------------------------------------------------------------------- evaluation


def _images_of(name: str) -> list[Path]:
    from ball.render import dataset_layout

    return dataset_layout(data_dir())[name][0]


def missing_inputs(fast: bool = False) -> list[tuple[Path, str]]:
    """(path, command that makes it) of each input of ``make_figures`` that is missing.

    The data files are made by ``ball.render.data_command`` (``pset4 data``, or with
    ``--force`` where a plain run would refuse), the rest by ``pset4 train`` of the
    configuration. The visibility files are optional (the course's own predictions come
    without one).
    """
    from ball.render import data_command, dataset_layout

    train_command = f"pset4 train{' --fast' if fast else ''}"
    layout = dataset_layout(data_dir())
    data = [layout[name][1] for name in ("test", "B", "D")]
    data += [next((p for p in layout[name][0] if not p.exists()), layout[name][0][0])
             for name in ("test", "D")]
    data = [path for path in data if not path.exists()]
    trained = [checkpoint_path(fast), noise_path(), *map(prediction_path, TRAJECTORIES)]
    missing = [(path, data_command(data_dir())) for path in data[:1]]
    missing += [(path, missing[0][1]) for path in data[1:]]
    return missing + [(path, train_command) for path in trained if not path.exists()]


def load_trajectory_inputs(name: str, fast: bool = False):
    """(truth (1000, 3) m, detections (1000, 3) m, visibility (1000,) or None) of "B" or "D".

    Row 0 is t = 0. Every file is checked (shape, dtype, finiteness; visibility in
    [0, 1]); the visibility file is optional. A bad detections or visibility file names
    ``pset4 train [--fast] --force`` (a plain train keeps predictions it did not write).
    """
    from ball.render import RERENDER, dataset_layout
    from pset4.errors import BadInputError
    from pset4.io import load_array

    retrain = f"pset4 train{' --fast' if fast else ''} --force"
    positions_path = dataset_layout(data_dir())[name][1]
    truth = load_array(positions_path, (TRAJECTORY_FRAMES, 3), command=RERENDER,
                       what="ground-truth positions")
    detections = load_array(prediction_path(name), (TRAJECTORY_FRAMES, 3),
                            command=retrain, allow_nan_rows=True, what="detections")
    visible = None
    if visibility_path(name).exists():
        visible = load_array(visibility_path(name), (TRAJECTORY_FRAMES,),
                             command=retrain, what="visibility")
        if visible.min() < 0 or visible.max() > 1:
            raise BadInputError(f"expected probabilities in [0, 1], got values in "
                                f"[{visible.min():.3g}, {visible.max():.3g}]",
                                path=visibility_path(name), command=retrain)
    return truth, detections, visible


def validate_inputs(fast: bool = False) -> None:
    """Read and check every input of ``make_figures`` (the ``fast`` or full configuration).

    Raises ``MissingInputError`` for a missing file and ``BadInputError`` for one that is
    corrupt, of another shape, dtype or range, or that belongs to another detector; the
    CLI calls it before anything is written (``checked_checkpoint`` does the work).
    """
    checked_checkpoint(fast)


def checked_checkpoint(fast: bool = False) -> dict:
    """Check every input of ``make_figures`` as ``validate_inputs`` says and return the
    checkpoint's contents (``read_checkpoint``), so that the caller reads it once.

    The images it reads (Q4A test, Q4D) are checked by their headers (8-bit RGB PNG of
    640 x 480: ``ball.render.check_image_formats``). Each error names the command that
    mends it: ``pset4 data --force --only p4`` for a bad data file, ``pset4 train
    [--fast]`` for a noise file of another detector, ``... --force`` for a corrupt one.
    """
    from ball.detector import read_checkpoint
    from ball.render import RERENDER, check_image_formats, dataset_layout
    from pset4.errors import BadInputError, MissingInputError
    from pset4.io import load_array

    for path, command in missing_inputs(fast):
        raise MissingInputError("is missing", path=path, command=command)
    for name in TRAJECTORIES:
        load_trajectory_inputs(name, fast)
    layout = dataset_layout(data_dir())
    load_array(layout["test"][1], (len(layout["test"][0]), 3), command=RERENDER,
               what="test positions")
    for name in ("test", "D"):  # the images make_figures reads
        check_image_formats(layout[name][0], name)
    train_command = f"pset4 train{' --fast' if fast else ''}"
    noise = _noise(command=f"{train_command} --force")
    expected = checkpoint_path(fast).name
    if noise["model"] != expected:
        raise BadInputError(f"the detections in data/ are those of {noise['model'] or 'another'}"
                            f" detector, not of {expected}", path=noise_path(),
                            command=train_command)
    if noise["gate"] is None:
        raise BadInputError("no calibrated outlier gate", path=noise_path(), command=train_command)
    return read_checkpoint(checkpoint_path(fast))


def autocorrelation(errors: np.ndarray, lags=(1, 2, 5, 10)) -> dict:
    """Per-axis sample autocorrelation {lag: (3,)} of errors (N, 3) of a time series."""
    e = errors - errors.mean(axis=0)
    variance = np.mean(e**2, axis=0)
    return {int(k): np.mean(e[k:] * e[:-k], axis=0) / variance for k in lags}


def measurements_for_filter(detections, visible, remove_outliers: bool) -> np.ndarray:
    """The filter's measurements (N, 3) m of detections (N, 3) and visibility (N,) or None.

    With ``remove_outliers`` a frame whose visibility is at most ``VISIBLE_THRESHOLD``
    becomes a row of NaN (missing: predict only); otherwise (part c), or without a
    visibility file, the raw detections.
    """
    from ball.detector import VISIBLE_THRESHOLD

    z = np.array(detections, dtype=float)
    if remove_outliers and visible is not None:
        z[np.asarray(visible) <= VISIBLE_THRESHOLD] = np.nan
    return z


def track(name: str, remove_outliers: bool, use_visibility: bool = True) -> dict:
    """Filter data set ``name``'s detections from t = 1 on; return arrays for figures/metrics.

    ``use_visibility=False`` ignores the visibility file (the NIS gate alone rejects).

    Keys: truth (1000, 3), detections (1000, 3), visible (1000,) or None, means (1000,
    6), covs (1000, 6, 6) (row 0 = mu_0, sigma_0), accepted (999,), nis (999,),
    missing (999,) (frames the visibility head dropped), detection_nis (999,)
    (``detection_nis``).
    """
    truth, detections, visible = load_trajectory_inputs(name)
    visible = visible if use_visibility else None
    z = measurements_for_filter(detections, visible, remove_outliers)
    solution = Q4_solution()
    mu_0, sigma_0 = process.INITIAL_MEAN, process.INITIAL_COV
    result = solution.filter(z[1:], mu_0, sigma_0, remove_outliers)
    means, covs = with_initial_state(result, mu_0, sigma_0)
    return {"truth": truth, "detections": detections, "visible": visible, "means": means,
            "covs": covs, "accepted": result.accepted, "nis": result.nis,
            "missing": np.isnan(z[1:]).all(axis=1),
            "detection_nis": detection_nis(detections[1:], result)}


def detection_nis(detections, result) -> np.ndarray:
    """NIS (N,) of each raw detection (N, 3) m against the filter's prediction of its step,
    also where the filter did not use it (a frame without a ball: what the gate would see)."""
    r = np.asarray(detections, dtype=float) - result.predicted_obs_means
    return normalized_squared(r, result.predicted_obs_covs)


def occlusion_bound(truth: np.ndarray, blank: np.ndarray) -> float:
    """3D RMSE (m, t = 1..N-1) of the filter fed the *exact* positions on visible frames.

    ``truth`` (N, 3) m, ``blank`` (N,) bool. Frames t >= 1 that are blank are missing
    (predict only), the others measure the true position with the detector's R. No
    detector can do better on average with this filter: what remains is the
    prediction error of the process model across the blank runs.
    """
    z = np.array(truth[1:], dtype=float)
    z[np.asarray(blank)[1:]] = np.nan
    result = Q4_solution().filter(z, process.INITIAL_MEAN, process.INITIAL_COV, False)
    return rms_norm(result.means[:, :3] - truth[1:])


def tracking_metrics(B: dict, D_plain: dict, D_gated: dict, blank: np.ndarray) -> dict:
    """Numbers of parts b–d (metres; frames t = 1..999 unless said otherwise).

    ``blank`` (1000,) bool: the frames of Q4D that are pure white. A frame counts as
    rejected when the filter did not use its detection (missing or over the gate).
    """
    out = {}
    for key, run in (("B", B), ("D_no_rejection", D_plain), ("D_with_rejection", D_gated)):
        error = run["means"][1:, :3] - run["truth"][1:]
        out[f"{key}_filtered_rmse_xyz"], out[f"{key}_filtered_rmse"] = rmse(error), rms_norm(error)
    error = B["detections"][1:] - B["truth"][1:]
    out["B_detection_rmse_xyz"], out["B_detection_rmse"] = rmse(error), rms_norm(error)
    visible = ~blank[1:]
    error = D_plain["detections"][1:][visible] - D_plain["truth"][1:][visible]
    out["D_detection_rmse_visible_xyz"] = rmse(error)
    out["D_detection_rmse_visible"] = rms_norm(error)
    error = D_plain["detections"][1:] - D_plain["truth"][1:]
    out["D_detection_rmse_all_xyz"], out["D_detection_rmse_all"] = rmse(error), rms_norm(error)
    out["B_filtered_to_detection_ratio"] = out["B_filtered_rmse"] / out["B_detection_rmse"]
    gated_error = D_gated["means"][1:, :3] - D_gated["truth"][1:]
    out["D_with_rejection_rmse_visible_frames"] = rms_norm(gated_error[visible])
    out["D_with_rejection_rmse_blank_frames"] = (rms_norm(gated_error[~visible])
                                                 if (~visible).any() else None)
    gated_std = posterior_std(D_gated["covs"][1:, :3, :3])  # its 3D RMS: sqrt(trace P)
    out["D_with_rejection_predicted_std_blank_frames"] = (
        rms_norm(gated_std[~visible]) if (~visible).any() else None)
    out["D_bound_exact_detections_rmse"] = occlusion_bound(D_gated["truth"], blank)
    out["D_bound_to_B_ratio"] = out["D_bound_exact_detections_rmse"] / out["B_filtered_rmse"]
    out["D_with_rejection_to_bound_ratio"] = (out["D_with_rejection_filtered_rmse"]
                                              / out["D_bound_exact_detections_rmse"])
    out["D_with_rejection_to_B_ratio"] = out["D_with_rejection_filtered_rmse"] / out[
        "B_filtered_rmse"]
    # Consistency: the filter's own predicted standard deviation against its error.
    std = posterior_std(B["covs"][1:, :3, :3])
    out["B_predicted_std_xyz"] = rmse(std)  # the RMS of the predicted std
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
    missing = D_gated.get("missing", np.zeros_like(rejected))
    out["D_frames_missing_not_visible"] = int(missing.sum())
    out["D_frames_over_gate"] = int((rejected & ~missing).sum())
    out["D_visibility_used"] = D_gated.get("visible") is not None
    out["blank_frames"] = int(is_blank.sum())
    out["gate_threshold_nis"] = gate
    out["gate_chi2_floor"] = gate_threshold(3, GATE_PROBABILITY)
    # The NIS of the raw detections against the gated filter's predictions, blank frames
    # included (where the visibility head made them missing, this is what the gate would see).
    nis = D_gated.get("detection_nis", D_gated["nis"])
    seen = ~is_blank & np.isfinite(nis)
    out["D_max_visible_nis"] = float(np.max(nis[seen])) if seen.any() else None
    hidden = is_blank & np.isfinite(nis)
    out["D_min_blank_nis"] = float(np.min(nis[hidden])) if hidden.any() else None
    out["R_diagonal_m2"] = np.diag(Q4_solution.observation_noise_covariance())
    return out


# ----------------------------------------------------------------------------- figures


def plot_learning_curve(ax, history: dict, baseline_mse: float | None = None):
    """Per-epoch train and test MSE (m²) on ``ax`` (log scale); return the lines."""
    import matplotlib.pyplot as plt

    epochs = history["epoch"]
    lines = [ax.plot(epochs, history["train_mse"], "o-", ms=3, label="train (mini-batch mean)")[0],
             ax.plot(epochs, history["test_mse"], "s-", ms=3,
                     label=f"test ({history.get('test_in_view', '?')} images, ball in view)")[0]]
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


#: How each route of ``ball.detector.locate`` is named in the figures.
ROUTE_NAMES = {"cnn": "CNN (ball in view)", "silhouette": "silhouette fit (ball cut by the border)",
               "guess": "no ball: mean white-image position"}


def plot_test_examples(axes, images, truth, predictions, camera: dict, routes, half: int = 60):
    """Test images (N, 480, 640, 3) with the true (N, 3) and predicted (N, 3) centres
    projected through the fitted ``camera``, one ax per image; ``routes`` (N,) says which
    estimate each is (``ball.detector.image_routes``). A crop around the true centre,
    widened to show both centres when one lies outside the frame (the frame's border is
    drawn); a white image is shown whole. Returns the axes."""
    from matplotlib.patches import Rectangle

    from ball.detector import project_labels

    height, width = images.shape[1:3]
    for ax, image, p_true, p_pred, route in zip(axes, images, truth, predictions, routes):
        (u, v), (pu, pv) = project_labels(camera, p_true)[0], project_labels(camera, p_pred)[0]
        e = (p_pred - p_true) * 100
        error = f"error (cm) x {e[0]:+.1f}, y {e[1]:+.1f}, z {e[2]:+.1f}"
        if route == "guess":
            ax.imshow(image, extent=(-0.5, width - 0.5, height - 0.5, -0.5))
            ax.add_patch(Rectangle((-0.5, -0.5), width, height, fill=False, color="gray"))
            ax.set_title(f"no ball in view (true z = {p_true[2]:.2f} m)\n"
                         f"guess: error (m) x {e[0] / 100:+.2f}, y {e[1] / 100:+.2f}, "
                         f"z {e[2] / 100:+.2f}", fontsize=9)
            ax.plot(np.clip(u, 0, width), np.clip(v, 0, height), "+", color="lime", ms=14,
                    mew=2, label="true centre (clipped to the frame)")
            ax.plot(pu, pv, "x", color="blue", ms=10, mew=2, label="the guess")
        else:
            u0 = int(np.clip(u - half, 0, width - 2 * half))
            v0 = int(np.clip(v - half, 0, height - 2 * half))
            ax.imshow(image[v0:v0 + 2 * half, u0:u0 + 2 * half],
                      extent=(u0 - 0.5, u0 + 2 * half - 0.5, v0 + 2 * half - 0.5, v0 - 0.5))
            ax.add_patch(Rectangle((-0.5, -0.5), width, height, fill=False, color="gray",
                                   ls="--", label="image border"))
            lo_u, hi_u = min(u0, u, pu) - 8, max(u0 + 2 * half, u, pu) + 8
            lo_v, hi_v = min(v0, v, pv) - 8, max(v0 + 2 * half, v, pv) + 8
            ax.set_xlim(lo_u, hi_u)
            ax.set_ylim(hi_v, lo_v)
            ax.plot(u, v, "+", color="lime", ms=14, mew=2, label="true centre")
            ax.plot(pu, pv, "x", color="blue", ms=10, mew=2, label="estimate")
            ax.set_title(f"{'cut by the border' if route == 'silhouette' else 'in view'}, "
                         f"z = {p_true[2]:.2f} m\n{error}", fontsize=9)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
    axes[0].legend(loc="lower left", fontsize="x-small")
    return axes


def example_indices(routes, whole: int = 3, cut: int = 2, white: int = 1) -> np.ndarray:
    """Indices of up to ``whole`` "cnn", ``cut`` "silhouette" and ``white`` "guess" images
    (the first of each in the set's order), in that order."""
    routes = np.asarray(routes)
    picks = [np.flatnonzero(routes == route)[:count]
             for route, count in (("cnn", whole), ("silhouette", cut), ("guess", white))]
    return np.concatenate(picks).astype(int)


def show_test_examples(count: int = 6, start: int = 0, fast: bool = False, model=None):
    """A figure of test images with the detector's estimates (``ball.detector.locate``):
    balls in view (the CNN), balls cut by the border (the silhouette fit) and a white image
    (the guess), ``count`` in all (half of them in view), from the ``start``-th of each
    kind; ``model`` defaults to the ``fast`` or full configuration's checkpoint (for the
    notebook)."""
    import matplotlib.pyplot as plt

    from ball.detector import BallImageDataset, image_routes, load_detector, locate
    from ball.render import read_png

    if model is None:
        model, _ = load_detector(checkpoint_path(fast))
    test_set = BallImageDataset.from_folder("test", data_dir=data_dir(), progress=False)
    routes = image_routes(test_set.images)
    shifted = np.concatenate([routes[start:], routes[:start]])
    whole = max(count - 3, 1)
    index = (example_indices(shifted, whole, min(2, count - whole), 1) + start) % len(routes)
    index = index[:count]
    predictions, _ = locate(model, test_set.images[index], progress=False)
    paths = _images_of("test")
    images = np.stack([read_png(paths[i]) for i in index])
    columns = min(len(index), 3)
    rows = -(-len(index) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.8 * columns, 4.2 * rows), squeeze=False)
    plot_test_examples(axes.ravel()[:len(index)], images, test_set.positions.numpy()[index],
                       predictions, model.camera, routes[index])
    for ax in axes.ravel()[len(index):]:
        ax.set_visible(False)
    fig.suptitle("Q4A test images: true centre (+) and the detector's estimate (×)")
    fig.tight_layout()
    return fig


def plot_partly_visible(ax, fraction, squared_error, label: str, marker: str = "o"):
    """Squared error (m², mean over x, y, z) (N,) against the visible fraction of the disc
    (N,) of balls cut by the border, on ``ax`` (log y); returns the scatter."""
    points = ax.scatter(fraction, np.maximum(squared_error, 1e-8), s=14, marker=marker,
                        label=label, alpha=0.7)
    ax.set_yscale("log")
    ax.set_xlim(0, 1)
    ax.set_xlabel("visible fraction of the ball's disc")
    ax.set_ylabel("squared error (m², mean over x, y, z)")
    ax.grid(alpha=0.3, which="both")
    return points


def partly_visible_errors(ax, model) -> dict:
    """Figure 4a's partly visible balls: the squared error of ``locate`` against the visible
    fraction of the disc, training and test sets, on ``ax``; returns their counts and MSEs
    (``{set}_partly_fraction`` and ``{set}_partly_squared_error`` (N,) too)."""
    from ball.detector import BallImageDataset, locate, view_parts

    out = {}
    for name, marker in (("train", "o"), ("test", "s")):
        data = BallImageDataset.from_folder(name, data_dir=data_dir(), progress=False)
        truth = data.positions.numpy().astype(float)
        parts = view_parts(data.images, truth, model.camera)
        partly = parts["partly_in_view"]
        predicted, _ = locate(model, data.images[np.flatnonzero(partly)])
        squared = np.mean((predicted - truth[partly]) ** 2, axis=1)
        plot_partly_visible(ax, parts["fraction"][partly], squared,
                            f"{name}: {int(partly.sum())} balls, MSE {np.mean(squared):.2g} m²",
                            marker)
        out[f"{name}_partly_fraction"] = parts["fraction"][partly]
        out[f"{name}_partly_squared_error"] = squared
    ax.axvline(0.25, color="gray", ls="--", lw=0.8, label="a quarter of the disc")
    ax.set_title("Q4A balls cut by the image border: error of the silhouette fit", fontsize=10)
    ax.legend(fontsize="small")
    return out


def y_direction(camera: dict) -> str:
    """"up" when the labels' y points up the image (fitted fy < 0), else "down"."""
    return "up" if camera["fy"] < 0 else "down"


def _plot_tracks(fig, run: dict, title: str, rejected: np.ndarray | None = None,
                 blank: np.ndarray | None = None, zoom: bool = False, y_dir: str = "up"):
    """3D view and x–z, y–z views of truth, detections and the filtered estimate.

    ``y_dir`` ("up" or "down", ``y_direction``): which way the labels' y points in the
    image; the y–z view is drawn with y increasing that way.

    ``zoom``: limit the views to the true trajectory and the estimate (with equal metres
    in 3D) and say how many detections lie outside; otherwise the axes span everything.
    """
    from common.plotting import new_3d_axes, set_equal_3d

    truth, det, est = run["truth"], run["detections"], run["means"][:, :3]
    lo = np.minimum(truth.min(axis=0), est.min(axis=0)) - 0.3
    hi = np.maximum(truth.max(axis=0), est.max(axis=0)) + 0.3
    outside = ~np.all((det >= lo) & (det <= hi), axis=1)
    ax3 = new_3d_axes(fig, 131)
    ax3.set_ylabel(f"y (m, {y_dir})")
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
            missing = run.get("missing", np.zeros_like(rejected))
            # No ball seen: the filter only predicts; mark its estimate on those frames.
            r = np.flatnonzero(rejected & missing) + 1
            if len(r):
                ax.scatter(est[r, 2], est[r, k], s=6, marker="o", color="tab:purple",
                           zorder=3, label=f"estimate, no ball seen ({len(r)} frames)")
            r = np.flatnonzero(rejected & ~missing) + 1
            if len(r):
                ax.scatter(det[r, 2], det[r, k], s=18, marker="x", color="tab:red", lw=0.8,
                           label=f"rejected: over the NIS gate ({len(r)})")
        ax.plot(est[:, 2], est[:, k], color="tab:blue", lw=1.0, label="Kalman filter")
        if zoom:
            ax.set_xlim(lo[2], hi[2])
            ax.set_ylim(lo[k], hi[k])
            far = np.flatnonzero(outside[1:]) + 1
            if len(far):
                note = f"{len(far)} detections outside the axes (e.g. z = {det[far[0], 2]:.0f} m)"
                if rejected is not None:
                    note += f", {int(rejected[far - 1].sum())} of them rejected"
                ax.set_xlabel(f"z (m, forward)\n{note}", fontsize="small")
        if not ax.get_xlabel():
            ax.set_xlabel("z (m, forward)")
        ax.set_ylabel(f"{name} (m, {'right' if k == 0 else y_dir})")
        if k == 1 and y_dir == "down":
            ax.invert_yaxis()
        ax.set_title(f"{name}–z view", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", loc="best")
    return fig


def plot_trajectory_b(run: dict, metrics: dict, y_dir: str = "up"):
    """Figure 4b: 3D trajectory and per-axis time series of truth, detections, estimate.

    ``y_dir``: which way the labels' y points in the image (``y_direction``)."""
    import matplotlib.pyplot as plt

    from common.plotting import new_3d_axes, set_equal_3d

    fig = plt.figure(figsize=(15, 5.5))
    ax3 = new_3d_axes(fig, 121)
    ax3.set_ylabel(f"y (m, {y_dir})")
    truth, det, est = run["truth"], run["detections"], run["means"][:, :3]
    ax3.plot(*truth.T, color="black", lw=1.0, label="ground truth")
    ax3.scatter(*det[1:].T, s=2, color="tab:orange", alpha=0.4, label="detections (CNN)")
    ax3.plot(*est.T, color="tab:blue", lw=1.0, label="Kalman filter")
    set_equal_3d(ax3, truth, est)
    ax3.legend(fontsize="small", loc="upper left")
    ax3.set_title(f"Q4B: RMSE detections {metrics['B_detection_rmse']:.3f} m, "
                  f"filtered {metrics['B_filtered_rmse']:.3f} m (3D)", fontsize=10)
    times = np.arange(len(truth)) * process.DT
    std = posterior_std(run["covs"][:, :3, :3])
    for k, name in enumerate("xyz"):
        ax = fig.add_subplot(3, 2, 2 * k + 2)
        ax.plot(times[1:], det[1:, k], ".", ms=1.5, color="tab:orange", label="detections")
        ax.plot(times, truth[:, k], color="black", lw=0.9, label="ground truth")
        ax.plot(times, est[:, k], color="tab:blue", lw=0.8, label="Kalman filter")
        ax.fill_between(times, est[:, k] - 2 * std[:, k], est[:, k] + 2 * std[:, k],
                        color="tab:blue", alpha=0.25, label="±2σ")
        ax.set_ylabel(f"{name} (m, {('right', y_dir, 'forward')[k]})")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize="x-small", ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def render_comparison_figure():
    """Figure "4_render_vs_course": ``ball.stats`` measurements of the Q4A test images."""
    from ball import stats as ball_stats
    from ball.render import dataset_layout
    from pset4.io import load_array

    paths, positions_path, _ = dataset_layout(data_dir())["test"]
    positions = load_array(positions_path, (len(paths), 3), command="pset4 data",
                           what="test positions")
    return ball_stats.comparison_figure(ball_stats.measure_images(paths, positions))


def make_figures(fast: bool = False) -> dict:
    """``pset4 figures``: filter Q4B and Q4D, draw 4a–4d, return the numbers of parts b–d.

    Every input is checked first (``checked_checkpoint``), the checkpoint read once;
    nothing in data/ is written.
    The blank frames of Q4D are read from its images (``ball_render.blank_frames``).
    """
    import matplotlib.pyplot as plt

    from ball import render as ball_render
    from ball.detector import detector_from_checkpoint
    from pset4.io import save_figure

    model, info = detector_from_checkpoint(checked_checkpoint(fast), checkpoint_path(fast))
    y_dir = y_direction(info["camera"])
    blank = np.asarray(ball_render.blank_frames(data_dir()), dtype=bool)
    B = track("B", remove_outliers=False)
    D_plain = track("D", remove_outliers=False)
    D_gated = track("D", remove_outliers=True)
    metrics = tracking_metrics(B, D_plain, D_gated, blank)
    if D_gated["visible"] is not None:
        # The NIS gate alone, as on the course's own predictions (no visibility file).
        alone = ~track("D", remove_outliers=True, use_visibility=False)["accepted"]
        hits = int(np.sum(alone & blank[1:]))
        metrics["D_gate_only_precision"] = hits / max(int(alone.sum()), 1)
        metrics["D_gate_only_recall"] = hits / max(int(blank[1:].sum()), 1)
    noise = _noise()
    baseline = noise["raw"].get("baseline_test_mse") if noise else None

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    plot_learning_curve(ax, info["history"], baseline)
    ax.set_title("Q4A: ball detector learning curve (test: balls wholly in view)")
    save_figure(fig, "4a_learning_curve")
    save_figure(show_test_examples(6, model=model), "4a_test_examples")
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    metrics.update(partly_visible_errors(ax, model))
    save_figure(fig, "4a_partly_visible")
    save_figure(plot_trajectory_b(B, metrics, y_dir), "4b_trajectory")

    fig = plt.figure(figsize=(16, 5))
    _plot_tracks(fig, D_plain, "Q4D without outlier rejection: RMSE "
                 f"{metrics['D_no_rejection_filtered_rmse']:.2f} m", blank=blank, y_dir=y_dir)
    fig.tight_layout()
    save_figure(fig, "4c_no_rejection")
    fig = plt.figure(figsize=(16, 5))
    how = "visibility + NIS gate" if metrics["D_visibility_used"] else "NIS gate"
    _plot_tracks(fig, D_gated, f"Q4D with rejection ({how} {metrics['gate_threshold_nis']:.0f}):"
                 f" RMSE {metrics['D_with_rejection_filtered_rmse']:.3f} m",
                 rejected=~D_gated["accepted"], zoom=True, y_dir=y_dir)
    fig.tight_layout()
    save_figure(fig, "4d_with_rejection")
    try:
        save_figure(render_comparison_figure(), "4_render_vs_course")
    except ImportError as error:  # ball.stats is the renderer's; say so, keep going
        warnings.warn(f"figure 4_render_vs_course not drawn: {error}", stacklevel=2)
    metrics["label_y_direction"] = y_dir
    metrics["camera_fit"] = dict(info["camera"])
    return metrics


# --- The starter's main: ``python p4.py`` beside the course's data/ ----------------------

#: ``ball.detector.VISIBLE_THRESHOLD``, here so that the main runs without ``ball/``.
MAIN_VISIBLE_THRESHOLD = 0.5


def main_measurements(detections, visible, remove_outliers: bool) -> np.ndarray:
    """:func:`measurements_for_filter` without ``ball/``: detections (N, 3) m, with each
    frame of visibility (N,) at most ``MAIN_VISIBLE_THRESHOLD`` a row of NaN when
    ``remove_outliers`` and ``visible`` is not None."""
    z = np.array(detections, dtype=float)
    if remove_outliers and visible is not None:
        z[np.asarray(visible) <= MAIN_VISIBLE_THRESHOLD] = np.nan
    return z


if __name__ == "__main__":  # the starter's main: 4b, 4c and 4d on data/Q4B_*, data/Q4D_*
    import sys

    import matplotlib.pyplot as plt

    from p2 import read_main_inputs, write_main_figures

    def tracks_figure(truth, detections, means, title):
        """3D, x-z and y-z views of the truth, the detections and the estimates (N, 3) m."""
        fig = plt.figure(figsize=(16, 5))
        ax = fig.add_subplot(131, projection="3d")
        ax.plot(*truth.T, color="black", label="ground truth")
        ax.plot(*detections.T, ".", color="tab:orange", ms=2, label="detections")
        ax.plot(*means[:, :3].T, color="tab:blue", label="Kalman filter")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend()
        for position, axis, name in ((132, 0, "x"), (133, 1, "y")):
            ax = fig.add_subplot(position)
            ax.plot(truth[:, axis], truth[:, 2], color="black")
            ax.plot(detections[:, axis], detections[:, 2], ".", color="tab:orange", ms=2)
            ax.plot(means[:, axis], means[:, 2], color="tab:blue")
            ax.set_xlabel(f"{name} (m)")
            ax.set_ylabel("z (m)")
            ax.set_title(f"{name} vs z")
        fig.suptitle(title)
        return fig

    def filtered(detections, visible, remove_outliers):
        z = main_measurements(detections, visible, remove_outliers)
        means, _, _, _ = Q4_solution().KF(z[1:], process.INITIAL_MEAN, process.INITIAL_COV,
                                          remove_outliers)
        return means

    try:
        files = {"Q4B_predictions.npy": (TRAJECTORY_FRAMES, 3),
                 "Q4B_data/Q4B_positions_gt.npy": (TRAJECTORY_FRAMES, 3),
                 "Q4D_predictions.npy": (TRAJECTORY_FRAMES, 3),
                 "Q4D_data/Q4D_positions_gt.npy": (TRAJECTORY_FRAMES, 3)}
        b_detections, b_truth, d_detections, d_truth = read_main_inputs(__file__, files)
        visibility = Path(__file__).resolve().parent / "data" / "Q4D_visible.npy"
        d_visible = (read_main_inputs(__file__, {visibility.name: (TRAJECTORY_FRAMES,)})[0]
                     if visibility.exists() else None)
        figures = {
            "4b_trajectory": tracks_figure(b_truth, b_detections,
                                           filtered(b_detections, None, False), "4b: Q4B"),
            "4c_no_rejection": tracks_figure(d_truth, d_detections,
                                             filtered(d_detections, d_visible, False),
                                             "4c: Q4D without outlier rejection"),
            "4d_with_rejection": tracks_figure(d_truth, d_detections,
                                               filtered(d_detections, d_visible, True),
                                               "4d: Q4D with outlier rejection")}
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p4.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
