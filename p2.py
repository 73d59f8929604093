"""Problem 2: an extended Kalman filter tracking a fly with one camera.

The model (camera frame: x right, y down, z forward; metres, pixels):
x_{t+1} = A x_t + w,  w ~ N(0, Q);  z_t = h(x_t) + v,  v ~ N(0, R = diag(5, 5) px²),
with h the pinhole projection through K. ``python p2.py`` simulates and filters as the
starter's main does (PNGs into outputs/ beside it); ``pset4 figures --only p2`` draws the
report's figures.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

from common import process
from common.camera import project, project_jacobian
from common.checks import check_finite_result, check_in_front, check_shape
from common.kalman import run_filter
from common.metrics import STATE_NAMES, by_axis, posterior_std, rmse

#: Mono pixel noise: R = diag(5, 5) px².
PIXEL_VARIANCE = 5.0
#: The priors of x_0 = (p0, 0): the starter's P0 = blockdiag(0.01 I3, 0 I3) is the default;
#: the handout's blockdiag(0.1 I3, 0 I3) is ``EKF(observations, sigma_0=HANDOUT_INITIAL_COV)``.
STARTER_INITIAL_COV = process.STARTER_INITIAL_COV
HANDOUT_INITIAL_COV = process.HANDOUT_INITIAL_COV


class Q2_solution:
    """The monocular fly tracker; the model functions accept x of shape (6,) or (..., 6)."""

    def __init__(self, rng: np.random.Generator | np.random.RandomState | int | None = None):
        """``rng`` of :meth:`simulation`: None (the default) draws from numpy's global
        generator, as the course's starter does after ``np.random.seed``; a
        ``numpy.random.Generator`` or ``RandomState`` is used as given; an int seeds a
        new ``numpy.random.default_rng`` (a ``SeedSequence`` or ``BitGenerator`` too).
        Anything else (a bool, a negative or non-integer number, a string, a
        ``torch.Generator``) raises ``ValueError`` naming ``rng``."""
        if rng is None or isinstance(rng, (np.random.Generator, np.random.RandomState)):
            self.rng = rng
        elif (isinstance(rng, (np.random.SeedSequence, np.random.BitGenerator))
              or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0)):
            self.rng = np.random.default_rng(rng)
        else:
            raise ValueError(f"rng: expected None, a numpy Generator or RandomState, or a seed "
                             f"(an int >= 0), got {type(rng).__name__} {rng!r}")

    #: A (6, 6) = [[I3, dt I3], [0, 0.8 I3]], dt = 0.1 s.
    system_matrix = staticmethod(process.system_matrix)
    #: Q (6, 6) = blockdiag(0 I3, 0.05 I3) (m²/s²; the noise enters the velocity).
    process_noise_covariance = staticmethod(process.process_noise_covariance)

    @staticmethod
    def observation_noise_covariance() -> np.ndarray:
        """R (2, 2) = diag(5, 5) px²."""
        return PIXEL_VARIANCE * np.eye(2)

    @staticmethod
    def observation(x) -> np.ndarray:
        """h(x) = (u, v) pixels, shape (..., 2), for states x (..., 6) with z > 0."""
        x = check_shape("x", x, (6,), allow_batch=True)
        check_in_front("x", x)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # refused below
            pixels = project(x[..., :3])
        return check_finite_result("x", pixels, x)

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H = dh/dx (..., 2, 6): [[f/z, 0, -f x/z², 0, 0, 0], [0, f/z, -f y/z², 0, 0, 0]]."""
        x = check_shape("x", x, (6,), allow_batch=True)
        check_in_front("x", x)
        H = np.zeros(x.shape[:-1] + (2, 6))
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # refused below
            H[..., :3] = project_jacobian(x[..., :3])
        return check_finite_result("x", H, x)

    def simulation(self, T: int = 100) -> tuple[np.ndarray, np.ndarray]:
        """Simulate T >= 1 steps from rest at p0: ``(states (T, 6), observations (T, m))``.

        Rows are t = 0..T-1; x_0 = (p0, 0) is not sampled. The starter's recipe
        (:func:`common.process.starter_simulate`): only ``multivariate_normal``, w_t before
        v_t, from ``self.rng`` (numpy's global generator when None, so
        ``np.random.seed(402); Q2_solution().simulation()`` is the course's Q2E run).
        """
        return process.starter_simulate(self, T, self.rng, process.INITIAL_MEAN)

    def EKF(self, observations, sigma_0=None):
        """Extended Kalman filter over observations (N, m) or (B, N, m) of t = 1..N.

        Starts from x_0 ~ N((p0, 0), sigma_0); ``sigma_0`` (6, 6) defaults to the starter's
        ``STARTER_INITIAL_COV`` (pass ``HANDOUT_INITIAL_COV`` for the handout's 0.1).
        Returns ``(state_means (N, 6), state_covs (N, 6, 6), predicted_obs_means (N, m),
        predicted_obs_covs (N, m, m))`` with the batch dimension in front when given; the
        initial state is not included. A row of NaN is a missing measurement (predict only).
        """
        cov0 = process.DEFAULT_INITIAL_COV if sigma_0 is None else sigma_0
        result = run_filter(self, observations, process.INITIAL_MEAN, cov0,
                            prior_names=("mean0", "sigma_0"))
        return result.means, result.covs, result.predicted_obs_means, result.predicted_obs_covs


# --- The stage of the ``pset4`` command: data, figures and the numbers of 2f -------------

#: ``np.random.seed`` of the course's data/Q2E_*.npy (and of figure 2c, the same trajectory).
DATA_SEED = 402
#: Seed and size of the Monte Carlo consistency study.
MONTE_CARLO_SEED = 20
MONTE_CARLO_RUNS = {False: 200, True: 100}  # by ``fast``


def data_paths():
    """(state path, measurement path) of problem 2e: (99, 6) and (99, 2) float64, rows t = 1..99."""
    from pset4.paths import DATA_DIR

    return DATA_DIR / "Q2E_state.npy", DATA_DIR / "Q2E_measurement.npy"


def course_simulation(model_class=None, seed: int = DATA_SEED, T: int = 100):
    """``np.random.seed(seed); model_class().simulation(T)`` without touching the global state.

    A ``RandomState(seed)`` draws exactly what the seeded global generator would.
    Returns ``(states (T, 6), observations (T, m))``, t = 0..T-1.
    """
    model_class = Q2_solution if model_class is None else model_class
    return model_class(np.random.RandomState(seed)).simulation(T)


def generate_data(force: bool = False, fast: bool = False) -> None:
    """Write data/Q2E_state.npy and data/Q2E_measurement.npy: the course's own files.

    They are the starter's simulation after ``np.random.seed(DATA_SEED)`` (402), rows
    t = 1..99 (t = 0 is the known start). Re-running gives identical bytes; existing files
    are kept unless ``force``; a kept file that ``load_data`` would refuse is refused first
    (``BadInputError`` naming ``pset4 data --force --only p2``), before anything is written.
    """
    from pset4.io import keep_existing, load_array, save_npy

    if not force:
        for path, width, what in zip(data_paths(), (6, 2), ("state", "measurement")):
            if path.exists():
                load_array(path, (None, width), command="pset4 data --force --only p2",
                           allow_nan_rows=width == 2, what=f"Q2E {what} file")
        if all(path.exists() for path in data_paths()):
            load_data()
    states, observations = course_simulation(Q2_solution, DATA_SEED, 100)
    for path, rows in zip(data_paths(), (states[1:], observations[1:])):
        if not keep_existing(path, force):
            save_npy(path, rows, force=True)
            print(f"  wrote {path}")


def missing_inputs(fast: bool = False) -> list[tuple[Path, str]]:
    """(path, command that makes it) of each input of ``make_figures`` that is missing."""
    return [(path, "pset4 data") for path in data_paths() if not path.exists()]


def load_data(state_path=None, measurement_path=None):
    """The problem-2e data: ``(states (N, 6), measurements (N, 2))`` float64, rows t = 1..N.

    Both files are checked (real-valued, finite, the shapes, N >= 1 rows in both; a
    measurement row may be all NaN, a missing measurement: the filter only predicts there):
    ``pset4.errors.MissingInputError`` or ``BadInputError`` naming the file and
    ``pset4 data`` otherwise.
    """
    from pset4.io import load_array

    default_states, default_measurements = data_paths()
    state_path = state_path or default_states
    measurement_path = measurement_path or default_measurements
    states = load_array(state_path, (None, 6), command="pset4 data --force --only p2",
                        what="Q2E state file")
    measurements = load_array(measurement_path, (len(states), 2),
                              command="pset4 data --force --only p2", allow_nan_rows=True,
                              what="Q2E measurement file")
    if len(states) == 0:
        from pset4.errors import BadInputError

        raise BadInputError("expected at least one row (t = 1..N), got 0", path=state_path,
                            command="pset4 data --force --only p2")
    return states, measurements


@contextmanager
def data_must_filter(path: Path, command: str):
    """Run the block's filters on a data set: a ``FilterDivergenceError`` there is the data's
    fault (finite values no fly produces: far outside the image, say), raised as a
    ``BadInputError`` naming the measurement file ``path`` and ``command``."""
    from common.kalman import FilterDivergenceError
    from pset4.errors import BadInputError

    try:
        with np.errstate(over="ignore", invalid="ignore"):
            yield
    except FilterDivergenceError as error:
        raise BadInputError(f"the EKF cannot follow these measurements ("
                            f"{str(error).split(':')[0]}): not measurements of the model's fly",
                            path=path, command=command) from None


def filter_data_set(states, measurements) -> tuple:
    """The filters of 2e on the data: ``(EKF outputs as Q2_solution.EKF returns them,
    prior_comparison)``; ``BadInputError`` for measurements the EKF cannot follow."""
    with data_must_filter(data_paths()[1], "pset4 data --force --only p2"):
        return (Q2_solution().EKF(measurements),
                prior_comparison(Q2_solution(), states, measurements))


def validate_inputs(fast: bool = False) -> None:
    """Read and check every input of :func:`make_figures` (the Q2E files, and that the EKF
    can follow the measurements); write nothing.

    Raises the ``pset4.errors.UserError`` subclass that fits (missing or bad file).
    """
    filter_data_set(*load_data())


def per_axis_errors(states, means, covs) -> dict:
    """Position/velocity RMSE and mean posterior std per state axis over all leading dims."""
    mean_std = posterior_std(covs).reshape(-1, len(STATE_NAMES)).mean(axis=0)
    return {"rmse": by_axis(rmse(means - states)), "mean_std": by_axis(mean_std)}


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


def prior_comparison(model, states, measurements) -> dict:
    """The starter's P0 (0.01 I3) against the handout's (0.1 I3) on one data set.

    ``states`` (N, 6), ``measurements`` (N, m) of t = 1..N. Returns the max and RMS over
    t of the distance (m) between the two filters' position means, and each filter's
    position RMSE (m, over t and the three axes) against the true states.
    """
    starter = run_filter(model, measurements, process.INITIAL_MEAN, STARTER_INITIAL_COV)
    handout = run_filter(model, measurements, process.INITIAL_MEAN, HANDOUT_INITIAL_COV)
    gap = np.linalg.norm(starter.means[:, :3] - handout.means[:, :3], axis=-1)

    def position_rmse(means):
        return float(np.sqrt(np.mean(rmse(means[:, :3] - states[:, :3]) ** 2)))

    return {"max_position_difference_m": float(gap.max()),
            "rms_position_difference_m": float(np.sqrt(np.mean(gap**2))),
            "position_rmse_starter_m": position_rmse(starter.means),
            "position_rmse_handout_m": position_rmse(handout.means),
            "sigma_0_starter": 0.01, "sigma_0_handout": 0.1}


def consistency(states, result) -> tuple[dict, dict]:
    """NEES (6-D state) and NIS (m-D measurement) summaries of a :func:`monte_carlo` study."""
    from common.consistency import consistency_summary, normalized_squared

    nees = normalized_squared(states - result.means, result.covs)
    return (consistency_summary(nees, states.shape[-1]),
            consistency_summary(result.nis, result.predicted_obs_means.shape[-1]))


def plot_simulation(states, observations):
    """Figure 2c: the simulated trajectory in 3D and its measurements in the image."""
    import matplotlib.pyplot as plt

    from common import plotting

    fig = plt.figure(figsize=(12, 5))
    ax3 = plotting.new_3d_axes(fig, 121)
    plotting.plot_trajectory_3d(ax3, states[:, :3], color="black")
    plotting.set_equal_3d(ax3, states[:, :3])
    ax3.set_title(f"2c: simulated fly trajectory, {len(states)} steps of {process.DT} s")
    ax3.legend(loc="upper left")
    ax = fig.add_subplot(122)
    plotting.setup_image_axes(ax, "2c: its measurements in the 640 x 480 image")
    plotting.plot_image_measurements(ax, observations, label="noisy measurement z_t")
    ax.plot(*project(states[:, :3]).T, color="black", lw=0.8, label="noise-free projection h(x_t)")
    ax.legend(loc="upper right", fontsize="small")
    return fig


def plot_predicted_measurements(ax, measurements, obs_means, obs_covs, every: int = 1):
    """Predicted measurements with 95 % ellipses over the measurements, on an image-plane ax."""
    from common import plotting

    plotting.plot_image_measurements(ax, measurements, label="measurement", color="black", s=6)
    ax.plot(obs_means[:, 0], obs_means[:, 1], color="tab:blue", lw=0.9, zorder=3,
            label="predicted measurement")
    for t in range(0, len(obs_means), every):
        plotting.draw_2d(ax, obs_covs[t], obs_means[t])
    ax.plot([], [], color="tab:red", lw=0.8, alpha=0.7, label="95 % ellipse")
    ax.legend(loc="upper right", fontsize="small")
    return ax


def plot_estimated_positions(fig, position, states, means, covs, title, every: int = 10):
    """Estimated positions with 95 % ellipsoids (every ``every`` steps) over the true trajectory."""
    from common import plotting

    ax = plotting.new_3d_axes(fig, position)
    plotting.plot_trajectory_3d(ax, states[:, :3], color="black")
    ax.plot(*means[:, :3].T, color="tab:blue", lw=1.0, label="EKF estimate")
    shown = np.arange(0, len(means), every)
    for t in shown:
        plotting.draw_3d(ax, covs[t, :3, :3], means[t, :3])
    ax.plot([], [], color="tab:red", lw=0.6, label=f"95 % ellipsoid (every {every} steps)")
    reach = plotting.confidence_scale(3) * posterior_std(covs[shown, :3, :3])
    plotting.set_equal_3d(ax, states[:, :3], means[shown, :3] + reach, means[shown, :3] - reach)
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize="small")
    return ax


def compare_filters(model, fast: bool, name: str, title: str, figure_dir=None) -> dict:
    """The graded EKF beside an iterated EKF, a UKF and an inverse-depth EKF, against a
    Rao-Blackwellised reference posterior (``common.filter_comparison.compare``) on Monte
    Carlo runs of ``model`` (``Q2_solution()`` or ``Q3_solution()``); draws figure ``name``
    (their mean NEES per step against the 95 % band, titled ``title``).

    Returns ``{"filters": {filter: {"rmse_over_reference", "nees_fraction_in_band",
    "nis_fraction_in_band", "nees_mean", "us_per_step"}}, "reference_mc_fraction",
    "reference_rmse", "reference_us_per_step", "reference_sizes"}``, the per-axis values
    named x, y, z (RMSE in m, cost in µs per trajectory step).
    """
    import matplotlib.pyplot as plt

    from common.filter_comparison import compare, plot_comparison
    from pset4.io import save_figure

    print(f"  {name}: the filters beyond the EKF and the reference posterior", flush=True)
    entry = compare(model, fast)
    fig, ax = plt.subplots(figsize=(8.5, 4.8))
    plot_comparison(ax, entry, title)
    fig.tight_layout()
    save_figure(fig, name, figure_dir)
    filters = {key: {"rmse_over_reference": by_axis(f["rmse_over_reference"]),
                     **{k: f[k] for k in ("nees_fraction_in_band", "nis_fraction_in_band",
                                          "nees_mean", "us_per_step")}}
               for key, f in entry["filters"].items()}
    return {"filters": filters, "reference_mc_fraction": by_axis(entry["reference_mc_fraction"]),
            "reference_rmse": by_axis(entry["reference_rmse"]),
            "reference_us_per_step": entry["reference_us_per_step"],
            "reference_sizes": entry["sizes"]}


def make_figures(fast: bool = False) -> dict:
    """Draw 2c, 2e, the consistency figure and the filters' comparison; return the numbers
    of 2f."""
    import matplotlib.pyplot as plt

    from common import plotting
    from pset4.io import save_figure

    states, measurements = load_data()  # checked before anything is written
    (means, covs, obs_means, obs_covs), priors = filter_data_set(states, measurements)
    states_sim, observations_sim = course_simulation(Q2_solution, DATA_SEED, 100)
    save_figure(plot_simulation(states_sim, observations_sim), "2c_simulation")

    fig, ax = plt.subplots(figsize=(8, 6))
    plotting.setup_image_axes(ax, "2e: predicted measurements (95 % ellipses) over measurements")
    plot_predicted_measurements(ax, measurements, obs_means, obs_covs)
    save_figure(fig, "2e_predicted_measurements")

    fig = plt.figure(figsize=(8, 7))
    plot_estimated_positions(fig, 111, states, means, covs,
                             "2e: EKF position estimates over the true trajectory (mono)")
    save_figure(fig, "2e_estimated_positions")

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
    fig, (ax_nees, ax_nis) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    times = process.DT * np.arange(1, len(nees["per_step"]) + 1)
    plotting.plot_consistency(ax_nees, nees, "NEES", times)
    plotting.plot_consistency(ax_nis, nis, "NIS", times)
    ax_nis.set_xlabel("time (s)")
    fig.suptitle(f"Mono EKF consistency over {runs} Monte Carlo runs")
    save_figure(fig, "2_consistency")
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


# --- The starter's main: ``python p2.py`` beside the course's data/ ----------------------


def read_main_inputs(script, files: dict) -> list[np.ndarray]:
    """The arrays of ``files`` ({file name: trailing shape}) in the data/ folder beside
    ``script``, in order; only numpy and ``common``, as in the autograder's archive.

    Raises ``FileNotFoundError`` (a missing file) or ``ValueError`` (an unreadable one, or
    one of another shape), each with a one-line message naming the file.
    """
    folder = Path(script).resolve().parent / "data"
    arrays = []
    for name, shape in files.items():
        path = folder / name
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: the course's data files go in "
                                    f"{folder} (`pset4 data` makes them)")
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: not a readable .npy file ({error})") from None
        arrays.append(check_shape(str(path), array, shape))
    return arrays


def check_rows(name: str, states: np.ndarray, measurements: np.ndarray) -> None:
    """``ValueError`` unless ``states`` has a row for each of the N measurements (t = 1..N)."""
    if len(states) != len(measurements):
        raise ValueError(f"{name}: expected {len(measurements)} rows (one per measurement), "
                         f"got {len(states)}")


def write_main_figures(script, figures: dict) -> list[Path]:
    """Save each figure of ``figures`` ({name: matplotlib Figure}) as outputs/<name>.png
    beside ``script`` (the folder is made when missing); return the paths.

    A name already taken by anything but a regular file (a folder, a link) is refused with
    ``ValueError`` before anything is written.
    """
    folder = Path(script).resolve().parent / "outputs"
    paths = [folder / f"{name}.png" for name in figures]
    for path in paths:
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise ValueError(f"{path}: expected a PNG file or nothing there, got a "
                             f"{'link' if path.is_symlink() else 'folder or device'}")
    folder.mkdir(parents=True, exist_ok=True)
    for path, fig in zip(paths, figures.values()):
        fig.savefig(path, dpi=120)
    return paths


if __name__ == "__main__":  # the starter's main: 2c's simulation, 2e's filter on data/Q2E_*
    import sys

    import matplotlib.pyplot as plt

    from common import plotting

    np.random.seed(DATA_SEED)  # noqa: NPY002 (the starter seeds the global generator)
    sim_states, sim_observations = Q2_solution().simulation()
    figures = {"2c_simulation": plot_simulation(sim_states, sim_observations)}
    try:
        measurements, states = read_main_inputs(
            __file__, {"Q2E_measurement.npy": (None, 2), "Q2E_state.npy": (None, 6)})
        check_rows("Q2E_state.npy", states, measurements)
        means, covs, obs_means, obs_covs = Q2_solution().EKF(measurements)
        fig, ax = plt.subplots(figsize=(8, 6))
        plotting.setup_image_axes(ax, "2e: predicted measurements (95 % ellipses)")
        plot_predicted_measurements(ax, measurements, obs_means, obs_covs)
        figures["2e_predicted_measurements"] = fig
        fig = plt.figure(figsize=(8, 7))
        plot_estimated_positions(fig, 111, states, means, covs, "2e: EKF position estimates")
        figures["2e_estimated_positions"] = fig
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p2.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
