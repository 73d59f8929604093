"""Problem 4 renderer: geometry against independent references (skimage region moments, K)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image
from skimage.measure import label, regionprops

from common import process
from common.ball_render import (
    BALL_RADIUS,
    apparent_radius,
    encode_png,
    image_seed,
    in_volume,
    render_ball,
    sample_positions,
    sample_trajectory,
    silhouette_ellipse,
)
from common.camera import FOCAL, project

POSITIONS = sample_positions(np.random.default_rng(11), 8)


def ball_region(image: np.ndarray):
    """The largest non-white region of a noise-free render (skimage regionprops)."""
    mask = image[..., 1] < 128  # the ball's green channel is ~0.05-0.4, the background 1
    regions = regionprops(label(mask))
    return max(regions, key=lambda r: r.area)


@pytest.mark.parametrize("position", POSITIONS, ids=lambda p: f"z={p[2]:.2f}")
def test_centroid_and_radius_follow_the_projection(position):
    image = render_ball(position, image_seed(99, 0), noise=0.0, stripe_probability=0.0)
    region = ball_region(image)
    v, u = region.centroid
    assert np.hypot(*(np.array([u, v]) - project(position))) < 1.0
    radius = np.sqrt(region.area / np.pi)
    assert radius == pytest.approx(FOCAL * BALL_RADIUS / position[2], rel=0.10)
    assert radius == pytest.approx(apparent_radius(position), rel=0.03)


def test_silhouette_ellipse_matches_the_region_moments():
    position = np.array([1.6, -1.2, 3.8])  # far off axis: a visibly stretched ellipse
    region = ball_region(render_ball(position, image_seed(99, 1), noise=0.0,
                                     stripe_probability=0.0))
    centre, major, minor = silhouette_ellipse(position)
    assert region.axis_major_length / 2 == pytest.approx(major, rel=0.03)
    assert region.axis_minor_length / 2 == pytest.approx(minor, rel=0.03)
    assert np.hypot(*(np.array(region.centroid[::-1]) - centre)) < 0.5


def test_same_seed_same_bytes_and_the_png_decodes():
    a = encode_png(render_ball(POSITIONS[0], image_seed(0, 5)))
    b = encode_png(render_ball(POSITIONS[0], image_seed(0, 5)))
    c = encode_png(render_ball(POSITIONS[0], image_seed(0, 6)))
    assert a == b and a != c
    decoded = np.asarray(Image.open(io.BytesIO(a)).convert("RGB"))
    assert decoded.shape == (480, 640, 3)
    assert np.array_equal(decoded, render_ball(POSITIONS[0], image_seed(0, 5)))


def test_noise_and_stripes_corrupt_the_image():
    clean = render_ball(POSITIONS[1], image_seed(1, 1), noise=0.0, stripe_probability=0.0)
    striped = render_ball(POSITIONS[1], image_seed(1, 1), noise=0.0, stripe_probability=1.0)
    noisy = render_ball(POSITIONS[1], image_seed(1, 1), stripe_probability=0.0)
    assert ball_region(striped).area < ball_region(clean).area
    assert 5 < np.std(noisy[:50, :50].astype(float)) < 20  # clipped at white


def test_trajectory_stays_in_the_volume_and_starts_at_p0():
    states = sample_trajectory(np.random.default_rng(3), steps=1000)
    assert np.array_equal(states[0], process.INITIAL_MEAN)
    assert in_volume(states[:, :3]).all()
    # The unconstrained model would leave: the volume is what keeps it in view.
    assert np.ptp(states[:, 2]) > 1.0


def test_positions_cover_the_volume():
    positions = sample_positions(np.random.default_rng(0), 2000)
    assert in_volume(positions).all()
    assert not in_volume(np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 5.0]])).any()
