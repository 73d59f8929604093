"""The figures of the fly tracker (problems 2 and 3), drawn by the starter's mains in p2.py
and p3.py and by the report's stages alike.

Positions in the camera frame (x right, y down, z forward, metres), measurements in pixels
(u column, v row); matplotlib is imported when the module is (``common.plotting``).
"""

from __future__ import annotations

import numpy as np

from common import plotting, process
from common.camera import project, to_right_image
from common.metrics import posterior_std


def plot_simulation(states, observations):
    """Figure 2c: the simulated trajectory in 3D and its measurements in the image."""
    import matplotlib.pyplot as plt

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


def figure_mono_predicted_measurements(measurements, obs_means, obs_covs,
                                       title: str = "2e: predicted measurements (95 % "
                                                    "ellipses) over measurements"):
    """2e: predicted measurements (N, 2) with 95 % ellipses of S (N, 2, 2) over the
    measurements (N, 2), in the 640 x 480 image."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6))
    plotting.setup_image_axes(ax, title)
    plot_predicted_measurements(ax, measurements, obs_means, obs_covs)
    return fig


def figure_mono_estimated_positions(states, means, covs,
                                    title: str = "2e: EKF position estimates over the true "
                                                 "trajectory (mono)"):
    """2e: estimated positions (N, 6) with 95 % ellipsoids over the true states (N, 6)."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 7))
    plot_estimated_positions(fig, 111, states, means, covs, title)
    return fig


def figure_consistency(nees_summary: dict, nis_summary: dict, times, title: str):
    """NEES and NIS averaged over Monte Carlo runs (``common.consistency.consistency_summary``
    of each), with their 95 % bands, over ``times`` (s)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True, constrained_layout=True)
    plotting.plot_consistency(axes[0], nees_summary, "NEES", times)
    plotting.plot_consistency(axes[1], nis_summary, "NIS", times)
    axes[1].set_xlabel("time (s)")
    fig.suptitle(title)
    return fig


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
