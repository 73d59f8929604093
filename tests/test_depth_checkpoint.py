"""Reading a problem-1 depth checkpoint: a configuration with an extra or a
missing key, a bad rig (camera) entry, weights of another network or a corrupt file is
one ``BadInputError`` naming the file, the entry, the expected and the actual value and
the command that remakes it; never a TypeError, KeyError or ValueError of the loader."""

from dataclasses import replace

import pytest
import torch

from p1.synthetic import StereoRig
from p1.train_depth import (
    DEFAULT,
    SHIPPED_CHECKPOINT,
    load_depth_checkpoint,
    make_model,
    save_depth_checkpoint,
)
from pset4.errors import BadInputError, MissingInputError, UserError

TINY = replace(DEFAULT, channels=(4, 4, 4, 4, 4))


def write(path, edit=None, config=TINY):
    """A real checkpoint of a tiny network, its payload changed by ``edit(payload)``."""
    save_depth_checkpoint(path, make_model(config), config, StereoRig(), {"history": {}})
    if edit is not None:
        payload = torch.load(path, weights_only=True)
        edit(payload)
        torch.save(payload, path)
    return path


def test_a_valid_checkpoint_loads(tmp_path):
    model, config, rig, info = load_depth_checkpoint(write(tmp_path / "a.pt"), device="cpu")
    assert config == TINY and rig == StereoRig() and info == {"history": {}}
    assert sum(p.numel() for p in model.parameters()) > 0


def _set(part, key, value):
    def edit(payload):
        payload[part][key] = value
    return edit


def _drop(part, key):
    def edit(payload):
        del payload[part][key]
    return edit


@pytest.mark.parametrize("edit, needle", [
    (_set("config", "dropout", 0.5), "config: expected the keys .*unknown dropout"),
    (_drop("config", "steps"), "config: expected the keys .*missing steps"),
    (_set("config", "scales", 7), r"config.scales a int in \[1, 3\], got 7"),
    (_set("config", "channels", [4, 4]), "config.channels a list of 5 widths"),
    (_set("config", "flip", "yes"), "config.flip a bool, got 'yes'"),
    (_set("config", "learning_rate", float("nan")), "config.learning_rate a float"),
    (_set("rig", "width", 100), "rig.width a multiple of 32, got 100"),
    (_set("rig", "height", -64), r"rig.height a int in \[64, inf\], got -64"),
    (_set("rig", "baseline", "0.54"), "rig.baseline a float"),
    (_set("rig", "focal_fraction", float("inf")), "rig.focal_fraction a float"),
    (_set("rig", "horizon_fraction", 1.5), r"rig.horizon_fraction a float in \[0.0, 1.0\]"),
    (_set("rig", "fov", 60.0), "rig: expected the keys .*unknown fov"),
    (_drop("rig", "baseline"), "rig: expected the keys .*missing baseline"),
    (lambda p: p.pop("info"), "the checkpoint: expected the keys .*missing info"),
    (lambda p: p.update(rig=[64, 128]), "expected rig to be a dict, got list"),
])
def test_a_bad_checkpoint_entry_is_one_bad_input_error(tmp_path, edit, needle):
    path = write(tmp_path / "a.pt", edit)
    with pytest.raises(BadInputError, match=needle) as info:
        load_depth_checkpoint(path, device="cpu")
    text = str(info.value)
    assert text.startswith(f"{path}: ") and "pset4 train-depth --force" in text
    assert "\n" not in text


def test_weights_of_another_network_and_corrupt_files_are_refused(tmp_path):
    path = write(tmp_path / "a.pt")
    other = write(tmp_path / "b.pt", config=DEFAULT)

    def swap(payload):
        payload["state_dict"] = torch.load(other, weights_only=True)["state_dict"]
    write(path, swap)
    with pytest.raises(BadInputError, match="weights do not fit its configuration"):
        load_depth_checkpoint(path, device="cpu")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(BadInputError, match="cannot be read") as info:
        load_depth_checkpoint(path, device="cpu")
    assert "weights_only" not in str(info.value)  # never torch's advice to run the file
    torch.save(torch.zeros(3), path)
    with pytest.raises(BadInputError, match="expected the checkpoint to be a dict, got Tensor"):
        load_depth_checkpoint(path, device="cpu")
    with pytest.raises(MissingInputError, match="pset4 train-depth"):
        load_depth_checkpoint(tmp_path / "none.pt")


def test_the_shipped_checkpoint_passes_and_a_bad_one_stops_the_stage_check(tmp_path,
                                                                          monkeypatch):
    load_depth_checkpoint(SHIPPED_CHECKPOINT, device="cpu")
    from stages import p1_depth as depth_pipeline

    bad = write(tmp_path / "depth_checkpoint.pt", _set("rig", "width", 100))
    monkeypatch.setattr(depth_pipeline, "SHIPPED_CHECKPOINT", bad)
    monkeypatch.setattr(depth_pipeline, "ABLATION_CHECKPOINT", tmp_path / "none.pt")
    with pytest.raises(UserError, match="depth_checkpoint.pt"):
        depth_pipeline.validate_inputs(fast=True)


def test_the_figures_reader_keeps_the_loaders_precise_error(tmp_path):
    # p1's figures read the checkpoint through depth_pipeline.read_checkpoint: the entry
    # and the expected value stay in the message (it used to become a generic one).
    from stages.p1_depth import read_checkpoint

    path = write(tmp_path / "a.pt", _set("config", "dropout", 0.5))
    with pytest.raises(BadInputError, match="unknown dropout"):
        read_checkpoint(path)
