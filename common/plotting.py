"""Plot helpers shared by the problems. Each takes an ``ax``, returns what it drew, never shows."""

from __future__ import annotations

import numpy as np
from matplotlib.patches import Ellipse
from scipy.stats import chi2

from common.camera import HEIGHT, WIDTH
from common.checks import as_real_array, check_covariance, check_finite, check_shape

#: Probability mass inside the drawn error ellipses and ellipsoids.
CONFIDENCE = 0.95
AXIS_NAMES = ("x", "y", "z")


def confidence_scale(dim: int, probability: float = CONFIDENCE) -> float:
    """Mahalanobis radius enclosing ``probability`` of a ``dim``-D Gaussian: sqrt(chi2.ppf)."""
    return float(np.sqrt(chi2.ppf(probability, dim)))


def ellipse_axes(covariance, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Semi-axis lengths (dim,) and directions (columns, (dim, dim)) of the 95 % region.

    Uses the leading ``dim`` x ``dim`` block of a square ``covariance`` (so a full state
    covariance draws its position part); raises ``ValueError`` if it is smaller, not
    square, not finite, not symmetric or not positive semi-definite (``check_covariance``).
    """
    cov = as_real_array("covariance", covariance)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1] or cov.shape[0] < dim:
        raise ValueError(f"covariance: expected a square matrix of size {dim} or more, "
                         f"got shape {cov.shape}")
    cov = check_covariance("covariance", cov[:dim, :dim], dim)
    values, vectors = np.linalg.eigh(cov)
    return confidence_scale(dim) * np.sqrt(np.clip(values, 0.0, None)), vectors


def _centre(mean, dim: int) -> np.ndarray:
    mean = as_real_array("mean", mean)
    if mean.ndim != 1 or mean.shape[0] < dim:
        raise ValueError(f"mean: expected a vector of {dim} or more entries, got shape "
                         f"{mean.shape}")
    return check_finite("mean", mean[:dim])


def _check_axes(ax, dim: int) -> None:
    """ValueError unless ``ax`` is a matplotlib Axes of ``dim`` (2 or 3) dimensions.

    An ellipse patch added to 3-D axes is drawn flat in the wrong place without an error,
    and 2-D axes have no ``plot_wireframe``, so both are refused here, naming ``ax``.
    """
    from matplotlib.axes import Axes

    if not isinstance(ax, Axes):
        raise ValueError(f"ax: expected a matplotlib Axes, got {type(ax).__name__}")
    got = 3 if ax.name == "3d" else 2
    if got != dim:
        other = {2: "draw_2d", 3: "draw_3d"}[got]
        made = "plt.subplots()" if dim == 2 else "fig.add_subplot(projection='3d')"
        raise ValueError(f"ax: expected {dim}-D axes (as {made} makes), got {got}-D axes "
                         f"({type(ax).__name__}; {other} draws on those)")


def draw_2d(ax, covariance, mean, **style):
    """Draw the 95 % error ellipse of N(mean (2,), covariance (2, 2)) on ``ax``; return it.

    ``ax`` is a 2-D matplotlib Axes; 3-D axes raise ``ValueError`` (see :func:`draw_3d`).
    A longer ``mean`` is taken as a vector whose first two entries the covariance is of
    (a stereo measurement (u, v, d) with the covariance of (u, v), or a state (p, v)).
    """
    _check_axes(ax, 2)
    radii, vectors = ellipse_axes(covariance, 2)
    angle = np.degrees(np.arctan2(vectors[1, 1], vectors[0, 1]))
    style = {"fill": False, "edgecolor": "tab:red", "linewidth": 0.8, "alpha": 0.7} | style
    patch = Ellipse(_centre(mean, 2), 2 * radii[1], 2 * radii[0], angle=angle, **style)
    ax.add_patch(patch)
    return patch


def draw_3d(ax, covariance, mean, resolution: int = 16, **style):
    """Draw the 95 % error ellipsoid of N(mean (3,), covariance (3, 3)) as a 3D wireframe.

    ``ax`` is a 3-D matplotlib Axes (``fig.add_subplot(projection="3d")``); 2-D axes raise
    ``ValueError``. A longer ``mean`` is taken as a vector whose first three entries the
    covariance is of (a state (p, v) with the position's covariance). Returns the wireframe.
    """
    _check_axes(ax, 3)
    radii, vectors = ellipse_axes(covariance, 3)
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, resolution),
                       np.linspace(0, np.pi, resolution // 2))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    points = (sphere * radii) @ vectors.T + _centre(mean, 3)
    style = {"color": "tab:red", "linewidth": 0.4, "alpha": 0.35} | style
    return ax.plot_wireframe(points[..., 0], points[..., 1], points[..., 2], **style)


def new_3d_axes(fig, position=111):
    """A 3D axes in the camera frame, labelled in metres."""
    from matplotlib.ticker import MaxNLocator

    ax = fig.add_subplot(position, projection="3d")
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(5))
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, down)")
    ax.set_zlabel("z (m, forward)")
    return ax


def plot_trajectory_3d(ax, positions, label="true trajectory", **style):
    """Plot positions (N, 3) in metres as a line on a 3D ax, marking the start; return the line.

    A NaN (or masked) row leaves a gap in the line.
    """
    p = check_shape("positions", positions, (None, 3))
    (line,) = ax.plot(p[:, 0], p[:, 1], p[:, 2], label=label, **style)
    ax.scatter(*p[0], color=line.get_color(), marker="o", s=30, label="start (t = 0)")
    return line


def set_equal_3d(ax, *point_sets):
    """Give a 3D ax equal metres on every axis, spanning all the given (N, 3) point sets."""
    points = np.concatenate([as_real_array("point_sets", p).reshape(-1, 3) for p in point_sets])
    lo, hi = np.nanmin(points, axis=0), np.nanmax(points, axis=0)  # NaN (masked) rows left out
    centre, half = (lo + hi) / 2, max((hi - lo).max() / 2, 1e-3) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    return ax


def setup_image_axes(ax, title=None, width=WIDTH, height=HEIGHT):
    """Make ``ax`` the 640 x 480 image plane: u to the right, v (the row) pointing down."""
    ax.set_xlim(0, width - 1)
    ax.set_ylim(height - 1, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px, column)")
    ax.set_ylabel("v (px, row)")
    if title:
        ax.set_title(title)
    return ax


def plot_image_measurements(ax, pixels, label="measurements", **style):
    """Scatter pixel measurements (N, 2) = (u, v) on an image-plane ax; return the collection.

    NaN (or masked) rows, missing measurements, are not drawn.
    """
    p = check_shape("pixels", pixels, (None, 2))
    style = {"s": 8, "color": "tab:blue"} | style
    return ax.scatter(p[:, 0], p[:, 1], label=label, **style)


def plot_axis_estimates(axes, times, truth, means, stds, names=AXIS_NAMES, units="m"):
    """Per-axis estimate with a ±2σ band against the truth over time.

    ``axes``: one ax per column of truth/means/stds (N, k); ``units`` one string or one per
    axis. Returns the list of artists drawn.
    """
    units = [units] * len(axes) if isinstance(units, str) else units
    drawn = []
    for k, ax in enumerate(axes):
        drawn.append(ax.plot(times, truth[:, k], color="black", lw=1.2, label="truth")[0])
        drawn.append(ax.plot(times, means[:, k], color="tab:blue", lw=1.0, label="estimate")[0])
        drawn.append(ax.fill_between(times, means[:, k] - 2 * stds[:, k],
                                     means[:, k] + 2 * stds[:, k], color="tab:blue", alpha=0.2,
                                     label="±2σ"))
        ax.set_ylabel(f"{names[k]} ({units[k]})")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(loc="best", fontsize="small")
    return drawn


def plot_consistency(ax, summary: dict, name: str, times=None):
    """Per-step average NEES or NIS (from ``consistency_summary``) with its 95 % band."""
    per_step = summary["per_step"]
    times = np.arange(1, len(per_step) + 1) if times is None else times
    lo, hi = summary["band"]
    line = ax.plot(times, per_step, lw=1.0, label=f"average {name} over {summary['runs']} runs")[0]
    band = ax.axhspan(lo, hi, color="tab:green", alpha=0.2, label="95 % band")
    ax.axhline(summary["dim"], color="black", lw=0.8, ls="--", label=f"expected ({summary['dim']})")
    ax.set_title(f"{name}: mean {summary['mean']:.2f}, {100 * summary['fraction_in_band']:.0f} % "
                 "of steps in band")
    ax.set_ylabel(name)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return line, band
