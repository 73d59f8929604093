"""Problem 4 renderer: geometry against independent references (skimage, an analytic disc, K),
the course's measured statistics, the label convention, the ranges, the trajectory (the
process model, checked by its residuals against chi-square bounds) and the blank runs."""

from __future__ import annotations

import io
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from scipy import stats
from skimage.draw import disk
from skimage.measure import label, regionprops

from ball.dataset import encode_png, png_is_sound
from ball.render import (
    BALL_RADIUS,
    apparent_radius,
    blank_image,
    blank_run_lengths,
    blank_runs,
    downsample,
    image_extent,
    image_seed,
    in_view,
    is_blank,
    label_to_camera,
    planned_blank_frames,
    render_ball,
    render_label,
    sample_positions,
    sample_trajectory,
    silhouette_ellipse,
    simulate_trajectory,
    trajectory_rng,
)
from common import process
from common.camera import FOCAL, project


def in_view_positions(rng: np.random.Generator, count: int, z=(4.0, 9.0)) -> np.ndarray:
    """Camera-frame centres (count, 3) whose ball is well inside the image."""
    zs = rng.uniform(*z, count)
    return np.stack([rng.uniform(-0.5, 0.5, count) * zs, rng.uniform(-0.4, 0.4, count) * zs, zs],
                    axis=-1)


POSITIONS = in_view_positions(np.random.default_rng(11), 8)


def ball_region(image: np.ndarray):
    """The largest non-white region of a render: green < 128 is coverage above about 1/2."""
    regions = regionprops(label(image[..., 1] < 128))
    return max(regions, key=lambda r: r.area)


def clearly_red_radius(image: np.ndarray) -> float:
    """sqrt(area / pi) of the pixels whose red excess R - max(G, B) is at least 128."""
    i = image.astype(int)
    return float(np.sqrt(np.sum(i[..., 0] - np.maximum(i[..., 1], i[..., 2]) >= 128) / np.pi))


def distinct_colours(image: np.ndarray) -> int:
    i = image.astype(np.int64)
    return len(np.unique((i[..., 0] << 16) | (i[..., 1] << 8) | i[..., 2]))


# ----------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("position", POSITIONS, ids=lambda p: f"z={p[2]:.2f}")
def test_centroid_and_radius_follow_the_projection(position):
    region = ball_region(render_ball(position))
    v, u = region.centroid
    assert np.hypot(*(np.array([u, v]) - project(position))) < 1.0
    radius = np.sqrt(region.area / np.pi)
    assert radius == pytest.approx(FOCAL * BALL_RADIUS / position[2], rel=0.10)
    assert radius == pytest.approx(apparent_radius(position), rel=0.03)


def test_silhouette_ellipse_matches_the_region_moments():
    position = np.array([1.6, -1.2, 4.2])  # far off axis: a visibly stretched ellipse
    region = ball_region(render_ball(position))
    centre, major, minor = silhouette_ellipse(position)
    assert region.axis_major_length / 2 == pytest.approx(major, rel=0.03)
    assert region.axis_minor_length / 2 == pytest.approx(minor, rel=0.03)
    assert np.hypot(*(np.array(region.centroid[::-1]) - centre)) < 0.5


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(-0.4, 0.4), st.floats(4.0, 9.0))
def test_the_ball_lies_between_two_analytic_discs_and_the_rest_is_pure_white(sx, sy, z):
    """Every non-white pixel lies in the disc of radius a + 1.5 about the ellipse's centre,
    every pixel of the disc of radius b - 1.5 is ball (skimage.draw.disk), and all else
    is exactly (255, 255, 255): no noise, no stripe."""
    position = np.array([sx * z, sy * z, z])
    image = render_ball(position)
    (u, v), major, minor = silhouette_ellipse(position)
    outer = np.zeros(image.shape[:2], bool)
    outer[disk((v, u), major + 1.5, shape=outer.shape)] = True
    inner = np.zeros_like(outer)
    inner[disk((v, u), minor - 1.5, shape=inner.shape)] = True
    non_white = (image != 255).any(axis=-1)
    assert not (non_white & ~outer).any()
    assert non_white[inner].all()
    assert (image[~outer] == 255).all()


def test_image_extent_brackets_the_silhouette_and_in_view_follows_it():
    position = np.array([1.0, -0.5, 4.5])
    u_lo, u_hi, v_lo, v_hi = image_extent(position)
    ys, xs = np.nonzero((render_ball(position) != 255).any(axis=-1))
    assert u_lo - 1 <= xs.min() and xs.max() <= u_hi + 1
    assert v_lo - 1 <= ys.min() and ys.max() <= v_hi + 1
    assert abs(xs.min() - u_lo) < 1.5 and abs(ys.max() - v_hi) < 1.5
    # in_view: the whole extent inside [-0.5, 639.5] x [-0.5, 479.5].
    z = 5.0
    edge_x = (639.5 - 320) * z / FOCAL  # the centre on the right border: half the ball out
    assert not in_view(np.array([edge_x, 0.0, z]))
    assert in_view(np.array([edge_x - 0.3, 0.0, z]))
    assert not in_view(np.array([0.0, 0.0, -5.0]))


# ----------------------------------------------------------------------------- course facts


def test_clearly_red_radius_is_about_90_over_depth():
    positions = in_view_positions(np.random.default_rng(5), 24)
    radius = np.array([clearly_red_radius(render_ball(p)) for p in positions])
    inverse_depth = 1.0 / positions[:, 2]
    k = np.sum(radius * inverse_depth) / np.sum(inverse_depth**2)  # least squares r = k / z
    # +-6 (ours ~95.6): the course's ring 0.8-0.9 (165) and its 90 / z cannot both hold
    # for a monotone radial profile without a step (test_radial_profile_matches_the_courses);
    # the fit favours the ring profile, which carries the colour mass the detector sees.
    assert k == pytest.approx(90.0, abs=6.0)
    assert np.max(np.abs(radius - k * inverse_depth)) < 1.5
    # The geometric radius stays f r / z = 100 / z: the dark limb is the difference.
    geometric = np.array([np.sqrt(ball_region(render_ball(p)).area / np.pi) for p in positions])
    assert np.median(geometric * positions[:, 2]) == pytest.approx(100.0, rel=0.05)


def test_about_200_distinct_colours_and_darker_toward_the_limb():
    positions = in_view_positions(np.random.default_rng(6), 16)
    counts = [distinct_colours(render_ball(p)) for p in positions]
    assert 150 <= np.median(counts) <= 250
    position = np.array([0.0, 0.0, 4.5])
    image = render_ball(position).astype(float)
    vv, uu = np.mgrid[:480, :640]
    rho = np.hypot(uu - 320, vv - 240) / apparent_radius(position)
    red = image[..., 0]
    centre, ring = red[rho < 0.3].mean(), red[(rho > 0.8) & (rho < 0.9)].mean()
    assert centre == 255 and ring < 0.85 * centre


#: The course's radial profile (CONVENTIONS, measured on the course's own images): mean
#: colour per ring of r / R, rings of 0.1, R = 106 / z px the fitted full radius.
COURSE_PROFILE = np.array([[255, 0, 0]] * 6 + [[247, 0, 0], [216, 0, 0], [165, 3, 3],
                                               [205, 158, 158]], dtype=float)
COURSE_FULL_K, COURSE_CLEARLY_RED_K = 106.0, 90.0


def measured_profiles(images, depths):
    """(full k, per-image ring means (N, 10, 3), inner (N,) share exactly (255, 0, 0) below
    0.6 R) written out here, apart from ball.stats: R = sqrt(non-white area / pi) fitted as
    k / z, rings about the non-white centroid."""
    masks = [(im != 255).any(axis=-1) for im in images]
    radius = np.array([np.sqrt(m.sum() / np.pi) for m in masks])
    inverse = 1.0 / np.asarray(depths)
    k = np.sum(radius * inverse) / np.sum(inverse**2)
    vv, uu = np.mgrid[:480, :640]
    profiles, inner = [], []
    for image, mask, z in zip(images, masks, depths):
        ys, xs = np.nonzero(mask)
        rho = np.hypot(uu - xs.mean(), vv - ys.mean()) / (k / z)
        ring = np.floor(rho * 10).astype(int)
        profiles.append([image[ring == j].mean(axis=0) for j in range(10)])
        inner.append(np.mean((image[rho < 0.6] == [255, 0, 0]).all(axis=-1)))
    return k, np.array(profiles), np.array(inner)


@pytest.fixture(scope="module")
def course_like_renders():
    """Renders of the Q4A test positions with a whole ball (the course's box, so the
    off-axis stretch is the course's too), and their depths."""
    from ball.dataset import expected_positions

    camera = label_to_camera(expected_positions()["test"])
    camera = camera[in_view(camera)][:40]
    return [render_ball(p) for p in camera], camera[:, 2]


def test_radial_profile_matches_the_courses(course_like_renders):
    """Ring by ring against the course's numbers. Tolerances: rings below 0.6 R saturated
    ((255, 0, 0) exactly in >= 90 % of their pixels: off-axis balls stretch, so a circular
    ring is not a ring of mu, and the course's "exactly" came from its own images); the
    graded rings 0.6-0.9 within 8 of 255 (the course's numbers are "about", two digits of
    a ~10-per-ring gradient); the anti-aliased rim at 0.9-1.0 within 15 (it depends on how
    each edge falls on the pixel grid, ~20 from image to image); G = B = 0 up to 0.8 R."""
    images, depths = course_like_renders
    k, profiles, inner = measured_profiles(images, depths)
    mean = profiles.mean(axis=0)
    assert k == pytest.approx(COURSE_FULL_K, abs=4.0)
    assert inner.min() >= 0.95 and np.median(inner) == 1.0
    np.testing.assert_allclose(mean[:6], COURSE_PROFILE[:6], atol=1.0)
    np.testing.assert_allclose(mean[6:8], COURSE_PROFILE[6:8], atol=8.0)
    # 0.8-0.9 within 14: with the clearly red edge at 90 / 106 = 0.85 R, a monotone radial
    # profile can reach 165 there only with a step from ~216 to 128 at 0.85 R exactly; the
    # fit trades the two (ours ~154 and ~95 / z).
    np.testing.assert_allclose(mean[8], COURSE_PROFILE[8], atol=14.0)
    np.testing.assert_allclose(mean[9], COURSE_PROFILE[9], atol=15.0)
    assert (profiles[:, :8, 1:] == 0).all()
    # The same at every depth: near (z < 6) and far (z > 7) halves agree ring by ring.
    near, far = profiles[depths < 6].mean(axis=0), profiles[depths > 7].mean(axis=0)
    np.testing.assert_allclose(near[:9, 0], far[:9, 0], atol=12.0)


def test_green_and_blue_are_zero_wherever_the_ball_covers_a_pixel():
    position = np.array([0.3, -0.2, 5.0])
    image = render_ball(position)
    (u, v), _, minor = silhouette_ellipse(position)
    vv, uu = np.mgrid[:480, :640]
    inside = np.hypot(uu - u, vv - v) < minor - 1.5  # past the filter's 1 px reach
    assert (image[inside][:, 1:] == 0).all() and (image[inside][:, 0] >= 100).all()


def test_label_convention_u_plus_v_minus():
    """A label (x, y, z) shows the ball at u = 320 + 500 x / z, v = 240 - 500 y / z."""
    label_position = np.array([1.0, 0.8, 6.0])
    v, u = ball_region(render_label(label_position)).centroid
    assert u == pytest.approx(320 + 500 * 1.0 / 6.0, abs=1.0)
    assert v == pytest.approx(240 - 500 * 0.8 / 6.0, abs=1.0)
    assert np.array_equal(label_to_camera(label_to_camera(label_position)), label_position)


def test_training_positions_are_uniform_in_the_courses_box():
    positions = sample_positions(np.random.default_rng(0), 5000)
    for axis, (lo, hi) in enumerate([(-3, 3), (-3, 3), (4, 9)]):
        column = positions[:, axis]
        assert lo <= column.min() and column.max() <= hi
        assert stats.kstest(column, "uniform", args=(lo, hi - lo)).pvalue > 1e-3
    # Partly or wholly out of view, as in the course's data.
    assert 0.05 < np.mean(~in_view(label_to_camera(positions))) < 0.3


# ----------------------------------------------------------------------------- trajectory


def reference_trajectories(seed_indexes, steps: int) -> np.ndarray:
    """The documented recipe, written out for several seeds at once (K, steps, 6):
    v <- 0.8 v + sqrt(0.05) n_t, p <- p + 0.1 v_old, n from trajectory_rng(k)."""
    noise = np.stack([trajectory_rng(k).standard_normal((steps - 1, 3)) for k in seed_indexes])
    p = np.tile([0.5, 0.0, 5.0], (len(noise), 1))
    v = np.zeros_like(p)
    out = [np.concatenate([p, v], axis=-1)]
    for t in range(steps - 1):
        p, v = p + 0.1 * v, 0.8 * v + noise[:, t] * np.sqrt(0.05)
        out.append(np.concatenate([p, v], axis=-1))
    return np.stack(out, axis=1)


def test_trajectory_is_the_pure_model_from_p0_and_the_first_admissible_seed():
    states, index = sample_trajectory(1000)
    assert np.array_equal(states[0], [0.5, 0.0, 5.0, 0.0, 0.0, 0.0])
    earlier = reference_trajectories(range(index + 1), 1000)
    np.testing.assert_allclose(states, earlier[-1], atol=1e-9)
    camera = label_to_camera(states[:, :3])
    assert ((camera[:, 2] >= 4.0) & (camera[:, 2] <= 9.0)).all() and in_view(camera).all()
    # Every earlier seed leaves [4, 9] m or the view somewhere (an independent check).
    cam = label_to_camera(earlier[:-1, :, :3])
    depth_ok = ((cam[..., 2] >= 4.0) & (cam[..., 2] <= 9.0)).all(axis=1)
    assert not (depth_ok & in_view(cam).all(axis=1)).any()
    assert np.ptp(states[:, :3], axis=0).min() > 1.0  # it moves in every axis


def test_trajectory_residuals_have_the_models_covariance():
    """w_t = x_t - A x_{t-1}: zero on the positions, N(0, 0.05 I3) and white on the velocity.

    Chi-square bounds at total probability 1e-3 per statistic; a damping of 0.75 instead of
    0.8 (or a redrawn noise that bends the model) would put the statistics outside them.
    """
    states, _ = sample_trajectory(1000)
    A, Q = process.system_matrix(), process.process_noise_covariance()
    w = states[1:] - states[:-1] @ A.T
    np.testing.assert_allclose(w[:, :3], 0.0, atol=1e-12)
    velocity, q, n = w[:, 3:], Q[3, 3], len(w)
    lo, hi = stats.chi2.ppf([5e-4, 1 - 5e-4], n)
    for axis in range(3):
        assert lo < np.sum(velocity[:, axis] ** 2) / q < hi
    for i, j in itertools.combinations(range(3), 2):
        assert abs(np.sum(velocity[:, i] * velocity[:, j])) / (q * np.sqrt(n)) < 3.5
    for axis in range(3):
        lag1 = np.sum(velocity[1:, axis] * velocity[:-1, axis]) / (q * np.sqrt(n - 1))
        assert abs(lag1) < 3.5
    # The same statistic on a wrong model falls outside: the test can fail.
    wrong = states[1:, 3:] - 0.6 * states[:-1, 3:]
    assert not all(lo < np.sum(wrong[:, a] ** 2) / q < hi for a in range(3))


def test_simulate_trajectory_is_deterministic_and_refuses_zero_steps():
    a = simulate_trajectory(trajectory_rng(3), 50)
    assert np.array_equal(a, simulate_trajectory(trajectory_rng(3), 50))
    with pytest.raises(ValueError, match="steps"):
        simulate_trajectory(trajectory_rng(3), 0)


# ----------------------------------------------------------------------------- blank frames


def test_blank_frames_come_in_33_runs_of_1_to_14_summing_to_223():
    blank = planned_blank_frames(1000)
    assert blank.dtype == bool and blank.shape == (1000,)
    runs = [len(list(group)) for value, group in itertools.groupby(blank) if value]
    assert len(runs) == 33 and sum(runs) == 223 and min(runs) == 1 and max(runs) == 14
    assert not blank[0]
    assert [length for _, length in blank_runs(blank)] == runs
    assert np.array_equal(blank, planned_blank_frames(1000))


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 12), st.integers(1, 4), st.integers(0, 6), st.data())
def test_blank_run_lengths_sum_to_the_total_within_the_bounds(runs, lo, spread, data):
    hi = lo + spread
    least, most = (runs - 1) * lo + hi, lo + (runs - 1) * hi  # one run of each extreme
    # Totals near the extremes make the rejection sampler slow: stay in the middle half.
    quarter = (most - least) // 4
    total = data.draw(st.integers(least + quarter, most - quarter))
    lengths = blank_run_lengths(np.random.default_rng(runs), total, runs, (lo, hi))
    assert lengths.shape == (runs,) and lengths.sum() == total
    assert lengths.min() == lo and lengths.max() == hi


def test_blank_run_lengths_refuse_an_impossible_total():
    with pytest.raises(ValueError, match="total"):
        blank_run_lengths(np.random.default_rng(0), total=500, runs=33, lengths=(1, 14))
    with pytest.raises(ValueError, match="total"):  # 2 runs reaching 1 and 2 need 3 frames
        blank_run_lengths(np.random.default_rng(0), total=2, runs=2, lengths=(1, 2))
    assert blank_run_lengths(np.random.default_rng(0), total=5, runs=1, lengths=(1, 9)) == [5]


def test_is_blank_needs_every_pixel_white():
    image = blank_image()
    assert is_blank(image) and is_blank(downsample(image))
    image[100, 200, 1] = 254
    assert not is_blank(image)
    with pytest.raises(ValueError, match="uint8"):
        is_blank(np.ones((4, 4, 3)))


# ----------------------------------------------------------------------------- bytes


def test_same_input_same_bytes_and_the_png_decodes():
    a = encode_png(render_ball(POSITIONS[0]))
    assert a == encode_png(render_ball(POSITIONS[0])) != encode_png(render_ball(POSITIONS[1]))
    decoded = np.asarray(Image.open(io.BytesIO(a)).convert("RGB"))
    assert np.array_equal(decoded, render_ball(POSITIONS[0]))


def test_png_is_sound_refuses_a_truncated_file(tmp_path):
    path = tmp_path / "img.png"
    path.write_bytes(encode_png(render_ball(POSITIONS[0])))
    assert png_is_sound(path)
    path.write_bytes(path.read_bytes()[:-30])
    assert not png_is_sound(path)


def test_noise_and_stripes_are_options_that_still_work():
    clean = render_ball(POSITIONS[1])
    striped = render_ball(POSITIONS[1], image_seed(1, 1), stripe_probability=1.0)
    noisy = render_ball(POSITIONS[1], image_seed(1, 1), noise=0.05)
    assert ball_region(striped).area < ball_region(clean).area
    assert 5 < np.std(noisy[:50, :50].astype(float)) < 20  # clipped at white
    with pytest.raises(ValueError, match="rng"):
        render_ball(POSITIONS[1], noise=0.05)


# ----------------------------------------------------------------------------- ball_stats


def write_set(folder, positions, **options):
    """PNGs of label-frame positions (N, 3) in ``folder``; their paths."""
    from ball.dataset import write_png

    folder.mkdir(exist_ok=True)
    paths = []
    for i, p in enumerate(positions):
        paths.append(folder / f"img_{i:03d}.png")
        write_png(paths[-1], render_label(p, image_seed(7, i), **options))
    return paths


def test_measure_images_finds_the_courses_statistics_in_our_renders(tmp_path):
    from ball.render import POSITION_RANGE, SEED, SET_TRAIN
    from ball.stats import measure_images

    positions = sample_positions(np.random.default_rng([SEED, SET_TRAIN]), 40)
    stats_ = measure_images(write_set(tmp_path, positions), positions)
    assert stats_["images"] == 40 and 25 <= stats_["fitted"] < 40  # some are out of view
    assert stats_["radius_k"] == pytest.approx(90.0, abs=6.0)  # why 6: see above
    assert stats_["full_radius_k"] == pytest.approx(COURSE_FULL_K, abs=4.0)
    np.testing.assert_allclose(stats_["profile"][:8], COURSE_PROFILE[:8], atol=8.0)
    assert stats_["saturated_fraction"].min() >= 0.95
    assert stats_["background_pure_images"] == 1.0
    assert 170 <= stats_["distinct_colours_median"] <= 240
    c = stats_["convention"]
    assert c["fx"] == pytest.approx(500, abs=3) and c["fy"] == pytest.approx(-500, abs=3)
    assert c["cx"] == pytest.approx(320, abs=1) and c["cy"] == pytest.approx(240, abs=1)
    assert all(lo <= z <= hi for z in stats_["depth"] for lo, hi in [POSITION_RANGE[2]])


def test_measure_images_sees_noise_and_another_label_convention(tmp_path):
    from ball.stats import measure_images

    positions = label_to_camera(in_view_positions(np.random.default_rng(8), 3))
    noisy = measure_images(write_set(tmp_path / "noisy", positions, noise=0.05), positions)
    assert noisy["background_pure_images"] == 0.0 and noisy["distinct_colours_median"] > 1000
    flipped = positions * [1.0, -1.0, 1.0]  # labels y down: fy = +500
    assert measure_images(write_set(tmp_path, positions), flipped)["convention"]["fy"] == (
        pytest.approx(500, abs=3))


def test_the_fits_recover_known_constants():
    from ball.stats import fit_inverse_depth, fit_label_convention

    z = np.linspace(4, 9, 20)
    k, rms = fit_inverse_depth(77.0 / z, z)
    assert k == pytest.approx(77.0) and rms == pytest.approx(0.0, abs=1e-9)
    p = in_view_positions(np.random.default_rng(9), 20)
    uv = np.stack([300 - 450 * p[:, 0] / p[:, 2], 250 + 520 * p[:, 1] / p[:, 2]], axis=-1)
    c = fit_label_convention(uv, p)
    assert (c["fx"], c["cx"], c["fy"], c["cy"]) == pytest.approx((-450, 300, 520, 250))
    with pytest.raises(ValueError, match="positions"):
        fit_label_convention(uv, p[:5])


def test_comparison_figure_draws_both_sets_as_measured_and_labelled(tmp_path):
    import matplotlib.pyplot as plt

    from ball.stats import comparison_figure, load_course_measurement, measure_images, summary

    positions = label_to_camera(in_view_positions(np.random.default_rng(10), 8))
    stats_ = measure_images(write_set(tmp_path, positions), positions)
    course = load_course_measurement()
    assert "course" in course["source"] and course["images"] == 100
    # The stored measurement is this code's: a summary of a set round-trips unchanged.
    assert summary(stats_, "x")["radius_k"] == stats_["radius_k"]
    fig = comparison_figure(stats_, labels=("mine/", "theirs"))
    try:
        crops, radius_ax, colour_ax = fig.axes[:4], fig.axes[4], fig.axes[5]
        assert all(ax.images for ax in crops)
        labels = [line.get_label() for line in radius_ax.get_lines()]
        assert f"fit {course['radius_k']:.1f} / z (rms {course['radius_rms_px']:.2f} px)" in labels
        medians = [line.get_xdata()[0] for line in colour_ax.get_lines()]
        assert course["distinct_colours_median"] in medians
        profile_ax = fig.axes[6]
        theirs = [line for line in profile_ax.get_lines() if line.get_label() == "theirs, red"]
        np.testing.assert_allclose(theirs[0].get_ydata(), course["profile"][:, 0])
        assert any(line.get_label() == "mine/, red" for line in profile_ax.get_lines())
        assert " ours " not in fig._suptitle.get_text()
    finally:
        plt.close(fig)


def test_radial_profile_and_full_radius_recover_a_drawn_target():
    """A target of rings drawn with skimage.draw.disk (independent of the renderer): the
    ring means and the equivalent radius come back."""
    from ball.stats import full_radius, radial_profile

    image = np.full((480, 640, 3), 255, np.uint8)
    for radius, value in ((30.0, 40), (20.0, 120), (10.0, 200)):
        image[disk((200.0, 300.0), radius, shape=image.shape[:2])] = (value, 0, 0)
    u, v, radius = full_radius(image)
    assert (u, v) == pytest.approx((300.0, 200.0), abs=0.01)
    assert radius == pytest.approx(30.0, rel=0.02)
    profile = radial_profile(image, (300.0, 200.0), 30.0)
    assert profile[1, 0] == 200 and profile[5, 0] == 120 and profile[8, 0] == 40
    assert (profile[:, 1] == 0).all()
    assert np.isnan(radial_profile(image, (300.0, 200.0), 30.0, [20.0, 30.0])).all()
