"""The stage of problem 2 (mono EKF): the Q2E data, figures 2c and 2e, and the numbers of 2f.

Figures: ``2c_simulation``, ``2e_predicted_measurements``, ``2e_estimated_positions``,
``2e_per_axis``, ``2_consistency`` (NEES and NIS over Monte Carlo runs) and ``2f_filters``
(the filters beyond the EKF against a reference posterior).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from common import plotting, process
from common.fly_figures import (
    figure_consistency,
    figure_mono_estimated_positions,
    figure_mono_predicted_measurements,
    plot_simulation,
)
from common.kalman import run_filter
from common.metrics import STATE_NAMES, posterior_std
from p2 import DATA_SEED, Q2_solution
from pset4.atomic import save_figure
from stages import Stage
from stages.fly import (
    FlyDataSet,
    compare_filters,
    consistency,
    course_simulation,
    per_axis_errors,
    prior_comparison,
    writes,
)

#: The course's data/Q2E_state.npy (99, 6) and Q2E_measurement.npy (99, 2), rows t = 1..99.
DATA = FlyDataSet("Q2E", Q2_solution, DATA_SEED, "p2")
#: Seed and size (by ``fast``) of the Monte Carlo consistency study.
MONTE_CARLO_SEED = 20
MONTE_CARLO_RUNS = {False: 200, True: 100}


def generate_data(force: bool = False, fast: bool = False) -> None:
    """Write data/Q2E_*.npy, the course's own files (``FlyDataSet.generate``; ``fast``
    changes nothing)."""
    DATA.generate(force)


def filter_data_set(states, measurements) -> tuple:
    """The filters of 2e on the data: ``(EKF outputs as Q2_solution.EKF returns them,
    prior_comparison)``; ``BadInputError`` for measurements the EKF cannot follow."""
    with DATA.must_filter():
        return (Q2_solution().EKF(measurements),
                prior_comparison(Q2_solution(), states, measurements))


def validate_inputs(fast: bool = False) -> None:
    """Read and check every input of :func:`make_figures` (the Q2E files, and that the EKF
    can follow the measurements); write nothing."""
    filter_data_set(*DATA.load())


def monte_carlo(model, runs: int, steps: int = 100, seed: int = MONTE_CARLO_SEED,
                sigma_0=None):
    """Simulate ``runs`` trajectories (x0 ~ N(p0, sigma_0)) and filter them in one batched call.

    The filter assumes the prior the states were drawn from; ``sigma_0`` defaults to the
    starter's P0. Returns ``(states (runs, steps-1, 6), result)`` with the FilterResult of
    t = 1..steps-1.
    """
    cov0 = process.DEFAULT_INITIAL_COV if sigma_0 is None else sigma_0
    rng = np.random.default_rng(seed)
    x0 = process.sample_initial_states(rng, runs, process.INITIAL_MEAN, cov0)
    states, observations = process.simulate(model, rng, steps, x0, batch=(runs,))
    result = run_filter(model, observations[:, 1:], process.INITIAL_MEAN, cov0)
    return states[:, 1:], result


def make_figures(fast: bool = False) -> dict:
    """Draw 2c, 2e, the consistency figure and the filters' comparison; return the numbers
    of 2f."""
    states, measurements = DATA.load()  # checked before anything is written
    (means, covs, obs_means, obs_covs), priors = filter_data_set(states, measurements)
    states_sim, observations_sim = course_simulation(Q2_solution, DATA_SEED, 100)
    save_figure(plot_simulation(states_sim, observations_sim), "2c_simulation")

    save_figure(figure_mono_predicted_measurements(measurements, obs_means, obs_covs),
                "2e_predicted_measurements")
    save_figure(figure_mono_estimated_positions(states, means, covs), "2e_estimated_positions")

    times = process.DT * np.arange(1, len(states) + 1)
    stds = posterior_std(covs)
    fig, axes = plt.subplots(6, 1, figsize=(8, 11), sharex=True)
    plotting.plot_axis_estimates(axes, times, states, means, stds, names=STATE_NAMES,
                                 units=("m",) * 3 + ("m/s",) * 3)
    axes[0].set_title("2e: mono EKF estimate ±2σ against the truth, per state axis")
    save_figure(fig, "2e_per_axis")

    runs = MONTE_CARLO_RUNS[fast]
    mc_states, mc_result = monte_carlo(Q2_solution, runs)
    nees, nis = consistency(mc_states, mc_result)
    times = process.DT * np.arange(1, len(nees["per_step"]) + 1)
    save_figure(figure_consistency(nees, nis, times,
                                   f"Mono EKF consistency over {runs} Monte Carlo runs"),
                "2_consistency")
    comparison = compare_filters(Q2_solution(), fast, "2f_filters",
                                 "Mono: mean NEES of each filter over Monte Carlo runs")

    return {
        **comparison,
        "data_run": per_axis_errors(states, means, covs),
        "prior_comparison": priors,
        "monte_carlo": per_axis_errors(mc_states, mc_result.means, mc_result.covs) | {"runs": runs},
        "nees": {k: v for k, v in nees.items() if k != "per_step"},
        "nis": {k: v for k, v in nis.items() if k != "per_step"},
    }


STAGE = Stage(
    name="p2",
    generate_data=generate_data,
    make_figures=make_figures,
    missing_inputs=lambda fast: DATA.missing(),
    validate_inputs=validate_inputs,
    writes=writes,
    headlines={"2f  mono EKF posterior std, x / z (m)":
               lambda m: f"{m['monte_carlo']['mean_std']['x']:.3f} / "
                         f"{m['monte_carlo']['mean_std']['z']:.3f}"},
)
