"""Benchmark: ``p1.problems.bilinear_sampler`` against a bare ``torch.nn.functional.grid_sample``.

Both run in this process, interleaved repeat by repeat, on the same image (B, C, H, W) =
(8, 3, 256, 512) and the same disparity field (up to 10 % of W): the sampler with its
input checks and gather, grid_sample (bilinear, zeros padding, align_corners=True) on the
equivalent precomputed grid (source column x + d W, source row y), so the memory access
pattern is the same. Each timing is one forward and one backward pass (gradients to the
image and to the disparity / grid); the table gives the median over the repeats in ms
and the ratio sampler / grid_sample. Goal: at most 1.2.

The sampler is a handful of memory-bound passes where grid_sample is one fused kernel, so
on a CPU shared with other jobs (load above the core count) its ratio grows: every pass
waits for its slowest thread. The table prints the torch thread count and the load.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from common.device import choose_device
from p1.problems import bilinear_sampler


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "mps":
        torch.mps.synchronize()


def _equivalent_grid(disp: torch.Tensor) -> torch.Tensor:
    """The grid_sample grid (B, H, W, 2) (align_corners=True) reading img[y, x + disp W]."""
    _, _, height, width = disp.shape
    columns = torch.arange(width, dtype=disp.dtype, device=disp.device)
    rows = torch.arange(height, dtype=disp.dtype, device=disp.device)
    x = 2.0 * (columns + disp[:, 0] * width) / (width - 1) - 1.0
    y = (2.0 * rows / (height - 1) - 1.0).view(1, height, 1).expand_as(x)
    return torch.stack([x, y], dim=-1)


def _medians(shape, repeats: int, device: torch.device) -> dict:
    """Median seconds of {("sampler" | "grid_sample", backward 0 | 1)}, interleaved repeats."""
    generator = torch.Generator().manual_seed(0)
    batch, _, height, width = shape
    img = torch.rand(shape, generator=generator).to(device).requires_grad_()
    disp = (0.1 * torch.rand((batch, 1, height, width), generator=generator)).to(device)
    grid = _equivalent_grid(disp).requires_grad_()
    disp.requires_grad_()
    upstream = torch.rand(shape, generator=generator).to(device)

    def sampler(backward: bool):
        out = bilinear_sampler(img, disp)
        if backward:
            out.backward(upstream)

    def baseline(backward: bool):
        out = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        if backward:
            out.backward(upstream)

    times = {(name, backward): [] for name in ("sampler", "grid_sample") for backward in (0, 1)}
    for function in (sampler, baseline):
        function(True)  # warm-up
    for _ in range(repeats):
        for backward in (0, 1):
            for function, name in ((sampler, "sampler"), (baseline, "grid_sample")):
                img.grad = disp.grad = grid.grad = None
                _sync(device)
                start = time.perf_counter()
                function(bool(backward))
                _sync(device)
                times[(name, backward)].append(time.perf_counter() - start)
    return {key: float(np.median(value)) for key, value in times.items()}


def run(fast: bool = False, device: torch.device | None = None):
    """Time both; return ``(table, numbers)``: median ms and the sampler / grid_sample ratios.

    On the CPU with several torch threads it measures twice: with the default thread count
    (keys without suffix) and with one thread (suffix ``_1thread``), restoring the count.
    """
    shape, repeats = ((2, 3, 128, 256), 5) if fast else ((8, 3, 256, 512), 15)
    device = device or choose_device()
    threads = torch.get_num_threads()
    configurations = [("", threads)]
    if device.type == "cpu" and threads > 1:
        configurations.append(("_1thread", 1))
    load = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    numbers = {"shape": list(shape), "device": str(device), "repeats": repeats,
               "torch_threads": threads, "load_average_1min": load}
    lines = [f"bilinear_sampler vs grid_sample at {tuple(shape)} on {device}, 1-min load "
             f"{load} (median of {repeats} interleaved repeats; goal: ratio <= 1.2 "
             "forward+backward)",
             f"{'threads':>7s} {'pass':20s} {'sampler ms':>11s} {'grid_sample ms':>15s} "
             f"{'ratio':>7s}"]
    for suffix, count in configurations:
        torch.set_num_threads(count)
        try:
            median = _medians(shape, repeats, device)
        finally:
            torch.set_num_threads(threads)
        for backward, key, name in ((1, "forward_backward", "forward + backward"),
                                    (0, "forward", "forward only")):
            sampler, baseline = median[("sampler", backward)], median[("grid_sample", backward)]
            numbers[f"sampler_{key}_ms{suffix}"] = 1e3 * sampler
            numbers[f"grid_sample_{key}_ms{suffix}"] = 1e3 * baseline
            numbers[f"ratio_{key}{suffix}"] = sampler / baseline
            lines.append(f"{count:7d} {name:20s} {1e3 * sampler:11.2f} {1e3 * baseline:15.2f} "
                         f"{sampler / baseline:6.2f}x")
    return "\n".join(lines), numbers


if __name__ == "__main__":
    print(run()[0])
