"""bilinear_sampler and generate_image_left/right against independent references.

References: numpy's np.interp on a zero-padded row, scipy's map_coordinates (order 1,
mode "grid-constant"), torch's grid_sample (align_corners=True), torch.autograd.gradcheck.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.ndimage import map_coordinates

from p1.problems import bilinear_sampler, generate_image_left, generate_image_right


def _random(shape, seed=0, dtype=torch.float32, scale=1.0, offset=0.0):
    generator = torch.Generator().manual_seed(seed)
    return (scale * torch.rand(shape, generator=generator, dtype=torch.float64) + offset).to(dtype)


def _numpy_reference(img: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """out[b, c, y, x] = linear interpolation of the zero-extended row at x + disp W."""
    batch, channels, height, width = img.shape
    disp = np.broadcast_to(disp, (batch, 1, height, width))
    out = np.zeros_like(img)
    columns = np.arange(-1, width + 1)
    for b in range(batch):
        for c in range(channels):
            for y in range(height):
                row = np.concatenate([[0.0], img[b, c, y], [0.0]])
                source = np.arange(width) + disp[b, 0, y] * width
                out[b, c, y] = np.interp(source, columns, row, left=0.0, right=0.0)
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_zero_disparity_returns_the_image_exactly(dtype):
    img = _random((2, 3, 5, 7), dtype=dtype)
    for disp in (torch.zeros(2, 1, 5, 7, dtype=dtype), torch.zeros(1, 1, 5, 7, dtype=dtype)):
        assert torch.equal(bilinear_sampler(img, disp), img)
        assert torch.equal(generate_image_left(img, disp), img)
        assert torch.equal(generate_image_right(img, disp), img)


@pytest.mark.parametrize("k", [1, 3, -2, -5, 16, 40])
def test_constant_disparity_shifts_by_whole_pixels_with_zeros_entering(k):
    width = 16  # a power of two: k / W * W is exact
    img = _random((2, 3, 4, width), seed=1)
    out = bilinear_sampler(img, torch.full((1, 1, 4, width), k / width))
    expected = torch.zeros_like(img)
    if 0 <= k < width:
        expected[..., : width - k] = img[..., k:]
    elif -width < k < 0:
        expected[..., -k:] = img[..., : width + k]
    assert torch.equal(out, expected)


def test_constant_disparity_on_an_odd_width():
    width, k = 13, 4
    img = _random((1, 2, 3, width), seed=2, dtype=torch.float64)
    left = generate_image_left(img, torch.full((1, 1, 3, width), k / width, dtype=torch.float64))
    right = generate_image_right(img, torch.full((1, 1, 3, width), k / width, dtype=torch.float64))
    torch.testing.assert_close(left[..., k:], img[..., :-k], rtol=0, atol=1e-12)
    torch.testing.assert_close(left[..., :k], torch.zeros_like(left[..., :k]), rtol=0, atol=1e-12)
    torch.testing.assert_close(right[..., :-k], img[..., k:], rtol=0, atol=1e-12)
    torch.testing.assert_close(right[..., -k:], torch.zeros_like(right[..., -k:]), rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("disp_batch", [1, 3])
def test_random_fractional_disparities_match_numpy_and_scipy(disp_batch):
    img = _random((3, 2, 6, 11), seed=3, dtype=torch.float64)
    disp = _random((disp_batch, 1, 6, 11), seed=4, dtype=torch.float64, scale=0.6, offset=-0.3)
    out = bilinear_sampler(img, disp).numpy()
    np.testing.assert_allclose(out, _numpy_reference(img.numpy(), disp.numpy()), atol=1e-12)
    # scipy: order-1 spline (linear) interpolation, zeros beyond the edges, rows fixed.
    rows, columns = np.meshgrid(np.arange(6), np.arange(11), indexing="ij")
    for b in range(3):
        source = columns + disp.numpy()[b % disp_batch, 0] * 11
        for c in range(2):
            expected = map_coordinates(img.numpy()[b, c], [rows, source], order=1,
                                       mode="grid-constant", cval=0.0)
            np.testing.assert_allclose(out[b, c], expected, atol=1e-12)


def test_matches_grid_sample_with_align_corners():
    img = _random((2, 3, 8, 20), seed=5, dtype=torch.float64)
    disp = _random((2, 1, 8, 20), seed=6, dtype=torch.float64, scale=0.4, offset=-0.2)
    height, width = 8, 20
    x = 2 * (torch.arange(width, dtype=torch.float64) + disp[:, 0] * width) / (width - 1) - 1
    y = (2 * torch.arange(height, dtype=torch.float64) / (height - 1) - 1).view(1, -1, 1)
    grid = torch.stack([x, y.expand_as(x)], dim=-1)
    expected = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros",
                             align_corners=True)
    torch.testing.assert_close(bilinear_sampler(img, disp), expected, rtol=0, atol=1e-10)


def test_left_and_right_are_opposite_shifts():
    img = _random((2, 3, 4, 9), seed=7)
    disp = _random((2, 1, 4, 9), seed=8, scale=0.2)
    assert torch.equal(generate_image_left(img, disp), bilinear_sampler(img, -disp))
    assert torch.equal(generate_image_right(img, disp), bilinear_sampler(img, disp))
    # A right view built as R[x] = L[x + 2]: the left view is rebuilt as R[x - 2].
    left = _random((1, 3, 4, 9), seed=9)
    right = bilinear_sampler(left, torch.full((1, 1, 4, 9), 2 / 9))
    rebuilt = generate_image_left(right, torch.full((1, 1, 4, 9), 2 / 9))
    torch.testing.assert_close(rebuilt[..., 2:-2], left[..., 2:-2])


@pytest.mark.parametrize("img_batch, disp_batch", [(2, 2), (2, 1), (1, 2)])
def test_gradcheck_image_and_disparity(img_batch, disp_batch):
    img = _random((img_batch, 2, 3, 6), seed=10, dtype=torch.float64).requires_grad_()
    # Fractional source positions away from integers (the kernel has kinks there).
    shift = torch.tensor([0.13, 0.37, 0.61, 0.83], dtype=torch.float64)
    index = torch.randint(0, 4, (disp_batch, 1, 3, 6), generator=torch.Generator().manual_seed(0))
    whole = torch.randint(-3, 3, (disp_batch, 1, 3, 6), generator=torch.Generator().manual_seed(1))
    disp = ((whole + shift[index]) / 6).requires_grad_()
    assert torch.autograd.gradcheck(bilinear_sampler, (img, disp), eps=1e-6, atol=1e-8)


def test_gradients_reach_both_inputs():
    img = _random((1, 3, 4, 10), seed=11).requires_grad_()
    disp = _random((1, 1, 4, 10), seed=12, scale=0.1).requires_grad_()
    generate_image_left(img, disp).sum().backward()
    assert img.grad is not None and img.grad.abs().sum() > 0
    assert disp.grad is not None and disp.grad.abs().sum() > 0


def _error(call):
    with pytest.raises(ValueError) as info:
        call()
    return str(info.value)


def test_bad_shapes_raise_value_errors_naming_expected_and_actual():
    img = torch.zeros(2, 3, 4, 5)
    message = _error(lambda: bilinear_sampler(torch.zeros(3, 4, 5), torch.zeros(1, 1, 4, 5)))
    assert "img" in message and "expected shape (B, C, H, W)" in message and "(3, 4, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(2, 1, 4, 6)))
    assert "disp" in message and "(B, 1, 4, 5)" in message and "(2, 1, 4, 6)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(2, 1, 3, 5)))
    assert "(B, 1, 4, 5)" in message and "(2, 1, 3, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(2, 3, 4, 5)))
    assert "(2, 3, 4, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(4, 1, 4, 5)))
    assert "(2 or 1, 1, 4, 5)" in message and "(4, 1, 4, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(4, 5)))
    assert "(4, 5)" in message


def test_mismatched_dtype_or_device_raise_value_errors():
    img = torch.zeros(1, 3, 4, 5)
    message = _error(lambda: bilinear_sampler(img, torch.zeros(1, 1, 4, 5, dtype=torch.float64)))
    assert "float64" in message and "float32" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(1, 1, 4, 5, device="meta")))
    assert "meta" in message and "cpu" in message
    message = _error(lambda: bilinear_sampler(img.numpy(), torch.zeros(1, 1, 4, 5)))
    assert "torch.Tensor" in message
