"""Configuration reaches what it configures: depth training uses its configuration's loss
weights (the paper's by default), the 1e figures evaluate the held-out pairs that training
evaluated, and the parser and ``pset4 all`` share one command table."""

import dataclasses
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from p1 import train_depth  # noqa: E402
from p1.losses import monodepth_loss  # noqa: E402
from p1.synthetic import StereoRig, make_dataset  # noqa: E402
from pset4 import cli  # noqa: E402
from stages import p1_depth as depth_pipeline  # noqa: E402

SMALL = StereoRig(height=64, width=64)
#: A network small enough for a test run of a step or two.
TINY = dataclasses.replace(train_depth.FAST, steps=1, batch_size=2, train_pairs=2, flip=False,
                           channels=(8, 8, 8, 8, 8))


def _reference_loss(outputs, left, right, weights: dict) -> dict:
    """Mean over scales s of the paper's loss with the smoothness weight over 2^s, each
    disparity upsampled bilinearly to the image size first."""
    terms = {}
    for s, disp in enumerate(outputs):
        full = F.interpolate(disp, size=left.shape[-2:], mode="bilinear")
        scale_weights = weights | {"smoothness_weight": weights["smoothness_weight"] / 2 ** s}
        for name, value in monodepth_loss(left, right, full[:, :1], full[:, 1:],
                                          **scale_weights).items():
            terms[name] = terms.get(name, 0.0) + value / len(outputs)
    return terms


#: Godard et al. (2017), eq. 1 and 2: appearance 1, left-right consistency 1, smoothness 0.1,
#: the SSIM share of the appearance 0.85.
PAPER = {"appearance_weight": 1.0, "lr_weight": 1.0, "smoothness_weight": 0.1, "alpha": 0.85}
OTHER = {"appearance_weight": 2.0, "lr_weight": 0.5, "smoothness_weight": 3.0, "alpha": 0.5}


@pytest.mark.parametrize("config, weights", [
    (train_depth.DEFAULT, PAPER),
    (dataclasses.replace(train_depth.DEFAULT, scales=2, **OTHER), OTHER),
], ids=["default", "other-weights-two-scales"])
def test_the_training_loss_uses_the_configurations_weights(config, weights):
    data = make_dataset(2, 2, SMALL)
    left, right = torch.from_numpy(data["left_image"]), torch.from_numpy(data["right_image"])
    torch.manual_seed(0)
    model = train_depth.make_model(config).train()
    for parameter in model.parameters():  # disparities that vary, so smoothness counts
        parameter.data.normal_(0, 0.1)
    with torch.no_grad():
        outputs = model(left)
        ours = train_depth.multiscale_loss(outputs, left, right, config)
        reference = _reference_loss(outputs, left, right, weights)
    assert len(outputs) == config.scales
    assert float(reference["smoothness"]) > 1e-3  # its weight moves the total
    for name in ("appearance", "lr_consistency", "smoothness", "total"):
        torch.testing.assert_close(ours[name], reference[name], rtol=1e-6, atol=0)


def _first_step_terms(config) -> dict:
    """The loss terms training logged at its first step (tiny data, same seed)."""
    _, info = train_depth.train(config, SMALL, device=torch.device("cpu"), progress=False,
                                data=make_dataset(2, 2, SMALL))
    return {name: values[0] for name, values in info["history"].items()}


def test_training_logs_the_loss_of_its_configurations_weights(monkeypatch):
    monkeypatch.setenv("PSET4_THREADS", "1")
    default = _first_step_terms(TINY)
    weights = {"appearance_weight": 2.0, "lr_weight": 0.5, "smoothness_weight": 3.0}
    other = _first_step_terms(dataclasses.replace(TINY, **weights))
    for terms, (a, c, s) in ((default, (1.0, 1.0, 0.1)), (other, weights.values())):
        expected = a * terms["appearance"] + c * terms["lr_consistency"] + s * terms["smoothness"]
        assert terms["total"] == pytest.approx(expected, rel=1e-6)
    # The same network and batch at the first step: the terms agree, the total does not.
    assert other["appearance"] == pytest.approx(default["appearance"], rel=1e-6)
    assert other["total"] > 1.5 * default["total"]
    # The SSIM weight reaches the appearance term.
    ssim_heavy = _first_step_terms(dataclasses.replace(TINY, alpha=0.5))
    assert ssim_heavy["appearance"] != pytest.approx(default["appearance"], rel=1e-3)


def test_the_full_figures_evaluate_the_pairs_training_evaluated(tmp_path, monkeypatch):
    """The 1e metrics of a full run are the held-out numbers written beside the checkpoint
    at the end of its training: the same pairs, the same network."""
    monkeypatch.setenv("PSET4_THREADS", "1")
    checkpoint = tmp_path / "net.pt"
    train_depth.train_and_save(checkpoint, TINY, force=False, label="a tiny run")
    trained = json.loads(train_depth.summary_path(checkpoint).read_text())["evaluation"]
    monkeypatch.setattr(depth_pipeline, "SHIPPED_CHECKPOINT", checkpoint)
    monkeypatch.setattr(depth_pipeline, "ABLATION_CHECKPOINT", tmp_path / "absent.pt")
    monkeypatch.setattr(depth_pipeline, "load_study", lambda: None)
    monkeypatch.setattr(depth_pipeline, "save_figure", lambda fig, name: plt.close(fig))
    figures = depth_pipeline.make_figures(fast=False)
    assert figures["held_out_pairs"] == trained["held_out_pairs"]
    for key in ("plain", "post_processed", "right"):
        assert figures[key] == pytest.approx(trained[key], rel=1e-5), key


def test_one_command_table_for_the_parser_and_pset4_all():
    table = cli.commands()
    assert set(cli.ALL_STEPS) <= set(table)
    parser_commands = cli.build_parser()._subparsers._group_actions[0].choices
    assert list(parser_commands) == list(table)
