"""The filters of :mod:`common.filters` against the Rao-Blackwellised reference.

:func:`compare` simulates Monte Carlo runs whose x_0 is drawn from the filters' own prior
N(p0, P0) (a consistency test judges a filter against the model it assumes), filters
them with every filter under one model (mono ``Q2_solution`` or stereo ``Q3_solution``),
and runs the
reference (:func:`common.reference.rao_blackwellised_filter`) in independent replicas on
the first runs. It returns a plain dict; :func:`plot_comparison` draws it.
"""

from __future__ import annotations

import time

import numpy as np

from common import process
from common.consistency import consistency_summary, normalized_squared
from common.filters import FILTERS
from common.reference import monte_carlo_fraction, rao_blackwellised_filter

#: By ``fast``: Monte Carlo runs of the filters; runs, particles and replicas of the reference.
SIZES = {False: {"runs": 200, "reference_runs": 64, "particles": 400, "replicas": 2},
         True: {"runs": 40, "reference_runs": 4, "particles": 200, "replicas": 2}}
SEED, REFERENCE_SEED = 1900, 1901


def _position_rmse(means, states):
    """RMSE (3,) over runs and steps of the position axes."""
    return np.sqrt(np.mean((means[..., :3] - states[..., :3]) ** 2, axis=(0, 1)))


def compare(model, fast: bool = False, seed: int = SEED) -> dict:
    """Every filter of one problem against the reference: a JSON-ready dict.

    ``model`` is problem 2's or 3's model object (``Q2_solution()`` or ``Q3_solution()``:
    A, Q, h, H, R as its methods); it simulates the runs and every filter uses it. Returns
    ``reference_mc_fraction`` (x, y, z): one reference run's Monte Carlo variance over its
    MSE (:func:`common.reference.monte_carlo_fraction`), ``reference_rmse`` (x, y, z) m (of
    the replicas' average, the yardstick), ``reference_us_per_step``, ``sizes`` and
    ``filters.<name>`` with ``rmse_over_reference`` (x, y, z) on the reference's runs,
    ``nees_fraction_in_band``, ``nis_fraction_in_band`` (95 % band of the per-step mean
    over all runs), ``nees_mean``, ``us_per_step`` (the batched filter's wall time per
    trajectory step) and ``nees_per_step`` (list, for the figure).
    """
    sizes = SIZES[bool(fast)]
    rng = np.random.default_rng(seed)
    mean0, cov0 = process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV
    x0 = process.sample_initial_states(rng, sizes["runs"], mean0, cov0)
    states, z = process.simulate(model, rng, 100, x0, batch=(sizes["runs"],))
    states, z = states[:, 1:], z[:, 1:]
    k = sizes["reference_runs"]
    start = time.perf_counter()
    replicas = np.stack([
        rao_blackwellised_filter(model, z[:k], mean0, cov0, sizes["particles"],
                                 seed=np.random.SeedSequence([REFERENCE_SEED, r])).means
        for r in range(sizes["replicas"])])
    reference_cost = (time.perf_counter() - start) / (sizes["replicas"] * z[:k, :, 0].size)
    reference_rmse = _position_rmse(replicas.mean(axis=0), states[:k])
    out = {"reference_mc_fraction": monte_carlo_fraction(replicas, states[:k])[:3].tolist(),
           "reference_rmse": reference_rmse.tolist(),
           "reference_us_per_step": 1e6 * reference_cost, "sizes": dict(sizes), "filters": {}}
    for name, run in FILTERS.items():
        start = time.perf_counter()
        result = run(model, z, mean0, cov0)
        cost = (time.perf_counter() - start) / z[..., 0].size
        nees = consistency_summary(normalized_squared(states - result.means, result.covs), 6)
        nis = consistency_summary(result.nis, z.shape[-1])
        out["filters"][name] = {
            "rmse_over_reference": (_position_rmse(result.means[:k], states[:k])
                                    / reference_rmse).tolist(),
            "nees_fraction_in_band": nees["fraction_in_band"],
            "nis_fraction_in_band": nis["fraction_in_band"],
            "nees_mean": nees["mean"], "nees_band": list(nees["band"]),
            "us_per_step": 1e6 * cost,
            "nees_per_step": nees["per_step"].tolist()}
    return out


def goal_met(entry: dict, name: str, rmse_limit: float = 1.05, band: float = 0.9,
             cost_limit: float = 5.0) -> bool:
    """Whether filter ``name`` of ``entry`` (:func:`compare`) has RMSE within ``rmse_limit``
    of the reference on every axis, its NEES in band on ``band`` of the steps and a cost
    per step within ``cost_limit`` times the EKF's."""
    f, ekf = entry["filters"][name], entry["filters"]["ekf"]
    return (max(f["rmse_over_reference"]) <= rmse_limit and f["nees_fraction_in_band"] >= band
            and f["us_per_step"] <= cost_limit * ekf["us_per_step"])


def plot_comparison(ax, entry: dict, title: str):
    """Per-step mean NEES of every filter of one problem (:func:`compare`'s ``entry``) with
    the 95 % band (grey) on ``ax``, titled ``title``; returns the lines drawn."""
    drawn = []
    lo, hi = next(iter(entry["filters"].values()))["nees_band"]
    top = 20 * hi  # a diverging filter leaves the axes (its legend says so)
    for name, f in entry["filters"].items():
        times = process.DT * np.arange(1, len(f["nees_per_step"]) + 1)
        ratio = max(f["rmse_over_reference"])
        peak = max(f["nees_per_step"])
        note = f", peak {peak:.2g} off the axes" if peak > top else ""
        drawn += ax.plot(times, f["nees_per_step"], lw=1.0,
                         label=f"{name}: {100 * f['nees_fraction_in_band']:.0f} % of steps in "
                               f"band, RMSE ≤ {ratio:.2f}× reference{note}")
    ax.axhspan(lo, hi, color="0.85", zorder=0, label="95 % band of the mean NEES")
    ax.set_yscale("log")
    ax.set_ylim(lo / 2, top)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mean NEES over the runs (dimension 6)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="x-small")
    return drawn
