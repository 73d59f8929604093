"""Benchmark: ``p1.problems.bilinear_sampler`` against a bare ``torch.nn.functional.grid_sample``.

Both run in this process on the same image (B, C, H, W) = (8, 3, 256, 512) and the same
disparity field (up to 10 % of W): the sampler with its input checks and its grid built
from the disparity, grid_sample (bilinear, zeros padding, align_corners=True) on the
equivalent grid precomputed outside the timing (source column x + d (W - 1), source row y).
Each timing is one forward and one backward pass (gradients to the image and to the
disparity / grid), or the forward pass alone. Goal (``GOAL``): forward + backward at most
1.05 times grid_sample, at one thread and at the default thread count; the table flags a
median ratio above it.

The two are interleaved call by call (their order alternating from repeat to repeat), and
each repeat gives one ratio sampler / grid_sample of two neighbouring calls, so a load
change of this shared machine hits both; the table gives the median ms of each and the
median ratio with its spread (10th to 90th percentile of the per-repeat ratios).

The sampler is grid_sample itself (the same forward and backward kernels, on a grid of
the same size) plus four small passes over the (B, H, W) field: the grid from the
disparity (addcmul, nan_to_num, the y plane) and the disparity gradient from the grid's (one
multiply by 2 (W - 1) / P). Those passes are its whole excess over grid_sample, so its ratio
stays above 1.0 (about 1.1 - 1.2 on an idle 2-core machine); ``profile`` (or
``python -m benchmarks.bench_sampler --profile``) gives the per-op times of both side by
side. On a CPU shared with other jobs (load above the core count) each extra
multi-threaded pass can wait for a descheduled thread: the ratio grows with the load at
two threads. The table prints the torch thread count and the load.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from p1.problems import bilinear_sampler
from pset4.device import choose_device

#: The goal: the sampler's forward + backward at most this many times a bare grid_sample's.
GOAL = 1.05


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "mps":
        torch.mps.synchronize()


def _equivalent_grid(disp: torch.Tensor) -> torch.Tensor:
    """The grid_sample grid (B, H, W, 2) (align_corners=True) reading img[y, x + disp (W - 1)]:
    the starter's recipe, 2 (x / (W - 1) + disp) - 1."""
    _, _, height, width = disp.shape
    columns = torch.arange(width, dtype=disp.dtype, device=disp.device)
    rows = torch.arange(height, dtype=disp.dtype, device=disp.device)
    x = 2.0 * (columns + disp[:, 0] * (width - 1)) / (width - 1) - 1.0
    y = (2.0 * rows / (height - 1) - 1.0).view(1, height, 1).expand_as(x)
    return torch.stack([x, y], dim=-1)


def _passes(shape, device: torch.device):
    """``(img, disp, grid, sampler, baseline)``: the inputs (seeded; disparities up to 10 %
    of W; img, disp and grid require grad) and the two timed functions ``f(backward)``, one
    pass each (forward, then backward of a fixed random upstream gradient if ``backward``)."""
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

    return img, disp, grid, sampler, baseline


def _timings(shape, repeats: int, device: torch.device) -> dict:
    """Seconds per call of {("sampler" | "grid_sample", backward 0 | 1): [repeats]},
    interleaved call by call, the order alternating between repeats."""
    img, disp, grid, sampler, baseline = _passes(shape, device)
    functions = [(sampler, "sampler"), (baseline, "grid_sample")]
    times = {(name, backward): [] for name in ("sampler", "grid_sample") for backward in (0, 1)}
    for function, _ in functions:
        function(True)  # warm-up
    for repeat in range(repeats):
        for backward in (0, 1):
            for function, name in functions[:: 1 if repeat % 2 == 0 else -1]:
                img.grad = disp.grad = grid.grad = None
                _sync(device)
                start = time.perf_counter()
                function(bool(backward))
                _sync(device)
                times[(name, backward)].append(time.perf_counter() - start)
    return times


def run(fast: bool = False, device: torch.device | None = None):
    """Time both; return ``(table, numbers)``: median ms, the median sampler / grid_sample
    ratio of the repeats and its 10th / 90th percentiles (``ratio_*_p10``, ``ratio_*_p90``).

    On the CPU with several torch threads it measures twice: with the default thread count
    (keys without suffix) and with one thread (suffix ``_1thread``), restoring the count.
    """
    shape, repeats = ((2, 3, 128, 256), 5) if fast else ((8, 3, 256, 512), 21)
    device = device or choose_device()
    threads = torch.get_num_threads()
    configurations = [("", threads)]
    if device.type == "cpu" and threads > 1:
        configurations.append(("_1thread", 1))
    load = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    numbers = {"shape": list(shape), "device": str(device), "repeats": repeats,
               "torch_threads": threads, "load_average_1min": load}
    lines = [f"bilinear_sampler vs grid_sample at {tuple(shape)} on {device}, 1-min load "
             f"{load} ({repeats} interleaved repeats; goal: forward + backward ratio <= "
             f"{GOAL})",
             f"{'threads':>7s} {'pass':20s} {'sampler ms':>11s} {'grid_sample ms':>15s} "
             f"{'ratio':>7s} {'(p10 - p90)':>14s}"]
    for suffix, count in configurations:
        torch.set_num_threads(count)
        try:
            times = _timings(shape, repeats, device)
        finally:
            torch.set_num_threads(threads)
        for backward, key, name in ((1, "forward_backward", "forward + backward"),
                                    (0, "forward", "forward only")):
            sampler = np.asarray(times[("sampler", backward)])
            baseline = np.asarray(times[("grid_sample", backward)])
            ratios = sampler / baseline
            median, p10, p90 = (float(v) for v in np.percentile(ratios, [50, 10, 90]))
            numbers[f"sampler_{key}_ms{suffix}"] = 1e3 * float(np.median(sampler))
            numbers[f"grid_sample_{key}_ms{suffix}"] = 1e3 * float(np.median(baseline))
            numbers[f"ratio_{key}{suffix}"] = median
            numbers[f"ratio_{key}_p10{suffix}"] = p10
            numbers[f"ratio_{key}_p90{suffix}"] = p90
            missed = backward and median > GOAL
            numbers[f"goal_met_{key}{suffix}"] = not missed if backward else None
            lines.append(f"{count:7d} {name:20s} {1e3 * np.median(sampler):11.2f} "
                         f"{1e3 * np.median(baseline):15.2f} {median:6.3f}x "
                         f"({p10:.2f} - {p90:.2f})" + (f"  MISSED the goal {GOAL}" if missed
                                                       else ""))
    return "\n".join(lines), numbers


def profile(fast: bool = False, threads: int = 1, repeats: int = 5):
    """Where the time goes: torch's CPU profiler over ``repeats`` forward + backward passes
    of each, at ``threads`` torch threads, on the CPU. Returns ``(table, numbers)``:
    ``numbers[name][op]`` = (self ms per pass, calls per pass) for ``name`` in
    ``("sampler", "grid_sample")``; the table lists every op above 1 % of either total.

    Self times are wall time inside each op (the profiler's own overhead included, a few
    us per op), so they add up to the pass's time; compare the two columns side by side,
    not with :func:`run`'s medians.
    """
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    shape = (2, 3, 128, 256) if fast else (8, 3, 256, 512)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        img, disp, grid, sampler, baseline = _passes(shape, torch.device("cpu"))
        numbers = {}
        for name, function in (("sampler", sampler), ("grid_sample", baseline)):
            function(True)  # warm-up
            with torch_profile(activities=[ProfilerActivity.CPU]) as recorded:
                for _ in range(repeats):
                    img.grad = disp.grad = grid.grad = None
                    function(True)
            numbers[name] = {event.key: (event.self_cpu_time_total / 1e3 / repeats,
                                         event.count / repeats)
                             for event in recorded.key_averages()}
    finally:
        torch.set_num_threads(previous)
    totals = {name: sum(ms for ms, _ in ops.values()) for name, ops in numbers.items()}
    shown = sorted({op for name, ops in numbers.items() for op, (ms, _) in ops.items()
                    if ms >= 0.01 * totals[name]},
                   key=lambda op: -max(numbers[name].get(op, (0, 0))[0] for name in numbers))
    lines = [f"self CPU ms per forward + backward pass at {shape}, {threads} thread(s), "
             f"{repeats} passes each (ops above 1 % of either total)",
             f"{'op':44s} {'sampler ms (calls)':>20s} {'grid_sample ms (calls)':>24s}"]
    for op in shown:
        cells = []
        for name, width in (("sampler", 20), ("grid_sample", 24)):
            ms, calls = numbers[name].get(op, (0.0, 0.0))
            cells.append(f"{ms:.2f} ({calls:g})".rjust(width))
        lines.append(f"{op[:44]:44s} {cells[0]} {cells[1]}")
    lines.append(f"{'total':44s} {totals['sampler']:20.2f} {totals['grid_sample']:24.2f}")
    return "\n".join(lines), numbers


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="bilinear_sampler against a bare grid_sample "
                                     "at (8, 3, 256, 512): ratios measured side by side")
    parser.add_argument("--profile", action="store_true",
                        help="per-op CPU time of both at one thread instead of the ratios")
    parser.add_argument("--fast", action="store_true", help="a small, quick configuration")
    args = parser.parse_args()
    print(profile(fast=args.fast)[0] if args.profile else run(fast=args.fast)[0])
