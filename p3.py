"""Problem 3: the extended Kalman filter with a calibrated, perfectly parallel stereo camera.

The measurement is z = (u_L, v_L, d_L) in pixels: the fly's pixel in the left image and
its disparity d_L = u_L - u_R = f b / z > 0 (b = 0.2 m, the right camera at +b along x;
states in the left camera's frame: x right, y down, z forward, metres). The process and
the filter loop are those of problem 2; :class:`Q3_solution` overrides only the model.
``python p3.py`` simulates and filters as the starter's main does (PNGs into outputs/
beside it); ``pset4 data`` then ``pset4 figures`` draw the report's figures and metrics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common import process
from common.camera import BASELINE, FOCAL, project, project_jacobian
from common.checks import check_finite_result, check_in_front, check_shape
from common.kalman import run_filter
from common.metrics import STATE_NAMES, by_axis, posterior_std, rmse
from p2 import (
    PIXEL_VARIANCE,
    Q2_solution,
    compare_filters,
    consistency,
    course_simulation,
    data_must_filter,
    prior_comparison,
)

#: Steps simulated for the data set and the Monte Carlo runs (t = 0..99).
STEPS = 100
#: Seeds: ``np.random.seed`` of the course's data set Q3D, the Monte Carlo trajectories,
#: the particle filter.
DATA_SEED = 315
MONTE_CARLO_SEED = 3100
PARTICLE_SEED = 3200
#: By ``fast`` (False: the full run, True: CI and notebooks): EKF Monte Carlo runs;
#: particle-filter runs (a subset of them) and particles; runs with a second
#: particle-filter replica (the particle filter's own Monte Carlo error).
MONTE_CARLO_RUNS = {False: 200, True: 100}
PARTICLE_RUNS = {False: 32, True: 4}
PARTICLES = {False: 20_000, True: 2_000}
CHECK_RUNS = {False: 8, True: 2}
STATE_FILE = "Q3D_state.npy"
MEASUREMENT_FILE = "Q3D_measurement.npy"

#: (u_L, v_L, u_R, v_R) -> (u_L, v_L, d_L = u_L - u_R): the linear map behind R.
STEREO_SELECTION = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, -1.0, 0.0]])
#: (u_L, v_L, d_L) -> right-image pixel (u_R, v_R) = (u_L - d_L, v_L).
RIGHT_IMAGE_MAP = np.array([[1.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


# --------------------------------------------------------------------------- the model


def stereo_noise_covariance(pixel_variance: float = PIXEL_VARIANCE) -> np.ndarray:
    """R (3, 3) px² of (u_L, v_L, d_L) for independent noise of ``pixel_variance`` on each pixel.

    With M = ``STEREO_SELECTION`` and Cov(u_L, v_L, u_R, v_R) = σ² I4, R = σ² M Mᵀ =
    σ² [[1, 0, 1], [0, 1, 0], [1, 0, 2]]: u_L and d_L share the noise of u_L.
    """
    return pixel_variance * STEREO_SELECTION @ STEREO_SELECTION.T


def stereo_project(points: np.ndarray) -> np.ndarray:
    """(u_L, v_L, d_L) pixels (..., 3) of left-camera-frame points (..., 3) in metres, z > 0.

    d_L = u_L - u_R = f b / z: the right camera sees the point at x - b.
    """
    disparity = FOCAL * BASELINE / points[..., 2]
    return np.concatenate([project(points), disparity[..., None]], axis=-1)


def stereo_project_jacobian(points: np.ndarray) -> np.ndarray:
    """d(u_L, v_L, d_L)/d(x, y, z), shape (..., 3, 3); the last row is (0, 0, -f b / z²)."""
    z = points[..., 2]
    zero = np.zeros_like(z)
    disparity_row = np.stack([zero, zero, -FOCAL * BASELINE / z**2], axis=-1)
    return np.concatenate([project_jacobian(points), disparity_row[..., None, :]], axis=-2)


def to_right_image(mean, cov=None):
    """Map stereo measurement means (..., 3) and covariances (..., 3, 3) to the right image.

    z_R = (u_R, v_R) = (u_L - d_L, v_L) = M z with M = ``RIGHT_IMAGE_MAP`` (2, 3); the
    covariance maps as M S Mᵀ (exact: the map is linear). Returns ``mean_R (..., 2)`` and,
    when ``cov`` is given, ``(mean_R, cov_R (..., 2, 2))``.
    """
    mean = check_shape("mean", mean, (3,), allow_batch=True)
    mean_right = mean @ RIGHT_IMAGE_MAP.T
    if cov is None:
        return mean_right
    cov = check_shape("cov", cov, (3, 3), allow_batch=True)
    return mean_right, RIGHT_IMAGE_MAP @ cov @ RIGHT_IMAGE_MAP.T


def in_front(states: np.ndarray) -> np.ndarray:
    """Mask (...) of states (..., 6) in front of the camera (z > 0), where h is defined."""
    return states[..., 2] > 0


class Q3_solution(Q2_solution):
    """The stereo fly tracker: problem 2's filter with the measurement z = (u_L, v_L, d_L)."""

    @staticmethod
    def observation_noise_covariance() -> np.ndarray:
        """R (3, 3) = [[5, 0, 5], [0, 5, 0], [5, 0, 10]] px².

        u_L, v_L, u_R, v_R carry independent noise n of variance σ² = 5. Then
        u_L = ū_L + n_uL, v_L = v̄_L + n_vL and d_L = u_L - u_R = d̄_L + n_uL - n_uR, so
        Var(d_L) = 2σ² = 10, Cov(u_L, d_L) = Var(n_uL) = 5, and v_L is independent of
        both (v_R is not used: with parallel cameras v_R = v_L carries no new geometry).
        """
        return stereo_noise_covariance(PIXEL_VARIANCE)

    @staticmethod
    def observation(x) -> np.ndarray:
        """h(x) = (u_L, v_L, d_L) = (f x/z + c_x, f y/z + c_y, f b/z) px, shape (..., 3)."""
        x = check_shape("x", x, (6,), allow_batch=True)
        check_in_front("x", x)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # refused below
            pixels = stereo_project(x[..., :3])
        return check_finite_result("x", pixels, x)

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H = dh/dx (..., 3, 6): problem 2's two rows and (0, 0, -f b/z², 0, 0, 0)."""
        x = check_shape("x", x, (6,), allow_batch=True)
        check_in_front("x", x)
        H = np.zeros(x.shape[:-1] + (3, 6))
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # refused below
            H[..., :3] = stereo_project_jacobian(x[..., :3])
        return check_finite_result("x", H, x)


# --------------------------------------------------------------------------- data


def simulate_data_set(seed: int = DATA_SEED) -> tuple[np.ndarray, np.ndarray]:
    """The course's data set of 3d: ``np.random.seed(seed); Q3_solution().simulation(100)``
    without row t = 0 (the global generator is left alone: a ``RandomState(seed)`` draws).

    Returns ``(states (99, 6), measurements (99, 3))`` for t = 1..99.
    """
    states, measurements = course_simulation(Q3_solution, seed, STEPS)
    return states[1:], measurements[1:]


def _data_dir(directory=None):
    """``directory`` as a Path; None: the project's data folder (``pset4.paths.DATA_DIR``)."""
    from pset4 import paths

    return Path(paths.DATA_DIR if directory is None else directory)


def generate_data(force: bool = False, fast: bool = False, directory=None) -> None:
    """Write ``Q3D_state.npy`` (99, 6) and ``Q3D_measurement.npy`` (99, 3) into ``directory``.

    Deterministic (seed ``DATA_SEED``), so a rerun writes identical bytes; existing files
    are kept unless ``force``; a kept file that ``load_data`` would refuse is refused first
    (``BadInputError`` naming ``pset4 data --force --only p3``), before anything is written;
    the writes are atomic. ``fast`` changes nothing (it is small).
    """
    from pset4.io import keep_existing, load_array, save_npy

    directory = _data_dir(directory)
    paths = (directory / STATE_FILE, directory / MEASUREMENT_FILE)
    if not force:
        for path, width, what in zip(paths, (6, 3), ("state", "measurement")):
            if path.exists():
                load_array(path, (None, width), command="pset4 data --force --only p3",
                           allow_nan_rows=width == 3, what=f"Q3D {what} file")
        if all(path.exists() for path in paths):
            load_data(directory)
    if all(keep_existing(path, force) for path in paths):
        return
    states, measurements = simulate_data_set()
    for path, array in zip(paths, (states, measurements)):
        if force or not path.exists():
            save_npy(path, array, force=force)
            print(f"  wrote {path} {array.shape}", flush=True)


def missing_inputs(fast: bool = False, directory=None) -> list[tuple[Path, str]]:
    """(path, command that makes it) of each input of ``make_figures`` that is missing."""
    paths = (_data_dir(directory) / STATE_FILE, _data_dir(directory) / MEASUREMENT_FILE)
    return [(path, "pset4 data") for path in paths if not path.exists()]


def load_data(directory=None) -> tuple[np.ndarray, np.ndarray]:
    """Read ``(states (N, 6), measurements (N, 3))`` float64 of 3d (the course's N = 99).

    Both files are checked (real-valued, finite, the shapes, N >= 1 rows in both):
    ``pset4.errors.MissingInputError`` or ``BadInputError`` naming the file and the
    command that remakes it otherwise.
    """
    from pset4.errors import BadInputError
    from pset4.io import load_array

    paths = (_data_dir(directory) / STATE_FILE, _data_dir(directory) / MEASUREMENT_FILE)
    command = "pset4 data --force --only p3"
    states = load_array(paths[0], (None, 6), command=command, what="Q3D state file")
    measurements = load_array(paths[1], (len(states), 3), command=command,
                              allow_nan_rows=True,
                              what="Q3D measurement file")
    if len(states) == 0:
        raise BadInputError("expected at least one row (t = 1..N), got 0", path=paths[0],
                            command=command)
    return states, measurements


def filter_data_set(states, measurements, directory=None) -> tuple:
    """The filters of 3d on the data: ``((mono, stereo) of run_ekfs, prior_comparison)``;
    ``BadInputError`` naming the measurement file for measurements they cannot follow."""
    with data_must_filter(_data_dir(directory) / MEASUREMENT_FILE, "pset4 data --force --only p3"):
        return run_ekfs(measurements), prior_comparison(Q3_solution(), states, measurements)


def validate_inputs(fast: bool = False, directory=None) -> None:
    """Read and check every input of :func:`make_figures` (the Q3D files, and that the EKFs
    can follow the measurements); write nothing.

    Raises the ``pset4.errors.UserError`` subclass that fits (missing or bad file).
    """
    filter_data_set(*load_data(directory), directory)


# --------------------------------------------------------------------------- Monte Carlo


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
    from common.particle import bootstrap_filter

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


# --------------------------------------------------------------------------- figures


def _image_limits(*pixel_sets, margin: float = 25.0):
    points = np.concatenate([np.asarray(p).reshape(-1, 2) for p in pixel_sets])
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    return lo, hi


def figure_predicted_measurements(measurements, obs_means, obs_covs):
    """3d: predicted measurements with 95 % ellipses over the measurements, left and right image."""
    import matplotlib.pyplot as plt

    from common.plotting import draw_2d, plot_image_measurements

    left_mean, left_cov = obs_means[:, :2], obs_covs[:, :2, :2]
    right_mean, right_cov = to_right_image(obs_means, obs_covs)
    left_meas, right_meas = measurements[:, :2], to_right_image(measurements)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    panels = [("left image", left_meas, left_mean, left_cov),
              ("right image", right_meas, right_mean, right_cov)]
    spans = [np.subtract(*_image_limits(p[1], p[2])[::-1]) for p in panels]
    span = np.max(spans, axis=0)
    for ax, (title, meas, mean, cov) in zip(axes, panels):
        lo, hi = _image_limits(meas, mean)
        centre = (lo + hi) / 2
        plot_image_measurements(ax, meas, label="measurements z (t = 1..99)", s=10,
                                color="tab:blue", zorder=3)
        ax.plot(mean[:, 0], mean[:, 1], ".-", color="tab:red", ms=3, lw=0.6,
                label="predicted measurement h(x̂⁻)")
        for k in range(len(mean)):
            draw_2d(ax, cov[k], mean[k], label="95 % ellipse of S" if k == 0 else None)
        ax.text(0.98, 0.02, "largest ellipse: t = 1, predicted from the prior P0",
                transform=ax.transAxes, ha="right", va="bottom", fontsize="small",
                color="tab:red", bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
        ax.set_xlim(centre[0] - span[0] / 2, centre[0] + span[0] / 2)
        ax.set_ylim(centre[1] + span[1] / 2, centre[1] - span[1] / 2)  # v (row) points down
        ax.set_aspect("equal")
        ax.set_xlabel("u (px, column)")
        ax.set_ylabel("v (px, row)")
        ax.set_title(f"{title} (zoomed; full image 640 x 480 px)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    fig.suptitle("3d: stereo EKF, predicted measurements with 95 % ellipses over the measurements")
    return fig


def figure_estimated_positions(states, means, covs, every: int = 3):
    """3d: estimated positions with 95 % ellipsoids (every ``every``-th step) over the truth.

    Left a 3D view (y, pointing down, drawn downwards); right the top view x-z with the
    95 % ellipses of the (x, z) marginals, where the depth uncertainty shows best.
    """
    import matplotlib.pyplot as plt

    from common.plotting import draw_2d, draw_3d, new_3d_axes, plot_trajectory_3d, set_equal_3d

    fig = plt.figure(figsize=(14, 6.5), constrained_layout=True)
    ax = new_3d_axes(fig, 121)
    plot_trajectory_3d(ax, states[:, :3], color="black", lw=1.5)
    ax.plot(means[:, 0], means[:, 1], means[:, 2], ".-", color="tab:blue", ms=3, lw=0.8,
            label="EKF estimate")
    for k in range(0, len(means), every):
        draw_3d(ax, covs[k, :3, :3], means[k], label="95 % ellipsoid" if k == 0 else None)
    set_equal_3d(ax, states[:, :3], means[:, :3])
    ax.view_init(elev=25, azim=-60, vertical_axis="y")
    ax.invert_yaxis()  # y points down in the camera frame
    ax.legend(loc="upper left", fontsize="small")
    ax.set_title(f"3D view, 95 % ellipsoids every {every} steps")

    top = fig.add_subplot(122)
    top.plot(states[:, 0], states[:, 2], color="black", lw=1.5, label="true trajectory")
    top.plot(states[0, 0], states[0, 2], "o", color="black", ms=5)
    top.plot(means[:, 0], means[:, 2], ".-", color="tab:blue", ms=3, lw=0.8,
             label="EKF estimate")
    xz = np.ix_([0, 2], [0, 2])
    for k in range(0, len(means), every):
        draw_2d(top, covs[k][xz], means[k, [0, 2]],
                label="95 % ellipse of (x, z)" if k == 0 else None)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m, right)")
    top.set_ylabel("z (m, forward, depth)")
    top.set_title("top view (x-z plane): depth is the uncertain direction")
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize="small")
    fig.suptitle("3d: stereo EKF position estimates over the true trajectory (data set Q3D)")
    return fig


def figure_mono_vs_stereo_std(times, mono_covs, stereo_covs, mono_mc=None, stereo_mc=None):
    """Posterior std of x, y, z over time, mono vs stereo on the same trajectory, one scale."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True, constrained_layout=True)
    mono_std, stereo_std = posterior_std(mono_covs), posterior_std(stereo_covs)
    for k, ax in enumerate(axes):
        ax.semilogy(times, mono_std[:, k], color="tab:orange", lw=1.5, label="mono EKF")
        ax.semilogy(times, stereo_std[:, k], color="tab:blue", lw=1.5, label="stereo EKF")
        if mono_mc is not None:
            ax.semilogy(times, mono_mc[:, k], color="tab:orange", lw=1.0, ls=":",
                        label="mono, mean over Monte Carlo runs")
            ax.semilogy(times, stereo_mc[:, k], color="tab:blue", lw=1.0, ls=":",
                        label="stereo, mean over Monte Carlo runs")
        ax.set_title(f"posterior std of {STATE_NAMES[k]}")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("standard deviation (m, log scale)")
    axes[0].legend(loc="upper right", fontsize="small")
    fig.suptitle("Mono vs stereo on the same trajectory (data set 3d; the mono filter sees "
                 "the left image only)")
    return fig


def figure_consistency(nees_summary, nis_summary, times):
    """NEES (6-D) and NIS (3-D) of the stereo EKF averaged over Monte Carlo runs, with bands."""
    import matplotlib.pyplot as plt

    from common.plotting import plot_consistency

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True, constrained_layout=True)
    plot_consistency(axes[0], nees_summary, "NEES", times)
    plot_consistency(axes[1], nis_summary, "NIS", times)
    axes[1].set_xlabel("time (s)")
    fig.suptitle(f"Stereo EKF consistency over {nees_summary['runs']} Monte Carlo runs")
    return fig


def figure_pf_rmse(times, curves: dict, runs: int, particles: int):
    """Position RMSE over time (over runs) per axis: EKF vs particle filter, mono and stereo.

    ``curves``: label -> (N, 6) RMSE; labels "mono EKF", "mono PF", "stereo EKF", "stereo PF".
    """
    import matplotlib.pyplot as plt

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


# --------------------------------------------------------------------------- the stage


def make_figures(fast: bool = False, data_dir=None, figure_dir=None) -> dict:
    """Draw the figures of problem 3 and return its metrics (stage "p3" of ``pset4 figures``).

    The 3d figures use ``data/Q3D_*.npy``; the comparisons use ``MONTE_CARLO_RUNS``
    simulated trajectories (the particle filters the first ``PARTICLE_RUNS`` of them).
    """
    from pset4.io import save_figure

    runs, pf_runs = MONTE_CARLO_RUNS[fast], PARTICLE_RUNS[fast]
    check_runs, particles = CHECK_RUNS[fast], PARTICLES[fast]

    print("  p3: stereo and mono EKF on the 3d data set", flush=True)
    states, measurements = load_data(data_dir)
    times = process.DT * np.arange(1, len(states) + 1)
    (mono, stereo), priors = filter_data_set(states, measurements, data_dir)
    save_figure(figure_predicted_measurements(measurements, stereo.predicted_obs_means,
                                              stereo.predicted_obs_covs),
                "3d_predicted_measurements", figure_dir)
    save_figure(figure_estimated_positions(states, stereo.means, stereo.covs),
                "3d_estimated_positions", figure_dir)

    print(f"  p3: Monte Carlo, {runs} trajectories, mono and stereo EKF", flush=True)
    mc_states, mc_meas = simulate_runs(runs)
    mc_mono, mc_stereo = run_ekfs(mc_meas)
    save_figure(figure_mono_vs_stereo_std(times, mono.covs, stereo.covs,
                                          posterior_std(mc_mono.covs).mean(axis=0),
                                          posterior_std(mc_stereo.covs).mean(axis=0)),
                "3_mono_vs_stereo_std", figure_dir)
    nees, nis = consistency(mc_states, mc_stereo)
    save_figure(figure_consistency(nees, nis, times), "3_consistency", figure_dir)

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
    save_figure(figure_pf_rmse(times, curves, pf_runs, particles), "3_pf_rmse", figure_dir)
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


if __name__ == "__main__":  # the starter's main: 3d's stereo filter on data/Q3D_*
    import sys

    import matplotlib.pyplot as plt

    from common import plotting
    from p2 import check_rows, read_main_inputs, write_main_figures

    def simulation_figure(states, observations):
        """The simulated trajectory in 3D and its measurements in the left and right images."""
        fig = plt.figure(figsize=(16, 5))
        ax = plotting.new_3d_axes(fig, 131)
        plotting.plot_trajectory_3d(ax, states[:, :3], color="black")
        ax.set_title(f"simulated fly, {len(states)} steps")
        for position, pixels, title in ((132, observations[:, :2], "left image"),
                                        (133, to_right_image(observations), "right image")):
            ax = fig.add_subplot(position)
            plotting.setup_image_axes(ax, f"its measurements, {title}")
            plotting.plot_image_measurements(ax, pixels, label="measurement")
        fig.subplots_adjust(wspace=0.4)
        return fig

    np.random.seed(DATA_SEED)  # noqa: NPY002 (the starter seeds the global generator)
    sim_states, sim_observations = Q3_solution().simulation()
    figures = {"3_simulation": simulation_figure(sim_states, sim_observations)}
    try:
        measurements, states = read_main_inputs(
            __file__, {MEASUREMENT_FILE: (None, 3), STATE_FILE: (None, 6)})
        check_rows(STATE_FILE, states, measurements)
        means, covs, obs_means, obs_covs = Q3_solution().EKF(measurements)
        figures["3d_predicted_measurements"] = figure_predicted_measurements(
            measurements, obs_means, obs_covs)
        figures["3d_estimated_positions"] = figure_estimated_positions(states, means, covs)
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p3.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
