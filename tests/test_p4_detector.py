"""Problem 4 detector: camera fit, tiny training, weights-only checkpoints, data checks, flips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from skimage.measure import label, regionprops

from ball.detector import (
    BallImageDataset,
    BallNet,
    DetectorConfig,
    blob_measurements,
    classical_estimate,
    detect,
    detection_mse,
    fit_label_camera,
    label_masks,
    load_detector,
    load_small_images,
    random_flips,
    save_detector,
    train_detector,
    view_status,
)
from ball.noise import read_noise_file
from ball.render import downsample, render_ball
from common.camera import CX, CY, FOCAL
from common.observation_noise import residual_covariance
from pset4.errors import BadInputError, MissingInputError

#: The course's label convention: u = 320 + 500 x / z, v = 240 - 500 y / z (y up).
Y_UP = np.array([1.0, -1.0, 1.0])


def course_positions(rng, count):
    """Course-like label positions (count, 3): x, y uniform in [-3, 3] m, z in [4, 9] m."""
    return np.stack([rng.uniform(-3, 3, count), rng.uniform(-3, 3, count),
                     rng.uniform(4, 9, count)], axis=1)


def render_labels(labels, seed, y_sign=-1.0):
    """Full-resolution clean renders (N, 480, 640, 3) of label positions; the camera's y is
    ``y_sign`` times the label's (-1: the course's y-up labels)."""
    rng = np.random.default_rng(seed)
    return np.stack([render_ball(p * [1.0, y_sign, 1.0], rng, noise=0.0, stripe_probability=0.0)
                     for p in labels])


@pytest.fixture(scope="module")
def course_like():
    labels = course_positions(np.random.default_rng(4), 120)
    full = render_labels(labels, 40)
    return labels, full, np.stack([downsample(image) for image in full])


@pytest.fixture(scope="module")
def fitted(course_like):
    labels, _, small = course_like
    return fit_label_camera(blob_measurements(small), labels)


def test_camera_fit_recovers_the_course_mapping_and_radius(course_like, fitted):
    labels, full, small = course_like
    # The renderer's K (camera y down) with the labels' y up: fy = -f.
    assert fitted["fx"] == pytest.approx(FOCAL, rel=0.01)
    assert fitted["fy"] == pytest.approx(-FOCAL, rel=0.01)
    assert fitted["cx"] == pytest.approx(CX, abs=1.0)
    assert fitted["cy"] == pytest.approx(CY, abs=1.0)
    assert fitted["images"] >= 60 and fitted["rms_u"] < 0.5 and fitted["rms_v"] < 0.5
    # k against an independent measure: scikit-image's equivalent radius of the
    # non-white region of the full-resolution image, times z, over wholly visible balls.
    complete = blob_measurements(small)["complete"]
    radii = [max(regionprops(label(image.min(axis=2) < 250)), key=lambda r: r.area).area
             for image in full[complete]]
    k_reference = np.median(np.sqrt(np.array(radii) / np.pi) * labels[complete, 2])
    assert fitted["k"] == pytest.approx(k_reference, rel=0.04)


def test_camera_fit_follows_a_flipped_label_convention(course_like, fitted):
    labels, _, small = course_like
    flipped = fit_label_camera(blob_measurements(small), labels * Y_UP)
    assert flipped["fy"] == pytest.approx(-fitted["fy"], rel=1e-9)
    for key in ("fx", "cx", "cy", "k"):
        assert flipped[key] == pytest.approx(fitted[key], rel=1e-9)
    with pytest.raises(ValueError, match="at least 8 training images"):
        fit_label_camera(blob_measurements(np.full((5, 120, 160, 3), 255, np.uint8)),
                         labels[:5])


def test_view_status_matches_the_rendered_image_borders(course_like, fitted):
    labels, full, _ = course_like
    inside, overlap = view_status(fitted, labels)
    ink = full.min(axis=3) < 250
    touches = ink[:, 0].any(1) | ink[:, -1].any(1) | ink[:, :, 0].any(1) | ink[:, :, -1].any(1)
    shows = ink.any(axis=(1, 2))
    # The disc model may differ from the image by a pixel at the very edge: allow 2 %.
    assert np.mean(inside == (shows & ~touches)) >= 0.98
    assert np.mean(overlap == shows) >= 0.98
    assert (~inside).sum() >= 10 and inside.sum() >= 60  # the course's ranges give both


def test_classical_estimate_back_projects_through_the_fit(course_like, fitted):
    labels, _, small = course_like
    blobs = blob_measurements(small)
    estimate = classical_estimate(blobs, fitted)
    keep = blobs["complete"]
    error = estimate[keep] - labels[keep]
    assert np.sqrt(np.mean(error[:, 2] ** 2)) < 0.25
    assert np.sqrt(np.mean(error[:, :2] ** 2)) < 0.1
    assert np.isnan(estimate[~blobs["found"]]).all()


def tiny_sets(course_like):
    labels, _, small = course_like
    return BallImageDataset(small[:96], labels[:96]), BallImageDataset(small[96:], labels[96:])


def test_tiny_training_lowers_the_loss_and_round_trips_weights_only(course_like, tmp_path):
    train_set, test_set = tiny_sets(course_like)
    # Five epochs: the one-cycle schedule's warm-up takes the first two of them.
    config = DetectorConfig(epochs=5, batch_size=16, seed=1)
    model, history = train_detector(train_set, test_set, config, device="cpu", progress=False)
    torch.manual_seed(config.seed)
    initial = BallNet(config.width, camera=model.camera)
    in_view = label_masks(*train_set.tensors(), model.camera)[0]
    _, before = detection_mse(initial, *train_set.tensors(), in_view)
    _, after = detection_mse(model, *train_set.tensors(), in_view)
    assert after < 0.8 * before
    assert len(history["train_mse"]) == len(history["epoch_seconds"]) == 5
    path = save_detector(tmp_path / "net.pt", model, config, history)
    torch.load(path, weights_only=True)  # only tensors and plain data
    loaded, info = load_detector(path)
    images = test_set.tensors()[0]
    assert np.array_equal(detect(loaded, images)[0], detect(model, images)[0])
    assert info["config"]["epochs"] == 5 and info["history"] == history
    assert info["camera"]["fy"] < 0 and loaded.camera == model.camera


class _Planted:
    """Unpickles as a call of ``Path.write_text``: code that runs on load."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def test_a_checkpoint_with_a_pickled_callable_is_refused_and_not_run(tmp_path):
    marker = tmp_path / "ran.txt"
    path = tmp_path / "planted.pt"
    torch.save({"format": 2, "state_dict": {}, "hook": _Planted(marker)}, path)
    with pytest.raises(BadInputError, match="refused: not a weights-only checkpoint") as caught:
        load_detector(path)
    assert "pset4 train --force" in str(caught.value)
    assert not marker.exists()
    # The same file does run code when loaded without weights_only: the test can fail.
    torch.load(path, weights_only=False)
    assert marker.read_text() == "pwned"


def test_old_or_corrupt_checkpoints_name_the_command(tmp_path):
    old = tmp_path / "old.pt"
    torch.save({"state_dict": {}, "config": {}, "input_size": [160, 120]}, old)
    with pytest.raises(BadInputError, match="format 3"):
        load_detector(old)
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInputError, match="pset4 train --force"):
        load_detector(broken)
    with pytest.raises(MissingInputError, match="pset4 train"):
        load_detector(tmp_path / "none.pt")


def test_the_network_needs_a_fitted_camera():
    with pytest.raises(ValueError, match="camera: expected a fitted mapping"):
        BallNet()


def test_coverage_floor_keeps_the_background_out_of_the_keypoint(fitted):
    position = np.array([1.0, 0.6, 5.0])  # label frame, y up
    image = torch.tensor(downsample(render_labels(position[None], 52)[0]))
    images = image.permute(2, 0, 1)[None]
    expected = [fitted["fx"] * 0.2 + fitted["cx"], fitted["fy"] * 0.12 + fitted["cy"]]
    errors = {}
    for floor in (0.0, 0.1):
        net = BallNet(coverage_floor=floor, camera=fitted).eval()
        with torch.no_grad():
            net.coverage.bias += 3.0  # lifts the background's coverage to ~1e-4 per pixel
            u, v, _, _ = net.keypoints(1.0 - images.float() / 255.0)
        errors[floor] = float(np.hypot(u.item() - expected[0], v.item() - expected[1]))
    assert errors[0.1] < 1.0 < errors[0.0], errors


def test_wrong_image_size_is_rejected(tmp_path):
    path = tmp_path / "img_000_train.png"
    Image.fromarray(np.full((240, 320, 3), 255, np.uint8)).save(path)
    with pytest.raises(BadInputError, match="640 x 480"):
        load_small_images([path], progress=False)
    with pytest.raises(ValueError, match=r"positions: expected shape \(2, 3\)"):
        BallImageDataset(np.zeros((2, 120, 160, 3), np.uint8), np.zeros((3, 3)))


def test_missing_data_names_the_command(tmp_path):
    with pytest.raises(MissingInputError, match="pset4 data"):
        BallImageDataset.from_folder("train", data_dir=tmp_path)


@pytest.mark.parametrize("y_sign", [-1.0, 1.0])
def test_flips_move_the_label_with_the_image(y_sign):
    labels = np.array([[1.0, -0.6, 4.0]])
    full = render_labels(labels, 53, y_sign=y_sign)
    camera = {"fx": FOCAL, "cx": CX, "fy": y_sign * FOCAL, "cy": CY, "k": 100.0}
    images = torch.from_numpy(downsample(full[0]).copy()).permute(2, 0, 1)[None]
    images = images.repeat(32, 1, 1, 1)
    targets = torch.tensor(labels, dtype=torch.float32).repeat(32, 1)
    flipped, targets = random_flips(images, targets, torch.Generator().manual_seed(0), camera)
    for img, target in zip(flipped, targets.double().numpy()):
        region = max(regionprops(label(img[1].numpy() < 128)), key=lambda r: r.area)
        v, u = region.centroid
        # A low-resolution pixel j covers full-resolution pixels 4j .. 4j + 3.
        expected = [FOCAL * target[0] / target[2] + CX,
                    y_sign * FOCAL * target[1] / target[2] + CY]
        assert np.allclose(4 * np.array([u, v]) + 1.5, expected, atol=2.0)
        assert target[2] == pytest.approx(4.0)
    assert len({tuple(t) for t in targets.numpy().round(4)}) == 4  # all four flips drawn


def test_residual_covariance_is_the_per_axis_mean_square():
    rng = np.random.default_rng(8)
    truth = rng.normal(size=(20000, 3))
    predictions = truth + rng.normal(size=(20000, 3)) * [0.01, 0.02, 0.05]
    R = residual_covariance(predictions, truth)
    assert np.allclose(np.diag(R), [0.01**2, 0.02**2, 0.05**2], rtol=0.05)
    assert np.count_nonzero(R - np.diag(np.diag(R))) == 0


@pytest.mark.parametrize("diagonal, gate, match", [
    ([0.01, 0.01], 40.0, r"R_diagonal_m2: expected 3 variances in \[1e-12, 10000\] m²"),
    ([1e300, 0.01, 0.01], 40.0, "R_diagonal_m2"),  # hand-edited: no detection ever used
    ([0.01, 0.01, 0.01], 1e308, "gate.nis"),
    ([0.01, float("nan"), 0.01], 40.0, "R_diagonal_m2"),
    ([0.01, -0.01, 0.01], 40.0, "R_diagonal_m2"),
    ([0.01, 0.0, 0.01], 40.0, "R_diagonal_m2"),
    ("abc", 40.0, "R_diagonal_m2"),
    ([0.01, 0.01, 0.01], 0.5, r"gate.nis: expected an NIS threshold in \[1, 1e\+09\]"),
    ([0.01, 0.01, 0.01], float("inf"), "gate.nis"),
    ([0.01, 0.01, 0.01], "40", "gate.nis"),
])
def test_bad_noise_files_are_refused(tmp_path, diagonal, gate, match):
    path = tmp_path / "noise.json"
    payload = {"R_diagonal_m2": diagonal, "model": "x.pt", "gate": {"nis": gate}}
    path.write_text(json.dumps(payload))
    with pytest.raises(BadInputError, match=match) as caught:
        read_noise_file(path)
    assert "pset4 train" in str(caught.value)


@settings(max_examples=30, deadline=None)
@given(fx=st.floats(300, 800), fy=st.floats(300, 800), sx=st.sampled_from([-1.0, 1.0]),
       sy=st.sampled_from([-1.0, 1.0]), cx=st.floats(250, 390), cy=st.floats(180, 300),
       k=st.floats(50, 150), seed=st.integers(0, 2**16))
def test_camera_fit_recovers_any_mapping_despite_outliers(fx, fy, sx, sy, cx, cy, k, seed):
    # Exact blob measurements of a known mapping, 0.2 px of noise and 10 % gross errors
    # (a wrong blob): the robust fit recovers the mapping, whatever the signs.
    rng = np.random.default_rng(seed)
    p = course_positions(rng, 200)
    uv = np.stack([sx * fx * p[:, 0] / p[:, 2] + cx, sy * fy * p[:, 1] / p[:, 2] + cy], axis=1)
    rho = k / p[:, 2]
    uv += rng.normal(0, 0.2, uv.shape)
    wrong = rng.random(200) < 0.1
    uv[wrong] += rng.uniform(20, 80, (wrong.sum(), 2)) * rng.choice([-1, 1], (wrong.sum(), 2))
    rho[wrong] *= 2.0
    blobs = {"uv": uv, "rho": rho, "found": np.ones(200, bool), "complete": np.ones(200, bool)}
    fit = fit_label_camera(blobs, p)
    assert fit["fx"] == pytest.approx(sx * fx, rel=0.01)
    assert fit["fy"] == pytest.approx(sy * fy, rel=0.01)
    assert fit["cx"] == pytest.approx(cx, abs=0.5) and fit["cy"] == pytest.approx(cy, abs=0.5)
    assert fit["k"] == pytest.approx(k, rel=0.01)
