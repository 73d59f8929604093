"""Problem 4: a linear Kalman filter whose measurements come from a learned ball detector.

Positions are in the frame of the course's ball labels (x right, y *up*, z forward,
metres). The state x = (p, v) follows the problem-2 process model (A, Q of
``common.process``); the *measurement* is the detector's estimate of the ball centre,
z_t = H x_t + v_t with H = [I3 | 0] and v_t ~ N(0, R), R the diagonal covariance of the
detector's residuals on the test images whose ball is wholly in view, stored by
``pset4 train`` in data/Q4_observation_noise.json with the outlier gate.

Outlier rejection (part d): a frame whose detector says "no ball visible" (its
visibility, data/Q4*_visible.npy, at most ``VISIBLE_THRESHOLD``) becomes a missing
measurement, a row of NaN: the filter only predicts (``measurements_for_filter``). A
detection whose normalised innovation squared rᵀ S⁻¹ r (r = z - H x̂⁻, S = H P⁻ Hᵀ + R)
exceeds the gate is rejected too. Without a visibility file (the course's own
predictions file) the gate alone works; without rejection (part c) the raw detections
are used. The loop is the shared ``common.kalman.run_filter``.

``python p4.py`` filters data/Q4B_* and data/Q4D_* as the starter's main does (PNGs into
outputs/ beside it); ``pset4 train`` and ``pset4 figures`` make the report's figures.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from common import process
from common.checks import as_real_array, check_shape
from common.kalman import gate_threshold, run_filter
from common.noise_file import read_noise_file

#: Without a calibrated gate the filter rejects an NIS over chi2.ppf(GATE_PROBABILITY, 3)
#: = 30.7, which Gaussian errors exceed once in 10⁶ frames (with a warning).
GATE_PROBABILITY = 0.999999
#: Used, with a warning, only when no trained detector has stored its R yet: the
#: residual variances of the accuracy goal (0.05 m in x, y; 0.10 m in z), m².
DEFAULT_R = np.diag([0.05**2, 0.05**2, 0.10**2])
#: The noise file's name in the data folder.
NOISE_FILE = "Q4_observation_noise.json"
#: A frame counts as "ball visible" when the detector's probability exceeds this.
VISIBLE_THRESHOLD = 0.5
#: Frames in each trajectory (row 0 is t = 0).
TRAJECTORY_FRAMES = 1000


class Q4_solution:
    """The ball tracker: linear Kalman filter on 3D detections (model functions batch over x)."""

    #: The noise file of R and the gate that ``pset4 train`` writes: data/ beside this file,
    #: as in the repository and in the autograder's archive (a subclass may name another).
    noise_file = Path(__file__).resolve().parent / "data" / NOISE_FILE

    #: A (6, 6) = [[I3, dt I3], [0, 0.8 I3]], dt = 0.1 s.
    system_matrix = staticmethod(process.system_matrix)
    #: Q (6, 6) = blockdiag(0 I3, 0.05 I3) (m²/s²; the noise enters the velocity).
    process_noise_covariance = staticmethod(process.process_noise_covariance)

    @classmethod
    def observation_noise_covariance(cls) -> np.ndarray:
        """R (3, 3) m²: the detector's test-set residual covariance from the noise file;
        ``DEFAULT_R`` with a warning when there is none."""
        noise = read_noise_file(cls.noise_file)
        if noise is None:
            diagonal = ", ".join(f"{v:.4g}" for v in np.diag(DEFAULT_R))
            warnings.warn(f"{cls.noise_file} not found (run `pset4 train`); using the "
                          f"default R = diag({diagonal}) m²", stacklevel=2)
            return DEFAULT_R.copy()
        return noise["R"]

    @staticmethod
    def observation(x) -> np.ndarray:
        """h(x) = H x = the position (..., 3) m of states x (..., 6)."""
        return check_shape("x", x, (6,), allow_batch=True)[..., :3]

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H (..., 3, 6) = [I3 | 0] for states x (..., 6)."""
        x = check_shape("x", x, (6,), allow_batch=True)
        return np.broadcast_to(np.eye(3, 6), x.shape[:-1] + (3, 6))

    @classmethod
    def outlier_gate(cls) -> float:
        """The NIS above which a detection is rejected, from the noise file (``pset4 train``
        calibrates it); the chi-square floor with a warning when there is none."""
        noise = read_noise_file(cls.noise_file)
        if noise is None or noise["gate"] is None:
            floor = gate_threshold(3, GATE_PROBABILITY)
            warnings.warn(f"no calibrated gate in {cls.noise_file} (run `pset4 train`); "
                          f"using chi2.ppf({GATE_PROBABILITY}, 3) = {floor:.1f}", stacklevel=2)
            return floor
        return noise["gate"]

    def filter(self, observations, mu_0, sigma_0, remove_outliers: bool):
        """The ``common.kalman.FilterResult`` of observations (N, 3) of t = 1..N (see ``KF``)."""
        if not (isinstance(remove_outliers, (bool, np.bool_)) or (
                isinstance(remove_outliers, (int, np.integer)) and remove_outliers in (0, 1))):
            raise ValueError(f"remove_outliers: expected True or False, got "
                             f"{type(remove_outliers).__name__} {remove_outliers!r}")
        gate = self.outlier_gate() if remove_outliers else None
        return run_filter(self, observations, mu_0, sigma_0, nis_gate=gate,
                          prior_names=("mu_0", "sigma_0"))

    def KF(self, observations, mu_0, sigma_0, remove_outliers):
        """Kalman filter over detections (N, 3) m of t = 1..N from x_0 ~ N(mu_0 (6,), sigma_0).

        With ``remove_outliers`` a detection failing the NIS gate is not used. A row of
        NaN is a missing detection (predict only). Returns ``(state_means (N+1, 6),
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

def measurements_for_filter(detections, visible, remove_outliers: bool) -> np.ndarray:
    """The filter's measurements (N, 3) m of detections (N, 3) and visibility (N,) or None.

    With ``remove_outliers`` a frame whose visibility is at most ``VISIBLE_THRESHOLD``
    becomes a row of NaN (missing: predict only); otherwise (part c), or without a
    visibility file, the raw detections.
    """
    z = np.array(detections, dtype=float)
    if remove_outliers and visible is not None:
        z[np.asarray(visible) <= VISIBLE_THRESHOLD] = np.nan
    return z


if __name__ == "__main__":  # the starter's main: 4b, 4c and 4d on data/Q4B_*, data/Q4D_*
    import sys

    import matplotlib.pyplot as plt

    from common.main_files import read_main_inputs, write_main_figures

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

    def filtered(detections, visible, remove_outliers):
        z = measurements_for_filter(detections, visible, remove_outliers)
        means, _, _, _ = Q4_solution().KF(z[1:], process.INITIAL_MEAN, process.INITIAL_COV,
                                          remove_outliers)
        return means

    try:
        frames = (TRAJECTORY_FRAMES, 3)
        b_truth, d_truth = read_main_inputs(__file__, {
            "Q4B_data/Q4B_positions_gt.npy": frames, "Q4D_data/Q4D_positions_gt.npy": frames})
        b_detections, d_detections = read_main_inputs(__file__, {
            "Q4B_predictions.npy": frames, "Q4D_predictions.npy": frames}, made_by="pset4 train")
        visibility = Path(__file__).resolve().parent / "data" / "Q4D_visible.npy"
        d_visible = (read_main_inputs(__file__, {visibility.name: (TRAJECTORY_FRAMES,)},
                                      made_by="pset4 train")[0]
                     if visibility.exists() else None)
        figures = {
            "4b_trajectory": tracks_figure(b_truth, b_detections,
                                           filtered(b_detections, None, False), "4b: Q4B"),
            "4c_no_rejection": tracks_figure(d_truth, d_detections,
                                             filtered(d_detections, d_visible, False),
                                             "4c: Q4D without outlier rejection"),
            "4d_with_rejection": tracks_figure(d_truth, d_detections,
                                               filtered(d_detections, d_visible, True),
                                               "4d: Q4D with outlier rejection")}
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p4.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
