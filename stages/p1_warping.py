"""The stage of problem 1a-1d: the real stereo pair, figures 1a, 1c, 1d and their numbers.

``generate_data`` writes ``p1/data.npz`` (:mod:`p1.stereo_pair`); ``make_figures`` draws

- ``1a_flip.png``: the pair and its :class:`~p1.problems.StereoRandomFlip` flip (mirrored
  AND swapped views, with the disparities that follow them);
- ``1c_shift.png``: the left image through ``bilinear_sampler`` with disp = +0.5 and -0.5;
- ``1d_rebuilt_views.png``: the left view rebuilt from the right with the left disparity,
  the right view from the left with the right one, each beside the true view with the
  error maps of the rebuilt and of the unwarped view;
- ``1d_rebuilt_disparities.png``: disp'_l = generate_image_left(disp_r, disp_l) and
  disp'_r = generate_image_right(disp_l, disp_r) beside disp_l, disp_r and their difference;

and returns the photometric L1 of the rebuilt views against the true ones on the pixels
with known disparity, beside the L1 of no warping at all on the same pixels.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from p1.problems import (
    StereoRandomFlip,
    bilinear_sampler,
    generate_image_left,
    generate_image_right,
)
from p1.stereo_pair import DATA_PATH, read_pair, write_data
from p1.units import pixels_per_unit
from pset4 import paths
from pset4.atomic import save_figure
from stages import Stage

#: Colour map of disparities and of error maps.
DISPARITY_CMAP = "magma"
ERROR_CMAP = "viridis"
#: Upper end of the error colour scale (mean absolute RGB difference, image in [0, 1]).
ERROR_MAX = 0.3


def generate_data(force: bool, fast: bool) -> None:
    """Write ``p1/data.npz`` from scikit-image's Motorcycle pair (kept unless ``force``).

    ``fast`` changes nothing: the pair is small and takes under a second to build.
    """
    write_data(force=force)


def pair_tensors(arrays: dict) -> dict[str, torch.Tensor]:
    """The pair (the arrays of ``p1/data.npz``) as tensors: images (1, 3, H, W) float32;
    disparities (1, 1, H, W) float32, dense (holes filled), as fractions of W; and the
    boolean masks ``known_l``, ``known_r`` (1, 1, H, W) of measured disparities."""
    disparities = torch.from_numpy(np.asarray(arrays["disparities"], dtype=np.float32))
    known = torch.from_numpy(np.asarray(arrays["disparities_known"], dtype=bool))
    return {
        "img_l": torch.from_numpy(np.asarray(arrays["left_image"], dtype=np.float32)),
        "img_r": torch.from_numpy(np.asarray(arrays["right_image"], dtype=np.float32)),
        "disp_l": disparities[:, :1], "disp_r": disparities[:, 1:],
        "known_l": known[:, :1], "known_r": known[:, 1:],
    }


def masked_l1(estimate: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean over the pixels of ``mask`` (B, 1, H, W) of the channel-mean |estimate - target|."""
    error = (estimate - target).abs().mean(dim=1, keepdim=True)
    return float(error[mask].mean())


def view_synthesis(pair: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The handout's four syntheses: img'_l, img'_r, disp'_l, disp'_r (each (1, C, H, W)).

    Also ``lr_known_l`` / ``lr_known_r``: pixels whose own disparity is known and whose
    sampled disparity comes from known values (the masks warped the same way, exactly 1),
    and ``in_view_l``: left pixels whose source column x - d W lies inside the right image.
    """
    disp_l, disp_r = pair["disp_l"], pair["disp_r"]
    known_l, known_r = pair["known_l"].float(), pair["known_r"].float()
    return {
        "img_l": generate_image_left(pair["img_r"], disp_l),
        "img_r": generate_image_right(pair["img_l"], disp_r),
        "disp_l": generate_image_left(disp_r, disp_l),
        "disp_r": generate_image_right(disp_l, disp_r),
        "lr_known_l": pair["known_l"] & (generate_image_left(known_r, disp_l) >= 1.0),
        "lr_known_r": pair["known_r"] & (generate_image_right(known_l, disp_r) >= 1.0),
        "in_view_l": generate_image_left(torch.ones_like(disp_l), disp_l) >= 1.0,
    }


def synthesis_metrics(pair: dict[str, torch.Tensor], rebuilt: dict[str, torch.Tensor]) -> dict:
    """Photometric L1 (images in [0, 1], channel mean) of the rebuilt and the unwarped views
    on the pixels with known disparity (``l1_rebuilt_left_in_view``: also leaving out the
    left border strip whose source lies outside the right image, where zeros enter), and
    the left-right disparity disagreement |disp' - disp| in pixels where both are known."""
    width = pair["img_l"].shape[-1]
    pixels = pixels_per_unit(width)
    known_l, known_r = pair["known_l"], pair["known_r"]
    lr_l, lr_r = rebuilt["lr_known_l"], rebuilt["lr_known_r"]
    return {
        "image_width_px": width,
        "image_height_px": pair["img_l"].shape[-2],
        "known_fraction_left": float(known_l.float().mean()),
        "known_fraction_right": float(known_r.float().mean()),
        "l1_rebuilt_left": masked_l1(rebuilt["img_l"], pair["img_l"], known_l),
        "l1_unwarped_left": masked_l1(pair["img_r"], pair["img_l"], known_l),
        "l1_rebuilt_left_in_view": masked_l1(rebuilt["img_l"], pair["img_l"],
                                             known_l & rebuilt["in_view_l"]),
        "l1_rebuilt_right": masked_l1(rebuilt["img_r"], pair["img_r"], known_r),
        "l1_unwarped_right": masked_l1(pair["img_l"], pair["img_r"], known_r),
        "lr_disparity_l1_left_px": pixels * masked_l1(rebuilt["disp_l"], pair["disp_l"], lr_l),
        "lr_disparity_l1_right_px": pixels * masked_l1(rebuilt["disp_r"], pair["disp_r"], lr_r),
    }


def _rgb(image: torch.Tensor) -> np.ndarray:
    """(1, 3, H, W) tensor -> (H, W, 3) array clipped to [0, 1] for ``imshow``."""
    return np.clip(image[0].permute(1, 2, 0).detach().cpu().numpy(), 0.0, 1.0)


def _show_image(ax, image: torch.Tensor, title: str):
    """Show an RGB image with its pixel axes (u the column, v the row); return the artist."""
    artist = ax.imshow(_rgb(image), interpolation="nearest")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("u (px, column)", fontsize=8)
    ax.set_ylabel("v (px, row)", fontsize=8)
    ax.tick_params(labelsize=7)
    return artist


def _show_map(fig, ax, values: torch.Tensor, mask: torch.Tensor | None, title: str, cmap: str,
              vmin: float, vmax: float, label: str):
    """Show a (1, 1, H, W) map, grey where ``mask`` is False, with a labelled colour bar."""
    data = values[0, 0].detach().cpu().numpy().astype(float)
    if mask is not None:
        data = np.ma.masked_where(~mask[0, 0].cpu().numpy(), data)
    colours = plt.get_cmap(cmap).copy()
    colours.set_bad("0.75")
    artist = ax.imshow(data, cmap=colours, vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("u (px, column)", fontsize=8)
    ax.set_ylabel("v (px, row)", fontsize=8)
    ax.tick_params(labelsize=7)
    bar = fig.colorbar(artist, ax=ax, fraction=0.035, pad=0.02)
    bar.set_label(label, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    return artist


def figure_flip(pair: dict[str, torch.Tensor]):
    """Figure 1a: the pair (top) and its stereo flip (bottom), with the left disparities."""
    flip = StereoRandomFlip(probability=1.0)
    datum = {"left_image": pair["img_l"][0], "right_image": pair["img_r"][0],
             "left_disparity": pair["disp_l"][0], "right_disparity": pair["disp_r"][0]}
    flipped = flip(datum)
    rebuilt_right = generate_image_right(flipped["left_image"][None],
                                         flipped["right_disparity"][None])
    known = torch.flip(pair["known_l"], dims=(-1,))  # where the new right disparity is known
    error = masked_l1(rebuilt_right, flipped["right_image"][None], known)
    width = pair["img_l"].shape[-1]
    pixels = pixels_per_unit(width)  # disparities are pixels / (W - 1)
    vmax = float(pair["disp_l"].max()) * pixels
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.2), constrained_layout=True)
    rows = [(datum, "original", pair["known_l"]),
            (flipped, "flipped", torch.flip(pair["known_r"], dims=(-1,)))]
    for row, (sample, name, known_left) in zip(axes, rows):
        _show_image(row[0], sample["left_image"][None], f"{name}: left image")
        _show_image(row[1], sample["right_image"][None], f"{name}: right image")
        _show_map(fig, row[2], sample["left_disparity"][None] * pixels, known_left,
                  f"{name}: left disparity (grey: unknown)", DISPARITY_CMAP, 0.0, vmax,
                  "disparity (px)")
    fig.suptitle("1a  StereoRandomFlip: both views mirrored AND swapped (new left = mirrored "
                 "old right), so disparities stay >= 0;\nthe new right view rebuilt from the "
                 f"new left one with the mirrored disparity has L1 {error:.3f} on known pixels",
                 fontsize=11)
    return fig


def figure_shift(pair: dict[str, torch.Tensor]):
    """Figure 1c: ``bilinear_sampler`` with a constant disparity of 0, +0.5 and -0.5 (the
    starter's 0-1 coordinates: x (W - 1) pixels)."""
    image = pair["img_l"]
    pixels = pixels_per_unit(image.shape[-1])
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.9), constrained_layout=True)
    for ax, value in zip(axes, (0.0, 0.5, -0.5)):
        shifted = bilinear_sampler(image, torch.full_like(image[:, :1], value))
        if value == 0:
            title = "disp = 0: the input"
        else:
            title = (f"disp = {value:+.1f}: out[x] = img[x {'+' if value > 0 else '-'} "
                     f"{abs(value) * pixels:g} px]\n(image moves "
                     f"{'left' if value > 0 else 'right'}, zeros enter)")
        _show_image(ax, shifted, title)
    fig.suptitle(f"1c  bilinear_sampler(img, disp): a constant disparity of half the 0-1 range "
                 f"((W - 1) / 2 = {pixels / 2:g} px, W = {image.shape[-1]})", fontsize=11)
    return fig


def figure_rebuilt_views(pair, rebuilt, metrics):
    """Figure 1d (views): true, rebuilt, |rebuilt - true| and |unwarped - true| per view."""
    fig, axes = plt.subplots(2, 4, figsize=(19, 6.8), constrained_layout=True)
    rows = [("left", pair["img_l"], rebuilt["img_l"], pair["img_r"], pair["known_l"],
             "generate_image_left(img_r, disp_l)", "img_r"),
            ("right", pair["img_r"], rebuilt["img_r"], pair["img_l"], pair["known_r"],
             "generate_image_right(img_l, disp_r)", "img_l")]
    for row, (side, true, estimate, other, known, call, other_name) in zip(axes, rows):
        _show_image(row[0], true, f"true {side} view img_{side[0]}")
        _show_image(row[1], estimate, f"rebuilt {side} view {call}")
        for ax, image, name, key in ((row[2], estimate, "rebuilt", "rebuilt"),
                                     (row[3], other, f"unwarped ({other_name})", "unwarped")):
            error = (image - true).abs().mean(dim=1, keepdim=True)
            _show_map(fig, ax, error, known,
                      f"|{name} - true|, L1 {metrics[f'l1_{key}_{side}']:.3f} on known px",
                      ERROR_CMAP, 0.0, ERROR_MAX, "mean |RGB error|")
    fig.suptitle("1d  View synthesis on the Middlebury Motorcycle pair with its ground-truth "
                 "disparities (grey: disparity unknown; errors clipped at "
                 f"{ERROR_MAX})", fontsize=11)
    return fig


def figure_rebuilt_disparities(pair, rebuilt, metrics):
    """Figure 1d (disparities): disp_l, disp'_l, their difference; the same for the right."""
    width = pair["img_l"].shape[-1]
    pixels = pixels_per_unit(width)  # disparities are pixels / (W - 1)
    vmax = float(pair["disp_l"].max()) * pixels
    fig, axes = plt.subplots(2, 3, figsize=(16.5, 7.4), constrained_layout=True)
    rows = [("left", "l", "generate_image_left(disp_r, disp_l)"),
            ("right", "r", "generate_image_right(disp_l, disp_r)")]
    for row, (side, s, call) in zip(axes, rows):
        known, both = pair[f"known_{s}"], rebuilt[f"lr_known_{s}"]
        _show_map(fig, row[0], pair[f"disp_{s}"] * pixels, known, f"disp_{s} (ground truth)",
                  DISPARITY_CMAP, 0.0, vmax, "disparity (px)")
        _show_map(fig, row[1], rebuilt[f"disp_{s}"] * pixels, both, f"disp'_{s} = {call}",
                  DISPARITY_CMAP, 0.0, vmax, "disparity (px)")
        difference = (rebuilt[f"disp_{s}"] - pair[f"disp_{s}"]).abs() * pixels
        _show_map(fig, row[2], difference, both,
                  f"|disp'_{s} - disp_{s}|, mean "
                  f"{metrics[f'lr_disparity_l1_{side}_px']:.2f} px", ERROR_CMAP, 0.0, 3.0,
                  "|difference| (px, clipped at 3)")
    fig.suptitle("1d  Disparities warped like the views (the left-right consistency check); "
                 f"image width W = {width} px, grey: unknown", fontsize=11)
    return fig


def missing_inputs(fast: bool = False) -> list[tuple[Path, str]]:
    """(path, command that makes it) of each input of ``make_figures`` that is missing."""
    return [] if DATA_PATH.exists() else [(DATA_PATH, "pset4 data")]








def validate_inputs(fast: bool = False) -> None:
    """Read and check every input of ``make_figures`` (``p1/data.npz``); raise the
    ``pset4.errors`` kind that fits, naming the file and the command that fixes it."""
    read_pair(DATA_PATH)


def make_figures(fast: bool) -> dict:
    """Draw figures 1a, 1c, 1d on the real pair; return the synthesis metrics (stage "p1").

    ``fast`` changes nothing: everything runs on one 741 x 500 pair in a few seconds.
    """
    pair = pair_tensors(read_pair())  # checked by validate_inputs first
    with torch.no_grad():
        rebuilt = view_synthesis(pair)
        metrics = synthesis_metrics(pair, rebuilt)
        print("  figure 1a (flip), 1c (shift), 1d (rebuilt views and disparities)", flush=True)
        # Photographs 15-19 inches wide: 100 dpi is still above the report's resolution.
        save_figure(figure_flip(pair), "1a_flip", dpi=100)
        save_figure(figure_shift(pair), "1c_shift", dpi=100)
        save_figure(figure_rebuilt_views(pair, rebuilt, metrics), "1d_rebuilt_views", dpi=100)
        save_figure(figure_rebuilt_disparities(pair, rebuilt, metrics), "1d_rebuilt_disparities",
                    dpi=100)
    return metrics


def writes(command: str, force: bool, fast: bool) -> list[Path]:
    """The folders that ``command`` writes in: p1/ when ``pset4 data`` writes the pair (it
    is missing, or ``force``; a read-only installation with the pair in place is fine),
    the figures."""
    if command == "data":
        return [DATA_PATH.parent] if force or not DATA_PATH.exists() else []
    return [paths.figure_dir()] if command == "figures" else []


STAGE = Stage(
    name="p1",
    generate_data=generate_data,
    make_figures=make_figures,
    missing_inputs=missing_inputs,
    validate_inputs=validate_inputs,
    writes=writes,
    headlines={"1d  L1 of the rebuilt / the unwarped left view":
               lambda m: f"{m['l1_rebuilt_left']:.3f} / {m['l1_unwarped_left']:.3f}"},
)
