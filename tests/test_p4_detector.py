"""Problem 4 detector: tiny training run, checkpoint, data checks, baseline, flips."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image
from skimage.measure import label, regionprops

from common.ball_detector import (
    BallImageDataset,
    BallNet,
    TrainConfig,
    classical_detect,
    distance_from_radius,
    evaluate,
    load_checkpoint,
    load_small_images,
    random_flips,
    residual_covariance,
    save_checkpoint,
    train_detector,
)
from common.ball_render import (
    apparent_radius,
    downsample,
    image_seed,
    render_ball,
    sample_positions,
    write_png,
)
from common.camera import project


@pytest.fixture(scope="module")
def tiny_sets():
    positions = sample_positions(np.random.default_rng(4), 40)
    images = np.stack([downsample(render_ball(p, image_seed(50, i)))
                       for i, p in enumerate(positions)])
    return BallImageDataset(images[:32], positions[:32]), BallImageDataset(images[32:],
                                                                            positions[32:])


def test_tiny_training_lowers_the_loss_and_round_trips(tiny_sets, tmp_path):
    train_set, test_set = tiny_sets
    config = TrainConfig(epochs=8, batch_size=8, seed=1)
    torch.manual_seed(config.seed)
    initial = BallNet(config.width)
    _, before = evaluate(initial, *train_set.tensors())
    model, history = train_detector(train_set, test_set, config, device="cpu", progress=False)
    _, after = evaluate(model, *train_set.tensors())
    assert after < 0.8 * before
    assert len(history["train_mse"]) == len(history["test_mse"]) == 8
    path = save_checkpoint(tmp_path / "net.pt", model, config, history)
    loaded, info = load_checkpoint(path)
    images = test_set.tensors()[0]
    assert np.array_equal(evaluate(loaded, images), evaluate(model, images))
    assert info["config"]["epochs"] == 8 and info["history"] == history


def test_coverage_floor_keeps_the_background_out_of_the_keypoint():
    # A ball's worth of coverage at a known place plus a faint uniform background: with no
    # floor the keypoint is pulled toward the image centre, with the floor it is not.
    position = np.array([1.0, 0.6, 5.0])
    image = torch.tensor(downsample(render_ball(position, image_seed(52, 0))))
    images = image.permute(2, 0, 1)[None]
    expected = project(position)
    errors = {}
    for floor in (0.0, 0.1):
        net = BallNet(coverage_floor=floor).eval()
        with torch.no_grad():
            net.coverage.bias += 3.0  # lifts the background's coverage to ~1e-4 per pixel
            u, v, _ = net.keypoints(1.0 - images.float() / 255.0)
        errors[floor] = float(np.hypot(u.item() - expected[0], v.item() - expected[1]))
    assert errors[0.1] < 0.5 < errors[0.0], errors


def test_checkpoints_without_a_coverage_floor_load_without_one(tiny_sets, tmp_path):
    train_set, _ = tiny_sets
    config = TrainConfig(epochs=1, batch_size=16, coverage_floor=0.0)
    model, history = train_detector(train_set, None, config, device="cpu", progress=False)
    path = save_checkpoint(tmp_path / "old.pt", model, config, history)
    payload = torch.load(path, weights_only=False)
    del payload["config"]["coverage_floor"]  # as written before the floor existed
    torch.save(payload, path)
    loaded, _ = load_checkpoint(path)
    assert loaded.coverage_floor == 0.0
    images = train_set.tensors()[0][:4]
    assert np.array_equal(evaluate(loaded, images), evaluate(model, images))


def test_wrong_image_size_is_rejected(tmp_path):
    path = tmp_path / "img_000_train.png"
    Image.fromarray(np.full((240, 320, 3), 255, np.uint8)).save(path)
    with pytest.raises(ValueError, match="640 x 480"):
        load_small_images([path], progress=False)
    with pytest.raises(ValueError, match=r"positions: expected shape \(2, 3\)"):
        BallImageDataset(np.zeros((2, 120, 160, 3), np.uint8), np.zeros((3, 3)))


def test_missing_data_names_the_command(tmp_path):
    with pytest.raises(FileNotFoundError, match="pset4 data"):
        BallImageDataset.from_folder("train", data_dir=tmp_path)
    with pytest.raises(FileNotFoundError, match="pset4 train"):
        load_checkpoint(tmp_path / "none.pt")


def test_cache_is_used_only_when_fresh(tmp_path):
    image = render_ball(np.array([0.0, 0.0, 5.0]), image_seed(51, 0))
    write_png(tmp_path / "a.png", image)
    cache = tmp_path / "cache.npy"
    np.save(cache, np.zeros((1, 120, 160, 3), np.uint8))  # newer than the PNG
    assert not load_small_images([tmp_path / "a.png"], cache, progress=False).any()
    write_png(tmp_path / "a.png", image, force=True)  # now the PNG is newer: decode it
    fresh = load_small_images([tmp_path / "a.png"], cache, progress=False)
    assert np.array_equal(fresh[0], downsample(image))


def test_classical_baseline_on_clean_and_striped_images():
    for i, p in enumerate(sample_positions(np.random.default_rng(6), 5)):
        estimate = classical_detect(render_ball(p, image_seed(52, i), stripe_probability=1.0))
        assert np.hypot(*(project(estimate) - project(p))) < 2.5  # pixels (a cut cap shifts it)
        assert estimate[2] == pytest.approx(p[2], rel=0.05)
    assert np.isnan(classical_detect(np.full((480, 640, 3), 255, np.uint8))).all()


def test_distance_from_radius_inverts_the_apparent_radius():
    p = sample_positions(np.random.default_rng(7), 50)
    theta = np.arctan(np.hypot(p[:, 0], p[:, 1]) / p[:, 2])
    assert np.allclose(distance_from_radius(apparent_radius(p), theta), np.linalg.norm(p, axis=1))


def test_flips_move_the_label_with_the_image():
    p = np.array([[1.0, -0.6, 4.0]])
    image = downsample(render_ball(p[0], image_seed(53, 0), noise=0.0, stripe_probability=0.0))
    images = torch.from_numpy(image.copy()).permute(2, 0, 1)[None].repeat(16, 1, 1, 1)
    flipped, targets = random_flips(images, torch.tensor(p, dtype=torch.float32).repeat(16, 1),
                                    torch.Generator().manual_seed(0))
    for img, target in zip(flipped, targets.double().numpy()):
        region = max(regionprops(label(img[1].numpy() < 128)), key=lambda r: r.area)
        v, u = region.centroid
        # A low-resolution pixel j covers full-resolution pixels 4j .. 4j + 3.
        assert np.allclose(4 * np.array([u, v]) + 1.5, project(target), atol=2.0)
        assert target[2] == pytest.approx(4.0)


def test_residual_covariance_is_the_per_axis_mean_square():
    rng = np.random.default_rng(8)
    truth = rng.normal(size=(20000, 3))
    predictions = truth + rng.normal(size=(20000, 3)) * [0.01, 0.02, 0.05]
    R = residual_covariance(predictions, truth)
    assert np.allclose(np.diag(R), [0.01**2, 0.02**2, 0.05**2], rtol=0.05)
    assert np.count_nonzero(R - np.diag(np.diag(R))) == 0
