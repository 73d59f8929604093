"""Benchmark: the batched EKF of problem 2 against filterpy's ExtendedKalmanFilter.

Both run in this process on the same simulated measurements; the table gives
microseconds per filter step (one predict and one update of one trajectory) and the
speed-up over filterpy. The batched filter returns views of its time-major storage;
one row adds the copy to C order that a caller who needs contiguous arrays would make.
Needs filterpy (the ``dev`` extra) only when run.
"""

from __future__ import annotations

import time

import numpy as np

from common import process
from p2 import Q2_solution


def _median_seconds(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _filterpy_run(observations) -> None:
    from filterpy.kalman import ExtendedKalmanFilter

    model = Q2_solution
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=2)
    ekf.x, ekf.P = process.INITIAL_MEAN.copy(), process.DEFAULT_INITIAL_COV.copy()
    ekf.F, ekf.Q = model.system_matrix(), model.process_noise_covariance()
    ekf.R = model.observation_noise_covariance()
    for z in observations:
        ekf.predict()
        ekf.update(z, model.observation_state_jacobian, model.observation)


def run(fast: bool = False):
    """Time the filters; return ``(table, numbers)`` with µs per step and speed-ups."""
    runs, subset, repeats = (1000, 5, 3) if fast else (10000, 20, 5)
    rng = np.random.default_rng(0)
    x0 = process.sample_initial_states(rng, runs)
    _, observations = process.simulate(Q2_solution, rng, 100, x0, batch=(runs,))
    z = observations[:, 1:]
    steps = z.shape[1]
    ekf = Q2_solution()

    batched = _median_seconds(lambda: ekf.EKF(z), repeats) / (runs * steps)
    # The batched results are views of time-major storage; copying them to C order is extra.
    batched_copied = _median_seconds(
        lambda: [np.ascontiguousarray(x) for x in ekf.EKF(z)], repeats) / (runs * steps)
    single = _median_seconds(lambda: ekf.EKF(z[0]), repeats * 4) / steps
    reference = _median_seconds(lambda: [_filterpy_run(z[b]) for b in range(subset)],
                                repeats) / (subset * steps)
    numbers = {
        "filterpy_us_per_step": 1e6 * reference,
        "batched_us_per_step": 1e6 * batched,
        "single_us_per_step": 1e6 * single,
        "batched_copied_us_per_step": 1e6 * batched_copied,
        "batched_speedup": reference / batched,
        "single_speedup": reference / single,
        "batched_runs": runs,
    }
    rows = [
        ("filterpy ExtendedKalmanFilter", f"{subset} trajectories", reference, 1.0),
        ("pset4 EKF, batched", f"{runs} trajectories", batched, reference / batched),
        ("  + results copied to C order", f"{runs} trajectories", batched_copied,
         reference / batched_copied),
        ("pset4 EKF, one trajectory", "1 trajectory", single, reference / single),
    ]
    lines = [f"EKF of problem 2, {steps} steps per trajectory (median of {repeats} repeats)",
             f"{'filter':32s} {'workload':18s} {'µs/step':>10s} {'speed-up':>9s}"]
    lines += [f"{name:32s} {work:18s} {1e6 * seconds:10.2f} {ratio:8.1f}x"
              for name, work, seconds, ratio in rows]
    return "\n".join(lines), numbers


if __name__ == "__main__":
    print(run()[0])
