"""Problem 4's observation noise: which R and NIS gate filter a predictions file, and why.

R (3, 3) m² and the gate belong to the detections they filter (CONVENTIONS: "R and the
gate must be fitted to the file being filtered"). :func:`resolve` decides, for the data
folder that holds the predictions:

1. ``Q4_observation_noise.json`` (written by ``pset4 train``) when it records the sha256
   of the predictions files now there (or records none): R and the gate calibrated on
   the Q4A test images whose ball is wholly in view;
2. otherwise R refitted from ``Q4B_predictions.npy`` against ``Q4B_positions_gt.npy``,
   the handout's "tune a constant, diagonal R", with the gate calibrated on the same
   residuals (:func:`fit`);
3. otherwise (neither) ``DEFAULT_R`` and the chi-square gate.

Its ``source`` says which, in one line. numpy and ``common`` only: the autograder's archive
holds this module.

Part d's outlier rule lives here too (:func:`repeated_rows`): a detector that sees no ball
answers with the same row for every such image (a deterministic network on one white
image), so a detection that occurs ``REPEATS`` times or more, exactly, carries no
information about the ball. A real ball shows the same image at most twice: the process
moves the position only through the velocity, so a ball at rest at t = 0 is at the same
place at t = 1 (the course's Q4B frames 0 and 1 are one image, and its detector gives one
row for both), and from then on its random accelerations move it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.checks import check_shape
from common.consistency import normalized_squared
from common.kalman import gate_threshold
from common.noise_file import read_noise_file

#: The noise file's name in the data folder.
NOISE_FILE = "Q4_observation_noise.json"
#: Without a calibration the filter rejects an NIS over chi2.ppf(GATE_PROBABILITY, 3) =
#: 30.7, which Gaussian errors exceed once in 10⁶ frames.
GATE_PROBABILITY = 0.999999
#: The calibrated gate is GATE_MARGIN times the largest normalised error rᵀ R⁻¹ r of the
#: calibration residuals, and at least the chi-square level above. The detector's errors
#: are heavier-tailed than Gaussian, and the 1,000 frames of a sequence reach further into
#: that tail than the calibration images; a wrong detection is metres away (an NIS of 10⁴
#: or more). A gate an order of magnitude above the largest calibration error leaves a
#: wide gap on both sides.
GATE_MARGIN = 10.0
#: Used only when there is neither a noise file nor a Q4B predictions file to fit: the
#: residual variances of the accuracy goal (0.05 m in x, y; 0.10 m in z), m².
DEFAULT_R = np.diag([0.05**2, 0.05**2, 0.10**2])
#: The trajectories whose predictions a noise file records, and where their files live.
PREDICTIONS = {"B": "Q4B_predictions.npy", "D": "Q4D_predictions.npy"}
#: A detection that occurs this many times or more, exactly, is a detector's answer without a
#: ball (:func:`repeated_rows`): a real ball's image repeats at most twice.
REPEATS = 3
#: Q4B's ground truth, for refitting R.
B_TRUTH = Path("Q4B_data") / "Q4B_positions_gt.npy"


@dataclass(frozen=True)
class ObservationNoise:
    """R (3, 3) m², the NIS ``gate``, ``source`` (one line saying where they came from) and
    ``kind``: "noise file", "refitted" or "default" (the three cases of :func:`resolve`)."""

    R: np.ndarray
    gate: float
    source: str
    kind: str


def residual_covariance(predictions, truth) -> np.ndarray:
    """Diagonal R (3, 3) m² of detector residuals: predictions and truth (N, 3) m.

    R_kk = mean over the rows of (prediction - truth)_k², the variance about zero, so
    that a systematic bias of the detector counts as noise rather than making the filter
    over-confident. Rows with NaN are ignored; at least 2 finite rows are needed.
    """
    p = check_shape("predictions", predictions, (None, 3))
    t = check_shape("truth", truth, (p.shape[0], 3))
    residual = p - t
    residual = residual[np.isfinite(residual).all(axis=1)]
    if len(residual) < 2:
        raise ValueError(f"predictions: expected at least 2 finite rows, got {len(residual)}")
    return np.diag(np.mean(residual**2, axis=0))


def normalized_errors(predictions, truth, R) -> np.ndarray:
    """rᵀ R⁻¹ r (N,) of the residuals r = predictions - truth (N, 3) m; R (3, 3) m²
    (NaN rows give NaN)."""
    r = np.asarray(predictions, dtype=float) - np.asarray(truth, dtype=float)
    return normalized_squared(r, np.broadcast_to(np.asarray(R, dtype=float), (len(r), 3, 3)))


def calibrate_gate(predictions, truth, R) -> dict:
    """The NIS gate from detections (N, 3) of known positions ``truth`` (N, 3) m and R.

    Returns ``{"nis": threshold, "max_normalized_error": ..., "images": N, "margin":
    GATE_MARGIN, "chi2_floor": ..., "gaussian_largest": ...}`` (see ``GATE_MARGIN``).
    """
    largest = float(np.nanmax(normalized_errors(predictions, truth, R)))
    floor = gate_threshold(3, GATE_PROBABILITY)
    return {"nis": max(floor, GATE_MARGIN * largest), "max_normalized_error": largest,
            "images": len(truth), "margin": GATE_MARGIN, "chi2_floor": floor,
            # About where the largest of N Gaussian errors would lie, for comparison.
            "gaussian_largest": gate_threshold(3, 1 - 1 / len(truth))}


def fit(predictions, truth) -> tuple[np.ndarray, dict]:
    """``(R, gate record)`` fitted to detections (N, 3) of known positions (N, 3) m."""
    R = residual_covariance(predictions, truth)
    finite = np.isfinite(np.asarray(predictions, dtype=float)).all(axis=1)
    return R, calibrate_gate(np.asarray(predictions)[finite], np.asarray(truth)[finite], R)


def repeated_rows(observations, repeats: int | None = None) -> np.ndarray:
    """(N,) bool: the rows of observations (N, m) that occur ``repeats`` (default
    ``REPEATS``) times or more, exactly.

    Missing rows (all NaN) are never marked. A detector answers an image without a ball
    with one fixed row; a real ball's image repeats at most twice (see the module).
    """
    repeats = REPEATS if repeats is None else repeats
    z = np.asarray(observations)
    present = ~np.isnan(z).all(axis=1)
    marked = np.zeros(len(z), dtype=bool)
    if present.sum() < repeats:
        return marked
    _, inverse, counts = np.unique(z[present], axis=0, return_inverse=True,
                                   return_counts=True)
    marked[present] = counts[inverse.reshape(-1)] >= repeats
    return marked


def sha256(path) -> str:
    """The sha256 (hex) of the file at ``path``."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _load(path: Path, shape: tuple) -> np.ndarray:
    array = np.load(path, allow_pickle=False)
    return check_shape(str(path), array, shape)


def not_fitted_on(noise: dict, data_dir: Path) -> list[str]:
    """The predictions files in ``data_dir`` that the noise file was not fitted on: those
    its ``predictions_sha256`` does not record with their present sha256. [] when all match,
    or when it records none (a file of an earlier version, which recorded nothing)."""
    recorded = noise["raw"].get("predictions_sha256")
    if recorded is None:
        return []
    return [file for name, file in PREDICTIONS.items()
            if (data_dir / file).is_file() and recorded.get(name) != sha256(data_dir / file)]


def resolve(data_dir) -> ObservationNoise:
    """The R and gate that filter the predictions in ``data_dir`` (see the module's rule).

    A noise file that exists but cannot be used raises ``common.noise_file.NoiseFileError``;
    a Q4B file that cannot be read or has another shape raises ``ValueError``.
    """
    data_dir = Path(data_dir)
    noise = read_noise_file(data_dir / NOISE_FILE)
    if noise is not None:
        other = not_fitted_on(noise, data_dir)
        if not other:
            gate = noise["gate"]
            if gate is None:
                gate = gate_threshold(3, GATE_PROBABILITY)
            return ObservationNoise(noise["R"], float(gate), (
                f"R and the gate from {data_dir / NOISE_FILE} (pset4 train, "
                f"{noise['model'] or 'its detector'}: the test images whose ball is in view)"),
                "noise file")
        why = (f"{data_dir / NOISE_FILE} was fitted on other predictions than "
               f"{' and '.join(other)}")
    else:
        why = f"there is no {data_dir / NOISE_FILE}"
    predictions, truth = data_dir / PREDICTIONS["B"], data_dir / B_TRUTH
    if predictions.is_file() and truth.is_file():
        B = _load(predictions, (None, 3))
        R, gate = fit(B, _load(truth, (len(B), 3)))
        return ObservationNoise(R, float(gate["nis"]), (
            f"R and the gate refitted from {predictions} against {truth} ({why})"), "refitted")
    return ObservationNoise(DEFAULT_R.copy(), gate_threshold(3, GATE_PROBABILITY), (
        f"the default R and chi2.ppf({GATE_PROBABILITY}, 3) gate ({why}, and no "
        f"{predictions.name} with {truth} to fit R from: run `pset4 train`)"), "default")
