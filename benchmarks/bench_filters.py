"""Benchmark: per-step cost of the filters beyond the EKF, against filterpy's where there is one.

Each filter runs one trajectory of the mono problem (99 steps) in this process, interleaved
with its filterpy counterpart call by call (order alternating), so a load change of the
shared machine hits both; the table gives the median µs per step of each and the median
ratio of neighbouring calls with its spread (10th to 90th percentile). filterpy has an
ExtendedKalmanFilter and an UnscentedKalmanFilter; the iterated and inverse-depth
filters are timed against filterpy's EKF (their cost over the plain EKF's).
"""

from __future__ import annotations

import functools
import time

import numpy as np

from common import process
from common.filters import FILTERS
from p2 import Q2_solution

COV0 = np.diag([0.01, 0.01, 0.01, 0.02, 0.02, 0.02])  # filterpy's UKF needs P0 > 0


def _filterpy_ekf(z):
    from filterpy.kalman import ExtendedKalmanFilter

    model = Q2_solution
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=2)
    ekf.x, ekf.P = process.INITIAL_MEAN.copy(), COV0.copy()
    ekf.F, ekf.Q = model.system_matrix(), model.process_noise_covariance()
    ekf.R = model.observation_noise_covariance()
    for zt in z:
        ekf.predict()
        ekf.update(zt, model.observation_state_jacobian, model.observation)


def _filterpy_ukf(z):
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    model = Q2_solution
    A = model.system_matrix()
    points = MerweScaledSigmaPoints(6, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(6, 2, process.DT, model.observation, lambda x, dt: A @ x, points)
    ukf.x, ukf.P = process.INITIAL_MEAN.copy(), COV0.copy()
    ukf.Q, ukf.R = model.process_noise_covariance(), model.observation_noise_covariance()
    for zt in z:
        ukf.predict()
        ukf.update(zt)


def _time(function) -> float:
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def run(fast: bool = False):
    """Time the filters; return ``(table, numbers)``: µs per step and ratios to filterpy."""
    repeats = 5 if fast else 30
    rng = np.random.default_rng(0)
    _, z = process.simulate(Q2_solution(), rng, 100, process.INITIAL_MEAN)
    z = z[1:]
    steps = len(z)
    pairs = {"ekf": _filterpy_ekf, "iekf": _filterpy_ekf, "ukf": _filterpy_ukf,
             "inverse_depth": _filterpy_ekf}
    numbers, rows = {}, []
    for name, run_one in FILTERS.items():
        ours = functools.partial(run_one, Q2_solution(), z, process.INITIAL_MEAN, COV0)
        theirs = functools.partial(pairs[name], z)
        ours(), theirs()  # warm up
        ours_t, theirs_t, ratios = [], [], []
        for r in range(repeats):
            if r % 2 == 0:
                a, b = _time(ours), _time(theirs)
            else:
                b, a = _time(theirs), _time(ours)
            ours_t.append(a)
            theirs_t.append(b)
            ratios.append(a / b)
        lo, mid, hi = np.percentile(ratios, [10, 50, 90])
        us, ref_us = 1e6 * np.median(ours_t) / steps, 1e6 * np.median(theirs_t) / steps
        numbers[f"{name}_us_per_step"] = us
        numbers[f"{name}_filterpy_us_per_step"] = ref_us
        numbers[f"{name}_over_filterpy"] = float(mid)
        rows.append((name, pairs[name].__name__.lstrip("_"), us, ref_us, mid, lo, hi))
    lines = [f"Filters beyond the EKF, one mono trajectory of {steps} steps ({repeats} interleaved "
             f"repeats)",
             f"{'filter':14s} {'against':14s} {'µs/step':>9s} {'filterpy':>9s} "
             f"{'ratio':>6s} {'spread (p10-p90)':>17s}"]
    lines += [f"{n:14s} {ref:14s} {us:9.1f} {ref_us:9.1f} {mid:6.2f} {lo:8.2f} - {hi:.2f}"
              for n, ref, us, ref_us, mid, lo, hi in rows]
    return "\n".join(lines), numbers


if __name__ == "__main__":
    print(run()[0])
