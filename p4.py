"""Problem 4: a linear Kalman filter whose measurements come from a learned ball detector.

Positions are in the frame of the course's ball labels (x right, y *up*, z forward,
metres). The state x = (p, v) follows the problem-2 process model (A, Q of
``common.process``); the *measurement* is the detector's estimate of the ball centre,
z_t = H x_t + v_t with H = [I3 | 0] and v_t ~ N(0, R).

R and the outlier gate belong to the detections they filter
(``common.observation_noise.resolve``): those that ``pset4 train`` stored in
data/Q4_observation_noise.json for the predictions now in data/, else refitted from
data/Q4B_predictions.npy against Q4B's ground truth. ``Q4_solution().noise().source`` says
which. data/ is that of ``$PSET4_ROOT`` when set, else the one beside this file.

Outlier rejection (part d), inside ``KF(observations, mu_0, sigma_0, True)``, as the
course's main calls it on the predictions file alone:

1. a detection that occurs three times or more, exactly, is the detector's answer to an
   image without a ball (a deterministic detector gives one output for one white image; a
   real ball's image repeats at most twice, ``common.observation_noise.repeated_rows``): a
   missing measurement, the filter only predicts;
2. a detection whose normalised innovation squared rᵀ S⁻¹ r (r = z - H x̂⁻,
   S = H P⁻ Hᵀ + R: where the observation model expects the measurement, and how sure it
   is) exceeds the gate is rejected too.

The loop is the shared ``common.kalman.run_filter``. ``python p4.py`` filters
data/Q4B_* and data/Q4D_* as the starter's main does (PNGs into outputs/).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common import observation_noise, process
from common.checks import as_real_array, check_shape
from common.kalman import run_filter
from common.main_files import data_folder

#: Frames in each trajectory (row 0 is t = 0).
TRAJECTORY_FRAMES = 1000


def starter_prior(first_position) -> tuple[np.ndarray, np.ndarray]:
    """The course main's prior: mu_0 = (the first ground-truth position (3,) m, zero
    velocity) and sigma_0 = blockdiag(0.01 I3, 0 I3)."""
    position = check_shape("first_position", first_position, (3,))
    return np.concatenate([position, np.zeros(3)]), process.STARTER_INITIAL_COV.copy()


class Q4_solution:
    """The ball tracker: linear Kalman filter on 3D detections (model functions batch over x).

    ``data_dir``: the folder of the predictions and noise file that R and the gate belong
    to (default: ``common.main_files.data_folder``: $PSET4_ROOT/data, else data/ beside
    this file). ``Q4_solution()`` is the course's call.
    """

    def __init__(self, data_dir=None):
        if data_dir is not None and not Path(data_dir).is_dir():
            what = "a file" if Path(data_dir).exists() else "missing"
            raise ValueError(f"data_dir: expected the folder of the predictions and the noise "
                             f"file, got {data_dir} ({what})")
        self.data_dir = Path(data_folder(__file__) if data_dir is None else data_dir)

    #: A (6, 6) = [[I3, dt I3], [0, 0.8 I3]], dt = 0.1 s.
    system_matrix = staticmethod(process.system_matrix)
    #: Q (6, 6) = blockdiag(0 I3, 0.05 I3) (m²/s²; the noise enters the velocity).
    process_noise_covariance = staticmethod(process.process_noise_covariance)

    def noise(self) -> observation_noise.ObservationNoise:
        """R, the gate and where they came from, for the predictions in ``data_dir``."""
        return observation_noise.resolve(self.data_dir)

    def observation_noise_covariance(self) -> np.ndarray:
        """R (3, 3) m², constant and diagonal, fitted to the detections (see ``noise``)."""
        return self.noise().R

    def outlier_gate(self) -> float:
        """The NIS above which a detection is rejected (see ``noise``)."""
        return self.noise().gate

    @staticmethod
    def observation(x) -> np.ndarray:
        """h(x) = H x = the position (..., 3) m of states x (..., 6)."""
        return check_shape("x", x, (6,), allow_batch=True)[..., :3]

    @staticmethod
    def observation_state_jacobian(x=None) -> np.ndarray:
        """H = [I3 | 0]: (3, 6), or (..., 3, 6) for states x (..., 6); H is constant, so
        x may be left out (the starter calls it without one)."""
        if x is None:
            return np.eye(3, 6)
        x = check_shape("x", x, (6,), allow_batch=True)
        return np.broadcast_to(np.eye(3, 6), x.shape[:-1] + (3, 6))

    def filter(self, observations, mu_0, sigma_0, remove_outliers: bool = False):
        """The ``common.kalman.FilterResult`` of observations (N, 3) of t = 1..N (see ``KF``).

        Its ``accepted`` (N,) is False where a detection was not used (missing, repeated or
        over the gate).
        """
        if not (isinstance(remove_outliers, (bool, np.bool_)) or (
                isinstance(remove_outliers, (int, np.integer)) and remove_outliers in (0, 1))):
            raise ValueError(f"remove_outliers: expected True or False, got "
                             f"{type(remove_outliers).__name__} {remove_outliers!r}")
        z, gate = as_real_array("observations", observations), None
        if remove_outliers:
            if z.ndim in (2, 3) and z.size:  # other shapes: run_filter's own message
                repeated = np.stack([observation_noise.repeated_rows(run)
                                     for run in z.reshape((-1,) + z.shape[-2:])])
                z = np.where(repeated.reshape(z.shape[:-1])[..., None], np.nan, z)
            gate = self.outlier_gate()
        return run_filter(self, z, mu_0, sigma_0, nis_gate=gate,
                          prior_names=("mu_0", "sigma_0"))

    def KF(self, observations, mu_0, sigma_0, remove_outliers=False):
        """Kalman filter over detections (N, 3) m of t = 1..N from x_0 ~ N(mu_0 (6,), sigma_0).

        With ``remove_outliers`` (part d) a detection that occurs three times or more, exactly
        (the detector's answer without a ball), or fails the NIS gate is not used.
        A row of NaN is a missing detection (predict only). Returns ``(state_means (N+1, 6),
        state_covs (N+1, 6, 6), predicted_obs_means (N, 3), predicted_obs_covs (N, 3,
        3))``, the state arrays starting with mu_0 / sigma_0 (t = 0). One trajectory
        only: a batch (B, N, 3) is refused with a ``ValueError`` before filtering.
        """
        observations = as_real_array("observations", observations)
        if observations.ndim != 2 or observations.shape[1] != 3:
            raise ValueError(f"observations: expected shape (N, 3) (one trajectory), got "
                             f"{observations.shape}")
        mu_0 = check_shape("mu_0", mu_0, (6,))
        sigma_0 = check_shape("sigma_0", sigma_0, (6, 6))
        result = self.filter(observations, mu_0, sigma_0, remove_outliers)
        means, covs = with_initial_state(result, mu_0, sigma_0)
        return means, covs, result.predicted_obs_means, result.predicted_obs_covs


def with_initial_state(result, mu_0, sigma_0):
    """Posterior means (N+1, 6) and covariances (N+1, 6, 6) of a FilterResult, t = 0 first."""
    return (np.concatenate([np.asarray(mu_0)[None], result.means]),
            np.concatenate([np.asarray(sigma_0)[None], result.covs]))


if __name__ == "__main__":  # the starter's main: 4b, 4c and 4d on data/Q4B_*, data/Q4D_*
    import sys

    from common.main_files import (
        read_main_inputs,
        require_matplotlib,
        safe_console,
        write_main_figures,
    )

    safe_console()
    require_matplotlib(__file__)
    import matplotlib.pyplot as plt

    def tracks_figure(truth, detections, means, title):
        """3D, x-z and y-z views of the truth, the detections and the estimates (N, 3) m."""
        fig = plt.figure(figsize=(16, 5))
        ax = fig.add_subplot(131, projection="3d")
        ax.plot(*truth.T, color="black", label="ground truth")
        ax.plot(*detections.T, ".", color="tab:orange", ms=2, label="detections")
        ax.plot(*means[:, :3].T, color="tab:blue", label="Kalman filter")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend()
        for position, axis, name in ((132, 0, "x"), (133, 1, "y")):
            ax = fig.add_subplot(position)
            ax.plot(truth[:, axis], truth[:, 2], color="black")
            ax.plot(detections[:, axis], detections[:, 2], ".", color="tab:orange", ms=2)
            ax.plot(means[:, axis], means[:, 2], color="tab:blue")
            ax.set_xlabel(f"{name} (m)")
            ax.set_ylabel("z (m)")
            ax.set_title(f"{name} vs z")
        fig.suptitle(title)
        fig.subplots_adjust(left=0.03, right=0.97, wspace=0.35)
        return fig

    def filtered(solution, truth, detections, remove_outliers):
        """The course main's call: ``KF(detections[1:], (truth[0], 0), P0, remove_outliers)``;
        returns the means (1000, 6) and a line of what the filter did."""
        mu_0, sigma_0 = starter_prior(truth[0])
        means, _, _, _ = solution.KF(detections[1:], mu_0, sigma_0, remove_outliers)
        result = solution.filter(detections[1:], mu_0, sigma_0, remove_outliers)
        rmse = float(np.sqrt(np.mean(np.sum((means[1:, :3] - truth[1:]) ** 2, axis=1))))
        repeated = int(observation_noise.repeated_rows(detections[1:]).sum()) \
            if remove_outliers else 0
        rejected = int((~result.accepted).sum())
        return means, (f"RMSE {rmse:.3f} m; rejected {rejected} of {len(result.accepted)} "
                       f"detections ({repeated} repeated, {rejected - repeated} over the gate)")

    try:
        frames = (TRAJECTORY_FRAMES, 3)
        b_truth, d_truth = read_main_inputs(__file__, {
            "Q4B_data/Q4B_positions_gt.npy": frames, "Q4D_data/Q4D_positions_gt.npy": frames})
        b_detections, d_detections = read_main_inputs(__file__, {
            "Q4B_predictions.npy": frames, "Q4D_predictions.npy": frames}, made_by="pset4 train")
        solution = Q4_solution()
        noise = solution.noise()
        print(f"{noise.source}: R = diag({', '.join(f'{v:.3g}' for v in np.diag(noise.R))}) "
              f"m², gate NIS {noise.gate:.3g}")
        figures = {}
        for name, truth, detections, remove, title in (
                ("4b_trajectory", b_truth, b_detections, False, "4b: Q4B"),
                ("4c_no_rejection", d_truth, d_detections, False,
                 "4c: Q4D without outlier rejection"),
                ("4d_with_rejection", d_truth, d_detections, True,
                 "4d: Q4D with outlier rejection")):
            means, summary = filtered(solution, truth, detections, remove)
            print(f"{title}: {summary}")
            figures[name] = tracks_figure(truth, detections, means, f"{title}: {summary}")
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p4.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("p4.py: interrupted; the PNGs written so far are whole", file=sys.stderr)
        sys.exit(130)
