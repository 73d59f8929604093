"""Shared helpers: ellipses, input checks, safe I/O, the p2 data files."""

import hashlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import p2  # noqa: E402
import pset4.paths  # noqa: E402
from common import draw_2d, draw_3d  # noqa: E402
from common.checks import check_shape  # noqa: E402
from common.plotting import new_3d_axes  # noqa: E402
from pset4 import io  # noqa: E402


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


def test_check_shape_names_expected_and_actual():
    with pytest.raises(ValueError, match=r"img: expected shape \(N, 3\), got \(4, 2\)"):
        check_shape("img", np.zeros((4, 2)), (None, 3))
    assert check_shape("x", np.zeros((2, 5, 6)), (6,), allow_batch=True).shape == (2, 5, 6)


def test_save_npy_refuses_to_overwrite(tmp_path):
    path = tmp_path / "a.npy"
    io.save_npy(path, np.arange(3))
    with pytest.raises(FileExistsError, match="--force"):
        io.save_npy(path, np.arange(4))
    np.testing.assert_array_equal(np.load(path), np.arange(3))
    io.save_npy(path, np.arange(4), force=True)
    np.testing.assert_array_equal(np.load(path), np.arange(4))
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]  # no temporary left behind


def test_failed_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("old")
    with pytest.raises(RuntimeError), io.atomic_path(path, force=True) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_update_metrics_merges(tmp_path):
    path = tmp_path / "metrics.json"
    io.update_metrics("p2", {"a": np.float64(1.5), "b": np.arange(2)}, path)
    io.update_metrics("p2", {"c": 3}, path)
    assert io.load_metrics(path) == {"p2": {"a": 1.5, "b": [0, 1], "c": 3}}


def digest(paths):
    return [hashlib.sha256(p.read_bytes()).hexdigest() for p in paths]


def test_p2_data_is_byte_identical_and_kept(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    p2.generate_data()
    paths = p2.data_paths()
    first = digest(paths)
    states, measurements = p2.load_data()
    assert states.shape == (99, 6) and measurements.shape == (99, 2)
    assert states.dtype == measurements.dtype == np.float64
    paths[1].write_bytes(b"user data")
    paths[0].unlink()
    p2.generate_data()
    assert "kept" in capsys.readouterr().out
    assert paths[1].read_bytes() == b"user data"  # kept although its sibling was missing
    assert digest(paths[:1]) == first[:1]
    p2.generate_data(force=True)
    assert digest(paths) == first


def test_missing_data_names_the_command(tmp_path, monkeypatch):
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="pset4 data"):
        p2.load_data()


def test_atomic_write_gets_the_usual_permissions(tmp_path):
    import os

    path = io.save_npy(tmp_path / "p.npy", np.zeros(2))
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_draw_helpers_reject_bad_covariances():
    fig, ax = plt.subplots()
    with pytest.raises(ValueError, match="positive semi-definite"):
        draw_2d(ax, np.diag([1.0, -1.0]), np.zeros(2))
    with pytest.raises(ValueError, match="square matrix of size 2"):
        draw_2d(ax, np.ones((1, 1)), np.zeros(2))
    with pytest.raises(ValueError, match="vector of 2 or more"):
        draw_2d(ax, np.eye(2), np.zeros(1))
    plt.close(fig)


def test_free_cpu_threads_leaves_the_cores_other_work_uses(monkeypatch):
    import os
    import time

    from pset4 import device

    monkeypatch.delenv("PSET4_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(device, "_cpu_quota", lambda: None)
    # Four CPUs: of 1,200 jiffies that passed, 600 were busy, none of them this process's.
    readings = iter([(0, 0), (600, 1200)])
    monkeypatch.setattr(device, "_busy_and_total_jiffies", lambda cpus: next(readings))
    monkeypatch.setattr(time, "sleep", lambda seconds: None)
    monkeypatch.setattr(time, "process_time", lambda: 0.0)
    assert device.free_cpu_threads() == 2  # two cores busy elsewhere, two left
    readings = iter([(0, 0), (0, 1200)])
    monkeypatch.setattr(device, "_cpu_quota", lambda: 3.0)
    assert device.free_cpu_threads() == 3  # idle, but a quota of three CPUs
    monkeypatch.setenv("PSET4_THREADS", "5")
    assert device.free_cpu_threads() == 5


def test_free_cpu_threads_on_this_machine():
    import os

    from pset4.device import free_cpu_threads

    assert 1 <= free_cpu_threads(0.05) <= os.cpu_count()


def test_check_covariance_names_what_is_wrong():
    from common.checks import check_covariance

    good = np.diag([1.0, 2.0, 0.0])  # singular is fine: PSD
    np.testing.assert_array_equal(check_covariance("P", good, 3), good)
    with pytest.raises(ValueError, match=r"P: expected shape \(3, 3\), got \(2, 2\)"):
        check_covariance("P", np.eye(2), 3)
    with pytest.raises(ValueError, match=r"P: expected finite values, got nan at index \(1, 1\)"):
        check_covariance("P", np.diag([1.0, np.nan, 1.0]), 3)
    asymmetric = good.copy()
    asymmetric[0, 1] = 0.5
    with pytest.raises(ValueError, match=r"P: expected a symmetric matrix .* got \|C - Cᵀ\| = 0.5"):
        check_covariance("P", asymmetric, 3)
    with pytest.raises(ValueError, match=r"P: expected a positive semi-definite matrix "
                                         r"\(eigenvalues >= 0\), got smallest eigenvalue -1"):
        check_covariance("P", np.diag([1.0, -1.0, 2.0]), 3)
    batch = np.stack([good, np.diag([1.0, -1.0, 2.0])])
    with pytest.raises(ValueError, match=r"at batch index \(1,\)"):
        check_covariance("P", batch, 3, allow_batch=True)


def test_check_in_front_refuses_non_finite_coordinates():
    from common.checks import check_in_front

    check_in_front("x", np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 3.0]]))
    for index in range(3):
        for bad in (np.nan, np.inf):
            points = np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 3.0]])
            points[1, index] = bad
            with pytest.raises(ValueError, match=rf"x: expected finite positions \(x, y, z\), "
                                                 rf"got {bad} at index \(1, {index}\)"):
                check_in_front("x", points)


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
