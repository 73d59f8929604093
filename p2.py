"""Problem 2: an extended Kalman filter tracking a fly with one camera.

The model (camera frame: x right, y down, z forward; metres, pixels):
x_{t+1} = A x_t + w,  w ~ N(0, Q);  z_t = h(x_t) + v,  v ~ N(0, R = diag(5, 5) px²),
with h the pinhole projection through K. ``python p2.py`` simulates and filters as the
starter's main does (PNGs into outputs/ beside it); ``pset4 figures --only p2`` draws the
report's figures.
"""

from __future__ import annotations

import numpy as np

from common import process
from common.camera import project, project_jacobian
from common.checks import (
    API_MARGIN,
    as_real_array,
    implausible_measurements,
    position_function,
    position_jacobian,
)
from common.kalman import check_estimates_in_front, run_filter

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
        return position_function(x, project)

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H = dh/dx (..., 2, 6): [[f/z, 0, -f x/z², 0, 0, 0], [0, f/z, -f y/z², 0, 0, 0]]."""
        return position_jacobian(x, project_jacobian)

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
        Pixels no camera could measure (``common.checks.implausible_measurements`` with
        ``API_MARGIN``: 100 image widths outside, or a disparity 5 sigma below 0) are
        refused with a ``ValueError``, and an estimate pushed behind the camera with a
        ``common.kalman.FilterDivergenceError``.
        """
        cov0 = process.DEFAULT_INITIAL_COV if sigma_0 is None else sigma_0
        z = as_real_array("observations", observations)
        if z.ndim in (2, 3) and z.shape[-1] in (2, 3):  # other shapes: run_filter's message
            problem = implausible_measurements(z.reshape(-1, z.shape[-1]), margin=API_MARGIN)
            if problem is not None:
                raise ValueError(f"observations: {problem}")
        result = run_filter(self, z, process.INITIAL_MEAN, cov0,
                            prior_names=("mean0", "sigma_0"))
        check_estimates_in_front(result.means)
        return result.means, result.covs, result.predicted_obs_means, result.predicted_obs_covs


#: ``np.random.seed`` of the course's data/Q2E_*.npy (and of figure 2c, the same trajectory).
DATA_SEED = 402


if __name__ == "__main__":  # the starter's main: 2c's simulation, 2e's filter on data/Q2E_*
    import sys

    from common.main_files import (
        check_fly_data,
        read_main_inputs,
        require_matplotlib,
        safe_console,
        write_main_figures,
    )

    safe_console()
    require_matplotlib(__file__)
    from common.fly_figures import (
        figure_mono_estimated_positions,
        figure_mono_predicted_measurements,
        plot_simulation,
    )
    np.random.seed(DATA_SEED)  # noqa: NPY002 (the starter seeds the global generator)
    sim_states, sim_observations = Q2_solution().simulation()
    figures = {"2c_simulation": plot_simulation(sim_states, sim_observations)}
    try:
        measurements, states = read_main_inputs(
            __file__, {"Q2E_measurement.npy": (None, 2), "Q2E_state.npy": (None, 6)})
        check_fly_data(__file__, "Q2E", states, measurements)
        means, covs, obs_means, obs_covs = Q2_solution().EKF(measurements)
        figures["2e_predicted_measurements"] = figure_mono_predicted_measurements(
            measurements, obs_means, obs_covs)
        figures["2e_estimated_positions"] = figure_mono_estimated_positions(states, means, covs)
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p2.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("p2.py: interrupted; the PNGs written so far are whole", file=sys.stderr)
        sys.exit(130)
