"""Problem 4's figures: the detector's learning curve and test examples (4a), the balls cut
by the border, the trajectory of Q4B (4b) and the tracks of Q4D (4c, 4d).

Positions in the label frame (x right, y up, z forward), metres; matplotlib throughout.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from ball.dataset import dataset_layout, read_png
from ball.detector import BallImageDataset, image_routes, locate, project_labels, view_parts
from common import process
from common.metrics import posterior_std
from common.plotting import new_3d_axes, set_equal_3d


def plot_learning_curve(ax, history: dict, baseline_mse: float | None = None):
    """Per-epoch train and test MSE (m²) on ``ax`` (log scale); return the lines."""
    epochs = history["epoch"]
    lines = [ax.plot(epochs, history["train_mse"], "o-", ms=3, label="train (mini-batch mean)")[0],
             ax.plot(epochs, history["test_mse"], "s-", ms=3,
                     label=f"test ({history.get('test_in_view', '?')} images: the CNN's, a "
                           "ball in view with its whole blob)")[0]]
    if baseline_mse is not None:
        lines.append(ax.axhline(baseline_mse, color="gray", ls="--",
                                label=f"classical baseline, test ({baseline_mse:.2g})"))
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (m², mean over x, y, z)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small")
    return lines


def plot_test_examples(axes, images, truth, predictions, camera: dict, routes, half: int = 60):
    """Test images (N, 480, 640, 3) with the true (N, 3) and predicted (N, 3) centres
    projected through the fitted ``camera``, one ax per image; ``routes`` (N,) says which
    estimate each is (``ball.detector.image_routes``). A crop around the true centre,
    widened to show both centres when one lies outside the frame (the frame's border is
    drawn); a white image is shown whole. Returns the axes."""


    height, width = images.shape[1:3]
    for ax, image, p_true, p_pred, route in zip(axes, images, truth, predictions, routes):
        (u, v), (pu, pv) = project_labels(camera, p_true)[0], project_labels(camera, p_pred)[0]
        e = (p_pred - p_true) * 100
        error = f"error (cm) x {e[0]:+.1f}, y {e[1]:+.1f}, z {e[2]:+.1f}"
        if route == "guess":
            ax.imshow(image, extent=(-0.5, width - 0.5, height - 0.5, -0.5))
            ax.add_patch(Rectangle((-0.5, -0.5), width, height, fill=False, color="gray"))
            ax.set_title(f"no ball in view (true z = {p_true[2]:.2f} m)\n"
                         f"guess: error (m) x {e[0] / 100:+.2f}, y {e[1] / 100:+.2f}, "
                         f"z {e[2] / 100:+.2f}", fontsize=9)
            ax.plot(np.clip(u, 0, width), np.clip(v, 0, height), "+", color="lime", ms=14,
                    mew=2, label="true centre (clipped to the frame)")
            ax.plot(pu, pv, "x", color="blue", ms=10, mew=2, label="the guess")
        else:
            u0 = int(np.clip(u - half, 0, width - 2 * half))
            v0 = int(np.clip(v - half, 0, height - 2 * half))
            ax.imshow(image[v0:v0 + 2 * half, u0:u0 + 2 * half],
                      extent=(u0 - 0.5, u0 + 2 * half - 0.5, v0 + 2 * half - 0.5, v0 - 0.5))
            ax.add_patch(Rectangle((-0.5, -0.5), width, height, fill=False, color="gray",
                                   ls="--", label="image border"))
            lo_u, hi_u = min(u0, u, pu) - 8, max(u0 + 2 * half, u, pu) + 8
            lo_v, hi_v = min(v0, v, pv) - 8, max(v0 + 2 * half, v, pv) + 8
            ax.set_xlim(lo_u, hi_u)
            ax.set_ylim(hi_v, lo_v)
            ax.plot(u, v, "+", color="lime", ms=14, mew=2, label="true centre")
            ax.plot(pu, pv, "x", color="blue", ms=10, mew=2, label="estimate")
            ax.set_title(f"{'cut by the border' if route == 'silhouette' else 'in view'}, "
                         f"z = {p_true[2]:.2f} m\n{error}", fontsize=9)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
    axes[0].legend(loc="lower left", fontsize="x-small")
    return axes


def example_indices(routes, whole: int = 3, cut: int = 2, white: int = 1) -> np.ndarray:
    """Indices of up to ``whole`` "cnn", ``cut`` "silhouette" and ``white`` "guess" images
    (the first of each in the set's order), in that order."""
    routes = np.asarray(routes)
    picks = [np.flatnonzero(routes == route)[:count]
             for route, count in (("cnn", whole), ("silhouette", cut), ("guess", white))]
    return np.concatenate(picks).astype(int)


def plot_partly_visible(ax, fraction, squared_error, label: str, marker: str = "o"):
    """Squared error (m², mean over x, y, z) (N,) against the visible fraction of the disc
    (N,) of balls cut by the border, on ``ax`` (log y); returns the scatter."""
    points = ax.scatter(fraction, np.maximum(squared_error, 1e-8), s=14, marker=marker,
                        label=label, alpha=0.7)
    ax.set_yscale("log")
    ax.set_xlim(0, 1)
    ax.set_xlabel("visible fraction of the ball's disc")
    ax.set_ylabel("squared error (m², mean over x, y, z)")
    ax.grid(alpha=0.3, which="both")
    return points


def y_direction(camera: dict) -> str:
    """"up" when the labels' y points up the image (fitted fy < 0), else "down"."""
    return "up" if camera["fy"] < 0 else "down"


def plot_tracks(fig, run: dict, title: str, rejected: np.ndarray | None = None,
                 blank: np.ndarray | None = None, zoom: bool = False, y_dir: str = "up"):
    """3D view and x–z, y–z views of truth, detections and the filtered estimate.

    ``y_dir`` ("up" or "down", ``y_direction``): which way the labels' y points in the
    image; the y–z view is drawn with y increasing that way.

    ``zoom``: limit the views to the true trajectory and the estimate (with equal metres
    in 3D) and say how many detections lie outside; otherwise the axes span everything.
    """
    truth, det, est = run["truth"], run["detections"], run["means"][:, :3]
    lo = np.minimum(truth.min(axis=0), est.min(axis=0)) - 0.3
    hi = np.maximum(truth.max(axis=0), est.max(axis=0)) + 0.3
    outside = ~np.all((det >= lo) & (det <= hi), axis=1)
    ax3 = new_3d_axes(fig, 131)
    ax3.set_ylabel(f"y (m, {y_dir})")
    ax3.plot(*truth.T, color="black", lw=1.0, label="ground truth")
    shown = det[1:][~outside[1:]] if zoom else det[1:]
    ax3.scatter(*shown.T, s=2, color="tab:orange", alpha=0.4, label="detections")
    ax3.plot(*est.T, color="tab:blue", lw=1.0, label="Kalman filter")
    if zoom:
        set_equal_3d(ax3, truth, est)
    ax3.set_title(title, fontsize=10)
    ax3.legend(fontsize="x-small", loc="upper left")
    for position, (k, name) in zip((132, 133), ((0, "x"), (1, "y"))):
        ax = fig.add_subplot(position)
        ax.plot(truth[:, 2], truth[:, k], color="black", lw=1.0, label="ground truth")
        ax.scatter(det[1:, 2], det[1:, k], s=3, color="tab:orange", alpha=0.5, label="detections")
        if blank is not None and rejected is None:
            b = np.flatnonzero(blank[1:]) + 1
            ax.scatter(det[b, 2], det[b, k], s=12, marker="s", facecolor="none",
                       edgecolor="tab:red", lw=0.6, label="blank frames' detections")
        if rejected is not None:
            missing = run.get("missing", np.zeros_like(rejected))
            # A repeated detection (no ball seen): the filter only predicts; mark its estimate.
            r = np.flatnonzero(rejected & missing) + 1
            if len(r):
                ax.scatter(est[r, 2], est[r, k], s=6, marker="o", color="tab:purple",
                           zorder=3,
                           label=f"estimate, repeated detection dropped ({len(r)} frames)")
            r = np.flatnonzero(rejected & ~missing) + 1
            if len(r):
                ax.scatter(det[r, 2], det[r, k], s=18, marker="x", color="tab:red", lw=0.8,
                           label=f"rejected: over the NIS gate ({len(r)})")
        ax.plot(est[:, 2], est[:, k], color="tab:blue", lw=1.0, label="Kalman filter")
        if zoom:
            ax.set_xlim(lo[2], hi[2])
            ax.set_ylim(lo[k], hi[k])
            far = np.flatnonzero(outside[1:]) + 1
            if len(far):
                note = f"{len(far)} detections outside the axes (e.g. z = {det[far[0], 2]:.0f} m)"
                if rejected is not None:
                    note += f", {int(rejected[far - 1].sum())} of them rejected"
                ax.set_xlabel(f"z (m, forward)\n{note}", fontsize="small")
        if not ax.get_xlabel():
            ax.set_xlabel("z (m, forward)")
        ax.set_ylabel(f"{name} (m, {'right' if k == 0 else y_dir})")
        if k == 1 and y_dir == "down":
            ax.invert_yaxis()
        ax.set_title(f"{name}–z view", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", loc="best")
    return fig


def plot_trajectory_b(run: dict, metrics: dict, y_dir: str = "up"):
    """Figure 4b: 3D trajectory and per-axis time series of truth, detections, estimate.

    ``y_dir``: which way the labels' y points in the image (``y_direction``)."""


    fig = plt.figure(figsize=(15, 5.5))
    ax3 = new_3d_axes(fig, 121)
    ax3.set_ylabel(f"y (m, {y_dir})")
    truth, det, est = run["truth"], run["detections"], run["means"][:, :3]
    ax3.plot(*truth.T, color="black", lw=1.0, label="ground truth")
    ax3.scatter(*det[1:].T, s=2, color="tab:orange", alpha=0.4, label="detections (CNN)")
    ax3.plot(*est.T, color="tab:blue", lw=1.0, label="Kalman filter")
    set_equal_3d(ax3, truth, est)
    ax3.legend(fontsize="small", loc="upper left")
    ax3.set_title(f"Q4B: RMSE detections {metrics['B_detection_rmse']:.3f} m, "
                  f"filtered {metrics['B_filtered_rmse']:.3f} m (3D)", fontsize=10)
    times = np.arange(len(truth)) * process.DT
    std = posterior_std(run["covs"][:, :3, :3])
    for k, name in enumerate("xyz"):
        ax = fig.add_subplot(3, 2, 2 * k + 2)
        ax.plot(times[1:], det[1:, k], ".", ms=1.5, color="tab:orange", label="detections")
        ax.plot(times, truth[:, k], color="black", lw=0.9, label="ground truth")
        ax.plot(times, est[:, k], color="tab:blue", lw=0.8, label="Kalman filter")
        ax.fill_between(times, est[:, k] - 2 * std[:, k], est[:, k] + 2 * std[:, k],
                        color="tab:blue", alpha=0.25, label="±2σ")
        ax.set_ylabel(f"{name} (m, {('right', y_dir, 'forward')[k]})")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize="x-small", ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def show_test_examples(model, data_dir, count: int = 6, start: int = 0):
    """A figure of Q4A test images of ``data_dir`` with the estimates of the detector
    ``model`` (``ball.detector.locate``): balls in view (the CNN), balls cut by the border
    (the silhouette fit) and a white image (the guess), ``count`` in all (half of them in
    view), from the ``start``-th of each kind."""
    test_set = BallImageDataset.from_folder("test", data_dir=data_dir, progress=False)
    routes = image_routes(test_set.images)
    shifted = np.concatenate([routes[start:], routes[:start]])
    whole = max(count - 3, 1)
    index = (example_indices(shifted, whole, min(2, count - whole), 1) + start) % len(routes)
    index = index[:count]
    predictions, _ = locate(model, test_set.images[index], progress=False)
    paths = dataset_layout(data_dir)["test"][0]
    images = np.stack([read_png(paths[i]) for i in index])
    columns = min(len(index), 3)
    rows = -(-len(index) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.8 * columns, 4.2 * rows), squeeze=False)
    plot_test_examples(axes.ravel()[:len(index)], images, test_set.positions.numpy()[index],
                       predictions, model.camera, routes[index])
    for ax in axes.ravel()[len(index):]:
        ax.set_visible(False)
    fig.suptitle("Q4A test images: true centre (+) and the detector's estimate (×)")
    fig.tight_layout()
    return fig


def partly_visible_errors(ax, model, data_dir) -> dict:
    """Figure 4a's partly visible balls: the squared error of ``locate`` against the visible
    fraction of the disc, training and test sets of ``data_dir``, on ``ax``; returns
    ``{set}_partly_fraction`` and ``{set}_partly_squared_error`` (N,) of each set."""
    out = {}
    for name, marker in (("train", "o"), ("test", "s")):
        data = BallImageDataset.from_folder(name, data_dir=data_dir, progress=False)
        truth = data.positions.numpy().astype(float)
        parts = view_parts(data.images, truth, model.camera)
        partly = parts["partly_in_view"]
        predicted, _ = locate(model, data.images[np.flatnonzero(partly)])
        squared = np.mean((predicted - truth[partly]) ** 2, axis=1)
        plot_partly_visible(ax, parts["fraction"][partly], squared,
                            f"{name}: {int(partly.sum())} balls, MSE {np.mean(squared):.2g} m²",
                            marker)
        out[f"{name}_partly_fraction"] = parts["fraction"][partly]
        out[f"{name}_partly_squared_error"] = squared
    ax.axvline(0.25, color="gray", ls="--", lw=0.8, label="a quarter of the disc")
    ax.set_title("Q4A balls cut by the image border: error of the silhouette fit", fontsize=10)
    ax.legend(fontsize="small")
    return out
