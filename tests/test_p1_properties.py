"""Property-based tests (hypothesis) of problem 1's public functions.

Over shapes (zero-size included), dtypes, NaN / inf / huge disparities and broadcast
batches, each property states what must happen: the result of an independent numpy
reference (np.interp on the zero-extended row) or of an autograd reference, or a
ValueError whose message names the argument, the expected and the actual value.
The example counts come from the hypothesis profile of tests/conftest.py (``ci`` by
default, ``HYPOTHESIS_PROFILE=large`` for a long run by hand).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from p1.problems import (
    StereoRandomFlip,
    bilinear_sampler,
    generate_image_left,
    generate_image_right,
)

DTYPES = {torch.float64: 1e-10, torch.float32: 2e-5, torch.float16: 4 * 2.0 ** -10,
          torch.bfloat16: 4 * 2.0 ** -7}
SPECIAL = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 3e38, -3e38, 8e37, -3e36, 0.0]


def _numpy_reference(img: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """out[b, c, y, x] = the zero-extended row of img[b, c, y] linearly interpolated at
    x + disp (W - 1) (float64); a NaN or infinite disparity samples outside: 0."""
    batch = img.shape[0] if disp.shape[0] == 1 else disp.shape[0]
    _, channels, height, width = img.shape
    img = np.broadcast_to(img, (batch, channels, height, width)).astype(np.float64)
    disp = np.broadcast_to(disp, (batch, channels, height, width)).astype(np.float64)
    out = np.zeros((batch, channels, height, width))
    columns = np.arange(-1, width + 1)
    with np.errstate(invalid="ignore", over="ignore"):
        source = np.arange(width) + disp * (width - 1)
    source = np.where(np.isfinite(source), source, -10.0 * (width + 1))
    for b, c, y in np.ndindex(batch, channels, height):
        row = np.concatenate([[0.0], img[b, c, y], [0.0]])
        out[b, c, y] = np.interp(source[b, c, y], columns, row, left=0.0, right=0.0)
    return out


@st.composite
def sampler_inputs(draw, dtypes=tuple(DTYPES), special=True):
    """(img, disp) of every accepted shape: batch 0-3 with either side 1 to broadcast,
    disparity channels 1 or C; disparities up to +-1.5 W, some NaN / inf / huge."""
    dtype = draw(st.sampled_from(dtypes))
    batch = draw(st.integers(0, 3))
    channels, height, width = draw(st.integers(1, 3)), draw(st.integers(1, 5)), \
        draw(st.integers(1, 17))
    img_batch, disp_batch = draw(st.sampled_from([(batch, batch), (1, batch), (batch, 1)]))
    disp_channels = draw(st.sampled_from([1, channels]))
    img = draw(arrays(np.float64, (img_batch, channels, height, width),
                      elements=st.floats(0, 1)))
    values = st.floats(-1.5, 1.5)
    if special:
        values = st.one_of(values, st.sampled_from(SPECIAL))
    disp = draw(arrays(np.float64, (disp_batch, disp_channels, height, width), elements=values))
    return torch.from_numpy(img).to(dtype), torch.from_numpy(disp).to(dtype)


@given(sampler_inputs())
def test_sampler_matches_the_numpy_reference(inputs):
    img, disp = inputs
    out = bilinear_sampler(img, disp)
    expected = _numpy_reference(img.double().numpy(), disp.double().numpy())
    assert out.dtype == img.dtype and out.shape == expected.shape
    np.testing.assert_allclose(out.double().numpy(), expected, rtol=0, atol=DTYPES[img.dtype])


@given(sampler_inputs())
def test_left_and_right_views_are_the_two_shifts(inputs):
    img, disp = inputs
    disp = disp.abs()  # disparities >= 0
    flipped = -disp.double().numpy()
    np.testing.assert_allclose(generate_image_left(img, disp).double().numpy(),
                               _numpy_reference(img.double().numpy(), flipped),
                               rtol=0, atol=DTYPES[img.dtype])
    np.testing.assert_allclose(generate_image_right(img, disp).double().numpy(),
                               _numpy_reference(img.double().numpy(), disp.double().numpy()),
                               rtol=0, atol=DTYPES[img.dtype])


@given(sampler_inputs(special=True))
def test_gradients_are_finite_and_zero_where_the_disparity_is_not(inputs):
    img, disp = inputs
    img, disp = img.requires_grad_(), disp.requires_grad_()
    out = bilinear_sampler(img, disp)
    out.backward(torch.ones_like(out))
    assert img.grad.shape == img.shape and disp.grad.shape == disp.shape
    assert torch.isfinite(img.grad.float()).all() and torch.isfinite(disp.grad.float()).all()
    bad = ~torch.isfinite(disp.detach()) | (disp.detach().abs() > 1e29)
    assert torch.all(disp.grad[bad] == 0)


@st.composite
def kink_free_inputs(draw):
    """float64 (img, disp) whose source columns sit 0.05 - 0.95 px past an integer."""
    img, _ = draw(sampler_inputs(dtypes=(torch.float64,), special=False))
    batch_shape = draw(st.sampled_from([img.shape[0], 1]))
    channels = draw(st.sampled_from([1, img.shape[1]]))
    width = img.shape[-1]
    shape = (batch_shape if img.shape[0] != 1 else draw(st.integers(0, 3)), channels,
             *img.shape[2:])
    whole = draw(arrays(np.int64, shape, elements=st.integers(-width - 2, width + 1)))
    fraction = draw(arrays(np.float64, shape, elements=st.floats(0.05, 0.95)))
    return img, torch.from_numpy((whole + fraction) / max(width - 1, 1))


def _autograd_reference(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    batch = img.shape[0] if disp.shape[0] == 1 else disp.shape[0]
    _, channels, height, width = img.shape
    shape = (batch, channels, height, width)
    source = torch.arange(width, dtype=torch.float64) + disp.expand(shape) * (width - 1)
    left = torch.floor(source).detach()
    weight = source - left
    padded = F.pad(img, (1, 1)).expand(batch, channels, height, width + 2)
    value_left = torch.gather(padded, 3, (left.clamp(-1, width) + 1).long())
    value_right = torch.gather(padded, 3, ((left + 1).clamp(-1, width) + 1).long())
    return value_left + weight * (value_right - value_left)


@given(kink_free_inputs(), st.integers(0, 2 ** 16))
def test_gradients_match_an_autograd_reference(inputs, seed):
    img, disp = inputs
    img, disp = img.requires_grad_(), disp.requires_grad_()
    out = bilinear_sampler(img, disp)
    expected = _autograd_reference(img, disp)
    upstream = torch.rand(out.shape, generator=torch.Generator().manual_seed(seed),
                          dtype=torch.float64)
    if out.numel() == 0:
        return
    grads = torch.autograd.grad(out, (img, disp), upstream)
    expected_grads = torch.autograd.grad(expected, (img, disp), upstream)
    for grad, expected_grad in zip(grads, expected_grads):
        torch.testing.assert_close(grad, expected_grad, rtol=1e-10, atol=1e-9)


@given(st.integers(1, 3), st.integers(1, 4), st.integers(1, 5), st.integers(1, 9),
       st.sampled_from([torch.float32, torch.float64, torch.float16]))
def test_zero_disparity_is_exact(batch, channels, height, width, dtype):
    img = torch.rand(batch, channels, height, width).to(dtype)
    assert torch.equal(bilinear_sampler(img, torch.zeros_like(img[:, :1])), img)
    assert torch.equal(bilinear_sampler(img, torch.zeros_like(img)), img)


shapes = st.lists(st.integers(0, 6), min_size=0, max_size=6).map(tuple)


@given(shapes, shapes)
def test_bad_shapes_raise_a_value_error_naming_both_shapes(img_shape, disp_shape):
    valid_img = len(img_shape) == 4
    if valid_img:
        b, c, h, w = img_shape
        valid_disp = (len(disp_shape) == 4 and disp_shape[2:] == (h, w)
                      and disp_shape[1] in (1, c) and (disp_shape[0] in (1, b) or b == 1))
        assume(not valid_disp)
    with pytest.raises(ValueError) as info:
        bilinear_sampler(torch.zeros(img_shape), torch.zeros(disp_shape))
    message = str(info.value)
    name, actual = ("disp", disp_shape) if valid_img else ("img", img_shape)
    assert message.startswith(f"{name}: expected shape (")
    assert f"got {actual}" in message


@given(st.sampled_from([torch.float16, torch.float32, torch.float64, torch.int64, torch.uint8,
                        torch.bool]),
       st.sampled_from([torch.float16, torch.float32, torch.float64, torch.int64]))
def test_bad_dtypes_raise_a_value_error_naming_both(img_dtype, disp_dtype):
    assume(not (img_dtype == disp_dtype and img_dtype.is_floating_point))
    with pytest.raises(ValueError) as info:
        bilinear_sampler(torch.zeros(1, 2, 3, 4, dtype=img_dtype),
                         torch.zeros(1, 1, 3, 4, dtype=disp_dtype))
    message = str(info.value)
    assert "disp, img: expected the same floating dtype" in message
    assert str(img_dtype) in message and str(disp_dtype) in message


# ------------------------------------------------------------------- StereoRandomFlip


@st.composite
def stereo_data(draw):
    """A datum and whether it is valid: tensors (C, H, W) / (B, C, H, W) or PIL images,
    sometimes of two shapes or kinds, with both, one or no disparities."""
    kind = draw(st.sampled_from(["tensor3", "tensor4", "PIL"]))
    height, width = draw(st.integers(1, 5)), draw(st.integers(1, 6))
    generator = torch.Generator().manual_seed(draw(st.integers(0, 2 ** 16)))

    def image(h, w, kind=kind):
        if kind == "PIL":
            pixels = torch.randint(0, 256, (h, w, 3), generator=generator, dtype=torch.uint8)
            return Image.fromarray(pixels.numpy())
        shape = (3, h, w) if kind == "tensor3" else (2, 3, h, w)
        return torch.rand(shape, generator=generator)

    valid = True
    left = image(height, width)
    defect = draw(st.sampled_from(["none", "none", "size", "kind", "lone", "disp_size"]))
    if defect == "size":
        right = image(height + 1, width)
    elif defect == "kind":
        right = image(height, width, "PIL" if kind != "PIL" else "tensor3")
    else:
        right = image(height, width)
    datum = {"left_image": left, "right_image": right}
    disparities = draw(st.sampled_from(["none", "both"])) if defect in ("none", "size",
                                                                        "kind") else "both"
    batch = (2,) if kind == "tensor4" else ()  # disparities (1, H, W) or (B, 1, H, W)
    if defect == "lone":
        datum[draw(st.sampled_from(["left_disparity", "right_disparity"]))] = \
            torch.rand(batch + (1, height, width), generator=generator)
    elif disparities == "both" or defect == "disp_size":
        extra = 1 if defect == "disp_size" else 0
        for key in ("left_disparity", "right_disparity"):
            datum[key] = torch.rand(batch + (1, height + extra, width), generator=generator)
    valid = defect == "none"
    return datum, valid, defect


def _pixels(image) -> np.ndarray:
    return np.asarray(image) if isinstance(image, Image.Image) else image.numpy()


@given(stereo_data(), st.sampled_from([0.0, 1.0]))
def test_flip_is_correct_or_refused_on_both_branches(data, probability):
    datum, valid, defect = data
    flip = StereoRandomFlip(probability=probability)
    if not valid:
        with pytest.raises(ValueError) as info:
            flip(datum)
        key = {"size": "left_image", "kind": "left_image", "lone": "disparity",
               "disp_size": "disparity"}[defect]
        assert key in str(info.value) and "expected" in str(info.value)
        return
    out = flip(datum)
    if probability == 0.0:
        assert out is datum
        return
    axis = 1 if isinstance(datum["left_image"], Image.Image) else -1
    for left_key, right_key in StereoRandomFlip.PAIRS:
        if left_key not in datum:
            assert left_key not in out and right_key not in out
            continue
        np.testing.assert_array_equal(_pixels(out[left_key]),
                                      np.flip(_pixels(datum[right_key]), axis=axis
                                              if "image" in left_key else -1))
        np.testing.assert_array_equal(_pixels(out[right_key]),
                                      np.flip(_pixels(datum[left_key]), axis=axis
                                              if "image" in left_key else -1))
