"""The real stereo pair (p1/data.npz): format, forward-warped right disparity, reruns, and
the view synthesis on it. References: a brute-force loop, numpy's own .npz reader."""

from __future__ import annotations

from functools import lru_cache

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from p1.problems import generate_image_left, generate_image_right  # noqa: E402
from p1.stereo_pair import (  # noqa: E402
    build_pair,
    fill_holes,
    forward_warp_disparity,
    load_motorcycle,
    read_pair,
    save_npz,
    write_data,
)
from stages.p1_warping import pair_tensors, synthesis_metrics, view_synthesis  # noqa: E402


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
    assert set(arrays) == {"left_image", "right_image", "disparities", "disparities_known"}
    assert arrays["left_image"].shape == arrays["right_image"].shape == (1, 3, 500, 741)
    assert arrays["disparities"].shape == arrays["disparities_known"].shape == (1, 2, 500, 741)
    assert arrays["disparities_known"].dtype == bool
    assert all(arrays[k].dtype == np.float32 for k in ("left_image", "right_image", "disparities"))
    for name in ("left_image", "right_image"):
        assert 0.0 <= arrays[name].min() and arrays[name].max() <= 1.0
    disparities, known = arrays["disparities"], arrays["disparities_known"]
    assert np.isfinite(disparities).all()  # dense: the holes filled
    assert 0.8 < known[:, 0].mean() < 1.0 and 0.8 < known[:, 1].mean() < 1.0
    assert (disparities > 0).all() and (disparities < 0.1).all()  # pixels / (W - 1)
    # The known pixels are scikit-image's ground truth, unchanged, and only those.
    _, _, truth = load_motorcycle()
    np.testing.assert_array_equal(known[0, 0], np.isfinite(truth))
    np.testing.assert_array_equal(disparities[0, 0][known[0, 0]],
                                  truth[np.isfinite(truth)] / np.float32(740))


def _brute_force_fill(disparity: np.ndarray) -> np.ndarray:
    """Each hole: min of the nearest known values left and right in its row (or the one
    there is); a row with none known: the map's smallest known value."""
    out = disparity.copy()
    floor = np.nanmin(disparity)
    for y, row in enumerate(disparity):
        for x in np.flatnonzero(np.isnan(row)):
            left = [v for v in row[:x][::-1] if np.isfinite(v)][:1]
            right = [v for v in row[x + 1:] if np.isfinite(v)][:1]
            out[y, x] = min(left + right) if left + right else floor
    return out


def test_holes_are_filled_from_the_row_favouring_the_background():
    rng = np.random.default_rng(3)
    disparity = rng.uniform(1.0, 9.0, (6, 30))
    disparity[rng.random((6, 30)) < 0.3] = np.nan
    disparity[2] = np.nan  # a row with nothing known
    disparity[4, :5] = np.nan  # a hole at the border
    filled = fill_holes(disparity)
    np.testing.assert_array_equal(filled, _brute_force_fill(disparity))
    both = fill_holes(np.stack([disparity, disparity[::-1]]))  # maps of a batch, separately
    np.testing.assert_array_equal(both[1], _brute_force_fill(disparity[::-1]))
    with pytest.raises(ValueError, match=r"disparity: expected at least one known"):
        fill_holes(np.stack([disparity, np.full_like(disparity, np.nan)]))


def test_the_starters_imsave_calls_write_opaque_images(tmp_path):
    """The starter's main saves disparities[0, 0], [0, 1] and the two warped disparities
    with plt.imsave(cmap='plasma'); a NaN anywhere made such an image wholly transparent."""
    arrays = _arrays()
    disparities = torch.from_numpy(arrays["disparities"])
    disp_l, disp_r = disparities[:, :1], disparities[:, 1:]
    maps = {"disp_left": disparities[0, 0], "disp_right": disparities[0, 1],
            "warped_left": generate_image_left(disp_r, disp_l)[0, 0],
            "warped_right": generate_image_right(disp_l, disp_r)[0, 0]}
    for name, values in maps.items():
        plt.imsave(tmp_path / f"{name}.png", values.numpy(), cmap="plasma")
        image = plt.imread(tmp_path / f"{name}.png")
        assert image.shape == (500, 741, 4)
        assert (image[..., 3] == 1.0).all(), f"{name}: transparent pixels"
        assert len(np.unique(image[..., :3].reshape(-1, 3), axis=0)) > 50, f"{name}: flat"


def test_an_older_file_with_nan_disparities_is_read_in_the_current_format(tmp_path):
    arrays = _arrays()
    older = {k: arrays[k] for k in ("left_image", "right_image")}
    older["disparities"] = np.where(arrays["disparities_known"], arrays["disparities"], np.nan)
    path = save_npz(tmp_path / "data.npz", older)
    read = read_pair(path)
    for name, array in arrays.items():
        np.testing.assert_array_equal(read[name], array)


def test_write_data_is_atomic_kept_and_byte_identical(tmp_path):
    path = tmp_path / "data.npz"
    write_data(path=path)
    first = path.read_bytes()
    write_data(path=path)  # kept
    assert path.read_bytes() == first
    write_data(force=True, path=path)
    assert path.read_bytes() == first  # rebuilt byte for byte
    assert not list(tmp_path.glob("*.tmp"))
    loaded = read_pair(path)
    for name, array in _arrays().items():
        np.testing.assert_array_equal(loaded[name], array)
    with np.load(path) as archive:
        assert sorted(archive.files) == ["disparities", "disparities_known", "left_image",
                                         "right_image"]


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


def test_a_current_file_with_nan_or_a_bad_mask_is_refused(tmp_path):
    from pset4.errors import BadInputError

    rng = np.random.default_rng(2)
    good = {"left_image": rng.uniform(0, 1, (1, 3, 4, 6)).astype(np.float32),
            "right_image": rng.uniform(0, 1, (1, 3, 4, 6)).astype(np.float32),
            "disparities": rng.uniform(0, 0.2, (1, 2, 4, 6)).astype(np.float32),
            "disparities_known": rng.random((1, 2, 4, 6)) < 0.8}
    nan = good["disparities"].copy()
    nan[0, 1, 2, 3] = np.nan
    bad = {"nan": ({"disparities": nan}, r"disparities: expected finite values >= 0, got nan "
                                         r"at index \(0, 1, 2, 3\)"),
           "mask dtype": ({"disparities_known": np.ones((1, 2, 4, 6), np.float32)},
                          r"disparities_known: expected bool .* got float32"),
           "mask shape": ({"disparities_known": np.ones((1, 1, 4, 6), bool)},
                          r"disparities_known: expected bool of the shape of disparities "
                          r"\(1, 2, 4, 6\), got bool \(1, 1, 4, 6\)")}
    read = read_pair(save_npz(tmp_path / "good.npz", good))
    for name, array in good.items():
        np.testing.assert_array_equal(read[name], array)
    for name, (change, message) in bad.items():
        path = save_npz(tmp_path / f"{name.replace(' ', '_')}.npz", good | change)
        with pytest.raises(BadInputError, match=message):
            read_pair(path)
