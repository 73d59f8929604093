"""What the fly stages of problems 2 and 3 share: their data sets in data/, the filters run
on them, and the studies beside the graded EKF.

A data set (:class:`FlyDataSet`) is the starter's simulation under the course's seed,
rows t = 1..N of ``<prefix>_state.npy`` (N, 6) and ``<prefix>_measurement.npy`` (N, m):
the course's own files, byte for byte.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from common import process
from common.checks import implausible_measurements
from common.consistency import consistency_summary, normalized_squared
from common.filter_comparison import compare, plot_comparison
from common.kalman import FilterDivergenceError, run_filter
from common.metrics import STATE_NAMES, by_axis, posterior_std, rmse
from pset4 import paths
from pset4.atomic import keep_existing, save_figure, save_npy
from pset4.errors import BadInputError
from pset4.reads import load_array


@dataclass(frozen=True)
class FlyDataSet:
    """The data set of a fly problem: the simulation of ``model`` after ``np.random.seed(seed)``.

    ``prefix`` names the files (``Q2E``, ``Q3D``), ``stage`` the stage that makes them.
    """

    prefix: str
    model: type
    seed: int
    stage: str
    steps: int = 100

    @property
    def width(self) -> int:
        """m, the measurement's size."""
        return len(self.model.observation_noise_covariance())

    @property
    def command(self) -> str:
        """The command that remakes the files."""
        return f"pset4 data --force --only {self.stage}"

    def paths(self, directory=None) -> tuple[Path, Path]:
        """(state path, measurement path) in ``directory`` (default: the data folder)."""
        folder = paths.data_dir() if directory is None else Path(directory)
        return folder / f"{self.prefix}_state.npy", folder / f"{self.prefix}_measurement.npy"

    def simulate(self) -> tuple[np.ndarray, np.ndarray]:
        """``(states (steps-1, 6), measurements (steps-1, m))`` of t = 1..steps-1."""
        states, measurements = course_simulation(self.model, self.seed, self.steps)
        return states[1:], measurements[1:]

    def generate(self, force: bool = False, directory=None) -> None:
        """Write both files (atomically; a rerun writes identical bytes).

        Existing files are kept unless ``force``; a kept file that :meth:`load` would
        refuse is refused first (``BadInputError`` naming :attr:`command`), before
        anything is written.
        """
        files = self.paths(directory)
        if not force:
            for path, width, what in zip(files, (6, self.width), ("state", "measurement")):
                if path.exists():
                    load_array(path, (None, width), command=self.command,
                               allow_nan_rows=what == "measurement",
                               what=f"{self.prefix} {what} file")
            if all(path.exists() for path in files):
                self.load(directory)
        kept = [keep_existing(path, force) for path in files]  # each says so
        if all(kept):
            return
        for path, array, keep in zip(files, self.simulate(), kept):
            if not keep:
                save_npy(path, array, force=True)
                print(f"  wrote {path} {array.shape}", flush=True)

    def missing(self, directory=None) -> list[tuple[Path, str]]:
        """(path, command that makes it) of each file that is missing."""
        return [(path, "pset4 data") for path in self.paths(directory) if not path.exists()]

    def load(self, directory=None) -> tuple[np.ndarray, np.ndarray]:
        """``(states (N, 6), measurements (N, m))`` float64 of t = 1..N, both files checked.

        Real-valued, finite, the shapes, N >= 1 rows in both; a measurement row may be all
        NaN (a missing measurement: the filter only predicts there).
        ``pset4.errors.MissingInputError`` or ``BadInputError`` naming the file and
        :attr:`command` otherwise.
        """
        state_path, measurement_path = self.paths(directory)
        states = load_array(state_path, (None, 6), command=self.command,
                            what=f"{self.prefix} state file")
        measurements = load_array(measurement_path, (None, self.width),
                                  command=self.command, allow_nan_rows=True,
                                  what=f"{self.prefix} measurement file")
        if len(states) == 0:
            raise BadInputError("expected at least one row (t = 1..N), got 0", path=state_path,
                                command=self.command)
        if len(states) != len(measurements):
            raise BadInputError(f"expected one state per measurement (rows t = 1..N), got "
                                f"{len(states)} rows here and {len(measurements)} in "
                                f"{measurement_path.name}", path=state_path,
                                command=self.command)
        problem = implausible_measurements(measurements)
        if problem is not None:
            raise BadInputError(problem, path=measurement_path, command=self.command)
        return states, measurements

    def must_filter(self, directory=None):
        """:func:`data_must_filter` of this data set's measurement file."""
        return data_must_filter(self.paths(directory)[1], self.command)


def course_simulation(model_class, seed: int, T: int = 100):
    """``np.random.seed(seed); model_class().simulation(T)`` without touching the global state.

    A ``RandomState(seed)`` draws exactly what the seeded global generator would.
    Returns ``(states (T, 6), observations (T, m))``, t = 0..T-1.
    """
    return model_class(np.random.RandomState(seed)).simulation(T)


def writes(command: str, force: bool, fast: bool) -> list[Path]:
    """The folders a fly stage's ``command`` writes in: data/ for data, the figures."""
    return {"data": [paths.data_dir()], "figures": [paths.figure_dir()]}.get(command, [])


@contextmanager
def data_must_filter(path: Path, command: str):
    """Run the block's filters on a data set: a ``FilterDivergenceError`` there is the data's
    fault (finite values no fly produces: far outside the image, say), raised as a
    ``BadInputError`` naming the measurement file ``path`` and ``command``."""
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            yield
    except FilterDivergenceError as error:
        raise BadInputError(f"the EKF cannot follow these measurements ("
                            f"{str(error).split(':')[0]}): not measurements of the model's fly",
                            path=path, command=command) from None


def per_axis_errors(states, means, covs) -> dict:
    """Position/velocity RMSE and mean posterior std per state axis over all leading dims."""
    mean_std = posterior_std(covs).reshape(-1, len(STATE_NAMES)).mean(axis=0)
    return {"rmse": by_axis(rmse(means - states)), "mean_std": by_axis(mean_std)}


def prior_comparison(model, states, measurements) -> dict:
    """The starter's P0 (0.01 I3) against the handout's (0.1 I3) on one data set.

    ``states`` (N, 6), ``measurements`` (N, m) of t = 1..N. Returns the max and RMS over
    t of the distance (m) between the two filters' position means, and each filter's
    position RMSE (m, over t and the three axes) against the true states.
    """
    starter = run_filter(model, measurements, process.INITIAL_MEAN,
                         process.STARTER_INITIAL_COV)
    handout = run_filter(model, measurements, process.INITIAL_MEAN,
                         process.HANDOUT_INITIAL_COV)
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
    nees = normalized_squared(states - result.means, result.covs)
    return (consistency_summary(nees, states.shape[-1]),
            consistency_summary(result.nis, result.predicted_obs_means.shape[-1]))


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
