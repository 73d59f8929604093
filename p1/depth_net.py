"""A small Monodepth-style disparity network: a left image in, left and right disparities out.

Encoder-decoder with skip connections (after Godard et al., CVPR 2017, section 4, much
smaller): a stride-2 encoder to 1/32 of the input, a decoder of 3x3 convolutions + nearest
upsampling back to half resolution, ELU activations, and a disparity head at each of the
finest ``scales`` decoder resolutions (1/2, 1/4, ...) giving two channels (left, right) as
``max_disparity * sigmoid(.)`` (Monodepth: 0.3), in pixels / (W - 1). Disparities are
upsampled bilinearly to the input's size for the losses and the prediction (as Monodepth2,
Godard et al. 2019), which keeps the costly full-resolution layers out of a CPU budget.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from p1.problems import _check_tensor_shape

#: Encoder widths of the five stride-2 stages (1/2 .. 1/32 of the input).
DEFAULT_CHANNELS = (16, 32, 48, 64, 96)


def _conv_bn_elu(c_in: int, c_out: int, stride: int = 1, norm: bool = True) -> nn.Sequential:
    """3x3 convolution (reflection padding, as Monodepth), batch norm if ``norm``, ELU."""
    layers = [nn.ReflectionPad2d(1), nn.Conv2d(c_in, c_out, 3, stride, bias=not norm)]
    if norm:
        layers.append(nn.BatchNorm2d(c_out))
    return nn.Sequential(*layers, nn.ELU())


class DepthNet(nn.Module):
    """Disparity network. ``forward(image)`` -> list of (B, 2, H / 2^s, W / 2^s), s = 1 first.

    image: (B, 3, H, W) in [0, 1], H and W multiples of 32, at least 64. Channel 0 of each
    output is the left view's disparity, channel 1 the right view's, both in
    (0, max_disparity), in pixels / (W - 1). ``init_disparity`` sets the heads' bias so
    that training starts from that disparity everywhere instead of max_disparity / 2 (a
    gentler start for small images).
    ``norm`` adds batch normalisation after every convolution but the heads (not in
    Monodepth; it makes a few hundred CPU steps go much further).
    """

    def __init__(self, channels: tuple = DEFAULT_CHANNELS, scales: int = 3,
                 max_disparity: float = 0.3, init_disparity: float = 0.05, norm: bool = True):
        super().__init__()
        if not 1 <= scales <= 3:
            raise ValueError(f"scales: expected 1 to 3, got {scales}")
        self.config = {"channels": list(channels), "scales": scales,
                       "max_disparity": max_disparity, "init_disparity": init_disparity,
                       "norm": norm}
        self.max_disparity = max_disparity
        self.scales = scales
        c = list(channels)
        self.encoder = nn.ModuleList()
        c_prev = 3
        for c_out in c:
            self.encoder.append(nn.Sequential(_conv_bn_elu(c_prev, c_out, 2, norm),
                                              _conv_bn_elu(c_out, c_out, 1, norm)))
            c_prev = c_out
        # Decoder level k works at 1/2^k of the input (k = 4 .. 1); its skip is encoder
        # stage k (also at 1/2^k). Heads at levels 1 .. scales.
        skips = [0] + c[:-1]
        widths = [0, c[0]] + c[1:-1]
        self.up = nn.ModuleList()
        self.fuse = nn.ModuleList()
        self.heads = nn.ModuleDict()
        c_prev = c[-1]
        for k in range(len(c) - 1, 0, -1):
            extra = 2 if k < scales else 0  # the coarser disparity, upsampled
            self.up.append(_conv_bn_elu(c_prev, widths[k], 1, norm))
            self.fuse.append(_conv_bn_elu(widths[k] + skips[k] + extra, widths[k], 1, norm))
            if k <= scales:
                head = nn.Conv2d(widths[k], 2, 3, padding=1, padding_mode="reflect")
                nn.init.zeros_(head.weight)
                p = init_disparity / max_disparity
                nn.init.constant_(head.bias, math.log(p / (1 - p)))
                self.heads[str(k)] = head
            c_prev = widths[k]

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        _check_tensor_shape("image", image, (None, 3, None, None))
        if image.shape[-1] % 32 or image.shape[-2] % 32 or min(image.shape[-2:]) < 64:
            raise ValueError(f"image: expected height and width multiples of 32, at least 64, "
                             f"got shape {tuple(image.shape)}")
        features = [image]
        x = image - 0.5
        for stage in self.encoder:
            x = stage(x)
            features.append(x)
        outputs = {}
        level = len(self.encoder)
        for up, fuse in zip(self.up, self.fuse):
            level -= 1
            x = F.interpolate(up(x), scale_factor=2.0, mode="nearest")
            parts = [x, features[level]]
            if level + 1 in outputs:
                parts.append(F.interpolate(outputs[level + 1], scale_factor=2.0,
                                           mode="bilinear", align_corners=False))
            x = fuse(torch.cat(parts, dim=1))
            if str(level) in self.heads:
                outputs[level] = self.max_disparity * torch.sigmoid(self.heads[str(level)](x))
        return [outputs[s] for s in range(1, self.scales + 1)]

    def predict(self, image: torch.Tensor) -> torch.Tensor:
        """Full-resolution disparities (B, 2, H, W) (left, right; fractions of W) of image."""
        return upsample(self(image)[0], image.shape[-2:])


def upsample(disparity: torch.Tensor, size) -> torch.Tensor:
    """Bilinear upsampling (align_corners=False) of disparities (B, C, h, w) to size (H, W).

    Disparities are fractions of the width, so they need no rescaling with the size.
    """
    return F.interpolate(disparity, size=tuple(size), mode="bilinear", align_corners=False)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
