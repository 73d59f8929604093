"""StereoRandomFlip: mirror AND swap, an involution, a valid stereo pair, p = 0.5.

References: numpy's [..., ::-1] mirror, PIL pixel arrays, the real Middlebury pair.
"""

from __future__ import annotations

import re
from functools import lru_cache

import numpy as np
import pytest
import torch
from PIL import Image

from p1.problems import StereoRandomFlip, generate_image_left, generate_image_right
from p1.stereo_pair import build_pair


@lru_cache(maxsize=1)
def _real_pair():
    arrays = build_pair()
    disparities = torch.from_numpy(arrays["disparities"])
    known = torch.from_numpy(arrays["disparities_known"])
    return (torch.from_numpy(arrays["left_image"]), torch.from_numpy(arrays["right_image"]),
            disparities[:, :1], disparities[:, 1:], known[:, :1], known[:, 1:])


def _images(shape, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(shape, generator=generator), torch.rand(shape, generator=generator)


@pytest.mark.parametrize("shape", [(3, 4, 6), (2, 3, 4, 6)])
def test_flip_mirrors_and_swaps_tensors(shape):
    left, right = _images(shape)
    new_left, new_right = StereoRandomFlip()._flip(left, right)
    np.testing.assert_array_equal(new_left.numpy(), right.numpy()[..., ::-1])
    np.testing.assert_array_equal(new_right.numpy(), left.numpy()[..., ::-1])


@pytest.mark.parametrize("shape", [(3, 4, 6), (2, 3, 4, 6)])
def test_flipping_twice_gives_the_original_pair(shape):
    left, right = _images(shape, seed=1)
    flip = StereoRandomFlip(probability=1.0)
    once = flip({"left_image": left, "right_image": right})
    twice = flip(once)
    assert torch.equal(twice["left_image"], left) and torch.equal(twice["right_image"], right)
    assert not torch.equal(once["left_image"], left)


def test_flip_of_pil_images():
    generator = np.random.default_rng(2)
    left = Image.fromarray(generator.integers(0, 256, (4, 6, 3), dtype=np.uint8))
    right = Image.fromarray(generator.integers(0, 256, (4, 6, 3), dtype=np.uint8))
    new_left, new_right = StereoRandomFlip()._flip(left, right)
    assert isinstance(new_left, Image.Image)
    np.testing.assert_array_equal(np.asarray(new_left), np.asarray(right)[:, ::-1])
    np.testing.assert_array_equal(np.asarray(new_right), np.asarray(left)[:, ::-1])
    back_left, back_right = StereoRandomFlip()._flip(new_left, new_right)
    np.testing.assert_array_equal(np.asarray(back_left), np.asarray(left))
    np.testing.assert_array_equal(np.asarray(back_right), np.asarray(right))


def test_about_half_of_many_calls_flip():
    left, right = _images((1, 2, 3))
    datum = {"left_image": left, "right_image": right, "name": "pair"}
    flip = StereoRandomFlip(generator=torch.Generator().manual_seed(3))
    calls = 2000
    flipped = 0
    for _ in range(calls):
        out = flip(datum)
        if out is datum:
            continue
        flipped += 1
        assert out["name"] == "pair" and torch.equal(out["left_image"], torch.flip(right, (-1,)))
    # Binomial(2000, 0.5): standard deviation 22.4; the bound is 4.5 of them.
    assert abs(flipped - calls / 2) < 100
    assert datum["left_image"] is left  # the input is never modified


def test_disparities_are_flipped_and_swapped_with_the_images():
    left, right = _images((3, 4, 6))
    disp_left, disp_right = _images((1, 4, 6), seed=4)
    out = StereoRandomFlip(probability=1.0)({"left_image": left, "right_image": right,
                                             "left_disparity": disp_left,
                                             "right_disparity": disp_right})
    np.testing.assert_array_equal(out["left_disparity"].numpy(), disp_right.numpy()[..., ::-1])
    np.testing.assert_array_equal(out["right_disparity"].numpy(), disp_left.numpy()[..., ::-1])


def test_flipped_synthesis_is_the_mirrored_synthesis():
    """For any pair: the new right view rebuilt from the new left with the mirrored
    disparity equals the mirror of the old left view rebuilt from the old right."""
    left, right = _images((2, 3, 5, 17), seed=5)
    disp_left = 0.3 * torch.rand((2, 1, 5, 17), generator=torch.Generator().manual_seed(6))
    new_left, new_right = StereoRandomFlip()._flip(left, right)
    new_disp_left, new_disp_right = StereoRandomFlip()._flip(disp_left, disp_left)
    rebuilt = generate_image_right(new_left, new_disp_right)
    torch.testing.assert_close(rebuilt, torch.flip(generate_image_left(right, disp_left), (-1,)),
                               rtol=0, atol=1e-5)


def _masked_l1(estimate, target, mask):
    return float((estimate - target).abs().mean(1, keepdim=True)[mask].mean())


def test_flipped_real_pair_is_still_a_valid_stereo_pair():
    left, right, disp_left, disp_right, known_left, _ = _real_pair()
    flip = StereoRandomFlip(probability=1.0)
    out = flip({"left_image": left, "right_image": right,
                "left_disparity": disp_left, "right_disparity": disp_right})
    known = torch.flip(known_left, (-1,))  # where the new right disparity is known
    rebuilt = generate_image_right(out["left_image"], out["right_disparity"])
    valid = _masked_l1(rebuilt, out["right_image"], known)
    # Mirroring without swapping breaks the pair: d = x_left - x_right changes sign.
    wrong_left, wrong_right = torch.flip(left, (-1,)), torch.flip(right, (-1,))
    wrong = _masked_l1(generate_image_right(wrong_left, out["right_disparity"]), wrong_right,
                       known)
    unwarped = _masked_l1(out["left_image"], out["right_image"], known)
    # Measured: valid 0.045, unwarped 0.152, mirrored-only 0.19.
    assert valid < 0.4 * unwarped and valid < 0.4 * wrong


def test_bad_input():
    flip = StereoRandomFlip(probability=1.0)
    with pytest.raises(ValueError, match="left_image"):
        flip({"left": torch.zeros(3, 2, 2)})
    with pytest.raises(ValueError, match="PIL"):
        StereoRandomFlip()._flip(np.zeros((3, 2, 2)), np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="probability"):
        StereoRandomFlip(probability=1.5)


@pytest.mark.parametrize("probability", [0.0, 1.0])
@pytest.mark.parametrize("lone, missing", [("left_disparity", "right_disparity"),
                                           ("right_disparity", "left_disparity")])
def test_a_lone_disparity_is_refused_whether_or_not_it_flips(probability, lone, missing):
    """Flipping the images and keeping a lone disparity would be silently wrong (the new
    left disparity is the mirrored old RIGHT one), so it is refused on both branches."""
    left, right = _images((3, 4, 6))
    datum = {"left_image": left, "right_image": right, lone: torch.rand(1, 4, 6)}
    with pytest.raises(ValueError) as info:
        StereoRandomFlip(probability=probability)(datum)
    message = str(info.value)
    assert lone in message and missing in message and "both" in message


_TENSOR = torch.zeros(3, 4, 6)
_PIL = Image.fromarray(np.zeros((4, 6, 3), dtype=np.uint8))


@pytest.mark.parametrize("probability", [0.0, 1.0])
@pytest.mark.parametrize("left, right, names", [
    (np.zeros((3, 4, 6)), np.zeros((3, 4, 6)), ["left_image", "PIL", "ndarray"]),
    (_TENSOR, np.zeros((3, 4, 6)), ["right_image", "ndarray"]),
    (_TENSOR, _PIL, ["left_image", "right_image", "tensor", "PIL"]),
    (_TENSOR, torch.zeros(3, 4, 7), ["left_image", "right_image", "(3, 4, 6)", "(3, 4, 7)"]),
    (_PIL, Image.fromarray(np.zeros((5, 6, 3), dtype=np.uint8)),
     ["left_image", "right_image", "(6, 4)", "(6, 5)"]),
    (torch.zeros(4, 6), torch.zeros(4, 6), ["left_image", "(C, H, W)", "(4, 6)"]),
    ("left.png", "right.png", ["left_image", "str"]),
])
def test_bad_images_are_refused_whether_or_not_they_flip(probability, left, right, names):
    with pytest.raises(ValueError) as info:
        StereoRandomFlip(probability=probability)({"left_image": left, "right_image": right})
    assert all(name in str(info.value) for name in names), str(info.value)


@pytest.mark.parametrize("probability", [0.0, 1.0])
def test_bad_disparities_are_refused_whether_or_not_they_flip(probability):
    left, right = _images((3, 4, 6))
    flip = StereoRandomFlip(probability=probability)
    bad = [
        ({"left_disparity": torch.zeros(1, 4, 6), "right_disparity": torch.zeros(1, 4, 5)},
         ["left_disparity", "right_disparity", "(1, 4, 5)"]),
        ({"left_disparity": torch.zeros(1, 5, 6), "right_disparity": torch.zeros(1, 5, 6)},
         ["left_disparity", "(4, 6)", "(5, 6)"]),
        ({"left_disparity": np.zeros((1, 4, 6)), "right_disparity": np.zeros((1, 4, 6))},
         ["left_disparity", "ndarray"]),
    ]
    for disparities, names in bad:
        with pytest.raises(ValueError) as info:
            flip({"left_image": left, "right_image": right, **disparities})
        assert all(name in str(info.value) for name in names), str(info.value)
    for datum in (None, [left, right], "pair"):
        with pytest.raises(ValueError, match="datum: expected a dict"):
            flip(datum)


def test_bad_probability_or_generator():
    for probability in (-0.1, 1.5, float("nan"), "half", None, "0.5", True, np.True_, [0.5]):
        with pytest.raises(ValueError, match=r"^probability: expected a number in \[0, 1\], "
                                             rf"got {type(probability).__name__} "):
            StereoRandomFlip(probability=probability)
    for probability in (0, 1, 0.25, np.float32(0.5), np.int64(1)):
        assert StereoRandomFlip(probability).probability == float(probability)
    with pytest.raises(ValueError, match="generator: expected a torch.Generator"):
        StereoRandomFlip(generator=3)


def test_valid_input_that_does_not_flip_is_returned_itself():
    left, right = _images((2, 3, 4, 6))
    datum = {"left_image": left, "right_image": right, "left_disparity": torch.rand(2, 1, 4, 6),
             "right_disparity": torch.rand(2, 1, 4, 6)}
    assert StereoRandomFlip(probability=0.0)(datum) is datum
    pil = {"left_image": _PIL, "right_image": _PIL.copy()}
    assert StereoRandomFlip(probability=0.0)(pil) is pil


@pytest.mark.parametrize("probability", [0.0, 1.0])
@pytest.mark.parametrize("left, right, names", [
    (torch.zeros(3, 4, 6), torch.zeros(3, 4, 6, dtype=torch.float64),
     ["left_image, right_image", "torch.float32", "torch.float64"]),
    (torch.zeros(3, 4, 6), torch.zeros(3, 4, 6, dtype=torch.uint8),
     ["left_image, right_image", "torch.float32", "torch.uint8"]),
    (_PIL, _PIL.convert("L"), ["left_image, right_image", "mode RGB", "mode L"]),
    (_PIL, _PIL.convert("RGBA"), ["left_image, right_image", "mode RGB", "mode RGBA"]),
])
def test_a_pair_of_mixed_dtypes_or_modes_is_refused(probability, left, right, names):
    with pytest.raises(ValueError) as info:
        StereoRandomFlip(probability)({"left_image": left, "right_image": right})
    assert all(name in str(info.value) for name in names), str(info.value)


@pytest.mark.parametrize("probability", [0.0, 1.0])
@pytest.mark.parametrize("images, disparity, wanted", [
    ((3, 4, 6), (2, 4, 6), "(1, 4, 6)"),  # two channels
    ((2, 3, 4, 6), (2, 2, 4, 6), "(2, 1, 4, 6)"),
    ((2, 3, 4, 6), (3, 1, 4, 6), "(2, 1, 4, 6)"),  # a batch unlike the images'
    ((2, 3, 4, 6), (1, 4, 6), "(2, 1, 4, 6)"),
    ((3, 4, 6), (1, 1, 4, 6), "(1, 4, 6)"),
])
def test_disparities_must_have_one_channel_and_the_images_batch(probability, images, disparity,
                                                                wanted):
    left, right = _images(images)
    datum = {"left_image": left, "right_image": right,
             "left_disparity": torch.zeros(disparity), "right_disparity": torch.zeros(disparity)}
    with pytest.raises(ValueError, match=rf"^left_disparity: expected shape {re.escape(wanted)} "
                                         rf".* got {re.escape(str(disparity))}"):
        StereoRandomFlip(probability)(datum)


def test_pil_disparities_must_have_one_band():
    datum = {"left_image": _PIL, "right_image": _PIL, "left_disparity": _PIL,
             "right_disparity": _PIL}
    with pytest.raises(ValueError, match=r"^left_disparity: expected a single-band PIL image, "
                                         r"got mode RGB with 3 bands"):
        StereoRandomFlip(1.0)(datum)
    band = Image.fromarray(np.arange(24, dtype=np.float32).reshape(4, 6), mode="F")
    out = StereoRandomFlip(1.0)({"left_image": _PIL, "right_image": _PIL,
                                 "left_disparity": band, "right_disparity": band.copy()})
    np.testing.assert_array_equal(np.asarray(out["left_disparity"]), np.asarray(band)[:, ::-1])
    # Tensor disparities (1, H, W) go with PIL images too.
    disparity = torch.rand(1, 4, 6)
    out = StereoRandomFlip(1.0)({"left_image": _PIL, "right_image": _PIL,
                                 "left_disparity": disparity, "right_disparity": disparity})
    assert torch.equal(out["left_disparity"], disparity.flip(-1))


def test_tensors_that_require_grad_flip_and_keep_their_gradient():
    left, right = (t.requires_grad_() for t in _images((3, 4, 6)))
    out = StereoRandomFlip(1.0)({"left_image": left, "right_image": right})
    (out["left_image"] * torch.arange(6.0)).sum().backward()
    assert torch.equal(right.grad, torch.arange(5.0, -1.0, -1.0).expand(3, 4, 6))
    assert left.grad is None


def test_flip_applies_self_transform_so_a_replacement_takes_effect():
    """As the starter: ``_flip`` mirrors with ``self.transform``; one put in its place is used."""
    left, right = _images((3, 4, 6), seed=4)
    flip = StereoRandomFlip(probability=1.0)
    calls = []
    flip.transform = lambda image: calls.append(image) or image * 2
    out = flip({"left_image": left, "right_image": right})
    assert len(calls) == 2
    assert torch.equal(out["left_image"], right * 2) and torch.equal(out["right_image"], left * 2)
