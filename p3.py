"""Problem 3: the extended Kalman filter with a calibrated, perfectly parallel stereo camera.

The measurement is z = (u_L, v_L, d_L) in pixels: the fly's pixel in the left image and
its disparity d_L = u_L - u_R = f b / z > 0 (b = 0.2 m, the right camera at +b along x;
states in the left camera's frame: x right, y down, z forward, metres). The process and
the filter loop are those of problem 2; :class:`Q3_solution` overrides only the model.
``python p3.py`` simulates and filters as the starter's main does (PNGs into outputs/
beside it); ``pset4 data`` then ``pset4 figures`` draw the report's figures and metrics.
"""

from __future__ import annotations

import numpy as np

from common.camera import BASELINE, FOCAL, project, project_jacobian, to_right_image
from common.checks import position_function, position_jacobian
from p2 import PIXEL_VARIANCE, Q2_solution

#: ``np.random.seed`` of the course's data set Q3D, and its files in data/.
DATA_SEED = 315
STATE_FILE = "Q3D_state.npy"
MEASUREMENT_FILE = "Q3D_measurement.npy"

#: (u_L, v_L, u_R, v_R) -> (u_L, v_L, d_L = u_L - u_R): the linear map behind R.
STEREO_SELECTION = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, -1.0, 0.0]])


def stereo_noise_covariance(pixel_variance: float = PIXEL_VARIANCE) -> np.ndarray:
    """R (3, 3) px² of (u_L, v_L, d_L) for independent noise of ``pixel_variance`` on each pixel.

    With M = ``STEREO_SELECTION`` and Cov(u_L, v_L, u_R, v_R) = σ² I4, R = σ² M Mᵀ =
    σ² [[1, 0, 1], [0, 1, 0], [1, 0, 2]]: u_L and d_L share the noise of u_L.
    """
    return pixel_variance * STEREO_SELECTION @ STEREO_SELECTION.T


def stereo_project(points: np.ndarray) -> np.ndarray:
    """(u_L, v_L, d_L) pixels (..., 3) of left-camera-frame points (..., 3) in metres, z > 0.

    d_L = u_L - u_R = f b / z: the right camera sees the point at x - b. Computed as that
    difference of the two projections, as the course's Q3D files were (to one ulp).
    """
    left = project(points)
    right_u = project(points - np.array([BASELINE, 0.0, 0.0]))[..., 0]
    return np.concatenate([left, (left[..., 0] - right_u)[..., None]], axis=-1)


def stereo_project_jacobian(points: np.ndarray) -> np.ndarray:
    """d(u_L, v_L, d_L)/d(x, y, z), shape (..., 3, 3); the last row is (0, 0, -f b / z²)."""
    z = points[..., 2]
    zero = np.zeros_like(z)
    disparity_row = np.stack([zero, zero, -FOCAL * BASELINE / z**2], axis=-1)
    return np.concatenate([project_jacobian(points), disparity_row[..., None, :]], axis=-2)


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
        return position_function(x, stereo_project)

    @staticmethod
    def observation_state_jacobian(x) -> np.ndarray:
        """H = dh/dx (..., 3, 6): problem 2's two rows and (0, 0, -f b/z², 0, 0, 0)."""
        return position_jacobian(x, stereo_project_jacobian)


if __name__ == "__main__":  # the starter's main: 3d's stereo filter on data/Q3D_*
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
    import matplotlib.pyplot as plt

    from common import plotting
    from common.fly_figures import figure_estimated_positions, figure_predicted_measurements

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
        check_fly_data(__file__, "Q3D", states, measurements)
        means, covs, obs_means, obs_covs = Q3_solution().EKF(measurements)
        figures["3d_predicted_measurements"] = figure_predicted_measurements(
            measurements, obs_means, obs_covs)
        figures["3d_estimated_positions"] = figure_estimated_positions(states, means, covs)
        for path in write_main_figures(__file__, figures):
            print(f"wrote {path}")
    except (OSError, ValueError, np.linalg.LinAlgError) as error:
        print(f"p3.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("p3.py: interrupted; the PNGs written so far are whole", file=sys.stderr)
        sys.exit(130)
