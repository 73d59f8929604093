"""Locating a ball from the part of its silhouette that the image shows.

A ball cut by the image border still shows an arc of its outline; the sphere whose
perspective image covers exactly the ink that the image holds, and none of the white
around it, locates it, even when its centre lies outside the frame (which a keypoint
held inside the image cannot express).

**Model.** Label frame (the detector's, see ``ball.detector``): a pixel (u, v) of the
640 x 480 image looks along the ray r = ((u - cx) / fx, (v - cy) / fy, 1) of the fitted
``PinholeCamera``. The ray passes the sphere's centre p at the distance
|p x r| / |r|; it hits the sphere (radius ``radius`` m) when that distance is below
the radius. The *coverage* of a full-resolution pixel is that margin turned into
pixels (times |fx| |r| / (p . r / |r|), the ray's pixels per metre at the centre's
range), plus 1/2, clipped to [0, 1]: an anti-aliased edge one pixel wide. A
downsampled pixel's coverage is the mean over its factor x factor full-resolution
pixels, as ``ball.render.downsample``'s box average does.

**Data.** The *ink* 1 - (G + B) / 510 of a downsampled pixel: the course's ball is
pure red (G = B = 0) inside, so ink is the fraction of the pixel that the ball covers
(the box average and the anti-aliasing both mix it linearly with the white
background); it is divided by the median ink of the blob's core (``blob_core_level``)
so that a renderer whose red is not pure still reads 1 inside.

**Fit.** ``fit_silhouette`` minimises the squared difference of model coverage and ink
over the pixels of the image near the blob (pixels outside the image are not
observed), over the label position p: first anywhere in view at the training labels'
depths; when the fitted ball shows less than ``WELL_SEEN`` of its disc, again within
``bounds``, the training labels' box (a thin sliver constrains the position little, and
the box is where balls are); by ``scipy.optimize.least_squares`` (trust region
reflective, the coverage's analytic Jacobian) from a few starts. The
sphere's radius is calibrated on the training images whose ball is wholly in view
(``calibrate_radius``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, optimize

from common.camera import HEIGHT, WIDTH, PinholeCamera

#: Downsampled pixels of image kept around the blob for the fit (white pixels there
#: hold the sphere back from growing).
WINDOW_MARGIN = 6
#: A downsampled pixel is the blob's core above this normalised ink.
CORE_INK = 0.5
#: A ball showing at least this fraction of its disc is located by the image alone; one
#: showing less is held to the prior's box (the training labels').
WELL_SEEN = 0.5
#: A fit whose rms ink residual is below this explains the image (a clean render's is
#: about 0.005); from a well-seen ball's first start it needs no other start.
EXPLAINED = 0.02
#: Ink quantisation of a downsampled pixel (of 1): fits within it are equally good.
QUANTISATION = 1.0 / 255
#: Starting depths tried, as fractions of the bounds' depth range.
START_DEPTHS = tuple(np.linspace(0.05, 0.95, 7))


def ink(images: np.ndarray) -> np.ndarray:
    """Ink 1 - (G + B) / 510 (N, h, w) float64 of uint8 RGB images (N, h, w, 3)."""
    images = np.asarray(images)
    return 1.0 - (images[..., 1].astype(float) + images[..., 2]) / 510.0


def coverage(position, radius: float, camera: PinholeCamera, u, v, jacobian: bool = False):
    """Fraction (...) of the full-resolution pixels (u, v) (arrays of one shape, px) that a
    sphere of ``radius`` m at label position (3,) m covers (the module's model); with
    ``jacobian``, also its derivative (..., 3) with respect to the position (per m).

    With r̂ the pixel's unit ray, a = p · r̂ the range of the ray's closest point to p,
    q = sqrt(|p|² - a²) its distance from p and m = (radius - q) |fx| |r| / a the margin in
    pixels: coverage = clip(1/2 + m, 0, 1), and where the clip is inactive
    dm/dp = |fx| |r| (-(p - a r̂) / (q a) - (radius - q) r̂ / a²).
    """
    p = np.asarray(position, dtype=float)
    ray_x, ray_y = np.broadcast_arrays((np.asarray(u, dtype=float) - camera.cx) / camera.fx,
                                       (np.asarray(v, dtype=float) - camera.cy) / camera.fy)
    length = np.sqrt(ray_x**2 + ray_y**2 + 1.0)
    along = (p[0] * ray_x + p[1] * ray_y + p[2]) / length  # range of the closest point, m
    cross = np.sqrt(np.maximum(p @ p - along**2, 0.0))     # the ray's distance to p, m
    safe_along = np.maximum(along, 1e-6)
    scale = abs(camera.fx) * length / safe_along
    ramp = 0.5 + (radius - cross) * scale
    front = along > 0
    value = np.clip(ramp, 0.0, 1.0) * front
    if not jacobian:
        return value
    unit = np.stack([ray_x, ray_y, np.ones_like(ray_x)], axis=-1) / length[..., None]
    to_p = p - along[..., None] * unit                      # p minus its foot on the ray
    d_cross = to_p / np.maximum(cross, 1e-12)[..., None]
    d_ramp = scale[..., None] * (-d_cross - ((radius - cross) / safe_along)[..., None] * unit)
    active = (front & (ramp > 0.0) & (ramp < 1.0))[..., None]
    return value, np.where(active, d_ramp, 0.0)


def downsampled_coverage(position, radius: float, camera: PinholeCamera, rows, cols,
                         factor: int, jacobian: bool = False):
    """Model coverage (len(rows), len(cols)) of the downsampled pixels ``rows`` x ``cols``
    (integer indices of a ``factor`` times smaller image): the mean of the full-resolution
    pixels' ``coverage`` (pixel centres at integers); with ``jacobian``, also its
    derivative (len(rows), len(cols), 3) with respect to the position."""
    offsets = np.arange(factor)
    v = (np.asarray(rows)[:, None] * factor + offsets).reshape(-1)
    u = (np.asarray(cols)[:, None] * factor + offsets).reshape(-1)
    shape = (len(rows), factor, len(cols), factor)
    if not jacobian:
        full = coverage(position, radius, camera, u[None, :], v[:, None])
        return full.reshape(shape).mean(axis=(1, 3))
    full, derivative = coverage(position, radius, camera, u[None, :], v[:, None], True)
    return (full.reshape(shape).mean(axis=(1, 3)),
            derivative.reshape(*shape, 3).mean(axis=(1, 3)))


def blob_core_level(image_ink: np.ndarray) -> float:
    """Median ink of the pixels above ``CORE_INK`` (1.0 when none): the ball's own ink."""
    core = image_ink > CORE_INK
    return float(np.median(image_ink[core])) if core.any() else 1.0


def _edge_points(normalised: np.ndarray, core: np.ndarray) -> np.ndarray:
    """(M, 2) downsampled (col, row) of the blob's outline away from the image border."""
    outline = core & ~ndimage.binary_erosion(core)
    outline[[0, -1], :] = False
    outline[:, [0, -1]] = False
    rows, cols = np.nonzero(outline)
    return np.stack([cols, rows], axis=1).astype(float)


def _circle(points: np.ndarray) -> tuple[float, float, float] | None:
    """Algebraic (Kasa) circle (centre col, centre row, radius) through points (M, 2)."""
    if len(points) < 3:
        return None
    design = np.column_stack([points, np.ones(len(points))])
    target = (points**2).sum(axis=1)
    (a, b, c), *_ = np.linalg.lstsq(design, target, rcond=None)
    centre = np.array([a, b]) / 2
    radius_sq = c + centre @ centre
    return None if radius_sq <= 0 else (centre[0], centre[1], float(np.sqrt(radius_sq)))


def _starts(normalised, core, camera, radius, bounds, factor) -> list[np.ndarray]:
    """Starting label positions, clipped into the bounds: the outline's circle and the
    blob's centroid at the circle's depth; for a blob cut by the border, whose arc may say
    little of its size or centre, both at ``START_DEPTHS`` of the bounds' depths too."""
    lower, upper = bounds
    rows, cols = np.nonzero(core)
    centres = [((cols.mean() + 0.5) * factor - 0.5, (rows.mean() + 0.5) * factor - 0.5)]
    circle = _circle(_edge_points(normalised, core))
    depths = []
    if circle is not None:
        centres.insert(0, ((circle[0] + 0.5) * factor - 0.5, (circle[1] + 0.5) * factor - 0.5))
        depths.append(abs(camera.fx) * radius / max(circle[2] * factor, 1e-3))
    if circle is None or core[[0, -1], :].any() or core[:, [0, -1]].any():
        depths += [lower[2] + s * (upper[2] - lower[2]) for s in START_DEPTHS]
    starts = []
    for centre in centres:
        for z in depths:
            z = float(np.clip(z, lower[2], upper[2]))
            starts.append(np.clip([*camera.back_project(*centre, z), z], lower, upper))
    return starts


def fit_silhouette(image: np.ndarray, camera: PinholeCamera, radius: float, bounds,
                   factor: int = 4) -> tuple[np.ndarray, float]:
    """(label position (3,) m, rms residual) of the sphere whose image best matches the ink.

    ``image`` a downsampled uint8 RGB image (h, w, 3) (``factor`` times smaller than 640 x
    480) holding a blob; ``camera`` the fitted label mapping; ``radius`` the calibrated
    sphere radius m; ``bounds`` = (lower (3,), upper (3,)) label-frame box, the prior (its
    depths always bound the fit; its x, y only for a ball that shows little). The blob is
    where the normalised ink exceeds ``CORE_INK`` or, for a sliver too faint for that, every
    pixel with ink; a pure white image gives a position of NaN.
    """
    level = blob_core_level(ink(image[None])[0])
    normalised = ink(image[None])[0] / level
    core = ndimage.binary_fill_holes(normalised > CORE_INK)
    if not core.any():  # a faint sliver at the border: every pixel that holds ink
        core = normalised > 0
    if not core.any():
        return np.full(3, np.nan), float("nan")
    rows, cols = np.nonzero(core)
    height, width = normalised.shape
    row_range = np.arange(max(rows.min() - WINDOW_MARGIN, 0),
                          min(rows.max() + WINDOW_MARGIN + 1, height))
    col_range = np.arange(max(cols.min() - WINDOW_MARGIN, 0),
                          min(cols.max() + WINDOW_MARGIN + 1, width))
    observed = np.clip(normalised[np.ix_(row_range, col_range)], 0.0, 1.0)
    prior = tuple(np.asarray(b, dtype=float) for b in bounds)

    def residual(p):
        return (downsampled_coverage(p, radius, camera, row_range, col_range, factor)
                - observed).ravel()

    def jacobian(p):
        return downsampled_coverage(p, radius, camera, row_range, col_range, factor,
                                    jacobian=True)[1].reshape(-1, 3)

    def fit_one(start, box):
        return optimize.least_squares(residual, start, jac=jacobian, bounds=box,
                                      x_scale=np.array([0.1, 0.1, 0.3]))

    def rms_of(fit):
        return float(np.sqrt(2 * fit.cost / observed.size))

    def mean_of_best(fits):
        costs = np.array([fit.cost for fit in fits])
        # Fits as good as the best (within the pixels' quantisation) are equally likely
        # balls: their mean is the estimate (a sliver's arc leaves a valley of them).
        tolerance = 1.5 * costs.min() + observed.size * QUANTISATION**2 / 2
        accepted = np.array([fit.x for fit in fits])[costs <= tolerance]
        return accepted.mean(axis=0), rms_of(fits[int(np.argmin(costs))])

    # First anywhere in view at the prior's depths, from the outline's circle: a ball that
    # shows most of its disc is located by the image alone (a trajectory may leave the
    # training labels' box). Only a ball that shows little of itself is held to the
    # prior's box, from every start.
    anywhere = frustum_box(camera, radius, prior)
    starts = _starts(normalised, core, camera, radius, anywhere, factor)
    first = fit_one(starts[0], anywhere)
    if disc_fraction(first.x, radius, camera) >= WELL_SEEN:
        if rms_of(first) < EXPLAINED:
            return first.x, rms_of(first)
        position, rms = mean_of_best([first] + [fit_one(s, anywhere) for s in starts[1:]])
        if disc_fraction(position, radius, camera) >= WELL_SEEN:
            return position, rms
    return mean_of_best([fit_one(s, prior) for s in
                         _starts(normalised, core, camera, radius, prior, factor)])


def frustum_box(camera: PinholeCamera, radius: float, bounds) -> tuple[np.ndarray, np.ndarray]:
    """The box (lower (3,), upper (3,)) m holding every ball of ``radius`` that overlaps the
    640 x 480 image at the depths of ``bounds`` (x, y: the image's extent at the largest
    depth, widened by the radius)."""
    lower, upper = (np.asarray(b, dtype=float) for b in bounds)
    far = upper[2]
    xs = sorted(((-0.5 - camera.cx) * far / camera.fx, (WIDTH - 0.5 - camera.cx) * far / camera.fx))
    ys = sorted(((-0.5 - camera.cy) * far / camera.fy,
                 (HEIGHT - 0.5 - camera.cy) * far / camera.fy))
    return (np.array([xs[0] - radius, ys[0] - radius, lower[2]]),
            np.array([xs[1] + radius, ys[1] + radius, upper[2]]))


def disc_in_image(centres, radii, samples: int = 48) -> np.ndarray:
    """Fraction (N,) of each disc (centres (N, 2) px, radii (N,) px) inside the 640 x 480
    image (pixel centres at integers, edges at -0.5 and 639.5 / 479.5), on a ``samples`` x
    ``samples`` grid over the disc (error about 1 / samples)."""
    centres, radii = np.asarray(centres, dtype=float), np.asarray(radii, dtype=float)
    grid = (np.arange(samples) + 0.5) / samples * 2 - 1
    du, dv = np.meshgrid(grid, grid)
    disc = du**2 + dv**2 <= 1
    u = centres[:, :1] + radii[:, None] * du[disc]
    v = centres[:, 1:] + radii[:, None] * dv[disc]
    inside = (u >= -0.5) & (u <= WIDTH - 0.5) & (v >= -0.5) & (v <= HEIGHT - 0.5)
    return inside.mean(axis=1)


def disc_fraction(position, radius: float, camera: PinholeCamera) -> float:
    """``disc_in_image`` of a sphere of ``radius`` m at label position (3,) m: its disc of
    radius |fx| radius / z px around its projection."""
    p = np.asarray(position, dtype=float)
    return float(disc_in_image(camera.project(p)[None], [abs(camera.fx) * radius / p[2]])[0])


def calibrate_radius(images: np.ndarray, positions: np.ndarray, camera: PinholeCamera,
                     radius: float, bounds, factor: int = 4) -> float:
    """The sphere radius (m) that makes ``fit_silhouette``'s depths match the labels.

    Fits each image (M, h, w, 3) of balls wholly in view with ``radius`` and returns
    ``radius`` times the median of label z / fitted z: the image of a sphere scaled
    by s about the camera is that of a sphere s times larger, so the fitted depth is
    proportional to the assumed radius.
    """
    lower, upper = (np.array(b, dtype=float) for b in bounds)
    lower[2], upper[2] = lower[2] / 2, upper[2] * 2  # depth room for a wrong radius
    ratios = []
    for image, label in zip(images, np.asarray(positions, dtype=float)):
        fitted, _ = fit_silhouette(image, camera, radius, (lower, upper), factor)
        if np.isfinite(fitted).all():
            ratios.append(label[2] / fitted[2])
    if not ratios:
        raise ValueError("images: expected at least one image with a ball, got none")
    return float(radius * np.median(ratios))


def label_bounds(positions, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The box (lower (3,), upper (3,)) m of label positions (N, 3), widened by ``pad`` of
    its size on each side."""
    p = np.asarray(positions, dtype=float)
    p = p[np.isfinite(p).all(axis=1)]
    lower, upper = p.min(axis=0), p.max(axis=0)
    span = upper - lower
    return lower - pad * span, upper + pad * span


def image_size_factor(image: np.ndarray) -> int:
    """The integer factor between 640 x 480 and a downsampled image (h, w, ...)."""
    factor = WIDTH // image.shape[1]
    if factor * image.shape[1] != WIDTH or factor * image.shape[0] != HEIGHT:
        raise ValueError(f"image: expected 640 x 480 divided by an integer, got "
                         f"{image.shape[1]} x {image.shape[0]}")
    return factor
