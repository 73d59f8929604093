"""Problem 2: an extended Kalman filter tracking a fly with one camera.

The model (camera frame: x right, y down, z forward; metres, pixels):
x_{t+1} = A x_t + w,  w ~ N(0, Q);  z_t = h(x_t) + v,  v ~ N(0, R = diag(5, 5) px²),
with h the pinhole projection through K. Run ``python p2.py`` for the figures.
"""

from __future__ import annotations

import numpy as np

from common import process
from common.camera import project, project_jacobian
from common.checks import check_in_front, check_shape
from common.kalman import run_filter

#: Mono pixel noise: R = diag(5, 5) px².
PIXEL_VARIANCE = 5.0


class Q2_solution:
    """The monocular fly tracker; the model functions accept x of shape (6,) or (..., 6)."""

    def __init__(self, rng: np.random.Generator | int | None = None):
        """``rng``: a ``numpy.random.Generator`` or a seed for :meth:`simulation`."""
        self.rng = np.random.default_rng(rng)

    @staticmethod
    def system_matrix() -> np.ndarray:
        """A (6, 6) = [[I3, dt I3], [0, 0.8 I3]], dt = 0.1 s."""
        return process.system_matrix()

    @staticmethod
    def process_noise_covariance() -> np.ndarray:
        """Q (6, 6) = blockdiag(0 I3, 0.05 I3) (m²/s²; the noise enters the velocity)."""
        return process.process_noise_covariance()

    @staticmethod
    def observation_noise_covariance() -> np.ndarray:
        """R (2, 2) = diag(5, 5) px²."""
        return PIXEL_VARIANCE * np.eye(2)

    @staticmethod
    def observation(x) -> np.ndarray:
        """h(x) = (u, v) pixels, shape (..., 2), for states x (..., 6) with z > 0."""
        x = check_shape("x", x, (6,), allow_batch=True)
        check_in_front("x", x)
        return project(x[..., :3])

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H = dh/dx (..., 2, 6): [[f/z, 0, -f x/z², 0, 0, 0], [0, f/z, -f y/z², 0, 0, 0]]."""
        x = check_shape("x", x, (6,), allow_batch=True)
        check_in_front("x", x)
        H = np.zeros(x.shape[:-1] + (2, 6))
        H[..., :3] = project_jacobian(x[..., :3])
        return H

    def simulation(self, T: int = 100) -> tuple[np.ndarray, np.ndarray]:
        """Simulate T steps from rest at p0: ``(states (T, 6), observations (T, m))``, t = 0..T-1."""
        return process.simulate(self, self.rng, T, process.INITIAL_MEAN)

    def EKF(self, observations):
        """Extended Kalman filter over observations (N, m) or (B, N, m) of t = 1..N.

        Starts from x_0 ~ N(p0 at rest, P0). Returns ``(state_means (N, 6), state_covs
        (N, 6, 6), predicted_obs_means (N, m), predicted_obs_covs (N, m, m))`` with the
        batch dimension in front when given; the initial state is not included. A row
        of NaN is a missing measurement (predict only).
        """
        result = run_filter(self, observations, process.INITIAL_MEAN, process.INITIAL_COV)
        return result.means, result.covs, result.predicted_obs_means, result.predicted_obs_covs


if __name__ == "__main__":
    print("figures for problem 2 follow")
