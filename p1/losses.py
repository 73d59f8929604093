"""The Monodepth training losses (Godard, Mac Aodha and Brostow, "Unsupervised Monocular
Depth Estimation with Left-Right Consistency", CVPR 2017, section 3.2).

Every loss returns a per-pixel map (B, 1, H, W) of the input's size; :func:`reduce_map`
is the one place that reduces a map to a scalar (its mean, the 1/N of the paper).
Images are (B, C, H, W) floats in [0, 1]; disparities (B, 1, H, W) are in
the sampler's unit, pixels / (W - 1) (:mod:`p1.problems`: a left pixel x sees the right pixel
x - d (W - 1)).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from p1.problems import _check_tensor_shape, generate_image_left, generate_image_right

#: Weight of the SSIM term in the appearance loss (Godard et al. 2017, eq. 2).
ALPHA = 0.85
#: Loss weights of the paper (eq. 1): appearance 1, left-right consistency 1, smoothness 0.1.
APPEARANCE_WEIGHT = 1.0
LR_WEIGHT = 1.0
SMOOTHNESS_WEIGHT = 0.1


def _check_same_shape(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor) -> None:
    """ValueError unless ``a`` is (B, C, H, W) and ``b`` has exactly its shape."""
    _check_tensor_shape(name_a, a, (None, None, None, None))
    _check_tensor_shape(name_b, b, tuple(a.shape))


def _box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over a window x window box around each pixel, (B, C, H, W) -> (B, C, H, W).

    The input is first extended by reflection without repeating the border pixel
    (``F.pad(mode="reflect")``: d c b | a b c d, scipy's ``mode="mirror"``), so the
    output keeps the input's size.
    """
    half = window // 2
    padded = F.pad(x, (half, half, half, half), mode="reflect")
    return _shifted_slice_mean(padded, window)


def _shifted_slice_mean(padded: torch.Tensor, window: int) -> torch.Tensor:
    """Mean of the window² shifted (H, W) slices of a tensor padded by window // 2 per side.

    ``padded`` is (B, C, H + window - 1, W + window - 1); the result (B, C, H, W) equals
    ``F.avg_pool2d(padded, window, stride=1)`` (the same sums), but summing the shifted views
    is about twice as fast on the CPU, forward and backward (measured ~3.7 ms instead of ~7 ms
    at (8, 3, 66, 130), window 3, one thread), and SSIM takes four box means per view: a
    default training step of :mod:`p1.train_depth` went from ~245 ms to ~195 ms.
    """
    height = padded.shape[-2] - window + 1
    width = padded.shape[-1] - window + 1
    total = padded[..., :height, :width]
    for dy in range(window):
        for dx in range(window):
            if dy or dx:
                total = total + padded[..., dy:dy + height, dx:dx + width]
    return total / (window * window)


def ssim_map(x: torch.Tensor, y: torch.Tensor, window: int = 3, c1: float = 0.01**2,
             c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel, per-channel SSIM of two images x, y (B, C, H, W) in [0, 1] -> (B, C, H, W).

    SSIM = (2 mu_x mu_y + c1)(2 s_xy + c2) / ((mu_x² + mu_y² + c1)(s_x² + s_y² + c2)),
    the means, variances and covariance taken over a window x window box (uniform
    weights, population variance, as Monodepth's 3 x 3 average pooling) with reflection
    padding at the border (see :func:`_box_mean`), so the output has the input's size.
    c1 = (0.01 L)², c2 = (0.03 L)² for a data range L = 1. Values clamped to [-1, 1].
    """
    _check_same_shape("x", x, "y", y)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd size >= 1, got {window}")
    mu_x, mu_y = _box_mean(x, window), _box_mean(y, window)
    var_x = _box_mean(x * x, window) - mu_x * mu_x
    var_y = _box_mean(y * y, window) - mu_y * mu_y
    cov_xy = _box_mean(x * y, window) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + c1) * (2 * cov_xy + c2)
    denominator = (mu_x * mu_x + mu_y * mu_y + c1) * (var_x + var_y + c2)
    return torch.clamp(numerator / denominator, -1.0, 1.0)


def appearance_loss(estimate: torch.Tensor, target: torch.Tensor,
                    alpha: float = ALPHA) -> torch.Tensor:
    """Photometric reconstruction error per pixel (Godard et al. 2017, eq. 2) -> (B, 1, H, W).

    alpha (1 - SSIM(estimate, target)) / 2 + (1 - alpha) |estimate - target|, SSIM on a
    3 x 3 box (:func:`ssim_map`), averaged over the channels. Images (B, C, H, W) in [0, 1].
    Zero for a perfect reconstruction, at most 1.
    """
    _check_same_shape("estimate", estimate, "target", target)
    structure = (1.0 - ssim_map(estimate, target)) / 2.0
    absolute = torch.abs(estimate - target)
    return (alpha * structure + (1.0 - alpha) * absolute).mean(dim=1, keepdim=True)


def lr_consistency_loss(disp: torch.Tensor, disp_projected: torch.Tensor) -> torch.Tensor:
    """Left-right disparity consistency |disp - disp_projected| (eq. 4) -> (B, 1, H, W).

    disp: a view's disparity (B, 1, H, W); disp_projected: the other view's disparity
    sampled into this view (e.g. ``generate_image_left(disp_r, disp_l)`` for the left).
    """
    _check_tensor_shape("disp", disp, (None, 1, None, None))
    _check_same_shape("disp", disp, "disp_projected", disp_projected)
    return torch.abs(disp - disp_projected)


def _forward_differences(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x[:, :, :, j+1] - x[:, :, :, j], x[:, :, i+1, :] - x[:, :, i, :]), each (B, C, H, W).

    The last column (x direction) and the last row (y direction) have no forward
    neighbour: their difference is padded with zeros so the maps keep the input's size.
    """
    dx = F.pad(x[..., :, 1:] - x[..., :, :-1], (0, 1, 0, 0))
    dy = F.pad(x[..., 1:, :] - x[..., :-1, :], (0, 0, 0, 1))
    return dx, dy


def smoothness_loss(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware disparity smoothness (eq. 3) -> (B, 1, H, W).

    |dx d| exp(-|dx I|) + |dy d| exp(-|dy I|), with forward differences zero-padded at the
    last column / row (:func:`_forward_differences`) and |dx I|, |dy I| the channel means
    of the absolute image gradients (as Monodepth's code). disp (B, 1, H, W) in pixels / (W - 1)
    of W; image (B, C, H, W) in [0, 1]. The paper's weight 0.1 (and its 1/2^s per scale s)
    is applied by the caller.
    """
    _check_tensor_shape("disp", disp, (None, 1, None, None))
    _check_tensor_shape("image", image, (disp.shape[0], None, disp.shape[2], disp.shape[3]))
    disp_dx, disp_dy = _forward_differences(disp)
    image_dx, image_dy = _forward_differences(image)
    weight_x = torch.exp(-image_dx.abs().mean(dim=1, keepdim=True))
    weight_y = torch.exp(-image_dy.abs().mean(dim=1, keepdim=True))
    return disp_dx.abs() * weight_x + disp_dy.abs() * weight_y


def reduce_map(loss_map: torch.Tensor) -> torch.Tensor:
    """The one reduction of every loss: the mean of a per-pixel map (a 0-d tensor)."""
    return loss_map.mean()


def monodepth_loss(img_l: torch.Tensor, img_r: torch.Tensor, disp_l: torch.Tensor,
                   disp_r: torch.Tensor, *, appearance_weight: float = APPEARANCE_WEIGHT,
                   lr_weight: float = LR_WEIGHT, smoothness_weight: float = SMOOTHNESS_WEIGHT,
                   alpha: float = ALPHA) -> dict[str, torch.Tensor]:
    """The single-scale Monodepth loss of a stereo pair and the two predicted disparities.

    img_l, img_r: (B, C, H, W) in [0, 1]; disp_l, disp_r: (B, 1, H, W) >= 0, pixels / (W - 1).
    Builds (handout, problem 1)

        img'_l  = generate_image_left(img_r, disp_l)
        img'_r  = generate_image_right(img_l, disp_r)
        disp'_l = generate_image_left(disp_r, disp_l)
        disp'_r = generate_image_right(disp_l, disp_r)

    and returns the scalars {"appearance", "lr_consistency", "smoothness", "total"}, each
    term summed over both views, total = appearance_weight * appearance + lr_weight *
    lr_consistency + smoothness_weight * smoothness. Defaults are Godard et al. (CVPR 2017):
    alpha_ap = 1, alpha_lr = 1, alpha_ds = 0.1, alpha = 0.85 (their code also divides the
    smoothness weight by 2^s at scale s; this loss is one scale, s = 0).
    """
    _check_same_shape("img_l", img_l, "img_r", img_r)
    batch, _, height, width = img_l.shape
    _check_tensor_shape("disp_l", disp_l, (batch, 1, height, width))
    _check_tensor_shape("disp_r", disp_r, (batch, 1, height, width))
    rebuilt_l = generate_image_left(img_r, disp_l)
    rebuilt_r = generate_image_right(img_l, disp_r)
    projected_l = generate_image_left(disp_r, disp_l)
    projected_r = generate_image_right(disp_l, disp_r)
    appearance = (reduce_map(appearance_loss(rebuilt_l, img_l, alpha))
                  + reduce_map(appearance_loss(rebuilt_r, img_r, alpha)))
    lr_consistency = (reduce_map(lr_consistency_loss(disp_l, projected_l))
                      + reduce_map(lr_consistency_loss(disp_r, projected_r)))
    smoothness = (reduce_map(smoothness_loss(disp_l, img_l))
                  + reduce_map(smoothness_loss(disp_r, img_r)))
    total = (appearance_weight * appearance + lr_weight * lr_consistency
             + smoothness_weight * smoothness)
    return {"appearance": appearance, "lr_consistency": lr_consistency,
            "smoothness": smoothness, "total": total}
