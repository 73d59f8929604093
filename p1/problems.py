"""Problem 1: stereo flip augmentation, the disparity sampler and view synthesis (Monodepth).

Conventions (``shared/CONVENTIONS.md``): images are (B, C, H, W) tensors, pixel centres
at integer columns x = 0 .. W-1; a disparity is a fraction of the image width W, so it
shifts by ``disp * W`` pixels, and disparities are >= 0 with d = x_left - x_right.
A left pixel x therefore sees the same scene point as the right pixel x - d W:

    img'_l = generate_image_left(img_r, disp_l)   # rebuilds the left view
    img'_r = generate_image_right(img_l, disp_r)  # rebuilds the right view

Run ``python p1/problems.py`` (or ``python problems.py`` inside p1/) for figures 1a, 1c, 1d.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from common.checks import check_shape

__all__ = ["StereoRandomFlip", "bilinear_sampler", "generate_image_left", "generate_image_right"]


def _check_tensor_shape(name: str, tensor: torch.Tensor, expected: tuple) -> None:
    """``check_shape`` on a tensor's shape only (no copy, works for CUDA and grad tensors)."""
    if not isinstance(tensor, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(tensor).__name__}")
    check_shape(name, np.broadcast_to(np.float64(0.0), tuple(tensor.shape)), expected)


def _horizontal_flip(image):
    """Mirror an image left-right: a tensor (..., H, W) along its last dim, or a PIL image."""
    if isinstance(image, torch.Tensor):
        return torch.flip(image, dims=(-1,))
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a dependency
        Image = None
    if Image is not None and isinstance(image, Image.Image):
        return image.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    raise ValueError(
        "expected a torch.Tensor (C, H, W) / (B, C, H, W) or a PIL image, "
        f"got {type(image).__name__}"
    )


class StereoRandomFlip:
    """Random horizontal flip of a rectified stereo pair that keeps it a valid stereo pair.

    Mirroring both views turns the left camera into the right one: the flipped left
    image sees the scene as a right camera would. So the flip mirrors both images AND
    swaps them (new left = mirrored old right, new right = mirrored old left); then
    d = x_left - x_right stays >= 0. Disparity maps, when present, follow the same rule
    (new left disparity = mirrored old right disparity).
    """

    #: Keys flipped and swapped together; other keys of a datum are copied unchanged.
    PAIRS = (("left_image", "right_image"), ("left_disparity", "right_disparity"))

    def __init__(self, probability: float = 0.5, generator: torch.Generator | None = None):
        """``probability`` of flipping per call; ``generator`` makes the draws reproducible."""
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability: expected a value in [0, 1], got {probability}")
        self.probability = probability
        self.generator = generator

    @staticmethod
    def _flip(left_image, right_image):
        """Return ``(mirror(right_image), mirror(left_image))``: tensors (C, H, W), (B, C, H, W)
        (flipped along the width, the last dim) or PIL images."""
        return _horizontal_flip(right_image), _horizontal_flip(left_image)

    def __call__(self, datum: dict) -> dict:
        """With probability 0.5 a new dict holding the flipped pair, else ``datum`` itself."""
        if "left_image" not in datum or "right_image" not in datum:
            raise ValueError(
                f"datum: expected keys 'left_image' and 'right_image', got {list(datum)}"
            )
        if torch.rand((), generator=self.generator).item() >= self.probability:
            return datum
        flipped = dict(datum)
        for left_key, right_key in self.PAIRS:
            if left_key in datum and right_key in datum:
                flipped[left_key], flipped[right_key] = self._flip(
                    datum[left_key], datum[right_key]
                )
        return flipped


def _check_sampler_inputs(img: torch.Tensor, disp: torch.Tensor) -> None:
    """ValueError unless img is (B, C, H, W) and disp (B or 1, 1, H, W), same dtype and device."""
    _check_tensor_shape("img", img, ("B", "C", "H", "W"))
    _, _, height, width = img.shape
    _check_tensor_shape("disp", disp, ("B", 1, height, width))
    if disp.shape[0] not in (1, img.shape[0]) and img.shape[0] != 1:
        raise ValueError(
            f"disp: expected shape ({img.shape[0]} or 1, 1, {height}, {width}), "
            f"got {tuple(disp.shape)}"
        )
    if not img.is_floating_point() or disp.dtype != img.dtype:
        raise ValueError(f"disp, img: expected the same floating dtype, got {disp.dtype} "
                         f"and {img.dtype}")
    if disp.device != img.device:
        raise ValueError(f"disp, img: expected the same device, got {disp.device} and {img.device}")


class _LinearAlongX(torch.autograd.Function):
    """Forward and backward of :func:`bilinear_sampler` (inputs already checked).

    Written out by hand so that one forward and one backward pass cost about as much as
    one ``grid_sample`` (see ``benchmarks/bench_sampler.py``); first order only.
    """

    @staticmethod
    def forward(ctx, img, disp):
        batch = max(img.shape[0], disp.shape[0])
        channels, height, width = img.shape[1:]
        shape = (batch, channels, height, width)
        columns = torch.arange(width, dtype=img.dtype, device=img.device)
        source = torch.add(columns, disp, alpha=width)  # (B, 1, H, W): source column, pixels
        left = torch.floor(source)
        weight_right = source.sub_(left)  # in [0, 1)
        # Indices into the image padded with one zero column on each side; clamping sends
        # every tap left of column 0 to the left zero column, right of W-1 to the right one.
        # (Few, in-place passes: on a busy CPU each multi-threaded pass costs a time slice.)
        index = left.nan_to_num_(nan=-1.0).clamp_(-2, width).to(torch.long)
        index_left = index.clamp(min=-1).add_(1).expand(shape)
        index_right = index.add_(2).clamp_(max=width + 1).expand(shape)
        padded = F.pad(img, (1, 1)).expand(batch, channels, height, width + 2)
        value_left = torch.gather(padded, 3, index_left)
        difference = torch.gather(padded, 3, index_right).sub_(value_left)
        ctx.save_for_backward(index_left, index_right, weight_right, difference)
        ctx.input_shapes = (img.shape, disp.shape)
        return torch.addcmul(value_left, weight_right, difference)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        index_left, index_right, weight_right, difference = ctx.saved_tensors
        img_shape, disp_shape = ctx.input_shapes
        grad_img = grad_disp = None
        if ctx.needs_input_grad[0]:
            grad_right = grad * weight_right
            padded = grad.new_zeros(grad.shape[:3] + (img_shape[3] + 2,))
            padded.scatter_add_(3, index_left, grad - grad_right)
            padded.scatter_add_(3, index_right, grad_right)
            grad_img = padded[..., 1:-1]
            if img_shape[0] != grad.shape[0]:
                grad_img = grad_img.sum(0, keepdim=True)
        if ctx.needs_input_grad[1]:
            grad_disp = (grad * difference).sum(1, keepdim=True) * img_shape[3]
            if disp_shape[0] != grad.shape[0]:
                grad_disp = grad_disp.sum(0, keepdim=True)
        return grad_img, grad_disp


def bilinear_sampler(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Shift ``img`` along x by a per-pixel disparity: out[..., y, x] = img[..., y, x + disp W].

    img: (B, C, H, W) float; disp: (B, 1, H, W) (or batch 1, broadcast over the batch and
    the channels), a fraction of the width W, same dtype and device. The source column
    s = x + disp[y, x] W is interpolated linearly between its two neighbouring pixel
    centres (integer columns) of the same row y: with x0 = floor(s),

        out[y, x] = (1 - (s - x0)) img[y, x0] + (s - x0) img[y, x0 + 1],

    the image being zero outside columns 0 .. W-1, so zeros enter from the border. Zero
    disparity returns ``img`` exactly, and a disparity k / W shifts by k whole pixels.
    Gradients flow to ``img`` and to ``disp`` (d out / d disp = W (img[x0 + 1] - img[x0])).
    Returns (B, C, H, W) (B the larger of the two batch sizes).

    This is the linear-along-x-only case of ``grid_sample(..., mode="bilinear",
    padding_mode="zeros", align_corners=True)`` with the source row fixed at y, written as
    a gather so that no rounding of normalised coordinates ever mixes rows or columns.
    """
    _check_sampler_inputs(img, disp)
    return _LinearAlongX.apply(img, disp)


def generate_image_left(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Rebuild the left view from the right image ``img`` with the left disparity ``disp``.

    out[x] = img[x - disp W] (a left pixel x sees the right pixel x - d). Shapes as
    :func:`bilinear_sampler`; disp >= 0 as a fraction of W.
    """
    return bilinear_sampler(img, -disp)


def generate_image_right(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Rebuild the right view from the left image ``img`` with the right disparity ``disp``.

    out[x] = img[x + disp W] (a right pixel x sees the left pixel x + d). Shapes as
    :func:`bilinear_sampler`; disp >= 0 as a fraction of W.
    """
    return bilinear_sampler(img, disp)


if __name__ == "__main__":
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from p1.pipeline import main

    main()
