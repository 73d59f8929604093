"""The stage of problem 3 (stereo EKF): the Q3D data, figures 3d and the comparisons of 3e.

Figures: ``3d_predicted_measurements``, ``3d_estimated_positions`` (the data set Q3D),
``3_mono_vs_stereo_std``, ``3_consistency``, ``3_pf_rmse`` (against a bootstrap particle
filter) and ``3_filters`` (the filters beyond the EKF), on simulated Monte Carlo runs.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from common import process
from common.fly_figures import (
    figure_consistency,
    figure_estimated_positions,
    figure_predicted_measurements,
)
from common.kalman import run_filter
from common.metrics import STATE_NAMES, by_axis, posterior_std, rmse
from common.particle import bootstrap_filter
from p2 import Q2_solution
from p3 import DATA_SEED, Q3_solution
from pset4.atomic import save_figure
from stages import Stage
from stages.fly import FlyDataSet, compare_filters, consistency, prior_comparison, writes

#: The course's data/Q3D_state.npy (99, 6) and Q3D_measurement.npy (99, 3), rows t = 1..99.
DATA = FlyDataSet("Q3D", Q3_solution, DATA_SEED, "p3")


#: Steps simulated for the Monte Carlo runs (t = 0..99), and the seeds of the Monte Carlo
#: trajectories and of the particle filter.
STEPS = 100
MONTE_CARLO_SEED = 3100
PARTICLE_SEED = 3200
#: By ``fast`` (False: the full run, True: CI and notebooks): EKF Monte Carlo runs;
#: particle-filter runs (a subset of them) and particles; runs with a second
#: particle-filter replica (the particle filter's own Monte Carlo error).
MONTE_CARLO_RUNS = {False: 200, True: 100}
PARTICLE_RUNS = {False: 32, True: 4}
PARTICLES = {False: 20_000, True: 2_000}
CHECK_RUNS = {False: 8, True: 2}


def generate_data(force: bool = False, fast: bool = False, directory=None) -> None:
    """Write Q3D_*.npy into ``directory`` (default data/), the course's own files
    (``FlyDataSet.generate``; ``fast`` changes nothing)."""
    DATA.generate(force, directory)


def filter_data_set(states, measurements, directory=None) -> tuple:
    """The filters of 3d on the data: ``((mono, stereo) of run_ekfs, prior_comparison)``;
    ``BadInputError`` naming the measurement file for measurements they cannot follow."""
    with DATA.must_filter(directory):
        return run_ekfs(measurements), prior_comparison(Q3_solution(), states, measurements)


def validate_inputs(fast: bool = False, directory=None) -> None:
    """Read and check every input of :func:`make_figures` (the Q3D files, and that the EKFs
    can follow the measurements); write nothing."""
    filter_data_set(*DATA.load(directory), directory)


def in_front(states: np.ndarray) -> np.ndarray:
    """Mask (...) of states (..., 6) in front of the camera (z > 0), where h is defined (the
    particle filter's support)."""
    return states[..., 2] > 0


def simulate_runs(runs: int, seed: int = MONTE_CARLO_SEED, steps: int = STEPS):
    """Simulate ``runs`` stereo trajectories from x_0 ~ N(INITIAL_MEAN, DEFAULT_INITIAL_COV),
    the prior the filters assume.

    Returns ``(states (runs, steps-1, 6), measurements (runs, steps-1, 3))`` of t = 1..steps-1.
    The mono problem's measurements of the same runs are ``measurements[..., :2]`` (the
    left image): noise of covariance diag(5, 5), the same draws the stereo filter sees.
    """
    rng = np.random.default_rng(seed)
    initial = process.sample_initial_states(rng, runs)
    states, measurements = process.simulate(Q3_solution(), rng, steps, initial, batch=(runs,))
    return states[:, 1:], measurements[:, 1:]


def run_ekfs(measurements):
    """Mono and stereo EKF on the same stereo measurements (..., N, 3): ``(mono, stereo)``.

    Both are :class:`common.kalman.FilterResult`; mono sees only (u_L, v_L).
    """
    mean0, cov0 = process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV
    stereo = run_filter(Q3_solution(), measurements, mean0, cov0)
    mono = run_filter(Q2_solution(), measurements[..., :2], mean0, cov0)
    return mono, stereo


def run_particle_filters(measurements, particles: int, seed: int = PARTICLE_SEED,
                         replica: int = 0, progress: bool = True):
    """Bootstrap particle filters, mono and stereo, on measurements (B, N, 3): ``(mono, stereo)``.

    Both are :class:`common.particle.ParticleResult`. ``replica`` k > 0 gives filters
    statistically independent of replica 0 (other streams of the same ``seed``), to
    measure the particle filter's own Monte Carlo error.
    """
    mean0, cov0 = process.INITIAL_MEAN, process.DEFAULT_INITIAL_COV
    seeds = np.random.SeedSequence([seed, replica]).spawn(2)
    mono = bootstrap_filter(Q2_solution(), measurements[..., :2], mean0, cov0, particles,
                            seed=seeds[0], support=in_front, progress=progress)
    stereo = bootstrap_filter(Q3_solution(), measurements, mean0, cov0, particles,
                              seed=seeds[1], support=in_front, progress=progress)
    return mono, stereo


def particle_filter_variance(first, second) -> np.ndarray:
    """Monte Carlo variance of a particle filter's mean, per axis (6,), from two replicas.

    ``first``, ``second``: means (runs, N, 6) of independent replicas on the same data.
    Each replica's mean is the posterior mean plus an independent error of variance V,
    so E[(a - b)²] = 2 V; returns mean((a - b)²) / 2 over runs and steps. A filter's MSE
    against the truth is then the optimal (posterior-mean) MSE plus V.
    """
    return np.mean((first - second) ** 2, axis=(0, 1)) / 2.0


def _summary_metrics(summary: dict) -> dict:
    return {key: summary[key] for key in ("mean", "fraction_in_band", "band", "dim", "runs")}


def particle_filter_study(states, measurements, ekf_means: dict, particles: int,
                          check_runs: int):
    """EKF against the bootstrap particle filter on the same runs, mono and stereo.

    ``states`` (B, N, 6) and stereo ``measurements`` (B, N, 3); ``ekf_means``: {"mono",
    "stereo"} -> (B, N, 6) EKF means on those runs. A second, independent replica of
    each particle filter on the first ``check_runs`` runs measures the particle filter's
    own Monte Carlo variance V (:func:`particle_filter_variance`): its MSE is the optimal
    MSE plus V, so V / MSE is the fraction of the particle filter's MSE that is its own
    sampling error. Returns ``(curves, metrics)``: curves maps "mono EKF", "mono PF",
    "stereo EKF", "stereo PF" to RMSE over runs per step (N, 6); metrics holds, per
    filter, ``pf_rmse_*``, ``ekf_over_pf_rmse_*``, ``pf_min_effective_size_*`` (all B
    runs) and ``pf_relative_mc_variance_*`` (V / the PF's MSE, on the check runs).
    """
    first = dict(zip(("mono", "stereo"), run_particle_filters(measurements, particles)))
    second = dict(zip(("mono", "stereo"),
                      run_particle_filters(measurements[:check_runs], particles, replica=1)))
    curves, metrics = {}, {"pf_runs": len(states), "pf_particles": particles,
                           "pf_check_runs": check_runs}
    truth = states[:check_runs]
    for name in ("mono", "stereo"):
        pf, ekf = first[name].means, ekf_means[name]
        curves[f"{name} EKF"] = rmse(ekf - states, axis=0)
        curves[f"{name} PF"] = rmse(pf - states, axis=0)
        metrics[f"pf_rmse_{name}"] = by_axis(rmse(pf - states))
        metrics[f"ekf_over_pf_rmse_{name}"] = by_axis(rmse(ekf - states) / rmse(pf - states))
        metrics[f"pf_min_effective_size_{name}"] = float(first[name].effective_sizes.min())
        a, b = pf[:check_runs], second[name].means
        variance = particle_filter_variance(a, b)
        metrics[f"pf_relative_mc_variance_{name}"] = by_axis(variance / rmse(a - truth) ** 2)
    return curves, metrics


def figure_mono_vs_stereo_std(times, mono_covs, stereo_covs, mono_mc=None, stereo_mc=None,
                              mc_times=None):
    """Posterior std of x, y, z over time, mono vs stereo on the same trajectory, one scale;
    ``times`` (N,) s of the data run, ``mc_times`` (T,) s of the Monte Carlo means (default
    ``times``: the data file may hold another number of rows than the simulated runs)."""
    mc_times = times if mc_times is None else mc_times
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True, constrained_layout=True)
    mono_std, stereo_std = posterior_std(mono_covs), posterior_std(stereo_covs)
    for k, ax in enumerate(axes):
        ax.semilogy(times, mono_std[:, k], color="tab:orange", lw=1.5, label="mono EKF")
        ax.semilogy(times, stereo_std[:, k], color="tab:blue", lw=1.5, label="stereo EKF")
        if mono_mc is not None:
            ax.semilogy(mc_times, mono_mc[:, k], color="tab:orange", lw=1.0, ls=":",
                        label="mono, mean over Monte Carlo runs")
            ax.semilogy(mc_times, stereo_mc[:, k], color="tab:blue", lw=1.0, ls=":",
                        label="stereo, mean over Monte Carlo runs")
        ax.set_title(f"posterior std of {STATE_NAMES[k]}")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("standard deviation (m, log scale)")
    axes[0].legend(loc="upper right", fontsize="small")
    fig.suptitle("Mono vs stereo on the same trajectory (data set 3d; the mono filter sees "
                 "the left image only)")
    return fig


def figure_pf_rmse(times, curves: dict, runs: int, particles: int):
    """Position RMSE over time (over runs) per axis: EKF vs particle filter, mono and stereo.

    ``curves``: label -> (N, 6) RMSE; labels "mono EKF", "mono PF", "stereo EKF", "stereo PF".
    """
    styles = {"mono EKF": ("tab:orange", "-"), "mono PF": ("tab:red", "--"),
              "stereo EKF": ("tab:blue", "-"), "stereo PF": ("tab:cyan", "--")}
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True, constrained_layout=True)
    for k, ax in enumerate(axes):
        for label, curve in curves.items():
            color, ls = styles[label]
            ax.semilogy(times, curve[:, k], color=color, ls=ls, lw=1.3, label=label)
        if all(label in curves for label in styles):
            total = {label: rmse(curve)[k] for label, curve in curves.items()}
            ax.set_title(f"RMSE of {STATE_NAMES[k]}; EKF/PF: mono "
                         f"{total['mono EKF'] / total['mono PF']:.2f}, stereo "
                         f"{total['stereo EKF'] / total['stereo PF']:.2f}", fontsize="medium")
        else:
            ax.set_title(f"RMSE of {STATE_NAMES[k]}")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("RMSE over runs (m, log scale)")
    axes[0].legend(loc="upper right", fontsize="small")
    fig.suptitle(f"EKF vs bootstrap particle filter ({particles:,} particles) on the same "
                 f"{runs} simulated trajectories")
    return fig


def make_figures(fast: bool = False, data_dir=None, figure_dir=None) -> dict:
    """Draw the figures of problem 3 and return its metrics (stage "p3" of ``pset4 figures``).

    The 3d figures use ``data/Q3D_*.npy``; the comparisons use ``MONTE_CARLO_RUNS``
    simulated trajectories (the particle filters the first ``PARTICLE_RUNS`` of them).
    """
    runs, pf_runs = MONTE_CARLO_RUNS[fast], PARTICLE_RUNS[fast]
    check_runs, particles = CHECK_RUNS[fast], PARTICLES[fast]

    print("  p3: stereo and mono EKF on the 3d data set", flush=True)
    states, measurements = DATA.load(data_dir)
    times = process.DT * np.arange(1, len(states) + 1)
    (mono, stereo), priors = filter_data_set(states, measurements, data_dir)
    save_figure(figure_predicted_measurements(measurements, stereo.predicted_obs_means,
                                              stereo.predicted_obs_covs),
                "3d_predicted_measurements", figure_dir)
    save_figure(figure_estimated_positions(states, stereo.means, stereo.covs),
                "3d_estimated_positions", figure_dir)

    print(f"  p3: Monte Carlo, {runs} trajectories, mono and stereo EKF", flush=True)
    mc_states, mc_meas = simulate_runs(runs)
    mc_times = process.DT * np.arange(1, mc_meas.shape[-2] + 1)  # the runs' own steps
    mc_mono, mc_stereo = run_ekfs(mc_meas)
    save_figure(figure_mono_vs_stereo_std(times, mono.covs, stereo.covs,
                                          posterior_std(mc_mono.covs).mean(axis=0),
                                          posterior_std(mc_stereo.covs).mean(axis=0), mc_times),
                "3_mono_vs_stereo_std", figure_dir)
    nees, nis = consistency(mc_states, mc_stereo)
    save_figure(figure_consistency(nees, nis, mc_times, f"Stereo EKF consistency over "
                                   f"{nees['runs']} Monte Carlo runs"),
                "3_consistency", figure_dir)

    stereo_rmse, mono_rmse = rmse(mc_stereo.means - mc_states), rmse(mc_mono.means - mc_states)
    stereo_std = posterior_std(mc_stereo.covs).mean(axis=(0, 1))
    mono_std = posterior_std(mc_mono.covs).mean(axis=(0, 1))
    stereo_var = np.diagonal(mc_stereo.covs, axis1=-2, axis2=-1)
    mono_var = np.diagonal(mc_mono.covs, axis1=-2, axis2=-1)

    print(f"  p3: bootstrap particle filters, {pf_runs} of those trajectories, "
          f"{particles:,} particles, and a second replica on {check_runs} of them", flush=True)
    curves, pf_metrics = particle_filter_study(mc_states[:pf_runs], mc_meas[:pf_runs],
                                               {"mono": mc_mono.means[:pf_runs],
                                                "stereo": mc_stereo.means[:pf_runs]},
                                               particles, check_runs)
    save_figure(figure_pf_rmse(mc_times, curves, pf_runs, particles), "3_pf_rmse", figure_dir)
    comparison = compare_filters(Q3_solution(), fast, "3_filters",
                                 "Stereo: mean NEES of each filter over Monte Carlo runs",
                                 figure_dir)

    return {
        **comparison,
        "monte_carlo_runs": runs,
        "steps": int(mc_states.shape[1]),
        "stereo_rmse": by_axis(stereo_rmse),
        "stereo_mean_std": by_axis(stereo_std),
        "mono_rmse": by_axis(mono_rmse),
        "mono_mean_std": by_axis(mono_std),
        "mono_over_stereo_rmse": by_axis(mono_rmse / stereo_rmse),
        "mono_over_stereo_mean_std": by_axis(mono_std / stereo_std),
        "stereo_rms_std": by_axis(np.sqrt(np.mean(stereo_var, axis=(0, 1)))),
        "mono_rms_std": by_axis(np.sqrt(np.mean(mono_var, axis=(0, 1)))),
        "stereo_nees": _summary_metrics(nees),
        "stereo_nis": _summary_metrics(nis),
        "prior_comparison": priors,
        **pf_metrics,
    }


STAGE = Stage(
    name="p3",
    generate_data=generate_data,
    make_figures=make_figures,
    missing_inputs=lambda fast: DATA.missing(),
    validate_inputs=validate_inputs,
    writes=writes,
    headlines={"3e  position RMSE z, mono / stereo EKF (m)":
               lambda m: f"{m['mono_rmse']['z']:.3f} / {m['stereo_rmse']['z']:.3f}"},
)
