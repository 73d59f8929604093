"""The Monodepth losses against scikit-image, scipy and numpy references.

SSIM: ``skimage.metrics.structural_similarity`` (3 x 3 uniform window, population
covariance, data range 1, so the same c1, c2) on interior pixels, and a scipy
``uniform_filter(mode="mirror")`` version of the same formula on every pixel (mirror is
torch's "reflect" padding). Gradients: numpy ``np.diff``. Loss directions: the real pair.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import torch
from scipy.ndimage import uniform_filter
from skimage.metrics import structural_similarity

from p1.losses import (
    appearance_loss,
    lr_consistency_loss,
    monodepth_loss,
    reduce_map,
    smoothness_loss,
    ssim_map,
)
from p1.stereo_pair import build_pair

C1, C2 = 0.01**2, 0.03**2


def _random(shape, seed=0, dtype=torch.float64):
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _pair(seed=0, noise=0.1, shape=(2, 3, 12, 17)):
    x = _random(shape, seed)
    y = (x + noise * (_random(shape, seed + 1) - 0.5)).clamp(0, 1)
    return x, y


def _scipy_ssim(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """SSIM of two 2-D images with 3 x 3 box statistics, mirror (reflect) padding."""
    def mean(a):
        return uniform_filter(a, size=3, mode="mirror")
    mu_x, mu_y = mean(x), mean(y)
    var_x, var_y = mean(x * x) - mu_x**2, mean(y * y) - mu_y**2
    cov = mean(x * y) - mu_x * mu_y
    return ((2 * mu_x * mu_y + C1) * (2 * cov + C2)
            / ((mu_x**2 + mu_y**2 + C1) * (var_x + var_y + C2)))


def test_ssim_matches_scikit_image_inside_and_scipy_everywhere():
    x, y = _pair(noise=0.4)
    ssim = ssim_map(x, y).numpy()
    assert ssim.shape == x.shape
    for b in range(2):
        for c in range(3):
            _, full = structural_similarity(x[b, c].numpy(), y[b, c].numpy(), win_size=3,
                                            data_range=1.0, gaussian_weights=False,
                                            use_sample_covariance=False, full=True)
            np.testing.assert_allclose(ssim[b, c, 1:-1, 1:-1], full[1:-1, 1:-1], atol=1e-10)
            np.testing.assert_allclose(ssim[b, c], _scipy_ssim(x[b, c].numpy(),
                                                               y[b, c].numpy()), atol=1e-10)


def test_ssim_range_and_identity():
    x, y = _pair(noise=2.0)
    ssim = ssim_map(x, y)
    assert ssim.min() >= -1 and ssim.max() <= 1 and ssim.min() < 0.5
    torch.testing.assert_close(ssim_map(x, x), torch.ones_like(x))
    torch.testing.assert_close(ssim_map(x, 1 - x).mean(), ssim_map(1 - x, x).mean())


def test_appearance_loss_formula_against_scikit_image():
    x, y = _pair(seed=3, noise=0.3)
    loss = appearance_loss(x, y, alpha=0.85)
    assert loss.shape == (2, 1, 12, 17)
    for b in range(2):
        expected = np.zeros((12, 17))
        for c in range(3):
            _, full = structural_similarity(x[b, c].numpy(), y[b, c].numpy(), win_size=3,
                                            data_range=1.0, gaussian_weights=False,
                                            use_sample_covariance=False, full=True)
            expected += 0.85 * (1 - full) / 2 + 0.15 * np.abs(x[b, c].numpy() - y[b, c].numpy())
        np.testing.assert_allclose(loss[b, 0, 1:-1, 1:-1].numpy(), expected[1:-1, 1:-1] / 3,
                                   atol=1e-10)
    # alpha = 0 is the plain L1, channel-averaged.
    torch.testing.assert_close(appearance_loss(x, y, alpha=0.0),
                               (x - y).abs().mean(1, keepdim=True))


def test_every_loss_is_zero_for_a_perfect_reconstruction_and_grows_with_the_error():
    x = _random((2, 3, 10, 14), seed=5)
    disp = 0.05 * _random((2, 1, 10, 14), seed=6)
    assert reduce_map(appearance_loss(x, x)) == pytest.approx(0.0, abs=1e-12)
    assert reduce_map(lr_consistency_loss(disp, disp)) == 0.0
    assert reduce_map(smoothness_loss(torch.full_like(disp, 0.03), x)) == 0.0
    appearance, lr, smooth = [], [], []
    for noise in (0.01, 0.05, 0.2):
        bump = noise * (_random(x.shape, seed=7) - 0.5)
        appearance.append(reduce_map(appearance_loss((x + bump).clamp(0, 1), x)).item())
        lr.append(reduce_map(lr_consistency_loss(disp + noise * bump[:, :1], disp)).item())
        smooth.append(reduce_map(smoothness_loss(0.03 + noise * bump[:, :1], x)).item())
    for values in (appearance, lr, smooth):
        assert 0 < values[0] < values[1] < values[2]


def test_lr_consistency_is_the_absolute_difference():
    a, b = _random((2, 1, 5, 6), seed=8), _random((2, 1, 5, 6), seed=9)
    np.testing.assert_array_equal(lr_consistency_loss(a, b).numpy(), np.abs(a.numpy() - b.numpy()))


def test_smoothness_against_numpy_differences():
    disp, image = _random((2, 1, 6, 9), seed=10), _random((2, 3, 6, 9), seed=11)
    d, im = disp.numpy(), image.numpy()
    dx = np.zeros_like(d)
    dy = np.zeros_like(d)
    dx[..., :, :-1] = np.abs(np.diff(d, axis=3))
    dy[..., :-1, :] = np.abs(np.diff(d, axis=2))
    wx = np.ones_like(d)
    wy = np.ones_like(d)
    wx[..., :, :-1] = np.exp(-np.abs(np.diff(im, axis=3)).mean(axis=1, keepdims=True))
    wy[..., :-1, :] = np.exp(-np.abs(np.diff(im, axis=2)).mean(axis=1, keepdims=True))
    np.testing.assert_allclose(smoothness_loss(disp, image).numpy(), dx * wx + dy * wy,
                               atol=1e-12)


def test_smoothness_is_edge_aware():
    disp = torch.zeros(1, 1, 4, 8, dtype=torch.float64)
    disp[..., 4:] = 0.1  # a disparity step between columns 3 and 4
    flat = torch.full((1, 3, 4, 8), 0.5, dtype=torch.float64)
    edge = flat.clone()
    edge[..., 4:] = 1.0  # an image edge at the same place
    on_flat = reduce_map(smoothness_loss(disp, flat)).item()
    on_edge = reduce_map(smoothness_loss(disp, edge)).item()
    assert on_edge == pytest.approx(on_flat * np.exp(-0.5))


def test_reduce_map_is_the_mean():
    loss = _random((2, 1, 3, 4), seed=12)
    assert reduce_map(loss).item() == pytest.approx(loss.numpy().mean())


@lru_cache(maxsize=1)
def _real_pair():
    arrays = build_pair()
    disparities = torch.from_numpy(arrays["disparities"])
    disparities = torch.where(torch.isfinite(disparities), disparities, 0.0)
    return (torch.from_numpy(arrays["left_image"]), torch.from_numpy(arrays["right_image"]),
            disparities[:, :1], disparities[:, 1:])


def test_monodepth_loss_composition_and_directions_on_the_real_pair():
    img_l, img_r, disp_l, disp_r = _real_pair()
    true = monodepth_loss(img_l, img_r, disp_l, disp_r)
    assert set(true) == {"appearance", "lr_consistency", "smoothness", "total"}
    expected_total = true["appearance"] + true["lr_consistency"] + 0.1 * true["smoothness"]
    torch.testing.assert_close(true["total"], expected_total)
    weighted = monodepth_loss(img_l, img_r, disp_l, disp_r, appearance_weight=2.0,
                              lr_weight=0.5, smoothness_weight=0.0)
    torch.testing.assert_close(weighted["total"],
                               2 * true["appearance"] + 0.5 * true["lr_consistency"])
    # The ground-truth disparities explain the pair far better than none, or than the same
    # disparities with the two views exchanged (each view then rebuilt by shifting the
    # other the wrong way). Measured appearance (sum of both views): 0.18 (truth),
    # 0.55 (zero disparity), 0.61 (views exchanged); the bound asserted is 0.6 x.
    zero = monodepth_loss(img_l, img_r, torch.zeros_like(disp_l), torch.zeros_like(disp_r))
    swapped = monodepth_loss(img_r, img_l, disp_l, disp_r)
    assert true["appearance"] < 0.6 * zero["appearance"]
    assert true["appearance"] < 0.6 * swapped["appearance"]


def test_monodepth_loss_is_zero_for_a_perfect_pair_and_differentiable():
    img = _random((1, 3, 8, 10), seed=13)
    zero = torch.zeros(1, 1, 8, 10, dtype=torch.float64, requires_grad=True)
    losses = monodepth_loss(img, img, zero, zero)
    assert losses["total"].item() == pytest.approx(0.0, abs=1e-12)
    disp_l = (0.05 * _random((1, 1, 8, 10), seed=14)).requires_grad_()
    disp_r = (0.05 * _random((1, 1, 8, 10), seed=15)).requires_grad_()
    monodepth_loss(img, _random((1, 3, 8, 10), seed=16), disp_l, disp_r)["total"].backward()
    assert disp_l.grad.abs().sum() > 0 and disp_r.grad.abs().sum() > 0


def test_bad_shapes_raise_value_errors():
    x = torch.zeros(2, 3, 6, 7)
    with pytest.raises(ValueError, match=r"expected shape \(2, 3, 6, 7\), got \(2, 3, 6, 8\)"):
        ssim_map(x, torch.zeros(2, 3, 6, 8))
    with pytest.raises(ValueError, match="got"):
        appearance_loss(x, torch.zeros(3, 6, 7))
    with pytest.raises(ValueError, match=r"expected shape \(N, 1, N, N\), got \(2, 3, 6, 7\)"):
        smoothness_loss(x, x)
    with pytest.raises(ValueError, match=r"expected shape \(2, 1, 6, 7\), got \(2, 1, 6, 8\)"):
        monodepth_loss(x, x, torch.zeros(2, 1, 6, 7), torch.zeros(2, 1, 6, 8))
    with pytest.raises(ValueError, match="odd"):
        ssim_map(x, x, window=4)
