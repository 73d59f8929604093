"""Measure a folder of problem-4 ball images against the course's measured facts.

The facts (measured on the course's own files) are in ``COURSE``:
background exactly (255, 255, 255), about 200 distinct colours per image, a clearly red
radius of about 90 / z px (the geometric radius is f r / z = 100 / z), and labels with
u = 320 + 500 x / z, v = 240 - 500 y / z (fx = +500, fy = -500).

*Clearly red* (``clearly_red``): a pixel whose red excess R - max(G, B) is at least
``CLEARLY_RED_EXCESS`` = 128 (of 255). The excess is linear in a mix with white or grey
(their excess is 0), so anti-aliased edge pixels and the dark limb fall below it; the
clearly red radius of an image is sqrt(area / pi) of those pixels.

*Full radius* (``full_radius``): sqrt(area / pi) of the non-white pixels, fitted as k / z
over the images (the course's: 106 / z). The *radial profile* (``radial_profile``) is
the mean colour per ring of r / R about the non-white centroid, with R = k / z of that
fit, in rings of 0.1 (``PROFILE_EDGES``); the course's (``COURSE["profile"]``) is
(255, 0, 0) exactly below 0.6 (G = B = 0 inside the ball), then about (247, 0, 0),
(216, 0, 0), (165, 3, 3) and an anti-aliased rim (205, 158, 158) at 0.9-1.0, the same
at every depth.

``measure_images(paths, positions)`` returns the statistics and
``comparison_figure(stats)`` draws them beside a few of the images.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ball.dataset import read_png
from ball.render import BALL_RADIUS, CLEARLY_RED_EXCESS
from common.camera import HEIGHT, WIDTH, fit_pinhole
from common.checks import check_shape

#: The course's facts, measured on its own files.
#: Ring edges of the radial profile, in r / R (R the fitted full radius).
PROFILE_EDGES = np.round(np.arange(11) / 10.0, 1)
#: Rings of r / R below this are saturated in the course's images: (255, 0, 0) exactly.
SATURATED_BELOW = 0.6
COURSE = {"background": (255, 255, 255), "distinct_colours": 200, "clearly_red_k": 90.0,
          "geometric_k": 100.0, "full_radius_k": 106.0, "fx": 500.0, "fy": -500.0,
          "cx": 320.0, "cy": 240.0,
          "profile": np.array([[255, 0, 0]] * 6 + [[247, 0, 0], [216, 0, 0], [165, 3, 3],
                                                   [205, 158, 158]], dtype=float)}
#: ``clearly_red`` thresholds R - max(G, B) at ``ball_render.CLEARLY_RED_EXCESS`` = 128 of 255.
__all__ = ["COURSE", "CLEARLY_RED_EXCESS", "PROFILE_EDGES", "clearly_red", "distinct_colours",
           "full_radius", "radial_profile", "red_region",
           "background_white_fraction", "fit_inverse_depth", "fit_label_convention",
           "measure_images", "comparison_figure"]
#: Images whose clearly red region has fewer pixels, or touches the image's outer
#: BORDER_PX pixels, are left out of the radius and convention fits (cut off or absent).
MIN_RED_PIXELS, BORDER_PX = 20, 2
#: Depth bins (m) of the per-depth radial profile.
DEPTH_BINS = np.array([4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
#: Side (px) of the example crops the figure shows.
CROP = 96


def clearly_red(image) -> np.ndarray:
    """Bool mask (H, W) of the clearly red pixels of a uint8 RGB image (H, W, 3)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    i = image.astype(np.int16)
    return i[..., 0] - np.maximum(i[..., 1], i[..., 2]) >= CLEARLY_RED_EXCESS


def _non_white(image: np.ndarray) -> np.ndarray:
    """Bool (H, W): not (255, 255, 255) (a bitwise and of the channels is 255 only for white)."""
    return (image[..., 0] & image[..., 1] & image[..., 2]) != 255


def distinct_colours(image) -> int:
    """Number of distinct RGB colours of a uint8 image (H, W, 3), white included."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    non_white = image[_non_white(image)]  # (n, 3): sorting only these is fast
    packed = (non_white[:, 0].astype(np.uint32) << 16) | (non_white[:, 1].astype(np.uint32) << 8)
    return int(np.unique(packed | non_white[:, 2]).size) + int(len(non_white) < image[..., 0].size)


def full_radius(image) -> tuple[float, float, float]:
    """(u, v, radius) px of the non-white region of a uint8 image (H, W, 3): its centroid
    and sqrt(count / pi); (NaN, NaN, 0) for a pure white image."""
    rows, cols = np.nonzero(_non_white(np.asarray(image)))
    if len(rows) == 0:
        return np.nan, np.nan, 0.0
    return float(cols.mean()), float(rows.mean()), float(np.sqrt(len(rows) / np.pi))


def radial_profile(image, centre, radius: float, edges=PROFILE_EDGES) -> np.ndarray:
    """Mean colour (rings, 3) of a uint8 image (H, W, 3) per ring of r / ``radius``.

    r is the distance (px) of a pixel centre from ``centre`` (u, v); ring j holds
    edges[j] <= r / radius < edges[j + 1]. An empty ring is NaN.
    """
    image = np.asarray(image)
    u, v = centre
    vv, uu = np.ogrid[:image.shape[0], :image.shape[1]]
    ring = np.digitize(np.hypot(uu - u, vv - v) / radius, edges) - 1
    profile = np.full((len(edges) - 1, 3), np.nan)
    for j in range(len(profile)):
        pixels = image[ring == j]
        if len(pixels):
            profile[j] = pixels.mean(axis=0)
    return profile


def saturated_fraction(image, centre, radius: float, below: float = SATURATED_BELOW) -> float:
    """Fraction of the pixels with r / ``radius`` < ``below`` that are (255, 0, 0) exactly."""
    image = np.asarray(image)
    u, v = centre
    vv, uu = np.ogrid[:image.shape[0], :image.shape[1]]
    inner = image[np.hypot(uu - u, vv - v) < below * radius]
    return float(np.mean((inner == [255, 0, 0]).all(axis=-1))) if len(inner) else np.nan


def red_region(image) -> dict:
    """The clearly red region of one image: {"count", "u", "v" (centroid, px; NaN when
    empty), "radius" sqrt(count / pi) px, "inside" (enough pixels, off the border)}."""
    mask = clearly_red(image)
    rows, cols = np.nonzero(mask)
    count = len(rows)
    if count == 0:
        return {"count": 0, "u": np.nan, "v": np.nan, "radius": 0.0, "inside": False}
    inside = (count >= MIN_RED_PIXELS and rows.min() >= BORDER_PX and cols.min() >= BORDER_PX
              and rows.max() < mask.shape[0] - BORDER_PX and cols.max() < mask.shape[1] - BORDER_PX)
    return {"count": count, "u": float(cols.mean()), "v": float(rows.mean()),
            "radius": float(np.sqrt(count / np.pi)), "inside": bool(inside)}


def _background_fraction(non_white: np.ndarray, centre, radius: float, shape) -> float:
    """``background_white_fraction`` from the (n, 2) (row, col) indices of non-white pixels."""
    u, v = centre
    total = shape[0] * shape[1]
    if not (np.isfinite(u) and np.isfinite(v) and np.isfinite(radius)):
        return 1.0 - len(non_white) / total
    limit = 1.2 * radius + 3.0
    vv, uu = np.ogrid[:shape[0], :shape[1]]
    outside = total - int(np.sum((uu - u) ** 2 + (vv - v) ** 2 <= limit**2))
    far = np.hypot(non_white[:, 1] - u, non_white[:, 0] - v) > limit
    return 1.0 - int(np.sum(far)) / outside if outside else 1.0


def background_white_fraction(image, centre, radius: float) -> float:
    """Fraction of the background pixels of a uint8 image (H, W, 3) that are (255, 255, 255).

    Background: outside the disc of radius 1.2 ``radius`` + 3 px about ``centre`` (u, v)
    px, the ball's geometric image (``measure_images`` predicts it from the label with the
    fitted convention, so partly visible balls are excluded too); the whole image when
    ``centre`` or ``radius`` is not finite.
    """
    image = np.asarray(image)
    return _background_fraction(np.argwhere(_non_white(image)), centre, radius,
                                image.shape[:2])


def fit_inverse_depth(radius, depth) -> tuple[float, float]:
    """Least-squares k of r = k / z and the RMS residual (px): radius (N,) px, depth (N,) m."""
    r, z = np.asarray(radius, float), np.asarray(depth, float)
    if r.shape != z.shape or r.ndim != 1 or len(r) == 0:
        raise ValueError(f"radius, depth: expected two equal (N,) arrays, N >= 1, got {r.shape}"
                         f" and {z.shape}")
    inverse = 1.0 / z
    k = float(np.sum(r * inverse) / np.sum(inverse**2))
    return k, float(np.sqrt(np.mean((r - k * inverse) ** 2)))


def fit_label_convention(pixels, positions) -> dict:
    """Fit u = cx + fx x / z and v = cy + fy y / z by least squares (``fit_pinhole``).

    ``pixels`` (N, 2) (u, v) px, ``positions`` (N, 3) labels (m), N >= 2. Returns
    {"fx", "cx", "fy", "cy", "rms_px"}; the course's labels give fx = +500, fy = -500.
    """
    uv = check_shape("pixels", pixels, (None, 2))
    p = check_shape("positions", positions, (len(uv), 3))
    if len(uv) < 2:
        raise ValueError(f"pixels: expected at least 2 rows, got {len(uv)}")
    camera, _ = fit_pinhole(uv, p)
    return {**camera.as_dict(), "rms_px": float(np.sqrt(np.mean((uv - camera.project(p)) ** 2)))}


def _ball_crop(image: np.ndarray, margin: float = 1.3) -> tuple[np.ndarray, tuple, float]:
    """(crop, centre (u, v) in the crop, full radius px) about the non-white region; the crop
    is ``margin`` full radii + 3 px either side (kept small: a profile needs only that)."""
    u, v, radius = full_radius(image)
    if not radius:
        return image[:0, :0], (np.nan, np.nan), 0.0
    half = int(np.ceil(margin * radius)) + 3
    top, left = max(int(round(v)) - half, 0), max(int(round(u)) - half, 0)
    crop = image[top:int(round(v)) + half + 1, left:int(round(u)) + half + 1].copy()
    return crop, (u - left, v - top), radius


def _crop(image: np.ndarray, u: float, v: float, side: int = CROP) -> np.ndarray:
    """A side x side crop centred at (u, v), padded with white beyond the image."""
    padded = np.pad(image, ((side, side), (side, side), (0, 0)), constant_values=255)
    top, left = int(round(v)) + side - side // 2, int(round(u)) + side - side // 2
    return padded[top:top + side, left:left + side].copy()


def measure_images(paths, positions, examples: int = 4) -> dict:
    """Statistics of ball images ``paths`` (N PNGs, 640 x 480 RGB) with their labels.

    ``positions`` (N, 3): the labels of the positions file (m), any sign convention (it
    is fitted). Returns a dict:
    - "images": N; "distinct_colours" (N,) per image, "distinct_colours_whole" (M,) those
      of the images with a whole ball (below) and their "distinct_colours_median";
    - "background_white_fraction" (N,) (``background_white_fraction``), its minimum
      "background_white_min" and "background_pure_images", the fraction of images whose
      background (off the ball's geometric disc predicted from the label with the fitted
      convention and radius |fx| 0.2 / z) is entirely (255, 255, 255);
    - "fitted": M, the images whose clearly red region is whole (``red_region``);
      "depth" (M,) m, "radius" (M,) px, "radius_k" (k of r = k / z, px m) and
      "radius_rms_px";
    - "full_radius" (M,) px (``full_radius``), its fit "full_radius_k" and
      "full_radius_rms_px"; "profile" (10, 3), the mean over the M images of their
      ``radial_profile`` with R = full_radius_k / z, "profile_by_depth" (3, 10, 3) the same
      per depth bin "depth_bins" (m), and "saturated_fraction" (M,), the share of each
      ball's pixels below r / R = 0.6 that are (255, 0, 0) exactly;
    - "convention": ``fit_label_convention`` of the red centroids;
    - "examples": up to ``examples`` (crop (96, 96, 3) uint8, depth m), spread in depth;
    - "course": ``COURSE``.
    """
    paths = list(paths)
    positions = check_shape("positions", positions, (len(paths), 3))
    colours = np.empty(len(paths), dtype=int)
    regions, non_white, balls = [], [], []
    for path in paths:
        image = read_png(path)
        if image.shape != (HEIGHT, WIDTH, 3):
            raise ValueError(f"{path}: expected a {WIDTH} x {HEIGHT} RGB image, got shape "
                             f"{image.shape}")
        regions.append(red_region(image))
        colours[len(regions) - 1] = distinct_colours(image)
        non_white.append(np.argwhere(_non_white(image)))  # (n, 2) rows, cols
        balls.append(_ball_crop(image))
    used = np.array([i for i, r in enumerate(regions) if r["inside"]], dtype=int)
    if len(used) < 2:
        raise ValueError(f"paths: expected at least 2 images with a whole clearly red ball, got "
                         f"{len(used)} of {len(paths)}")
    radius = np.array([regions[i]["radius"] for i in used])
    depth = positions[used, 2]
    k, rms = fit_inverse_depth(radius, depth)
    full = np.array([balls[i][2] for i in used])
    full_k, full_rms = fit_inverse_depth(full, depth)
    profiles = np.array([radial_profile(balls[i][0], balls[i][1], full_k / z)
                         for i, z in zip(used, depth)])
    saturated = np.array([saturated_fraction(balls[i][0], balls[i][1], full_k / z)
                          for i, z in zip(used, depth)])
    bins = np.digitize(depth, DEPTH_BINS[1:-1])
    by_depth = np.array([np.nanmean(profiles[bins == b], axis=0) if np.any(bins == b)
                         else np.full(profiles.shape[1:], np.nan)
                         for b in range(len(DEPTH_BINS) - 1)])
    pixels = np.array([[regions[i]["u"], regions[i]["v"]] for i in used])
    convention = fit_label_convention(pixels, positions[used])
    # Background: every pixel off the ball's predicted geometric disc must be pure white.
    p = positions
    predicted_u = convention["cx"] + convention["fx"] * p[:, 0] / p[:, 2]
    predicted_v = convention["cy"] + convention["fy"] * p[:, 1] / p[:, 2]
    geometric = abs(convention["fx"]) * BALL_RADIUS / p[:, 2]
    background = np.array([_background_fraction(nw, (u, v), r, (HEIGHT, WIDTH)) for nw, u, v, r
                           in zip(non_white, predicted_u, predicted_v, geometric)])
    images = {}
    for i in used[np.argsort(depth)][np.round(np.linspace(0, len(used) - 1, examples))
                                    .astype(int)]:
        images[i] = read_png(paths[i])
    return {
        "images": len(paths),
        "distinct_colours": colours,
        "distinct_colours_median": float(np.median(colours[used])),
        "background_white_fraction": background,
        "background_white_min": float(background.min()),
        "background_pure_images": float(np.mean(background == 1.0)),
        "fitted": len(used),
        "depth": depth,
        "radius": radius,
        "radius_k": k,
        "radius_rms_px": rms,
        "distinct_colours_whole": colours[used],
        "full_radius": full,
        "full_radius_k": full_k,
        "full_radius_rms_px": full_rms,
        "profile": np.nanmean(profiles, axis=0),
        "profile_by_depth": by_depth,
        "depth_bins": DEPTH_BINS.copy(),
        "saturated_fraction": saturated,
        "convention": convention,
        "examples": [(_crop(image, regions[i]["u"], regions[i]["v"]), float(positions[i, 2]))
                     for i, image in images.items()],
        "course": dict(COURSE),
    }


def profile_axes(ax, stats: dict, reference: dict, labels: tuple[str, str]):
    """Draw on ``ax`` the radial profile (R, G per ring of r / R) of ``stats`` (mean and per
    depth bin) against ``reference``'s, both measured by ``measure_images`` (``reference``
    may be a ``summary``); ``labels`` name where each came from. Returns ``ax``."""
    mids = (PROFILE_EDGES[:-1] + PROFILE_EDGES[1:]) / 2
    ours, theirs = labels
    bins = stats["depth_bins"]
    for b, row in enumerate(stats["profile_by_depth"]):
        if np.isfinite(row).all():
            ax.plot(mids, row[:, 0], color="tab:red", lw=0.8, alpha=0.35,
                    label=f"{ours} per depth bin (1 m)" if b == 0 else None)
    ax.plot(mids, stats["profile"][:, 0], "o-", color="tab:red", label=f"{ours}, red")
    ax.plot(mids, stats["profile"][:, 1], "o-", color="tab:green",
            label=f"{ours}, green = blue")
    profile = np.asarray(reference["profile"])
    ax.plot(mids, profile[:, 0], "ks--", mfc="none", label=f"{theirs}, red")
    ax.plot(mids, profile[:, 1], "k^--", mfc="none", label=f"{theirs}, green")
    ax.set_xlabel(f"r / R, R = {stats['full_radius_k']:.1f} / z ({theirs}: "
                  f"{reference['full_radius_k']:.1f} / z)")
    ax.set_ylabel("mean value per ring (of 255)")
    ax.set_title(f"radial profile ({bins[0]:.0f}-{bins[-1]:.0f} m)", fontsize=10)
    ax.set_ylim(-5, 265)
    ax.legend(fontsize=7, loc="center left", framealpha=1.0)
    ax.grid(alpha=0.3)
    return ax


def comparison_figure(stats: dict, reference: dict | None = None,
                      labels: tuple[str, str] = ("data/ test images", "course's 2022 test images"),
                      title: str = "rendered images against the course's"):
    """Figure: example crops, clearly red radius against depth, distinct colours per image
    and the radial profile (``profile_axes``), of ``stats`` against ``reference``.

    Both are measured by ``measure_images``, the same code: ``stats`` on the images at
    hand, ``reference`` (default: ``load_course_measurement``, the course's own test
    images) as its ``summary``. ``labels`` say where each came from. The radius panel adds
    the geometric f r / z = 100 / z. Returns the matplotlib Figure (not shown, not saved).
    """
    import matplotlib.pyplot as plt

    reference = load_course_measurement() if reference is None else reference
    ours, theirs = labels
    examples = stats["examples"]
    fig = plt.figure(figsize=(17.0, 4.3), layout="constrained")
    grid = fig.add_gridspec(2, 5, width_ratios=[0.9, 0.9, 2.2, 2.0, 2.2])
    for j, (crop, z) in enumerate(examples[:4]):
        ax = fig.add_subplot(grid[j // 2, j % 2])
        ax.imshow(crop, interpolation="nearest")
        ax.set_title(f"z = {z:.1f} m", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if examples:
        fig.axes[0].set_ylabel(f"{CROP} x {CROP} px crops", fontsize=8)

    ax = fig.add_subplot(grid[:, 2])
    depths = np.concatenate([stats["depth"], reference["depth"]])
    z = np.linspace(min(depths.min(), 4.0), max(depths.max(), 9.0), 200)
    for measured, name, colour, marker in ((stats, ours, "tab:red", "o"),
                                           (reference, theirs, "black", "x")):
        ax.scatter(measured["depth"], measured["radius"], s=8, color=colour, marker=marker,
                   alpha=0.5, lw=0.8, label=f"{name} ({measured['fitted']} whole balls)")
        ax.plot(z, measured["radius_k"] / z, color=colour, lw=2, alpha=0.6,
                ls="-" if colour == "tab:red" else "--",
                label=f"fit {measured['radius_k']:.1f} / z "
                      f"(rms {measured['radius_rms_px']:.2f} px)")
    ax.plot(z, abs(GEOMETRIC_FOCAL) * BALL_RADIUS / z, ":", color="grey",
            label=f"geometric f r / z = {abs(GEOMETRIC_FOCAL) * BALL_RADIUS:.0f} / z")
    ax.set_xlabel("depth z (m)")
    ax.set_ylabel("clearly red radius sqrt(area / pi) (px)")
    ax.set_title("ball radius against depth", fontsize=10)
    ax.legend(fontsize=7, framealpha=1.0)
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(grid[:, 3])
    values = [np.asarray(m["distinct_colours_whole"]) for m in (stats, reference)]
    bins = np.linspace(min(v.min() for v in values), max(v.max() for v in values), 31)
    for measured, counts, name, colour in ((stats, values[0], ours, "tab:red"),
                                           (reference, values[1], theirs, "black")):
        ax.hist(counts, bins=bins, color=colour, alpha=0.45 if colour == "black" else 0.6,
                histtype="stepfilled" if colour == "tab:red" else "step", lw=1.2,
                label=f"{name} ({len(counts)} with a whole ball)")
        ax.axvline(measured["distinct_colours_median"], color=colour,
                   ls="-" if colour == "tab:red" else "--",
                   label=f"median {measured['distinct_colours_median']:.0f}")
    ax.set_xlabel("distinct RGB colours per image")
    ax.set_ylabel("images")
    ax.set_title("colours per image (balls wholly in view)", fontsize=10)
    ax.set_ylim(0, ax.get_ylim()[1] * 1.6)  # room for the legend above the bars
    ax.legend(fontsize=7, loc="upper left", framealpha=1.0)

    ax = fig.add_subplot(grid[:, 4])
    profile_axes(ax, stats, reference, labels)

    def convention(c: dict) -> str:
        def term(offset: float, slope: float, axis: str) -> str:
            return f"{offset:.1f} {'+' if slope >= 0 else '-'} {abs(slope):.1f} {axis}/z"
        return (f"u = {term(c['cx'], c['fx'], 'x')}, v = {term(c['cy'], c['fy'], 'y')} "
                f"(rms {c['rms_px']:.2f} px)")

    fig.suptitle(
        f"{title}, measured by the same code (ball.stats)\n"
        f"background exactly (255, 255, 255): {ours} "
        f"{100 * stats['background_pure_images']:.0f} % of {stats['images']} images, "
        f"{theirs} {100 * reference['background_pure_images']:.0f} % of "
        f"{reference['images']}\nlabels fitted to the ball's centroid: {ours} "
        f"{convention(stats['convention'])}; {theirs} {convention(reference['convention'])}",
        fontsize=9)
    return fig


#: The course's own Q4A test images measured by ``measure_images`` (``summary``), for the
#: figure; ``python -m ball.stats FOLDER`` remakes it from a data folder of the course's.
COURSE_MEASUREMENT = Path(__file__).with_name("course_stats.json")
#: The summary's fields: what ``comparison_figure`` draws of a reference set.
SUMMARY_FIELDS = ("images", "fitted", "depth", "radius", "radius_k", "radius_rms_px",
                  "distinct_colours_whole", "distinct_colours_median", "full_radius_k",
                  "profile", "background_pure_images", "convention")
#: |fx| of the course's camera (px), for the geometric radius f r / z.
GEOMETRIC_FOCAL = 500.0


def summary(stats: dict, source: str) -> dict:
    """The JSON-ready part of ``measure_images``'s ``stats`` that the figure draws
    (``SUMMARY_FIELDS``, arrays as lists), with ``source``: where the images came from."""
    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return np.asarray(value).tolist() if isinstance(value, np.ndarray) else value
    return {"source": source, **{key: plain(stats[key]) for key in SUMMARY_FIELDS}}


def load_course_measurement(path: Path = COURSE_MEASUREMENT) -> dict:
    """The stored ``summary`` of the course's test images, arrays as numpy arrays."""
    value = json.loads(Path(path).read_text(encoding="utf-8"))
    missing = [key for key in SUMMARY_FIELDS if key not in value]
    if missing:
        raise ValueError(f"{path}: expected the fields {', '.join(SUMMARY_FIELDS)}, missing "
                         f"{', '.join(missing)} (remake it: python -m ball.stats FOLDER --force)")
    return {key: np.asarray(v) if isinstance(v, list) else v for key, v in value.items()}


def main(argv=None) -> int:
    """``python -m ball.stats FOLDER [--force]``: measure FOLDER's Q4A test images (a data
    folder in the course's layout) and store their ``summary`` as ``COURSE_MEASUREMENT``."""
    import argparse

    from ball.dataset import dataset_layout

    parser = argparse.ArgumentParser(prog="python -m ball.stats", description=main.__doc__)
    parser.add_argument("folder", type=Path, help="a data folder holding Q4A_data/testing_set")
    parser.add_argument("--source", default="", help="where the images came from (stored)")
    parser.add_argument("--force", action="store_true", help="replace the stored measurement")
    args = parser.parse_args(argv)
    if COURSE_MEASUREMENT.exists() and not args.force:
        parser.error(f"{COURSE_MEASUREMENT} exists; pass --force to replace it")
    paths, positions_path, _ = dataset_layout(args.folder)["test"]
    stats = measure_images(paths, np.load(positions_path, allow_pickle=False))
    source = f"measure_images of the {len(paths)} images of {args.source or args.folder}"
    text = json.dumps(summary(stats, source), indent=1) + "\n"
    tmp = COURSE_MEASUREMENT.with_name(f".{COURSE_MEASUREMENT.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(COURSE_MEASUREMENT)
    print(f"wrote {COURSE_MEASUREMENT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
