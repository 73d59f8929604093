"""Evaluation of predicted disparities against the synthetic ground truth.

The metrics are those of Monodepth (Godard et al., CVPR 2017, Table 1; Eigen et al. 2014),
computed on depth z = f b / (d W) in metres: abs rel, sq rel, RMSE, RMSE log and the
fractions of pixels with max(z / z*, z* / z) below 1.25, 1.25² and 1.25³, over the pixels
whose true depth lies in [MIN_DEPTH, MAX_DEPTH] with the predicted depth clipped to the same
range (as their evaluation code), averaged per image and then over the images.

The post-processing is Monodepth's: the prediction on the image and the mirrored prediction
on the mirrored image are averaged, except in the 5 % of the width nearest each border where
a ramp hands over to the one prediction that has that border away from its own left edge.
"""

from __future__ import annotations

import numpy as np
import torch

from common.checks import as_real_array
from p1.problems import _check_tensor_shape
from p1.synthetic import StereoRig
from p1.units import pixels_per_unit

#: Depth range evaluated (m), as Monodepth's KITTI evaluation.
MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0
#: Metric names in Monodepth's order.
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
#: Width of the border band (fraction of W) in which edge errors are measured: it holds
#: every column whose content can fall outside the other view (true disparity < 0.1 W).
EDGE_FRACTION = 0.1
#: The interior columns (fractions of W) the edge bands are compared with.
INTERIOR = (0.25, 0.75)


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict:
    """The seven Monodepth metrics of depths gt (N,) and pred (N,) > 0 (m; flat valid pixels)."""
    gt, pred = as_real_array("gt", gt), as_real_array("pred", pred)
    if gt.shape != pred.shape or gt.ndim != 1 or gt.size == 0:
        raise ValueError(f"gt, pred: expected the same shape (N,), N > 0, got {gt.shape} and "
                         f"{pred.shape}")
    ratio = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25 ** 2)),
        "a3": float(np.mean(ratio < 1.25 ** 3)),
    }


def disparity_metrics(pred_disp, gt_disp, rig: StereoRig) -> dict:
    """Monodepth metrics of disparities pred (N, H, W) against gt (N, H, W), fractions of W.

    Depth is z = rig.focal_fraction * rig.baseline / d; per-image metrics are averaged over
    the N images. Pixels whose gt is NaN (or masked, in a masked array) are left out.
    """
    pred = as_real_array("pred_disp", pred_disp)
    gt = as_real_array("gt_disp", gt_disp)
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(f"pred_disp, gt_disp: expected the same shape (N, H, W), got "
                         f"{pred.shape} and {gt.shape}")
    per_image = []
    for p, g in zip(pred, gt):
        with np.errstate(divide="ignore"):
            gt_depth = rig.depth_from_disparity(g)
            pred_depth = rig.depth_from_disparity(np.maximum(p, 1e-12))
        valid = (gt_depth > MIN_DEPTH) & (gt_depth < MAX_DEPTH)
        pred_depth = np.clip(pred_depth[valid], MIN_DEPTH, MAX_DEPTH)
        per_image.append(depth_errors(gt_depth[valid], pred_depth))
    return {name: float(np.mean([m[name] for m in per_image])) for name in METRIC_NAMES}


def column_errors(pred_disp, gt_disp) -> dict:
    """Error against the column, averaged over images and rows.

    pred_disp, gt_disp: (N, H, W) in pixels / (W - 1). Returns {'pixels': (W,) mean |d - d*|
    in pixels, 'abs_rel': (W,) mean |d - d*| / d, which is the depth's abs rel |z* - z| / z*}.
    """
    pred = as_real_array("pred_disp", pred_disp)
    gt = as_real_array("gt_disp", gt_disp)
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(f"pred_disp, gt_disp: expected the same shape (N, H, W), got "
                         f"{pred.shape} and {gt.shape}")
    width = pred.shape[-1]
    error = np.abs(pred - gt)
    return {"pixels": error.mean(axis=(0, 1)) * pixels_per_unit(width),
            "abs_rel": (error / np.maximum(pred, 1e-12)).mean(axis=(0, 1))}


def edge_summary(profile: np.ndarray, side: str) -> dict:
    """Means of a per-column profile (W,) in the border band of ``side`` ('left' or 'right'),
    in the band of the opposite border (the mirror-image control: the scenes are symmetric
    in x) and in the interior columns; 'ratio' is edge / interior."""
    profile = as_real_array("profile", profile)
    if side not in ("left", "right"):
        raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
    width = profile.shape[0]
    band = max(1, int(np.ceil(EDGE_FRACTION * width)))
    left, right = profile[:band].mean(), profile[width - band:].mean()
    edge, opposite = (left, right) if side == "left" else (right, left)
    lo, hi = int(INTERIOR[0] * width), int(INTERIOR[1] * width)
    interior = profile[lo:hi].mean()
    return {"edge": float(edge), "opposite_edge": float(opposite), "interior": float(interior),
            "ratio": float(edge / interior) if interior > 0 else None}


def post_process_disparity(disp: torch.Tensor, disp_of_flipped: torch.Tensor) -> torch.Tensor:
    """Monodepth's post-processing of a disparity map (Godard et al. 2017, section 4.3).

    disp: (B, 1, H, W) the prediction on the image; disp_of_flipped: (B, 1, H, W) the same
    disparity predicted on the mirrored image, in the mirrored frame. With m = mirror(
    disp_of_flipped), x in [0, 1] the column and l(x) = 1 - clip(20 (x - 0.05), 0, 1):

        out = l(x) m + l(1 - x) disp + (1 - l(x) - l(1 - x)) (disp + m) / 2,

    so the leftmost 5 % come from m (whose left edge was on the right), the rightmost 5 %
    from disp, the rest is the average, with 5 %-wide linear ramps in between.
    """
    _check_tensor_shape("disp", disp, (None, 1, None, None))
    _check_tensor_shape("disp_of_flipped", disp_of_flipped, tuple(disp.shape))
    width = disp.shape[-1]
    mirrored = torch.flip(disp_of_flipped, dims=(-1,))
    x = torch.linspace(0.0, 1.0, width, dtype=disp.dtype, device=disp.device)
    left_ramp = 1.0 - torch.clamp(20.0 * (x - 0.05), 0.0, 1.0)
    right_ramp = torch.flip(left_ramp, dims=(0,))
    mean = 0.5 * (disp + mirrored)
    return left_ramp * mirrored + right_ramp * disp + (1.0 - left_ramp - right_ramp) * mean


@torch.no_grad()
def predict(model, images, batch_size: int = 16, device=None) -> dict:
    """Disparities of ``model`` on images (N, 3, H, W) in [0, 1] (numpy or tensor).

    Returns numpy float32 arrays (N, H, W), fractions of W: 'left' and 'right' (the
    network's two channels), 'left_flipped' (the left channel of the mirrored image,
    mirrored back) and 'left_post_processed' (:func:`post_process_disparity`).
    """
    if isinstance(images, torch.Tensor):  # any device, with or without grad
        images = images.detach().to(torch.float32)
    else:
        images = torch.from_numpy(as_real_array("images", images).astype(np.float32))
    _check_tensor_shape("images", images, (None, 3, None, None))
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    parts = {"left": [], "right": [], "left_flipped": [], "left_post_processed": []}
    for start in range(0, images.shape[0], batch_size):
        batch = images[start:start + batch_size].to(device)
        both = model.predict(torch.cat([batch, torch.flip(batch, dims=(-1,))]))
        plain, flipped = both[: batch.shape[0]], both[batch.shape[0]:]
        processed = post_process_disparity(plain[:, :1], flipped[:, :1])
        parts["left"].append(plain[:, 0])
        parts["right"].append(plain[:, 1])
        parts["left_flipped"].append(torch.flip(flipped[:, 0], dims=(-1,)))
        parts["left_post_processed"].append(processed[:, 0])
    model.train(was_training)
    return {k: torch.cat(v).cpu().numpy().astype(np.float32) for k, v in parts.items()}


def evaluate_depth(model, data: dict, rig: StereoRig, device=None) -> dict:
    """Every number of the evaluation of ``model`` on held-out pairs ``data`` (make_dataset).

    Returns {'plain': metrics of the left disparity, 'post_processed': the same after
    post-processing, 'right': metrics of the right disparity, 'edges': border-band vs
    interior errors (pixels of disparity) of the left disparity at the left border
    (plain and post-processed) and of the right disparity at the right border,
    'profiles': per-column error profiles (lists, pixels), 'predictions': the arrays of
    :func:`predict`}.
    """
    pred = predict(model, data["left_image"], device=device)
    gt_left, gt_right = data["disparities"][:, 0], data["disparities"][:, 1]
    profiles = {
        "left_plain": column_errors(pred["left"], gt_left)["pixels"],
        "left_post_processed": column_errors(pred["left_post_processed"], gt_left)["pixels"],
        "right_plain": column_errors(pred["right"], gt_right)["pixels"],
    }
    edges = {
        "left_plain": edge_summary(profiles["left_plain"], "left"),
        "left_post_processed": edge_summary(profiles["left_post_processed"], "left"),
        "right_plain": edge_summary(profiles["right_plain"], "right"),
        "band_columns": max(1, int(np.ceil(EDGE_FRACTION * rig.width))),
    }
    return {
        "plain": disparity_metrics(pred["left"], gt_left, rig),
        "post_processed": disparity_metrics(pred["left_post_processed"], gt_left, rig),
        "right": disparity_metrics(pred["right"], gt_right, rig),
        "edges": edges,
        "profiles": {k: v.tolist() for k, v in profiles.items()},
        "predictions": pred,
    }
