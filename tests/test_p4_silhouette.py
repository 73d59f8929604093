"""Problem 4 on every image: the silhouette fit of balls cut by the border, the routes of
``locate``, the white images' guess and the MSE breakdown over every image.

The reference is the renderer (``ball.render``: a supersampled ray tracer of the sphere,
written independently of the silhouette model's one-pixel ramp) at known label positions.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ball import silhouette
from ball.detector import (
    BallNet,
    DetectorConfig,
    checked_locator,
    detect,
    detector_from_checkpoint,
    image_routes,
    locate,
    mse_breakdown,
    save_detector,
    visible_fraction,
)
from ball.render import BALL_RADIUS, downsample, render_label
from common.camera import PinholeCamera
from pset4.errors import BadInputError

#: The course's label mapping: u = 320 + 500 x / z, v = 240 - 500 y / z (y up).
LABEL_CAMERA = PinholeCamera(fx=500.0, fy=-500.0, cx=320.0, cy=240.0)
CAMERA = {**LABEL_CAMERA.as_dict(), "k": 106.0}
BOX = (np.array([-3.1, -3.1, 3.9]), np.array([3.1, 3.1, 9.1]))


def small(position) -> np.ndarray:
    """The downsampled render (120, 160, 3) uint8 of a label position (3,) m."""
    return downsample(render_label(np.asarray(position, dtype=float)))


def channels_first(images) -> torch.Tensor:
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()


# Whole balls across the image and the depth range; balls cut by each border, their
# centres inside and outside the frame (u < 0, u > 639, v < 0, v > 479).
WHOLE = [(0.5, 0.0, 5.0), (-1.8, 1.2, 7.5), (2.0, -1.5, 8.8), (0.0, 0.6, 4.2)]
CUT = [(-2.8, 0.3, 4.3), (2.55, -0.5, 4.2), (0.4, 2.05, 4.1), (-0.6, -2.1, 4.3),
       (2.6, 1.75, 4.0), (-3.05, -1.0, 4.9), (-2.6, 0.2, 4.0), (2.95, 0.0, 4.5)]


@pytest.mark.parametrize("position", WHOLE)
def test_a_whole_ball_is_located_to_millimetres(position):
    fitted, rms = silhouette.fit_silhouette(small(position), LABEL_CAMERA, BALL_RADIUS, BOX)
    # Measured: |error| <= 3 mm in x, y and 1 cm in z over 100 test balls; 3x margin.
    assert np.abs(fitted - position)[:2].max() < 0.01
    assert abs(fitted[2] - position[2]) < 0.03
    assert rms < 0.02  # the model explains the image to 2 % of ink per pixel


@pytest.mark.parametrize("position", CUT)
def test_a_ball_cut_by_the_border_is_located_even_with_its_centre_outside(position):
    image = small(position)
    assert image_routes(channels_first([image]))[0] == "silhouette"
    fitted, _ = silhouette.fit_silhouette(image, LABEL_CAMERA, BALL_RADIUS, BOX)
    fraction = visible_fraction(CAMERA, np.array([position]))[0]
    assert 0.0 < fraction < 1.0
    # Measured on 89 training balls cut by the border: MSE 0.001 m²; the larger the visible
    # part, the better. From a third of the disc on, a few centimetres.
    tolerance = 0.05 if fraction > 0.33 else 0.3
    assert np.abs(fitted - position).max() < tolerance, (fraction, fitted)


def test_some_cut_ball_centres_lie_outside_the_frame():
    centres = LABEL_CAMERA.project(np.array(CUT))
    outside = (centres[:, 0] < 0) | (centres[:, 0] > 639) | (centres[:, 1] < 0) | (
        centres[:, 1] > 479)
    assert outside.sum() >= 3  # the cases above do test what a keypoint cannot express


def test_the_radius_calibration_recovers_the_rendered_sphere():
    images = np.stack([small(p) for p in WHOLE])
    radius = silhouette.calibrate_radius(images, np.array(WHOLE), LABEL_CAMERA, 0.25, BOX)
    assert radius == pytest.approx(BALL_RADIUS, rel=0.01)


def test_coverage_is_the_exact_sphere_test_away_from_the_edge():
    # Rays through the disc's centre and far outside it, against the geometry itself.
    p = np.array([0.5, -0.4, 6.0])
    u, v = LABEL_CAMERA.project(p)
    assert silhouette.coverage(p, 0.2, LABEL_CAMERA, np.array([u]), np.array([v]))[0] == 1.0
    assert silhouette.coverage(p, 0.2, LABEL_CAMERA, np.array([u + 40]), np.array([v]))[0] == 0
    # The tangent ray (the silhouette's edge) is half covered: the ramp is centred on it.
    tangent_angle = np.arcsin(0.2 / np.linalg.norm(p))
    axis = p / np.linalg.norm(p)
    side = np.cross(axis, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    ray = np.cos(tangent_angle) * axis + np.sin(tangent_angle) * side
    edge = LABEL_CAMERA.project(ray)
    half = silhouette.coverage(p, 0.2, LABEL_CAMERA, np.array([edge[0]]), np.array([edge[1]]))
    assert half[0] == pytest.approx(0.5, abs=1e-6)


def test_visible_fraction_of_discs_on_and_off_the_border():
    z = 5.0
    on_border = [(0 - 320) * z / 500, 0.0, z]  # centre on the left edge's pixel centre
    inside, outside = [0.0, 0.0, z], [-10.0, 0.0, z]
    fraction = visible_fraction(CAMERA, np.array([on_border, inside, outside]))
    assert fraction[0] == pytest.approx(0.5 + 0.5 / (106 / z) / 2, abs=0.03)
    assert fraction[1] == 1.0 and fraction[2] == 0.0


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    locator = {"radius": BALL_RADIUS, "lower": BOX[0].tolist(), "upper": BOX[1].tolist(),
               "white_guess": [0.1, -0.2, 6.0]}
    return BallNet(camera=CAMERA, locator=locator).eval()


def test_locate_routes_each_image_to_what_can_see_it(model):
    white = np.full((120, 160, 3), 255, np.uint8)
    images = channels_first([small(WHOLE[0]), small(CUT[0]), white])
    assert list(image_routes(images)) == ["cnn", "silhouette", "guess"]
    positions, visible = locate(model, images, progress=False)
    cnn, cnn_visible = detect(model, images)
    assert np.array_equal(positions[0], cnn[0])                 # whole: the CNN's
    assert np.abs(positions[1] - CUT[0]).max() < 0.05           # cut: the silhouette's
    assert np.allclose(positions[2], model.locator["white_guess"])  # white: the guess
    assert np.isfinite(positions).all() and np.array_equal(visible, cnn_visible)


def test_mse_breakdown_adds_up_to_the_whole_and_the_floor_is_the_white_share():
    truth = np.array([WHOLE[0], WHOLE[1], CUT[0], CUT[2], [9.0, 9.0, 5.0]])
    images = [small(p) for p in truth[:4]] + [np.full((120, 160, 3), 255, np.uint8)]
    guess = np.array([0.0, 0.0, 6.0])
    rng = np.random.default_rng(3)
    predictions = truth + rng.normal(0, 0.1, truth.shape)
    predictions[4] = guess
    out = mse_breakdown("test", predictions, truth, channels_first(images), CAMERA, guess)
    squared = np.mean((predictions - truth) ** 2, axis=1)
    assert out["test_mse"] == pytest.approx(squared.mean(), rel=1e-12)
    assert (out["test_in_view_count"], out["test_partly_in_view_count"],
            out["test_not_in_view_count"], out["test_images"]) == (2, 2, 1, 5)
    parts = sum(out[f"test_mse_{p}"] * out[f"test_{p}_count"]
                for p in ("in_view", "partly_in_view", "not_in_view"))
    assert out["test_mse"] == pytest.approx(parts / 5, rel=1e-12)
    assert out["test_mse_floor"] == pytest.approx(squared[4] / 5, rel=1e-12)
    quarter = visible_fraction(CAMERA, truth[2:4]) >= 0.25
    assert out["test_partly_in_view_quarter_count"] == int(quarter.sum())


@pytest.mark.parametrize("bad", [None, {"radius": 0.2}, {"radius": -1, "lower": [0] * 3,
                                                        "upper": [1] * 3,
                                                        "white_guess": [0] * 3},
                                 {"radius": 0.2, "lower": [0] * 3, "upper": [1] * 3,
                                  "white_guess": [np.nan] * 3}])
def test_a_bad_locator_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="locator"):
        checked_locator(bad)


@pytest.mark.parametrize("damage", ["extra config key", "missing config key", "no locator",
                                    "camera entry", "NaN coverage floor", "zero epochs",
                                    "string width", "locator white guess"])
def test_a_damaged_checkpoint_is_a_one_line_error_naming_the_fix(model, tmp_path, damage):
    path = save_detector(tmp_path / "net.pt", model, DetectorConfig(), {"epoch": []})
    payload = torch.load(path, weights_only=True)
    if damage == "extra config key":
        payload["config"]["colour"] = "red"
    elif damage == "missing config key":
        del payload["config"]["width"]
        payload["config"]["bogus"] = 1
    elif damage == "no locator":
        del payload["locator"]
    elif damage == "camera entry":
        payload["camera"]["fx"] = "wide"
    elif damage == "NaN coverage floor":
        payload["config"]["coverage_floor"] = float("nan")
    elif damage == "zero epochs":
        payload["config"]["epochs"] = 0
    elif damage == "string width":
        payload["config"]["width"] = "16"
    else:
        payload["locator"]["white_guess"] = [0.0, 1.0]
    with pytest.raises(BadInputError, match="pset4 train --force"):
        detector_from_checkpoint(payload, path)


def test_a_sliver_too_faint_for_a_blob_core_is_still_fitted_not_guessed():
    # The disc's edge a pixel or two inside the frame: ink but no core above 1/2.
    position = np.array([-(320 + 23.0) * 5.0 / 500, 0.0, 5.0])
    image = small(position)
    assert 127 < image[..., 1:].min() < 255  # faint: no pixel half covered
    assert image_routes(channels_first([image]))[0] == "silhouette"
    fitted, _ = silhouette.fit_silhouette(image, LABEL_CAMERA, BALL_RADIUS, BOX)
    assert np.isfinite(fitted).all()
    # The fit keeps the ball at the left border, where the white guess would not be.
    assert LABEL_CAMERA.project(fitted)[0] < 0 and abs(fitted[0] - position[0]) < 0.5


@pytest.mark.parametrize("position", [WHOLE[1], CUT[0], CUT[4]])
def test_the_coverage_jacobian_matches_central_differences(position):
    rows, cols = np.arange(0, 120), np.arange(0, 160)
    _, analytic = silhouette.downsampled_coverage(position, BALL_RADIUS, LABEL_CAMERA, rows,
                                                  cols, 4, jacobian=True)
    step = 1e-6
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        plus = silhouette.downsampled_coverage(np.add(position, offset), BALL_RADIUS,
                                               LABEL_CAMERA, rows, cols, 4)
        minus = silhouette.downsampled_coverage(np.subtract(position, offset), BALL_RADIUS,
                                                LABEL_CAMERA, rows, cols, 4)
        numeric = (plus - minus) / (2 * step)
        # The ramp's kinks (at coverage 0 and 1) make a few pixels differ where a step
        # crosses one; everywhere else central differences agree to ~1e-6 relative.
        close = np.isclose(analytic[..., axis], numeric, rtol=1e-4, atol=1e-3)
        assert close.mean() > 0.999 and np.abs(numeric).max() > 1


def test_a_ball_near_the_border_outside_the_training_box_is_not_clipped_to_it():
    # A trajectory can leave the training labels' box (ours reaches x = 4.4 m at z = 7.3 m,
    # a few pixels from the right border): the image, not the box, locates such a ball.
    position = np.array([4.35, 0.9, 7.35])
    image = small(position)
    assert image_routes(channels_first([image]))[0] == "silhouette"
    fitted, _ = silhouette.fit_silhouette(image, LABEL_CAMERA, BALL_RADIUS, BOX)
    assert position[0] > BOX[1][0]
    assert np.abs(fitted - position)[:2].max() < 0.02 and abs(fitted[2] - position[2]) < 0.05


def test_a_model_without_its_locator_is_not_saved(tmp_path):
    with pytest.raises(ValueError, match="locator"):
        save_detector(tmp_path / "net.pt", BallNet(camera=CAMERA), DetectorConfig(), {})
    assert not (tmp_path / "net.pt").exists()
