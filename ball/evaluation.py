"""Problem 4's numbers: the detector's errors over every image (part a), its R and gate,
and the tracking metrics of parts b-d.

Positions in the label frame (x right, y up, z forward), metres; MSE in m², the mean over
x, y and z.
"""

from __future__ import annotations

import numpy as np

from ball.detector import (
    BallImageDataset,
    blob_measurements,
    classical_estimate,
    label_masks,
    locate,
    mse_breakdown,
    project_labels,
    view_parts,
)
from common.consistency import normalized_squared
from common.kalman import gate_threshold
from common.metrics import posterior_std, rms_norm, rmse
from common.observation_noise import GATE_PROBABILITY, calibrate_gate, residual_covariance
from p4 import Q4_solution, starter_prior

#: An image counts as "ball visible" when the detector's probability exceeds this.
VISIBLE_THRESHOLD = 0.5

def _pixel_rmse(camera: dict, predictions, truth) -> np.ndarray:
    """RMS (u, v) pixel error (2,) of predicted positions (N, 3) m, missed ones (NaN) left out."""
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
    camera, guess = model.camera, model.locator["white_guess"]
    out, located = {}, {}
    for name, data in (("train", train_set), ("test", test_set)):
        truth = data.positions.numpy().astype(float)
        blobs = blob_measurements(data.images)
        predicted, visibility = locate(model, data.images, blobs=blobs)
        visible = label_masks(data.images, truth, camera, blobs)[1]
        # One definition of "wholly in view" for every number of part a (the breakdown's,
        # R's, the gate's and the baseline's): view_parts', the labels' disc in the image.
        in_view = view_parts(data.images, truth, camera)["in_view"]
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


def autocorrelation(errors: np.ndarray, lags=(1, 2, 5, 10)) -> dict:
    """Per-axis sample autocorrelation {lag: (3,)} of errors (N, 3) of a time series."""
    e = errors - errors.mean(axis=0)
    variance = np.mean(e**2, axis=0)
    return {int(k): np.mean(e[k:] * e[:-k], axis=0) / variance for k in lags}


def detection_nis(detections, result) -> np.ndarray:
    """NIS (N,) of each raw detection (N, 3) m against the filter's prediction of its step,
    also where the filter did not use it (a frame without a ball: what the gate would see)."""
    r = np.asarray(detections, dtype=float) - result.predicted_obs_means
    return normalized_squared(r, result.predicted_obs_covs)


def occlusion_bound(tracker: Q4_solution, truth: np.ndarray, blank: np.ndarray) -> float:
    """3D RMSE (m, t = 1..N-1) of the filter fed the *exact* positions on visible frames.

    ``tracker``: the filter (its R); ``truth`` (N, 3) m, ``blank`` (N,) bool. Frames t >= 1
    that are blank are missing (predict only), the others measure the true position with
    the detector's R. No detector can do better on average with this filter: what remains
    is the prediction error of the process model across the blank runs.
    """
    z = np.array(truth[1:], dtype=float)
    z[np.asarray(blank)[1:]] = np.nan
    result = tracker.filter(z, *starter_prior(truth[0]), False)
    return rms_norm(result.means[:, :3] - truth[1:])


def tracking_metrics(tracker: Q4_solution, B: dict, D_plain: dict, D_gated: dict,
                     blank: np.ndarray) -> dict:
    """Numbers of parts b–d (metres; frames t = 1..999 unless said otherwise).

    ``tracker``: the filter that made the runs (its gate and R); ``blank`` (1000,) bool:
    the frames of Q4D that are pure white. A frame counts as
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
    out["D_bound_exact_detections_rmse"] = occlusion_bound(tracker, D_gated["truth"], blank)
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
    gate = tracker.outlier_gate()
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
    out["D_frames_repeated"] = int(missing.sum())
    out["D_frames_over_gate"] = int((rejected & ~missing).sum())
    out["blank_frames"] = int(is_blank.sum())
    out["gate_threshold_nis"] = gate
    out["gate_chi2_floor"] = gate_threshold(3, GATE_PROBABILITY)
    # The NIS of the raw detections against the gated filter's predictions, blank frames
    # included (where the repeated-detection rule dropped them, this is what the gate would see).
    nis = D_gated.get("detection_nis", D_gated["nis"])
    seen = ~is_blank & np.isfinite(nis)
    out["D_max_visible_nis"] = float(np.max(nis[seen])) if seen.any() else None
    hidden = is_blank & np.isfinite(nis)
    out["D_min_blank_nis"] = float(np.min(nis[hidden])) if hidden.any() else None
    out["R_diagonal_m2"] = np.diag(tracker.observation_noise_covariance())
    return out
