"""Tests of the synthetic stereo generator, the disparity network, its training, evaluation and
post-processing. References: the analytic disparity of a plane, sub-pixel ray
casting, hand-computed metrics, torch's own flips."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from p1 import synthetic
from p1.depth_eval import (
    column_errors,
    depth_errors,
    disparity_metrics,
    edge_summary,
    post_process_disparity,
    predict,
)
from p1.depth_net import DepthNet
from p1.problems import generate_image_left, generate_image_right
from p1.synthetic import StereoRig, make_dataset, render, scene_for, visible_in_right
from p1.train_depth import (
    FAST,
    SHIPPED_CHECKPOINT,
    load_depth_checkpoint,
    make_model,
    multiscale_loss,
    save_depth_checkpoint,
    train,
    train_and_save,
)

RIG = StereoRig()
SMALL = StereoRig(height=64, width=64)


# ----------------------------------------------------------------------------- generator


def test_ground_and_backdrop_disparity_match_the_plane_formula():
    scene = dataclasses.replace(scene_for(0, 0, RIG), boxes=np.zeros((0, 5)))
    left, right, disparities = synthetic.render_pair(scene, RIG)
    rows = np.arange(RIG.height, dtype=float)
    # Ground y = h seen from height h: z = f h / (v - cy), d = f b / z = b (v - cy) / h px;
    # stored in the sampler's unit, px / (W - 1).
    ground = RIG.baseline * (rows - RIG.cy) / RIG.camera_height / (RIG.width - 1)
    wall = RIG.focal_fraction * RIG.width * RIG.baseline / RIG.wall_depth / (RIG.width - 1)
    expected = np.where(ground > wall, ground, wall)
    for channel in range(2):
        np.testing.assert_allclose(disparities[channel], np.repeat(expected[:, None],
                                   RIG.width, axis=1), rtol=1e-5)
    assert left.shape == right.shape == (3, RIG.height, RIG.width)
    assert 0.0 <= left.min() and left.max() <= 1.0


def test_right_view_at_the_true_disparity_shows_the_same_point_exactly():
    """The left pixel (u, v) sees the point the right camera sees at (u - d (W - 1), v)."""
    for index in range(3):
        scene = scene_for(7, index, RIG)
        left, _, disparities = synthetic.render_pair(scene, RIG)
        visible = visible_in_right(scene, RIG, disparities[0])
        v, u = np.mgrid[0:RIG.height, 0:RIG.width].astype(float)
        shift = disparities[0] * (RIG.width - 1)  # pixels
        colour, depth = render(scene, RIG, RIG.baseline, u - shift, v)
        left_hwc = np.moveaxis(left, 0, -1)
        assert visible.mean() > 0.7
        np.testing.assert_allclose(colour[visible], left_hwc[visible], atol=1e-5)
        np.testing.assert_allclose(RIG.disparity_fraction(depth[visible]),
                                   disparities[0][visible], rtol=1e-4)
        # The left border's pixels whose match falls outside the right image are not visible.
        assert not visible[u - shift < 0].any()


def test_warping_with_the_true_disparities_rebuilds_both_views():
    data = make_dataset(4, 3, RIG)
    left, right = torch.from_numpy(data["left_image"]), torch.from_numpy(data["right_image"])
    disp = torch.from_numpy(data["disparities"])
    rebuilt_left = generate_image_left(right, disp[:, :1])
    rebuilt_right = generate_image_right(left, disp[:, 1:])
    for i in range(4):
        visible = torch.from_numpy(visible_in_right(scene_for(3, i, RIG), RIG,
                                                    data["disparities"][i, 0]))
        warped = (rebuilt_left[i] - left[i]).abs().mean(0)[visible].mean()
        unwarped = (right[i] - left[i]).abs().mean(0)[visible].mean()
        assert warped < 0.25 * unwarped  # bilinear interpolation of a textured image
    assert (rebuilt_right - right).abs().mean() < 0.35 * (left - right).abs().mean()


def test_dataset_is_deterministic_and_pair_i_does_not_depend_on_the_count():
    a, b = make_dataset(2, 5, SMALL), make_dataset(3, 5, SMALL)
    for key in ("left_image", "right_image", "disparities"):
        np.testing.assert_array_equal(a[key], b[key][:2])
        assert a[key].dtype == np.float32
    assert not np.array_equal(make_dataset(1, 6, SMALL)["left_image"], a["left_image"][:1])
    assert a["disparities"].min() > 0 and a["disparities"].max() < 0.3


# ----------------------------------------------------------------------------- network


def test_network_output_shapes_and_range():
    torch.manual_seed(0)
    net = DepthNet(scales=3).eval()
    image = torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        outputs = net(image)
        full = net.predict(image)
    assert [tuple(o.shape) for o in outputs] == [(2, 2, 32, 64), (2, 2, 16, 32), (2, 2, 8, 16)]
    assert full.shape == (2, 2, 64, 128)
    for o in outputs:
        assert (o > 0).all() and (o < 0.3).all()
    # Untrained heads start at init_disparity everywhere.
    torch.testing.assert_close(full, torch.full_like(full, 0.05))


@pytest.mark.parametrize("shape", [(2, 3, 60, 128), (2, 3, 32, 64), (2, 1, 64, 128),
                                   (3, 64, 128)])
def test_network_rejects_bad_images(shape):
    with pytest.raises(ValueError, match="image: expected"):
        DepthNet()(torch.rand(shape))


def test_a_few_training_steps_lower_the_loss(tmp_path):
    data = make_dataset(4, 2, SMALL)
    config = dataclasses.replace(FAST, steps=25, batch_size=4, train_pairs=4, flip=False,
                                 channels=(8, 16, 16, 16, 16))
    left, right = torch.from_numpy(data["left_image"]), torch.from_numpy(data["right_image"])

    def loss_of(model):
        with torch.no_grad():
            return float(multiscale_loss(model(left), left, right, config)["total"])

    torch.manual_seed(config.seed)
    before = loss_of(make_model(config).train())
    model, info = train(config, SMALL, device=torch.device("cpu"), progress=False, data=data)
    after = loss_of(model.train())
    assert after < 0.85 * before
    assert len(info["history"]["step"]) >= 3
    # What training returns can be saved and loaded with torch.load(weights_only=True).
    saved = save_depth_checkpoint(tmp_path / "t.pt", model, config, SMALL, info)
    loaded, *_ , loaded_info = load_depth_checkpoint(saved)
    assert loaded_info["history"] == info["history"]


def test_checkpoint_round_trip(tmp_path):
    config = dataclasses.replace(FAST, channels=(8, 8, 8, 8, 8))
    torch.manual_seed(1)
    model = make_model(config)
    for p in model.parameters():  # non-trivial weights, heads included
        p.data.normal_(0, 0.1)
    model.eval()
    path = save_depth_checkpoint(tmp_path / "net.pt", model, config, SMALL, {"note": "test"})
    loaded, loaded_config, rig, info = load_depth_checkpoint(path, device=torch.device("cpu"))
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predict(image), model.predict(image))
    assert loaded_config == config and rig == SMALL and info == {"note": "test"}


def test_an_existing_checkpoint_is_kept_without_force(tmp_path):
    path = tmp_path / "kept.pt"
    path.write_bytes(b"shipped")
    assert train_and_save(path, FAST, force=False, label="test") is None
    assert path.read_bytes() == b"shipped"


def test_missing_checkpoint_says_how_to_train(tmp_path):
    with pytest.raises(FileNotFoundError, match="pset4 train-depth"):
        load_depth_checkpoint(tmp_path / "absent.pt")


# ----------------------------------------------------------------------------- evaluation


def test_metrics_of_a_perfect_prediction():
    gt = make_dataset(2, 4, SMALL)["disparities"][:, 0]
    metrics = disparity_metrics(gt, gt, SMALL)
    for name in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert metrics[name] == pytest.approx(0.0, abs=1e-9)
    for name in ("a1", "a2", "a3"):
        assert metrics[name] == 1.0


def test_metrics_on_hand_computed_cases():
    m = depth_errors(np.array([10.0, 20.0]), np.array([12.5, 20.0]))
    assert m["abs_rel"] == pytest.approx(0.125)
    assert m["sq_rel"] == pytest.approx(6.25 / 10 / 2)
    assert m["rmse"] == pytest.approx(np.sqrt(6.25 / 2))
    assert m["rmse_log"] == pytest.approx(np.sqrt(np.log(1.25) ** 2 / 2))
    assert (m["a1"], m["a2"], m["a3"]) == (0.5, 1.0, 1.0)  # ratio 1.25 is not < 1.25
    # Doubling every disparity halves every depth: abs rel 0.5, no pixel within 1.25³.
    gt = make_dataset(1, 4, SMALL)["disparities"][:, 0]
    doubled = disparity_metrics(2 * gt, gt, SMALL)
    assert doubled["abs_rel"] == pytest.approx(0.5)
    assert doubled["a3"] == 0.0


def test_metrics_reject_mismatched_shapes():
    with pytest.raises(ValueError, match="expected the same shape"):
        disparity_metrics(np.ones((1, 4, 8)), np.ones((1, 4, 9)), SMALL)


def test_column_errors_and_edge_summary():
    gt = np.full((2, 3, 20), 0.1)
    pred = gt.copy()
    pred[..., :2] += 0.05  # the left border band (10 % of 20 columns) is off by 0.05
    profile = column_errors(pred, gt)["pixels"]
    np.testing.assert_allclose(profile[:2], 0.05 * 19)  # pixels: disp (W - 1)
    np.testing.assert_allclose(profile[2:], 0.0, atol=1e-12)
    summary = edge_summary(profile, "left")
    assert summary["edge"] == pytest.approx(0.95)
    assert summary["interior"] == summary["opposite_edge"] == 0.0
    assert edge_summary(profile, "right")["opposite_edge"] == pytest.approx(0.95)


def test_metrics_leave_out_masked_ground_truth_and_name_grad_tensors():
    gt = make_dataset(1, 4, SMALL)["disparities"][:, 0]
    pred = gt.copy()
    wrong = np.zeros(gt.shape, bool)
    wrong[0, :10] = True
    pred[wrong] *= 2.0  # wrong only where the ground truth is masked: a perfect score
    masked = np.ma.masked_array(gt, mask=wrong)
    metrics = disparity_metrics(pred, masked, SMALL)
    assert metrics["abs_rel"] == pytest.approx(0.0, abs=1e-12) and metrics["a1"] == 1.0
    # Without the mask, the same pixels count (the reference: the unmasked call).
    assert disparity_metrics(pred, gt, SMALL)["abs_rel"] > 0.05
    for call in (lambda t: disparity_metrics(t, gt, SMALL),
                 lambda t: column_errors(t, gt),
                 lambda t: depth_errors(gt.flatten(), t.flatten())):
        with pytest.raises(ValueError, match=r"pred(_disp)?: expected an array of real numbers, "
                                             r"got Tensor \(.*requires grad"):
            call(torch.tensor(pred, requires_grad=True))


def test_predict_takes_a_tensor_that_requires_grad():
    torch.manual_seed(3)
    net = DepthNet(channels=(8, 8, 8, 8, 8)).eval()
    images = torch.rand(2, 3, 64, 64)
    out = predict(net, images.clone().requires_grad_())
    np.testing.assert_array_equal(out["left"], predict(net, images.numpy())["left"])


def test_post_processing_ramps():
    torch.manual_seed(0)
    disp = torch.rand(2, 1, 4, 40)
    other = torch.rand(2, 1, 4, 40)
    mirrored = torch.flip(other, dims=(-1,))
    out = post_process_disparity(disp, other)
    torch.testing.assert_close(out[..., 0], mirrored[..., 0])  # left border: mirrored only
    torch.testing.assert_close(out[..., -1], disp[..., -1])  # right border: plain only
    torch.testing.assert_close(out[..., 20], (disp[..., 20] + mirrored[..., 20]) / 2)
    same = post_process_disparity(disp, torch.flip(disp, dims=(-1,)))
    torch.testing.assert_close(same, disp)
    with pytest.raises(ValueError, match="disp_of_flipped"):
        post_process_disparity(disp, other[..., :-1])


def test_predict_flips_back_the_prediction_of_the_mirrored_image():
    torch.manual_seed(2)
    net = DepthNet(channels=(8, 8, 8, 8, 8))
    for p in net.parameters():
        p.data.normal_(0, 0.2)
    net.eval()
    images = torch.rand(3, 3, 64, 64)
    out = predict(net, images, batch_size=2)
    with torch.no_grad():
        plain = net.predict(images)
        mirrored = torch.flip(net.predict(torch.flip(images, dims=(-1,))), dims=(-1,))
    np.testing.assert_allclose(out["left"], plain[:, 0].numpy(), atol=1e-6)
    np.testing.assert_allclose(out["right"], plain[:, 1].numpy(), atol=1e-6)
    np.testing.assert_allclose(out["left_flipped"], mirrored[:, 0].numpy(), atol=1e-6)


# ----------------------------------------------------------------------------- stage


@pytest.mark.skipif(not SHIPPED_CHECKPOINT.exists(), reason="no shipped checkpoint")
def test_stage_evaluates_the_shipped_checkpoint(tmp_path, monkeypatch):
    from pset4 import atomic
    from stages import p1_depth as depth_pipeline

    monkeypatch.setattr(depth_pipeline, "save_figure",
                        lambda fig, name: atomic.save_figure(fig, name, directory=tmp_path))
    metrics = depth_pipeline.make_figures(fast=True)
    assert {p.name for p in tmp_path.iterdir()} >= {"1e_figure3.png", "1e_edge_error.png"}
    assert metrics["held_out_pairs"] == depth_pipeline.HELD_OUT_PAIRS[True]
    for key in ("plain", "post_processed"):
        assert 0 < metrics[key]["abs_rel"] < 0.3 and 0.5 < metrics[key]["a1"] <= 1
    # The shipped network learnt something: far better than predicting one disparity.
    data = make_dataset(4, synthetic.TEST_SEED, RIG)
    gt = data["disparities"][:, 0]
    constant = disparity_metrics(np.full_like(gt, np.median(gt)), gt, RIG)
    assert metrics["plain"]["abs_rel"] < 0.6 * constant["abs_rel"]
