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
    """out[b, c, y, x] = linear interpolation of the zero-extended row at x + disp (W - 1)."""
    batch, channels, height, width = img.shape
    disp = np.broadcast_to(disp, (batch, 1, height, width))
    out = np.zeros_like(img)
    columns = np.arange(-1, width + 1)
    for b in range(batch):
        for c in range(channels):
            for y in range(height):
                row = np.concatenate([[0.0], img[b, c, y], [0.0]])
                source = np.arange(width) + disp[b, 0, y] * (width - 1)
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
    width = 17  # W - 1 a power of two: k / (W - 1) * (W - 1) is exact
    img = _random((2, 3, 4, width), seed=1)
    out = bilinear_sampler(img, torch.full((1, 1, 4, width), k / (width - 1)))
    expected = torch.zeros_like(img)
    if 0 <= k < width:
        expected[..., : width - k] = img[..., k:]
    elif -width < k < 0:
        expected[..., -k:] = img[..., : width + k]
    assert torch.equal(out, expected)


def test_constant_disparity_on_an_odd_width():
    width, k = 13, 4
    img = _random((1, 2, 3, width), seed=2, dtype=torch.float64)
    disp = torch.full((1, 1, 3, width), k / (width - 1), dtype=torch.float64)
    left, right = generate_image_left(img, disp), generate_image_right(img, disp)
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
        source = columns + disp.numpy()[b % disp_batch, 0] * 10
        for c in range(2):
            expected = map_coordinates(img.numpy()[b, c], [rows, source], order=1,
                                       mode="grid-constant", cval=0.0)
            np.testing.assert_allclose(out[b, c], expected, atol=1e-12)


def test_matches_grid_sample_with_align_corners():
    img = _random((2, 3, 8, 20), seed=5, dtype=torch.float64)
    disp = _random((2, 1, 8, 20), seed=6, dtype=torch.float64, scale=0.4, offset=-0.2)
    height, width = 8, 20
    x = 2 * (torch.arange(width, dtype=torch.float64) + disp[:, 0] * (width - 1)) / (width - 1) - 1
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
    right = bilinear_sampler(left, torch.full((1, 1, 4, 9), 2 / 8))
    rebuilt = generate_image_left(right, torch.full((1, 1, 4, 9), 2 / 8))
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
    assert "disp" in message and "(B, 1, 4, 5) or (B, 3, 4, 5)" in message
    assert "(2, 1, 4, 6)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(2, 1, 3, 5)))
    assert "(B, 1, 4, 5)" in message and "(2, 1, 3, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(2, 2, 4, 5)))  # 2 of 3 channels
    assert "(B, 1, 4, 5) or (B, 3, 4, 5)" in message and "(2, 2, 4, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(4, 1, 4, 5)))
    assert "(2 or 1, 1, 4, 5)" in message and "(4, 1, 4, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(4, 3, 4, 5)))
    assert "(2 or 1, 3, 4, 5)" in message and "(4, 3, 4, 5)" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(4, 5)))
    assert "disp" in message and "(4, 5)" in message


def test_mismatched_dtype_or_device_raise_value_errors():
    img = torch.zeros(1, 3, 4, 5)
    message = _error(lambda: bilinear_sampler(img, torch.zeros(1, 1, 4, 5, dtype=torch.float64)))
    assert "float64" in message and "float32" in message
    message = _error(lambda: bilinear_sampler(img, torch.zeros(1, 1, 4, 5, device="meta")))
    assert "meta" in message and "cpu" in message
    message = _error(lambda: bilinear_sampler(img.numpy(), torch.zeros(1, 1, 4, 5)))
    assert "torch.Tensor" in message


# ------------------------------------------------- shapes, dtypes, non-finite, speed path


def _reference(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """An independent autograd reference: gathers on the zero-padded row, float64.

    disp (B or 1, 1 or C, H, W); out[b, c, y, x] = lerp of img[b, c, y] at x + disp (W - 1).
    """
    batch = max(img.shape[0], disp.shape[0])
    channels, height, width = img.shape[1:]
    shape = (batch, channels, height, width)
    source = torch.arange(width, dtype=torch.float64) + disp.double().expand(shape) * (width - 1)
    left = torch.floor(source).detach()
    weight = source - left
    index_left = (left.clamp(-1, width) + 1).long()
    index_right = (left + 1).clamp(-1, width).long() + 1
    padded = F.pad(img.double(), (1, 1)).expand(batch, channels, height, width + 2)
    value_left = torch.gather(padded, 3, index_left)
    value_right = torch.gather(padded, 3, index_right)
    return value_left + weight * (value_right - value_left)


def _kink_free_disparity(shape, width, seed):
    """Disparities whose source columns sit 0.13 .. 0.83 px past an integer (no kinks)."""
    generator = torch.Generator().manual_seed(seed)
    shift = torch.tensor([0.13, 0.37, 0.61, 0.83], dtype=torch.float64)
    index = torch.randint(0, 4, shape, generator=generator)
    whole = torch.randint(-4, 4, shape, generator=generator)
    return (whole + shift[index]) / (width - 1)


@pytest.mark.parametrize("img_shape, disp_shape", [
    ((2, 3, 5, 7), (2, 3, 5, 7)),   # one disparity per channel
    ((1, 3, 5, 7), (2, 3, 5, 7)),   # per channel, image batch broadcast
    ((2, 3, 5, 7), (1, 3, 5, 7)),   # per channel, disparity batch broadcast
    ((2, 1, 5, 7), (2, 1, 5, 7)),   # one channel: rows folded into the batch
    ((1, 2, 6, 16), (3, 1, 6, 16)),  # power-of-two width, image broadcast
    ((3, 2, 4, 9), (1, 1, 4, 9)),   # disparity broadcast over batch and channels
])
def test_every_shape_matches_the_reference_forward_and_backward(img_shape, disp_shape):
    img = _random(img_shape, seed=20, dtype=torch.float64).requires_grad_()
    disp = _kink_free_disparity(disp_shape, img_shape[-1], seed=21).requires_grad_()
    out = bilinear_sampler(img, disp)
    expected = _reference(img, disp)
    assert out.shape == expected.shape
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
    upstream = _random(out.shape, seed=22, dtype=torch.float64)
    grads = torch.autograd.grad(out, (img, disp), upstream)
    expected_grads = torch.autograd.grad(expected, (img, disp), upstream)
    for grad, expected_grad in zip(grads, expected_grads):
        assert grad.shape == expected_grad.shape
        torch.testing.assert_close(grad, expected_grad, rtol=1e-12, atol=1e-10)
    assert torch.autograd.gradcheck(bilinear_sampler, (img, disp), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("img_shape, disp_shape", [
    ((2, 3, 5, 7), (2, 1, 5, 7)), ((2, 1, 5, 7), (2, 1, 5, 7)), ((2, 3, 5, 7), (2, 3, 5, 7)),
    ((1, 3, 4, 16), (2, 1, 4, 16)),
])
@pytest.mark.parametrize("inplace", ["clamp_", "mul_", "slice"])
def test_the_output_may_be_modified_in_place_as_grid_samples_may(img_shape, disp_shape,
                                                                 inplace):
    def modify(out):
        if inplace == "clamp_":
            out.clamp_(0.2, 0.7)
        elif inplace == "mul_":
            out.mul_(3.0)
        else:
            out[..., 0] = 0.0
        return out

    img = _random(img_shape, seed=25, dtype=torch.float64).requires_grad_()
    disp = _kink_free_disparity(disp_shape, img_shape[-1], seed=26).requires_grad_()
    upstream = _random(torch.broadcast_shapes(img_shape, disp_shape), seed=27,
                       dtype=torch.float64)
    out = modify(bilinear_sampler(img, disp))
    grads = torch.autograd.grad(out, (img, disp), upstream)
    expected = modify(_reference(img, disp))
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
    for grad, expected_grad in zip(grads, torch.autograd.grad(expected, (img, disp), upstream)):
        torch.testing.assert_close(grad, expected_grad, rtol=1e-12, atol=1e-10)


def test_one_disparity_per_channel_matches_grid_sample_channel_by_channel():
    height, width = 6, 12
    img = _random((2, 3, height, width), seed=23, dtype=torch.float64)
    disp = _random((2, 3, height, width), seed=24, dtype=torch.float64, scale=0.5, offset=-0.25)
    out = bilinear_sampler(img, disp)
    y = (2 * torch.arange(height, dtype=torch.float64) / (height - 1) - 1).view(1, -1, 1)
    for c in range(3):
        columns = torch.arange(width, dtype=torch.float64)
        x = 2 * (columns + disp[:, c] * (width - 1)) / (width - 1) - 1
        grid = torch.stack([x, y.expand_as(x)], dim=-1)
        expected = F.grid_sample(img[:, c:c + 1], grid, mode="bilinear", padding_mode="zeros",
                                 align_corners=True)
        torch.testing.assert_close(out[:, c:c + 1], expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("shape", [(2, 3, 7, 13), (1, 1, 5, 11), (2, 3, 256, 512), (1, 2, 3, 1)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_whole_pixel_shifts_on_any_size(shape, dtype):
    """Zero disparity returns img exactly; k / (W - 1) shifts by exactly k pixels wherever
    (k / (W - 1)) (W - 1) rounds to k (always when W - 1 is a power of two)."""
    img = _random(shape, seed=25, dtype=dtype)
    width = shape[-1]
    assert torch.equal(bilinear_sampler(img, torch.zeros_like(img[:, :1])), img)
    assert torch.equal(bilinear_sampler(img, torch.zeros_like(img)), img)
    for k in (1, -2, 3) if width > 1 else ():  # one column: no shift at all
        d = torch.tensor(k / (width - 1), dtype=dtype)
        if float(d * (width - 1)) != k:
            continue
        out = bilinear_sampler(img, d.expand_as(img[:, :1]).contiguous())
        expected = torch.zeros_like(img)
        if k >= 0:
            expected[..., : max(width - k, 0)] = img[..., k:]
        else:
            expected[..., -k:] = img[..., : width + k]
        assert torch.equal(out, expected), k


def test_rows_never_mix():
    """Huge values in the other rows change nothing: the source row is exactly y."""
    img = _random((1, 3, 6, 10), seed=26, dtype=torch.float32)
    disp = _random((1, 1, 6, 10), seed=27, dtype=torch.float32, scale=0.4, offset=-0.2)
    out = bilinear_sampler(img, disp)
    loud = img.clone()
    loud[:, :, 1::2] = 1e30  # every other row
    out_loud = bilinear_sampler(loud, disp)
    assert torch.equal(out_loud[:, :, 0::2], out[:, :, 0::2])


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_is_correct(dtype):
    """Coordinates in float32: zero disparity exact, fractional shifts within the
    precision of the dtype, gradients in the dtype (the old fp16 source column changed
    476 of 3000 pixels at zero disparity)."""
    img = _random((2, 3, 20, 50), seed=28).to(dtype)
    zero = torch.zeros((2, 1, 20, 50), dtype=dtype)
    assert torch.equal(bilinear_sampler(img, zero), img)
    disp = _random((2, 1, 20, 50), seed=29, scale=0.4, offset=-0.2).to(dtype)
    img.requires_grad_()
    disp.requires_grad_()
    out = bilinear_sampler(img, disp)
    assert out.dtype == dtype
    expected = _reference(img.detach(), disp.detach())  # float64 from the same inputs
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(out.double(), expected, rtol=0, atol=4 * eps)
    out.backward(torch.ones_like(out))
    assert img.grad.dtype == dtype and disp.grad.dtype == dtype
    reference_img = img.detach().double().requires_grad_()
    _reference(reference_img, disp.detach()).sum().backward()
    torch.testing.assert_close(img.grad.double(), reference_img.grad, rtol=0, atol=8 * eps)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_non_finite_and_huge_disparities_sample_outside(dtype):
    """NaN, +-inf and huge disparities: output 0, and no NaN into either gradient."""
    big = torch.finfo(dtype).max
    values = [float("nan"), float("inf"), -float("inf"), big, -big, big / 4, -big / 100,
              big / 1e6, 1e9, 0.0]
    width = len(values)
    img = _random((2, 3, 1, width), seed=30, dtype=dtype).requires_grad_()
    for channels in (1, 3):
        disp = torch.tensor(values, dtype=dtype).view(1, 1, 1, width).repeat(2, channels, 1, 1)
        disp.requires_grad_()
        out = bilinear_sampler(img, disp)
        assert torch.equal(out[..., :-1], torch.zeros_like(out[..., :-1]))
        assert torch.equal(out[..., -1], img[..., -1].detach())
        out.backward(torch.ones_like(out))
        assert torch.isfinite(img.grad).all() and torch.isfinite(disp.grad).all()
        assert torch.equal(img.grad[..., :-1], torch.zeros_like(img.grad[..., :-1]))
        assert torch.equal(disp.grad[..., :-1], torch.zeros_like(disp.grad[..., :-1]))
        img.grad = None
    # a NaN disparity among finite ones: only its own pixel goes to 0
    img = _random((1, 2, 3, 8), seed=31, dtype=dtype)
    disp = _random((1, 1, 3, 8), seed=32, dtype=dtype, scale=0.2)
    holed = disp.clone()
    holed[0, 0, 1, 4] = float("nan")
    out, out_holed = bilinear_sampler(img, disp), bilinear_sampler(img, holed)
    assert torch.equal(out_holed[..., 1, 4], torch.zeros_like(out_holed[..., 1, 4]))
    out_holed[..., 1, 4] = out[..., 1, 4]
    assert torch.equal(out_holed, out)


@pytest.mark.parametrize("img_shape, disp_shape, out_shape", [
    ((0, 3, 4, 5), (0, 1, 4, 5), (0, 3, 4, 5)),
    ((0, 3, 4, 5), (1, 1, 4, 5), (0, 3, 4, 5)),
    ((1, 3, 4, 5), (0, 3, 4, 5), (0, 3, 4, 5)),
    ((2, 0, 4, 5), (2, 1, 4, 5), (2, 0, 4, 5)),
    ((2, 3, 0, 5), (2, 1, 0, 5), (2, 3, 0, 5)),
    ((2, 3, 4, 0), (2, 3, 4, 0), (2, 3, 4, 0)),
])
def test_zero_size_inputs_give_zero_size_outputs(img_shape, disp_shape, out_shape):
    img = torch.zeros(img_shape, requires_grad=True)
    disp = torch.zeros(disp_shape, requires_grad=True)
    out = bilinear_sampler(img, disp)
    assert out.shape == out_shape and out.dtype == img.dtype
    out.sum().backward()
    assert img.grad.shape == img.shape and disp.grad.shape == disp.shape


def test_the_sampler_runs_each_grid_sample_kernel_once_per_pass():
    """The profile behind the benchmark's floor: the sampler's forward + backward calls
    grid_sample's two kernels once each, as a bare grid_sample does, and its extra ops are
    the small passes the benchmark names (a second kernel call would double the cost)."""
    from benchmarks.bench_sampler import profile

    table, numbers = profile(fast=True, repeats=2)
    for name in ("sampler", "grid_sample"):
        for kernel in ("aten::grid_sampler_2d", "aten::grid_sampler_2d_backward"):
            assert numbers[name][kernel][1] == 1, (name, kernel, numbers[name].get(kernel))
    assert "aten::grid_sampler_2d_backward" in table and "total" in table
    # ops grid_sample does not run: the grid's planes (addcmul, nan_to_num, the y plane's
    # copy_), the disparity gradient's multiply, views, and the scalar factor's tensor; no
    # pad, copy of an image, gather or scatter (this size needs no padding)
    extra = {op for op in numbers["sampler"] if op.startswith("aten::")}
    extra -= set(numbers["grid_sample"])
    assert extra <= {"aten::addcmul", "aten::nan_to_num", "aten::nan_to_num_", "aten::copy_",
                     "aten::mul", "aten::permute", "aten::reshape", "aten::expand",
                     "aten::view", "aten::select", "aten::as_strided", "aten::to",
                     "aten::_to_copy", "aten::empty_strided", "aten::lift_fresh",
                     "aten::detach_"}, extra


@pytest.mark.parametrize("generate", [generate_image_left, generate_image_right])
def test_a_negative_disparity_is_refused_by_the_view_synthesis(generate):
    # disp >= 0 (the conventions): a negative one would shift the wrong way, silently.
    img = torch.rand(1, 3, 4, 8)
    with pytest.raises(ValueError, match="disp: expected disparities >= 0"):
        generate(img, torch.full((1, 1, 4, 8), -0.1))
    out = generate(img, torch.full((1, 1, 4, 8), float("nan")))  # NaN samples outside: 0
    assert torch.equal(out, torch.zeros_like(out))


def _starter_recipe(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """The starter's recipe (CONVENTIONS, problem 1): x = linspace(0, 1, W) + disp, scaled to
    [-1, 1], ``grid_sample`` with ``align_corners=True`` and zeros outside; disp (B, 1 or C,
    H, W), one grid per channel."""
    batch, channels, height, width = img.shape
    out = []
    for c in range(channels):
        x = torch.linspace(0, 1, width, dtype=img.dtype).repeat(batch, height, 1)
        y = torch.linspace(0, 1, height, dtype=img.dtype).repeat(batch, width, 1).transpose(1, 2)
        grid = torch.stack((x + disp[:, min(c, disp.shape[1] - 1)], y), dim=3)
        out.append(F.grid_sample(img[:, c:c + 1], (grid - 0.5) * 2, align_corners=True))
    return torch.cat(out, dim=1)


@pytest.mark.parametrize("shape", [(2, 3, 7, 13), (1, 1, 5, 2), (2, 3, 64, 257), (1, 3, 40, 512)])
@pytest.mark.parametrize("per_channel", [False, True])
def test_equals_the_starters_recipe(shape, per_channel):
    """float64: to 1e-12 (both exact but for rounding). float32: the recipe rounds its
    coordinate (linspace, the sum, the scaling) to about 2 eps (W - 1) pixels, which an
    image step of height <= 1 turns into that much output; ours rounds less."""
    batch, channels, height, width = shape
    disp_shape = (batch, channels if per_channel else 1, height, width)
    for dtype, tolerance in ((torch.float64, 1e-12),
                             (torch.float32, 4 * torch.finfo(torch.float32).eps * width)):
        img = _random(shape, seed=40, dtype=dtype)
        disp = _random(disp_shape, seed=41, dtype=dtype, scale=1.2, offset=-0.6)
        torch.testing.assert_close(bilinear_sampler(img, disp), _starter_recipe(img, disp),
                                   rtol=0, atol=tolerance)
        half = torch.ones_like(img) * 0.5  # the starter's own test call
        torch.testing.assert_close(bilinear_sampler(img, half), _starter_recipe(img, half),
                                   rtol=0, atol=tolerance)
