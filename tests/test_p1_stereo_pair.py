"""The real stereo pair (p1/data.npz): format, forward-warped right disparity, reruns, and
the view synthesis on it. References: a brute-force loop, numpy's own .npz reader."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch

from p1.pipeline import pair_tensors, synthesis_metrics, view_synthesis
from p1.stereo_pair import build_pair, forward_warp_disparity, load_pair, write_data


@lru_cache(maxsize=1)
def _arrays():
    return build_pair()


def _brute_force_right_disparity(disp_left: np.ndarray) -> np.ndarray:
    """Right pixel u: the largest d_L(x) over left pixels x with x - d_L(x) within 1 px of u
    (landing on u or between u and a neighbour)."""
    height, width = disp_left.shape
    out = np.full((height, width), np.nan)
    for y in range(height):
        for u in range(width):
            best = -np.inf
            for x in range(width):
                d = disp_left[y, x]
                if np.isfinite(d) and abs(x - d - u) < 1.0:
                    best = max(best, d)
            if np.isfinite(best):
                out[y, u] = best
    return out


def test_forward_warp_matches_brute_force():
    rng = np.random.default_rng(0)
    disp = rng.uniform(0.0, 6.0, (5, 24))
    disp[:, 10:14] += 5.0  # a nearer object that hides background in the right view
    disp[rng.random((5, 24)) < 0.15] = np.nan
    np.testing.assert_allclose(forward_warp_disparity(disp), _brute_force_right_disparity(disp),
                               atol=1e-6)


def test_forward_warp_of_a_fronto_parallel_plane():
    disp = np.full((3, 20), 4.0)
    right = forward_warp_disparity(disp)
    np.testing.assert_array_equal(right[:, :16], 4.0)
    assert np.isnan(right[:, 16:]).all()  # seen by the right camera only


def test_format_of_the_pair():
    arrays = _arrays()
    assert set(arrays) == {"left_image", "right_image", "disparities"}
    assert arrays["left_image"].shape == arrays["right_image"].shape == (1, 3, 500, 741)
    assert arrays["disparities"].shape == (1, 2, 500, 741)
    assert all(a.dtype == np.float32 for a in arrays.values())
    for name in ("left_image", "right_image"):
        assert 0.0 <= arrays[name].min() and arrays[name].max() <= 1.0
    disparities = arrays["disparities"]
    known = np.isfinite(disparities)
    assert 0.8 < known[:, 0].mean() < 1.0 and 0.8 < known[:, 1].mean() < 1.0
    assert (disparities[known] > 0).all() and (disparities[known] < 0.1).all()  # fractions of W


def test_write_data_is_atomic_kept_and_byte_identical(tmp_path):
    path = tmp_path / "data.npz"
    write_data(path=path)
    first = path.read_bytes()
    write_data(path=path)  # kept
    assert path.read_bytes() == first
    write_data(force=True, path=path)
    assert path.read_bytes() == first  # rebuilt byte for byte
    assert not list(tmp_path.glob("*.tmp"))
    loaded = load_pair(path)
    for name, array in _arrays().items():
        np.testing.assert_array_equal(loaded[name], array)
    with np.load(path) as archive:
        assert sorted(archive.files) == ["disparities", "left_image", "right_image"]


def test_rebuilt_views_are_much_closer_than_the_unwarped_ones():
    pair = pair_tensors(_arrays())
    with torch.no_grad():
        metrics = synthesis_metrics(pair, view_synthesis(pair))
    # Measured: left 0.045 rebuilt vs 0.152 unwarped, right 0.019 vs 0.151 (images in [0, 1]).
    assert metrics["l1_rebuilt_left"] < 0.4 * metrics["l1_unwarped_left"]
    assert metrics["l1_rebuilt_right"] < 0.4 * metrics["l1_unwarped_right"]
    assert metrics["l1_rebuilt_left_in_view"] < metrics["l1_rebuilt_left"]
    # Independent of the pipeline: shifting the right view the wrong way is worse than not
    # shifting at all.
    img_l, img_r, disp_l = pair["img_l"], pair["img_r"], pair["disp_l"]
    known = pair["known_l"]
    columns = torch.arange(741.0)
    source = (columns - disp_l[0, 0] * 741).numpy()
    wrong = (columns + disp_l[0, 0] * 741).numpy()
    errors = []
    for positions in (source, wrong):
        rebuilt = np.stack([np.stack([np.interp(positions[y], columns.numpy(),
                                                img_r[0, c, y].numpy(), left=0.0, right=0.0)
                                      for y in range(500)]) for c in range(3)])
        error = np.abs(rebuilt - img_l[0].numpy()).mean(axis=0)
        errors.append(error[known[0, 0].numpy()].mean())
    assert abs(errors[0] - metrics["l1_rebuilt_left"]) < 1e-3
    assert errors[1] > metrics["l1_unwarped_left"]
