"""Problem 4 on course-format data: the label convention is learned, not assumed."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from ball.detector import (
    BallImageDataset,
    DetectorConfig,
    detect,
    label_masks,
    train_detector,
)
from ball.render import downsample, render_ball
from stages import p4_ball as p4_stage

#: Tolerance of "the same error": relative difference of the two test MSEs. Both runs
#: see identical images and targets up to the sign of y, so they differ only by
#: floating-point rounding; a detector that hard-coded y's sign would be off by metres.
SAME_ERROR_RTOL = 0.10


@pytest.fixture(scope="module")
def course_like_images():
    """Course-like clean renders: labels (N, 3) with y UP (v = 240 - 500 y / z) and the
    downsampled images (N, 120, 160, 3); x, y in [-3, 3] m, z in [4, 9] m."""
    rng = np.random.default_rng(21)
    count = 100
    labels = np.stack([rng.uniform(-3, 3, count), rng.uniform(-3, 3, count),
                       rng.uniform(4, 9, count)], axis=1)
    small = np.stack([downsample(render_ball(p * [1.0, -1.0, 1.0], rng, noise=0.0,
                                             stripe_probability=0.0)) for p in labels])
    return labels, small


def _train(labels, small, y_sign):
    flip = np.array([1.0, y_sign, 1.0])
    train = BallImageDataset(small[:75], labels[:75] * flip)
    test = BallImageDataset(small[75:], labels[75:] * flip)
    config = DetectorConfig(epochs=3, batch_size=16, seed=3)
    model, history = train_detector(train, test, config, device="cpu", progress=False)
    return model, history, test


@pytest.fixture(scope="module")
def trained_both_ways(course_like_images):
    labels, small = course_like_images
    return _train(labels, small, 1.0), _train(labels, small, -1.0)


def test_flipping_the_label_convention_gives_the_same_error(trained_both_ways):
    (up_model, up, test_up), (down_model, down, test_down) = trained_both_ways
    assert up_model.camera["fy"] < 0 < down_model.camera["fy"]
    assert up["test_in_view"] == down["test_in_view"] >= 12
    assert down["test_mse"][-1] == pytest.approx(up["test_mse"][-1], rel=SAME_ERROR_RTOL)
    # Trained briefly, yet far below what a wrong sign of y costs: (2 y)² / 3, ~ 4 m² here.
    wrong_sign = np.mean((2 * test_up.positions.numpy()[:, 1]) ** 2) / 3
    assert up["test_mse"][-1] < 0.2 * wrong_sign
    # The predictions themselves are mirror images in y.
    p_up, _ = detect(up_model, test_up.images)
    p_down, _ = detect(down_model, test_down.images)
    in_view = label_masks(test_up.images, test_up.positions.numpy(), up_model.camera)[0]
    assert np.allclose(p_down[in_view] * [1, -1, 1], p_up[in_view], atol=0.05)


def test_visibility_head_tells_white_frames_from_balls(trained_both_ways):
    model, _, test = trained_both_ways[0]
    _, in_view_prob = detect(model, test.images)
    in_view, visible = label_masks(test.images, test.positions.numpy(), model.camera)
    white = torch.full((8, 3, 120, 160), 255, dtype=torch.uint8)
    _, white_prob = detect(model, white)
    assert (white_prob < 0.5).all()
    assert (in_view_prob[in_view] > 0.5).all()
    assert np.mean((in_view_prob > 0.5) == visible) >= 0.95


# ----------------------------------------------------------------------------- course files


def _write_course_data(data_dir, rng, sizes):
    """A data/ holding only course-format files, written with PIL (as someone else would):
    positions files inside the image folders, no caches, no blank mask. Returns the
    blank-frame mask of D."""
    from PIL import Image

    from common import process

    def save(path, position):
        image = (np.full((480, 640, 3), 255, np.uint8) if position is None else
                 render_ball(position * [1.0, -1.0, 1.0], rng, noise=0.0, stripe_probability=0.0))
        Image.fromarray(image).save(path)

    a = data_dir / "Q4A_data"
    for folder, pattern, name, count in (("training_set", "img_{:03d}_train.png", "train",
                                          sizes["train"]),
                                         ("testing_set", "img_{:03d}_test.png", "test",
                                          sizes["test"])):
        (a / folder).mkdir(parents=True)
        labels = np.stack([rng.uniform(-3, 3, count), rng.uniform(-3, 3, count),
                           rng.uniform(4, 9, count)], axis=1)
        for i, p in enumerate(labels):
            save(a / folder / pattern.format(i), p)
        np.save(a / folder / f"Q4A_positions_{name}.npy", labels)
    steps = sizes["trajectory"]
    A, Q = process.system_matrix(), process.process_noise_covariance()
    states = [process.INITIAL_MEAN.copy()]
    for _ in range(steps - 1):
        states.append(A @ states[-1] + rng.multivariate_normal(np.zeros(6), Q))
    trajectory = np.array(states)[:, :3]
    blank = np.zeros(steps, bool)
    blank[[5, 6, 7, 20, 31, 32]] = True
    for name, hide in (("B", np.zeros(steps, bool)), ("D", blank)):
        folder = data_dir / f"Q4{name}_data"
        folder.mkdir()
        for i, p in enumerate(trajectory):
            save(folder / f"img_{i:03d}.png", None if hide[i] else p)
        np.save(folder / f"Q4{name}_positions_gt.npy", trajectory)
    return blank


def test_train_and_figures_run_on_course_files_and_never_write_over_them(tmp_path,
                                                                         monkeypatch):
    import hashlib

    from ball import render as ball_render

    sizes = {"train": 50, "test": 15, "trajectory": 36}
    monkeypatch.setattr(ball_render, "TRAIN_SIZE", sizes["train"])
    monkeypatch.setattr(ball_render, "TEST_SIZE", sizes["test"])
    monkeypatch.setattr(ball_render, "TRAJECTORY_LENGTH", sizes["trajectory"])
    monkeypatch.setattr(p4_stage, "TRAJECTORY_FRAMES", sizes["trajectory"])
    data = tmp_path / "data"
    blank = _write_course_data(data, np.random.default_rng(5), sizes)
    monkeypatch.setattr("pset4.paths.DATA_DIR", data)
    monkeypatch.setattr("pset4.paths.FIGURE_DIR", tmp_path / "figures")
    monkeypatch.setitem(p4_stage.CONFIGS, True, DetectorConfig(epochs=2, batch_size=16))

    def digest(path):
        return hashlib.sha256(path.read_bytes()).hexdigest()

    # The course's own detections of B, dropped into data/: kept, R refitted from them.
    truth_b = np.load(data / "Q4B_data" / "Q4B_positions_gt.npy")
    course_b = truth_b + np.random.default_rng(6).normal(0, 0.05, truth_b.shape)
    np.save(data / "Q4B_predictions.npy", course_b.astype(np.float32))
    before = {p: digest(p) for p in data.rglob("*") if p.is_file()}
    metrics = p4_stage.train(fast=True)
    assert metrics["kept_predictions"] == ["B"]
    assert metrics["camera_fit"]["fy"] < 0
    assert metrics["test_in_view_count"] < metrics["test_images"]  # some balls out of view
    assert p4_stage.load_trajectory_inputs("D")[1].shape == (sizes["trajectory"], 3)
    import torch

    payload = torch.load(data / "Q4_detector_fast.pt", weights_only=True)
    assert not set(payload) & set(metrics)  # the metrics stay out of the checkpoint
    loads = []
    real_load = torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: loads.append(a) or real_load(*a, **k))
    with pytest.warns(UserWarning) if _no_ball_stats() else contextlib.nullcontext():
        figures = p4_stage.make_figures(fast=True)
    assert len(loads) == 1  # make_figures reads the checkpoint once
    after = {p: digest(p) for p in data.rglob("*") if p.is_file()}
    assert all(after[p] == h for p, h in before.items())  # no course file changed
    written = {p.relative_to(data).as_posix() for p in set(after) - set(before)}
    assert written == {"Q4_detector_fast.pt", "Q4_observation_noise.json",
                       "Q4D_predictions.npy"}
    assert figures["label_y_direction"] == "up"
    assert figures["blank_frames"] == blank[1:].sum()
    assert "refitted" in figures["R_source"] and "Q4B_predictions.npy" in figures["R_source"]
    R = np.mean((np.load(data / "Q4B_predictions.npy") - truth_b) ** 2, axis=0)
    np.testing.assert_allclose(figures["R_diagonal_m2"], R, rtol=1e-9)
    assert figures["B_detection_rmse"] == pytest.approx(
        np.sqrt(np.mean(np.sum((course_b[1:].astype(np.float32) - truth_b[1:]) ** 2, axis=1))),
        rel=1e-5)
    for name in ("4a_learning_curve", "4a_test_examples", "4b_trajectory", "4c_no_rejection",
                 "4d_with_rejection"):
        assert (tmp_path / "figures" / f"{name}.png").stat().st_size > 10_000


def _no_ball_stats() -> bool:
    import importlib.util

    return importlib.util.find_spec("ball.stats") is None
