"""common.plotting: the 95 % ellipse and ellipsoid, the axes and covariances they refuse, the
trajectory and measurement helpers."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common import draw_2d, draw_3d  # noqa: E402
from common.plotting import new_3d_axes  # noqa: E402


def covariance(rng, dim):
    m = rng.normal(size=(dim, dim))
    return m @ m.T + 0.1 * np.eye(dim)


def test_draw_2d_encloses_95_percent():
    rng = np.random.default_rng(0)
    cov, mean = covariance(rng, 2), np.array([3.0, -1.0])
    fig, ax = plt.subplots()
    patch = draw_2d(ax, cov, mean)
    samples = rng.multivariate_normal(mean, cov, 20000)
    # The patch is the unit circle mapped into data coordinates by its patch transform.
    inside = patch.get_path().contains_points(samples, transform=patch.get_patch_transform())
    # Binomial sampling error of the fraction: sqrt(.95·.05/20000) ≈ 0.0015; allow 4σ.
    assert abs(inside.mean() - 0.95) < 0.006
    plt.close(fig)


def test_draw_3d_ellipsoid_surface_is_at_the_95_percent_level():
    rng = np.random.default_rng(1)
    cov, mean = covariance(rng, 3), np.array([1.0, 2.0, 3.0])
    fig = plt.figure()
    ax = new_3d_axes(fig)
    wire = draw_3d(ax, cov, mean)
    points = np.concatenate([seg for seg in wire._segments3d])
    d2 = np.einsum("ni,ni->n", points - mean, np.linalg.solve(cov, (points - mean).T).T)
    from scipy.stats import chi2

    np.testing.assert_allclose(d2, chi2.ppf(0.95, 3), rtol=1e-9)
    plt.close(fig)


def test_draw_helpers_reject_bad_covariances():
    fig, ax = plt.subplots()
    with pytest.raises(ValueError, match="positive semi-definite"):
        draw_2d(ax, np.diag([1.0, -1.0]), np.zeros(2))
    with pytest.raises(ValueError, match="square matrix of size 2"):
        draw_2d(ax, np.ones((1, 1)), np.zeros(2))
    with pytest.raises(ValueError, match="vector of 2 or more"):
        draw_2d(ax, np.eye(2), np.zeros(1))
    plt.close(fig)


def test_draw_2d_refuses_3d_axes_and_draw_3d_refuses_2d_axes():
    fig = plt.figure()
    flat, deep = fig.add_subplot(121), new_3d_axes(fig, 122)
    cov2, cov3 = np.eye(2), np.eye(3)
    with pytest.raises(ValueError, match=r"^ax: expected 2-D axes .* got 3-D axes \(Axes3D; "
                                         r"draw_3d draws on those\)"):
        draw_2d(deep, cov2, np.zeros(2))
    with pytest.raises(ValueError, match=r"^ax: expected 3-D axes .* got 2-D axes \(Axes; "
                                         r"draw_2d draws on those\)"):
        draw_3d(flat, cov3, np.zeros(3))
    for draw, cov in ((draw_2d, cov2), (draw_3d, cov3)):
        with pytest.raises(ValueError, match=r"^ax: expected a matplotlib Axes, got Figure"):
            draw(fig, cov, np.zeros(len(cov)))
    assert not deep.patches and not flat.collections  # nothing drawn on the wrong axes
    assert draw_2d(flat, cov2, np.zeros(2)) in flat.patches
    assert draw_3d(deep, cov3, np.zeros(3)) in deep.collections
    plt.close(fig)


def test_plot_helpers_leave_masked_rows_out_and_check_shapes():
    from common.plotting import plot_image_measurements, plot_trajectory_3d, set_equal_3d

    fig = plt.figure()
    flat, deep = fig.add_subplot(121), new_3d_axes(fig, 122)
    positions = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [99.0, 99.0, 99.0],
                          [2.0, 1.0, 6.0]])
    mask = np.zeros_like(positions, bool)
    mask[2] = True
    masked = np.ma.masked_array(positions, mask=mask)
    line = plot_trajectory_3d(deep, masked)
    xs = np.asarray(line.get_data_3d()[0], dtype=float)
    assert np.isnan(xs[2]) and not np.isnan(xs[[0, 1, 3]]).any()  # a gap, not 99 m
    set_equal_3d(deep, masked)
    assert deep.get_xlim()[1] < 10 and deep.get_zlim()[1] < 10
    pixels = np.ma.masked_array([[10.0, 20.0], [1e6, 1e6], [30.0, 40.0]],
                                mask=[[0, 0], [1, 1], [0, 0]])
    drawn = plot_image_measurements(flat, pixels).get_offsets()
    assert not np.any(np.asarray(drawn) == 1e6)
    with pytest.raises(ValueError, match=r"^pixels: expected shape \(N, 2\), got \(3, 3\)"):
        plot_image_measurements(flat, np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"^positions: expected shape \(N, 3\), got \(4, 2\)"):
        plot_trajectory_3d(deep, np.zeros((4, 2)))
    plt.close(fig)

