"""The stage of problem 4 (the ball): render the images, train the detector, filter Q4B and Q4D.

``generate_data`` renders data/Q4A_data, Q4B_data and Q4D_data (``ball.dataset``);
``train`` trains the detector (or reuses a checkpoint of the same configuration),
estimates R and the gate on the Q4A test images whose ball is in view and writes
data/Q4B_predictions.npy and data/Q4D_predictions.npy ((1000, 3) float32, the course's
format: the detector's output on every frame, the white guess where it sees no ball);
``make_figures`` filters them and draws 4a-4d. ``validate_inputs`` and
``validate_training_inputs`` check every input first.

``--fast`` renders the same data but trains 2 epochs on 300 images, into its own
checkpoint data/Q4_detector_fast.pt (``checkpoint_path`` is the one place that says
where a configuration's checkpoint lives). The numbers are ``ball.evaluation``'s, the
figures ``ball.figures``'s.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import textwrap
import time
from dataclasses import asdict
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ball import dataset as ball_dataset
from ball import stats as ball_stats
from ball.dataset import (
    RERENDER,
    check_image_formats,
    data_command,
    dataset_layout,
    generate_datasets,
)
from ball.detector import (
    BallImageDataset,
    DetectorConfig,
    detector_from_checkpoint,
    locate,
    read_checkpoint,
    save_detector,
    train_detector,
)
from ball.evaluation import detection_nis, detector_metrics, tracking_metrics
from ball.figures import (
    partly_visible_errors,
    plot_learning_curve,
    plot_tracks,
    plot_trajectory_b,
    show_test_examples,
    y_direction,
)
from ball.noise import save_noise
from common import kalman, observation_noise
from common.noise_file import NoiseFileError, read_noise_file
from common.observation_noise import NOISE_FILE, calibrate_gate, repeated_rows
from p4 import TRAJECTORY_FRAMES, Q4_solution, starter_prior, with_initial_state
from pset4 import paths
from pset4.atomic import check_writable, save_figure, save_npy
from pset4.device import choose_device
from pset4.errors import BadInputError, MissingInputError, UnwritableError
from pset4.reads import load_array
from stages import Stage

#: The checkpoint files ``pset4 train`` writes in the data folder, by ``fast``.
CHECKPOINT_FILES = {False: "Q4_detector.pt", True: "Q4_detector_fast.pt"}
#: The trajectories; the detector's (1000, 3) float32 outputs on every frame are
#: ``Q4{name}_predictions.npy``.
TRAJECTORIES = ("B", "D")
#: The training configuration by ``fast``: the full ``pset4 train``, and ``--fast`` (CI,
#: the notebooks' tests).
CONFIGS = {False: DetectorConfig(), True: DetectorConfig(epochs=2, train_limit=300)}


def checkpoint_path(fast: bool = False) -> Path:
    """Where the checkpoint of the fast (``fast``) or the full configuration lives.

    The one place that decides it: ``train`` writes there, ``missing_inputs`` and
    ``make_figures`` read there. No fallback to the other
    configuration's file, so a fast run never writes over the full detector and a
    full run never trains into (or twice beside) the fast one.
    """
    return data_dir() / CHECKPOINT_FILES[bool(fast)]


def data_dir() -> Path:
    """The data folder (``pset4.paths.data_dir``, read at each call)."""
    return paths.data_dir()


def noise_path() -> Path:
    """Where ``pset4 train`` stores R and the gate (``ball.noise.save_noise``)."""
    return data_dir() / NOISE_FILE


def prediction_path(name: str) -> Path:
    """The detector's (1000, 3) float32 positions of trajectory ``name`` ("B" or "D")."""
    return data_dir() / f"Q4{name}_predictions.npy"


def config_for(fast: bool = False) -> DetectorConfig:
    """The training configuration of ``--fast`` or of the full run."""
    return CONFIGS[bool(fast)]


def read_noise(command: str = "pset4 train --force") -> dict | None:
    """The checked noise file (``common.noise_file``: every field; parsed once per content),
    or None when (and only when) there is none.

    A file that cannot be used is a ``BadInputError`` naming ``command``, the one that
    rewrites it.
    """
    try:
        return read_noise_file(noise_path())
    except NoiseFileError as error:
        raise BadInputError(error.message, path=noise_path(), command=command) from None


def solution() -> Q4_solution:
    """The graded filter, its R and gate those of the predictions in the data folder."""
    return Q4_solution(data_dir())


def generate_data(force: bool = False, fast: bool = False) -> None:
    """Render data/Q4A_data, Q4B_data, Q4D_data (~2100 PNGs; kept when present).

    ``fast`` renders the same files: the course's layout (``ball.dataset.dataset_layout``)
    is fixed and the data are byte-identical either way, so a later full run never sees a
    smaller set.
    """
    del fast
    layout = dataset_layout(data_dir())
    for name, counts in generate_datasets(force=force, data_dir=data_dir()).items():
        folder = layout[name][0][0].parent
        print(f"  {folder}: {counts['rendered']} images rendered, {counts['kept']} kept"
              + (f" ({counts['broken']} broken ones replaced)" if counts["broken"] else ""),
              flush=True)


def train_outputs(fast: bool = False) -> list[Path]:
    """Every file ``train`` writes: the checkpoint, the noise file, the detections."""
    return [checkpoint_path(fast), noise_path(), *map(prediction_path, TRAJECTORIES)]


def check_files_writable(files) -> None:
    """Raise ``UnwritableError`` unless each file of ``files`` can be written: none of them
    is a folder, and their folders take a file (``pset4.atomic.check_writable``)."""
    for path in map(Path, files):
        if path.is_dir():
            raise UnwritableError("is a folder where pset4 train writes a file: move it away",
                                  path=path, command="pset4 train")
    for folder in dict.fromkeys(Path(path).parent for path in files):
        check_writable(folder, command="pset4 train")


def training_data_key(train_set, test_set) -> str:
    """The sha256 of what a detector is trained and measured on: the Q4A training and test
    images (the downsampled uint8 copies it sees) and their positions."""
    digest = hashlib.sha256()
    for data in (train_set, test_set):
        for tensor in (data.images, data.positions):
            array = tensor.numpy()
            digest.update(str((array.dtype, array.shape)).encode())
            digest.update(array.tobytes())
    return digest.hexdigest()


def reusable_detector(path: Path, config: DetectorConfig, data_key: str):
    """``(model, checkpoint entries)`` of the checkpoint at ``path`` when it was trained with
    ``config`` on the data of ``data_key`` (``training_data_key``) in the current format,
    else None; a checkpoint of other data, or an unusable file, is said and replaced."""
    if not Path(path).exists():
        return None
    try:
        payload = read_checkpoint(path)
        if payload.get("config") != asdict(config):
            return None
        if payload.get("data_sha256") != data_key:
            print(f"  {path} was trained on other images or positions than those in the data "
                  "folder now; training anew", flush=True)
            return None
        return detector_from_checkpoint(payload, path)
    except BadInputError as error:  # a derived file: retrained, but said
        print(f"  {path} is not a usable detector checkpoint ({error.message}); training a new "
              "one in its place", flush=True)
        return None


def fit_detector(config: DetectorConfig, train_set, test_set, progress: bool = True):
    """``(model, history)``: the detector trained with ``config`` on the Q4A data sets.

    The history (per-epoch ``train_mse``, ``test_mse`` in m², ``seconds``,
    ``epoch_seconds``) gets ``device`` and ``load_average`` (1 min, before and after).
    """
    device = choose_device()
    print(f"  training the ball detector on {device} ({config.epochs} epochs, "
          f"{config.train_limit or len(train_set)} images)", flush=True)
    load_before = os.getloadavg()[0]
    model, history = train_detector(train_set, test_set, config, device=device, progress=progress)
    history["device"] = str(device)
    history["load_average"] = [load_before, os.getloadavg()[0]]
    return model, history


def train_or_reuse(fast: bool, force: bool, train_set, test_set):
    """``(model, checkpoint entries, reused, seconds)``: the configuration's detector,
    trained on the data sets given and saved, unless its checkpoint was trained with the
    same configuration on the same data (``training_data_key``) and not ``force``."""
    config, path = config_for(fast), checkpoint_path(fast)
    start = time.perf_counter()
    data_key = training_data_key(train_set, test_set)
    found = None if force else reusable_detector(path, config, data_key)
    if found is not None:
        print(f"  {path} was trained with this configuration on these images; reusing it "
              "(pass --force to retrain)", flush=True)
        model, info = found
    else:
        model, history = fit_detector(config, train_set, test_set)
        save_detector(path, model, config, history, extra={"data_sha256": data_key})
        info = {"config": asdict(config), "history": history}
    return model, info, found is not None, time.perf_counter() - start


def foreign_predictions(name: str) -> bool:
    """Whether data set ``name``'s predictions file exists but was not written by ``train``.

    Ours are recorded (sha256) in the noise file; a file there with no noise file at all
    is someone else's (e.g. the course's own predictions dropped into data/). A noise
    file of an older version (no record) counts as ours.
    """
    if not prediction_path(name).exists():
        return False
    noise = read_noise()
    return noise is None or (observation_noise.PREDICTIONS[name]
                             in observation_noise.not_fitted_on(noise, data_dir()))


def write_detections(model, force: bool = False, images: dict | None = None) -> dict:
    """The detector's (1000, 3) float32 positions of Q4B and Q4D (the course's format: a
    finite row for every frame, the white guess where no ball is seen).

    ``images``: {name: uint8 images (1000, 3, h, w)} already read (default: read them).

    A predictions file that ``train`` did not write (``foreign_predictions``) is kept
    unless ``force``; its R and gate are then refitted from Q4B
    (``common.observation_noise.resolve``). Returns {name: sha256} of the files written.
    """
    written = {}
    for name in TRAJECTORIES:
        predictions = prediction_path(name)
        if not force and foreign_predictions(name):
            print(f"  kept {predictions}: pset4 train did not write it (the course's own "
                  "detections?); R and the gate that filter it are refitted from Q4B's "
                  "(pass --force to replace it)", flush=True)
            continue
        frames = (images[name] if images is not None
                  else BallImageDataset.from_folder(name, data_dir=data_dir()).images)
        positions, _ = locate(model, frames)
        save_npy(predictions, positions.astype(np.float32), force=True)
        written[name] = observation_noise.sha256(predictions)
        print(f"  wrote {predictions}", flush=True)
    return written


def check_fast_keeps_full(fast: bool) -> None:
    """A fast ``train`` never replaces the full detector's derived files: when the noise file
    is the full checkpoint's (its predictions and R are the report's), ``BadInputError``
    naming the way (a root of its own for fast runs)."""
    if not fast:
        return
    try:
        noise = read_noise_file(noise_path())
    except NoiseFileError:
        return  # a corrupt file is replaced, as any derived file
    if noise is not None and noise["model"] == CHECKPOINT_FILES[False]:
        raise BadInputError(
            f"holds the full detector's R ({CHECKPOINT_FILES[False]}), like the predictions "
            "beside it; a fast run would replace them: run the fast configuration in a folder "
            "of its own (PSET4_ROOT=/tmp/fast pset4 train --fast)", path=noise_path())


def validate_training_inputs(fast: bool = False) -> None:
    """Check what ``train`` needs before it trains (minutes) or writes anything: the outputs
    can be written (``UnwritableError``), every positions file (Q4A, Q4B, Q4D) is (N, 3)
    and finite with z > 0, and every image of Q4A, Q4B and Q4D exists and is an 8-bit RGB PNG of
    640 x 480 by its header (``ball.dataset.check_image_formats``). A missing file is a
    ``MissingInputError`` naming the command that makes it (``ball.dataset.data_command``),
    a bad one a ``BadInputError`` naming ``pset4 data --force --only p4``. ``pset4 train``
    calls it first."""
    check_files_writable(train_outputs(fast))
    check_fast_keeps_full(fast)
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

    The command checks its inputs first (``validate_training_inputs``). A checkpoint
    trained with the same configuration is reused unless ``force``. Writes
    data/Q4_observation_noise.json (R and the outlier gate from the in-view test
    residuals) and the detections of Q4B_data and Q4D_data (derived
    files, rewritten each time; a predictions file that train did not write, such as
    the course's own, is kept unless ``force``: ``write_detections``). Returns part a's
    metrics (``detector_metrics``) with ``kept_predictions``, the data sets whose
    predictions file was kept.
    """
    # Every image is read (its current cache, or the PNG decoded) before anything is
    # written: a truncated frame stops the command before minutes of training.
    sets = {name: BallImageDataset.from_folder(name, data_dir=data_dir())
            for name in ("train", "test", *TRAJECTORIES)}
    train_set, test_set = sets["train"], sets["test"]
    model, info, reused, seconds = train_or_reuse(fast, force, train_set, test_set)
    metrics = detector_metrics(model, test_set, train_set)
    written = write_detections(model, force, {name: sets[name].images for name in TRAJECTORIES})
    save_calibration(metrics.pop("R"), metrics, checkpoint_path(fast).name, written)
    kept = sorted(set(TRAJECTORIES) - set(written))
    return {**metrics, **training_summary(info, len(train_set)), "train_step_seconds": seconds,
            "reused_checkpoint": reused, "kept_predictions": kept, "fast": fast,
            "checkpoint": str(checkpoint_path(fast))}


def save_calibration(R, metrics: dict, model: str, written: dict) -> Path:
    """Write R (3, 3) m², the gate and the baseline's MSE of ``detector_metrics`` and the
    sha256 of the predictions ``written`` into the noise file, for checkpoint ``model``."""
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


def missing_inputs(fast: bool = False) -> list[tuple[Path, str]]:
    """(path, command that makes it) of each input of ``make_figures`` that is missing.

    The data files are made by ``ball.dataset.data_command`` (``pset4 data``, or with
    ``--force`` where a plain run would refuse), the rest by ``pset4 train`` of the
    configuration.
    """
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
    """(truth (1000, 3) m, detections (1000, 3) m) of "B" or "D"; row 0 is t = 0.

    Every file is checked (shape, dtype, finiteness). A bad detections file names
    ``pset4 train [--fast] --force`` (a plain train keeps predictions it did not write).
    """
    retrain = f"pset4 train{' --fast' if fast else ''} --force"
    positions_path = dataset_layout(data_dir())[name][1]
    truth = load_array(positions_path, (TRAJECTORY_FRAMES, 3), command=RERENDER,
                       what="ground-truth positions")
    detections = load_array(prediction_path(name), (TRAJECTORY_FRAMES, 3),
                            command=retrain, allow_nan_rows=True, what="detections")
    return truth, detections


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
    640 x 480: ``ball.dataset.check_image_formats``). Each error names the command that
    mends it: ``pset4 data --force --only p4`` for a bad data file, ``pset4 train
    [--fast]`` for a noise file of another detector, ``... --force`` for a corrupt one.
    """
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
    noise = read_noise(command=f"{train_command} --force")
    expected = checkpoint_path(fast).name
    if noise["model"] != expected:
        raise BadInputError(f"the detections in data/ are those of {noise['model'] or 'another'}"
                            f" detector, not of {expected}", path=noise_path(),
                            command=train_command)
    if noise["gate"] is None:
        raise BadInputError("no calibrated outlier gate", path=noise_path(), command=train_command)
    return read_checkpoint(checkpoint_path(fast))


def track(name: str, remove_outliers: bool, repeated: bool = True) -> dict:
    """Filter data set ``name``'s detections from t = 1 on as the course's main does
    (``Q4_solution().filter``, the work of ``KF``, from the starter's prior); return arrays
    for figures and metrics. ``repeated=False`` runs the NIS gate alone (a breakdown).

    Keys: truth (1000, 3), detections (1000, 3), means (1000, 6), covs (1000, 6, 6) (row 0
    = mu_0, sigma_0), accepted (999,), nis (999,), missing (999,) (detections dropped as
    repeated), detection_nis (999,) (``detection_nis``).
    """
    truth, detections = load_trajectory_inputs(name)
    mu_0, sigma_0 = starter_prior(truth[0])
    tracker = solution()
    if remove_outliers and not repeated:
        result = kalman.run_filter(tracker, detections[1:], mu_0, sigma_0,
                                   nis_gate=tracker.outlier_gate())
    else:
        result = tracker.filter(detections[1:], mu_0, sigma_0, remove_outliers)
    means, covs = with_initial_state(result, mu_0, sigma_0)
    missing = (repeated_rows(detections[1:]) if remove_outliers and repeated
               else np.zeros(len(detections) - 1, dtype=bool))
    return {"truth": truth, "detections": detections, "means": means, "covs": covs,
            "accepted": result.accepted, "nis": result.nis, "missing": missing,
            "detection_nis": detection_nis(detections[1:], result)}


def graded_calls() -> str:
    """What the course's p4 main gets from the graded call on the predictions files alone,
    ``Q4_solution().KF(z[1:], mu_0, sigma_0, remove_outliers)`` from the starter's prior: a
    line for R and the gate, and one per run (3D RMSE over t = 1..999, frames rejected)."""
    tracker = solution()
    noise = tracker.noise()
    lines = [f"{noise.source}: R = diag({', '.join(f'{v:.3g}' for v in np.diag(noise.R))}) "
             f"m², gate NIS {noise.gate:.3g}"]
    for name, remove in (("B", False), ("D", False), ("D", True)):
        truth, detections = load_trajectory_inputs(name)
        mu_0, sigma_0 = starter_prior(truth[0])
        means, *_ = tracker.KF(detections[1:], mu_0, sigma_0, remove)
        rmse = float(np.sqrt(np.mean(np.sum((means[1:, :3] - truth[1:]) ** 2, axis=1))))
        used = tracker.filter(detections[1:], mu_0, sigma_0, remove).accepted
        lines.append(f"Q4{name} KF(..., remove_outliers={remove}): RMSE {rmse:.4f} m, "
                     f"{int((~used).sum())} of {len(used)} detections rejected")
    return "\n".join(lines)


def render_comparison_figure():
    """Figure "4_render_vs_course": the Q4A test images of the data folder against the
    course's own, both measured by ``ball.stats.measure_images``; each labelled by where it
    came from (the data folder may hold the course's files too)."""
    paths, positions_path, _ = dataset_layout(data_dir())["test"]
    positions = load_array(positions_path, (len(paths), 3), command="pset4 data",
                           what="test positions")
    here = f"{paths[0].parent.relative_to(data_dir().parent)}/"
    return ball_stats.comparison_figure(ball_stats.measure_images(paths, positions),
                                        labels=(here, "course's 2022 test set"),
                                        title=f"{here} images against the course's")


def make_figures(fast: bool = False) -> dict:
    """``pset4 figures``: filter Q4B and Q4D, draw 4a–4d, return the numbers of parts b–d.

    Every input is checked first (``checked_checkpoint``), the checkpoint read once;
    nothing in data/ is written.
    The blank frames of Q4D are read from its images (``ball_dataset.blank_frames``).
    """
    model, info = detector_from_checkpoint(checked_checkpoint(fast), checkpoint_path(fast))
    y_dir = y_direction(info["camera"])
    blank = np.asarray(ball_dataset.blank_frames(data_dir()), dtype=bool)
    B = track("B", remove_outliers=False)
    D_plain = track("D", remove_outliers=False)
    D_gated = track("D", remove_outliers=True)
    tracker = solution()
    metrics = tracking_metrics(tracker, B, D_plain, D_gated, blank)
    # Breakdown of the rejection: the NIS gate alone, the repeated-detection rule alone.
    D_gate_only = track("D", remove_outliers=True, repeated=False)
    metrics["D_gate_only_filtered_rmse"] = float(np.sqrt(np.mean(np.sum(
        (D_gate_only["means"][1:, :3] - D_gate_only["truth"][1:]) ** 2, axis=1))))
    for key, rejected in (("gate_only", ~D_gate_only["accepted"]),
                          ("repeated_only", D_gated["missing"])):
        hits = int(np.sum(rejected & blank[1:]))
        metrics[f"D_{key}_precision"] = hits / max(int(rejected.sum()), 1)
        metrics[f"D_{key}_recall"] = hits / max(int(blank[1:].sum()), 1)
    noise_used = tracker.noise()
    metrics["R_source"], metrics["R_kind"] = noise_used.source, noise_used.kind
    metrics["graded_calls"] = graded_calls()
    print(f"  {noise_used.source}", flush=True)
    noise = read_noise()
    baseline = noise["raw"].get("baseline_test_mse") if noise else None

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    plot_learning_curve(ax, info["history"], baseline)
    ax.set_title("Q4A: ball detector learning curve (test: balls wholly in view)")
    save_figure(fig, "4a_learning_curve")
    save_figure(show_test_examples(model, data_dir(), 6), "4a_test_examples")
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    metrics.update(partly_visible_errors(ax, model, data_dir()))
    save_figure(fig, "4a_partly_visible")
    save_figure(plot_trajectory_b(B, metrics, y_dir), "4b_trajectory")

    fig = plt.figure(figsize=(16, 5))
    plot_tracks(fig, D_plain, "Q4D without outlier rejection: RMSE "
                 f"{metrics['D_no_rejection_filtered_rmse']:.2f} m", blank=blank, y_dir=y_dir)
    fig.tight_layout()
    save_figure(fig, "4c_no_rejection")
    fig = plt.figure(figsize=(16, 5))
    plot_tracks(fig, D_gated, "Q4D with rejection (repeated detections, NIS gate "
                 f"{metrics['gate_threshold_nis']:.0f}):"
                 f" RMSE {metrics['D_with_rejection_filtered_rmse']:.3f} m",
                 rejected=~D_gated["accepted"], zoom=True, y_dir=y_dir)
    fig.tight_layout()
    save_figure(fig, "4d_with_rejection")
    save_figure(render_comparison_figure(), "4_render_vs_course")
    metrics["label_y_direction"] = y_dir
    metrics["camera_fit"] = dict(info["camera"])
    return metrics


def outlier_code() -> str:
    """The source of problem 4's outlier rejection, for the report (4d asks for it)."""
    parts = (Q4_solution.filter, repeated_rows, calibrate_gate, kalman.update)
    return "\n\n".join(textwrap.dedent(inspect.getsource(part)).rstrip() for part in parts)


def writes(command: str, force: bool, fast: bool) -> list[Path]:
    """The folders that ``command`` writes in: data/ for data and train, the figures."""
    return {"data": [data_dir()], "train": [data_dir()],
            "figures": [paths.figure_dir()]}.get(command, [])


STAGE = Stage(
    name="p4",
    generate_data=generate_data,
    train=train,
    make_figures=make_figures,
    missing_inputs=missing_inputs,
    validate_inputs=validate_inputs,
    validate_training_inputs=validate_training_inputs,
    writes=writes,
    headlines={
        "4a  detector MSE over every image, train / test (m²)":
            lambda m: f"{m['train_mse']:.5f} / {m['test_mse']:.5f}",
        "4d  filtered RMSE on D, without / with rejection (m)":
            lambda m: f"{m['D_no_rejection_filtered_rmse']:.3f} / "
                      f"{m['D_with_rejection_filtered_rmse']:.3f}",
        "4d  rejection precision / recall":
            lambda m: f"{m['rejection_precision']:.3f} / {m['rejection_recall']:.3f}",
    },
    report_sources={"outlier_code": outlier_code},
)
