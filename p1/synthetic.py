"""Synthetic rectified stereo pairs of road-like scenes with exact ground-truth disparities.

A scene is a textured ground plane (a road with lane markings between grass verges), a few
upright textured boxes standing on it, and a far textured backdrop (a painted wall with a
skyline) at a fixed depth. Each pixel's ray is cast against every surface and the nearest hit
wins, so occlusions are exact. A surface's colour is a function of the 3D point it shows (and
of view-independent quantities only), so the left and the right camera see the same colour
for the same point: warping the right view with the true left disparity rebuilds the left
view exactly wherever the point is visible in both views.

Frames and units (the project's, as in the README): camera frame x right, y down, z forward, metres;
pixel centres at integer coordinates; the right camera sits at +baseline along x; disparity
d = u_L - u_R = f b / z > 0, stored in the sampler's unit, pixels / (W - 1) (``p1.units``),
so ``generate_image_left(right_image, disparity_left)`` rebuilds the left view. The rig is
KITTI-like (f = 0.58 W, b = 0.54 m, camera 1.65 m above the road): the road at the bottom
row has d ≈ 0.1, the backdrop d = 0.58 * 0.54 / 18 * W / (W - 1) ≈ 0.0175.

Everything is deterministic from a seed: pair ``i`` of ``make_dataset(n, seed)`` depends on
(seed, i) only, not on n.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.progress import progress_bar
from p1.units import pixels_per_unit

#: Seeds of the training pairs and of the held-out pairs (disjoint streams).
TRAIN_SEED = 0
TEST_SEED = 1


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo rig looking horizontally over a flat road.

    height, width: image size (px). focal_fraction: f / W (f in px, square pixels).
    baseline: b (m), the right camera at +b along x. camera_height: the cameras' height above
    the ground plane y = camera_height (m, y down). horizon_fraction: the principal point's
    row as a fraction of (H - 1), i.e. where the horizon lies. wall_depth: z of the backdrop (m).
    """

    height: int = 64
    width: int = 128
    focal_fraction: float = 0.58
    baseline: float = 0.54
    camera_height: float = 1.65
    horizon_fraction: float = 0.42
    wall_depth: float = 18.0

    @property
    def focal(self) -> float:
        """f in pixels."""
        return self.focal_fraction * self.width

    @property
    def cx(self) -> float:
        """Principal point column (px): the image centre."""
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        """Principal point row (px): the horizon."""
        return self.horizon_fraction * (self.height - 1)

    def disparity_fraction(self, depth):
        """Disparity in the sampler's unit, pixels / (W - 1), for depth z (m): f b / (z (W - 1))."""
        return self.focal * self.baseline / (pixels_per_unit(self.width) * np.asarray(depth))

    def depth_from_disparity(self, disparity):
        """Depth z (m) for a disparity in pixels / (W - 1) (the inverse of the above)."""
        return self.focal * self.baseline / (pixels_per_unit(self.width) * np.asarray(disparity))


# ----------------------------------------------------------------------------- textures


def _value_noise(lattice: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] at lattice coordinates (s, t) (any shape; periodic lattice)."""
    n = lattice.shape[0]
    i0, j0 = np.floor(s), np.floor(t)
    fs, ft = s - i0, t - j0
    fs, ft = fs * fs * (3 - 2 * fs), ft * ft * (3 - 2 * ft)
    i0, j0 = i0.astype(np.int64) % n, j0.astype(np.int64) % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    top = lattice[i0, j0] * (1 - fs) + lattice[i1, j0] * fs
    bottom = lattice[i0, j1] * (1 - fs) + lattice[i1, j1] * fs
    return top * (1 - ft) + bottom * ft


def _octave_weight(wavelength: float, footprint: np.ndarray) -> np.ndarray:
    """Anti-aliasing fade: 1 for wavelengths above 4 px of footprint, 0 below 2 px."""
    return np.clip((wavelength / footprint - 2.0) / 2.0, 0.0, 1.0)


def _fbm(lattices, offsets, wavelengths, s, t, footprint) -> np.ndarray:
    """Band-limited fractal noise, zero mean, roughly in [-0.5, 0.5].

    s, t: surface coordinates (m); footprint: the size of a pixel on the surface (m), used to
    fade octaves finer than the pixel grid can carry. Amplitudes fall as wavelength^0.5.
    """
    total = np.zeros_like(s)
    norm = 0.0
    for lattice, (ds, dt), wavelength in zip(lattices, offsets, wavelengths):
        amplitude = wavelength ** 0.5
        noise = _value_noise(lattice, s / wavelength + ds, t / wavelength + dt) - 0.5
        total += amplitude * _octave_weight(wavelength, footprint) * noise
        norm += amplitude
    return total / norm * 2.0


def _soft_band(distance: np.ndarray, half_width: float, footprint: np.ndarray) -> np.ndarray:
    """Coverage in [0, 1] of a band |distance| < half_width by a pixel of size ``footprint``."""
    return np.clip((half_width - np.abs(distance)) / footprint + 0.5, 0.0, 1.0)


def _periodic_band(coordinate, period, start, length, footprint) -> np.ndarray:
    """Coverage of the intervals [start, start + length) repeated every ``period``."""
    phase = np.mod(coordinate - start, period)
    distance = np.minimum(np.abs(phase - length / 2), np.abs(phase - period - length / 2))
    return _soft_band(distance, length / 2, footprint)


# ----------------------------------------------------------------------------- scenes


@dataclass
class Scene:
    """Random parameters of one scene (boxes as rows x0, x1, y_top, z0, z1; metres)."""

    boxes: np.ndarray
    box_colours: np.ndarray
    box_windows: np.ndarray  # per box: spacing_a, spacing_y, window fraction, darkness
    road_half_width: float
    road_colour: np.ndarray
    grass_colour: np.ndarray
    wall_colour: np.ndarray
    sky_colour: np.ndarray
    lattices: list
    offsets: np.ndarray
    skyline: np.ndarray  # (3,) base height, amplitude, wavelength of the skyline


def sample_scene(rng: np.random.Generator, rig: StereoRig) -> Scene:
    """Draw one random scene: 2 to 5 boxes spread over the view, colours, texture lattices."""
    h = rig.camera_height
    n_boxes = int(rng.integers(2, 6))
    half_view = rig.width / 2 / rig.focal  # x / z at the image border
    boxes = []
    for _ in range(n_boxes):
        width, depth = rng.uniform(1.0, 3.5), rng.uniform(1.0, 4.0)
        z0 = rng.uniform(4.0, rig.wall_depth - depth - 1.0)
        xc = rng.uniform(-1.0, 1.0) * half_view * z0
        height = rng.uniform(0.8, 4.0)
        boxes.append((xc - width / 2, xc + width / 2, h - height, z0, z0 + depth))
    colours = rng.uniform(0.15, 0.9, size=(n_boxes, 3))
    windows = np.column_stack([rng.uniform(0.4, 1.5, n_boxes), rng.uniform(0.4, 1.2, n_boxes),
                               rng.uniform(0.3, 0.7, n_boxes), rng.uniform(0.3, 0.8, n_boxes)])
    lattices = [rng.uniform(0.0, 1.0, size=(32, 32)) for _ in range(6)]
    return Scene(
        boxes=np.asarray(boxes, dtype=float),
        box_colours=colours,
        box_windows=windows,
        road_half_width=float(rng.uniform(2.5, 5.0)),
        road_colour=rng.uniform(0.3, 0.5) * np.ones(3) + rng.uniform(-0.03, 0.03, 3),
        grass_colour=np.array([rng.uniform(0.2, 0.45), rng.uniform(0.4, 0.65),
                               rng.uniform(0.1, 0.3)]),
        wall_colour=np.array([rng.uniform(0.15, 0.45), rng.uniform(0.25, 0.5),
                              rng.uniform(0.15, 0.4)]),
        sky_colour=np.array([rng.uniform(0.5, 0.7), rng.uniform(0.65, 0.8),
                             rng.uniform(0.85, 1.0)]),
        lattices=lattices,
        offsets=rng.uniform(0.0, 32.0, size=(6, 2)),
        skyline=np.array([rng.uniform(2.0, 5.0), rng.uniform(1.0, 3.0), rng.uniform(4.0, 12.0)]),
    )


#: Surface ids of a ray hit.
GROUND, WALL, BOX_FRONT, BOX_SIDE, BOX_TOP = range(5)


def _intersect(scene: Scene, rig: StereoRig, camera_x: float, dx, dy):
    """Nearest hit of rays from (camera_x, 0, 0) along (dx, dy, 1).

    Returns depth z (m), the surface id, the box index (-1 if none) and the hit point x, y.
    The ray parameter equals z because the direction's z component is 1.
    """
    depth = np.full(dx.shape, rig.wall_depth)
    surface = np.full(dx.shape, WALL, dtype=np.int64)
    box_index = np.full(dx.shape, -1, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ground = np.where(dy > 0, rig.camera_height / dy, np.inf)
    hit = ground < depth
    depth[hit], surface[hit] = ground[hit], GROUND
    for k, (x0, x1, y0, z0, z1) in enumerate(scene.boxes):
        with np.errstate(divide="ignore", invalid="ignore"):
            tx0, tx1 = (x0 - camera_x) / dx, (x1 - camera_x) / dx
            ty0, ty1 = y0 / dy, rig.camera_height / dy
        txn, txf = np.minimum(tx0, tx1), np.maximum(tx0, tx1)
        tyn, tyf = np.minimum(ty0, ty1), np.maximum(ty0, ty1)
        # Rays parallel to a slab: inside it for every t, or never.
        inside_x = (camera_x > x0) & (camera_x < x1)
        txn = np.where(dx == 0, np.where(inside_x, -np.inf, np.inf), txn)
        txf = np.where(dx == 0, np.where(inside_x, np.inf, -np.inf), txf)
        tyn = np.where(dy == 0, np.where(y0 < 0, -np.inf, np.inf), tyn)
        tyf = np.where(dy == 0, np.where(y0 < 0, np.inf, -np.inf), tyf)
        enter = np.maximum(np.maximum(txn, tyn), z0)
        leave = np.minimum(np.minimum(txf, tyf), z1)
        hit = (enter <= leave) & (enter > 0) & (enter < depth)
        face = np.where(enter == z0, BOX_FRONT, np.where(enter == txn, BOX_SIDE, BOX_TOP))
        depth[hit], surface[hit], box_index[hit] = enter[hit], face[hit], k
    return depth, surface, box_index, camera_x + depth * dx, depth * dy


def _shade(scene: Scene, rig: StereoRig, depth, surface, box_index, x, y) -> np.ndarray:
    """Colour (..., 3) in [0, 1] of the hit points; a function of the 3D point and surface only.

    Pixel footprints for anti-aliasing use the rig's midpoint (x = b / 2), never the camera,
    so both views compute the same colour for the same point.
    """
    rgb = np.zeros(depth.shape + (3,))
    f, h, mid = rig.focal, rig.camera_height, rig.baseline / 2
    lat, off = scene.lattices, scene.offsets
    z = depth

    m = surface == GROUND
    if m.any():
        gx, gz = x[m], z[m]
        fp = np.sqrt(gz / f * gz * gz / (f * h))  # geometric mean of the two directions
        noise = _fbm(lat[:5], off[:5], (6.0, 2.0, 0.7, 0.25, 0.1), gx, gz, fp)
        road = _soft_band(gx, scene.road_half_width, fp)
        asphalt = scene.road_colour[None] * (1 + 0.9 * noise[:, None])
        grass = scene.grass_colour[None] * (1 + 0.9 * noise[:, None])
        colour = road[:, None] * asphalt + (1 - road[:, None]) * grass
        lines = _soft_band(np.abs(gx) - (scene.road_half_width - 0.3), 0.08, fp)
        lines = np.maximum(lines, _soft_band(gx, 0.07, fp) * _periodic_band(gz, 6.0, 0.0, 3.0, fp))
        rgb[m] = (1 - lines[:, None]) * colour + lines[:, None] * 0.9

    m = surface == WALL
    if m.any():
        wx, wy = x[m], y[m]
        fp = np.full(wx.shape, rig.wall_depth / f)
        base, amplitude, wavelength = scene.skyline
        top = -base - amplitude * (_value_noise(lat[5], wx / wavelength, 0.5) - 0.5) * 4
        sky = 1 - _soft_band(wy - top - 50.0, 50.0, fp)  # 1 above the skyline (y < top)
        trees = _fbm(lat[:4], off[:4], (3.0, 1.0, 0.4, 0.15), wx, wy, fp)
        clouds = _fbm(lat[2:5], off[2:5], (8.0, 3.0, 1.0), wx, wy, fp)
        below = scene.wall_colour[None] * (1 + 0.9 * trees[:, None])
        above = scene.sky_colour[None] * (1 + 0.6 * clouds[:, None])
        rgb[m] = sky[:, None] * above + (1 - sky[:, None]) * below

    for face, brightness in ((BOX_FRONT, 1.0), (BOX_SIDE, 0.7), (BOX_TOP, 1.2)):
        m = surface == face
        if not m.any():
            continue
        k = box_index[m]
        bx, by, bz = x[m], y[m], z[m]
        x0, x1, y_top, z0, _ = scene.boxes[k].T
        if face == BOX_FRONT:
            a, b, fp = bx, by, bz / f
        elif face == BOX_SIDE:
            side_x = np.where(np.abs(bx - x0) < np.abs(bx - x1), x0, x1)
            a, b = bz, by
            fp = bz / f * np.maximum(1.0, bz / np.maximum(np.abs(side_x - mid), 1e-3))
        else:
            a, b = bx, bz
            fp = bz / f * np.maximum(1.0, bz / np.maximum(np.abs(y_top), 1e-3))
        spacing_a, spacing_y, fraction, darkness = scene.box_windows[k].T
        noise = _fbm(lat[1:5], off[1:5], (1.5, 0.6, 0.25, 0.1), a + 7.0 * k, b, fp)
        if face == BOX_TOP:
            windows = np.zeros_like(a)
        else:
            along = a - x0 if face == BOX_FRONT else a - z0
            windows = (_periodic_band(along, spacing_a, 0.1, fraction * spacing_a, fp)
                       * _periodic_band(b - y_top, spacing_y, 0.15, fraction * spacing_y, fp))
        colour = scene.box_colours[k] * brightness * (1 + 0.7 * noise[:, None])
        rgb[m] = colour * (1 - darkness[:, None] * windows[:, None])
    return np.clip(rgb, 0.0, 1.0)


def render(scene: Scene, rig: StereoRig, camera_x: float, u, v):
    """Render the camera at (camera_x, 0, 0) at pixel coordinates (u, v) (any shape, px).

    Returns (colour (..., 3) in [0, 1], depth z (...) in metres). Fractional u and v are
    allowed: the colour is that of the exact point seen along that ray.
    """
    u, v = np.broadcast_arrays(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
    dx, dy = (u - rig.cx) / rig.focal, (v - rig.cy) / rig.focal
    depth, surface, box_index, x, y = _intersect(scene, rig, camera_x, dx, dy)
    return _shade(scene, rig, depth, surface, box_index, x, y), depth


def render_pair(scene: Scene, rig: StereoRig):
    """Left and right views (3, H, W) float32 in [0, 1] and disparities (2, H, W) float32.

    Disparity channel 0 is the left view's, channel 1 the right view's, in pixels / (W - 1).
    """
    v, u = np.mgrid[0:rig.height, 0:rig.width].astype(float)
    views, disparities = [], []
    for camera_x in (0.0, rig.baseline):
        colour, depth = render(scene, rig, camera_x, u, v)
        views.append(np.moveaxis(colour, -1, 0).astype(np.float32))
        disparities.append(rig.disparity_fraction(depth).astype(np.float32))
    return views[0], views[1], np.stack(disparities)


def scene_for(seed: int, index: int, rig: StereoRig) -> Scene:
    """The scene of pair ``index`` of the stream ``seed`` (independent of how many are drawn)."""
    return sample_scene(np.random.default_rng([seed, index]), rig)


def make_dataset(count: int, seed: int = TRAIN_SEED, rig: StereoRig | None = None,
                 progress: bool = False) -> dict:
    """``count`` stereo pairs in the format of ``p1/data.npz`` (``p1.stereo_pair``).

    Returns {'left_image': (N, 3, H, W), 'right_image': (N, 3, H, W), 'disparities':
    (N, 2, H, W)}, float32; disparities in pixels / (W - 1), channel 0 left, channel 1 right.
    """
    rig = rig or StereoRig()
    if count < 0:
        raise ValueError(f"count: expected a non-negative number of pairs, got {count}")
    left = np.zeros((count, 3, rig.height, rig.width), np.float32)
    right = np.zeros_like(left)
    disparities = np.zeros((count, 2, rig.height, rig.width), np.float32)
    for i in progress_bar(range(count), desc=f"rendering synthetic stereo pairs (seed {seed})",
                          enabled=progress, leave=False):
        left[i], right[i], disparities[i] = render_pair(scene_for(seed, i, rig), rig)
    return {"left_image": left, "right_image": right, "disparities": disparities}


def visible_in_right(scene: Scene, rig: StereoRig, disparity_left: np.ndarray) -> np.ndarray:
    """Mask (H, W) of left pixels whose point the right camera also sees.

    The point at left pixel (u, v) projects to u - d (W - 1) in the right view; it is visible
    when that column lies inside the image and the right camera's ray there hits the same
    depth (nothing nearer in front of it).
    """
    v, u = np.mgrid[0:rig.height, 0:rig.width].astype(float)
    u_right = u - disparity_left * pixels_per_unit(rig.width)
    _, depth_right = render(scene, rig, rig.baseline, u_right, v)
    depth_left = rig.depth_from_disparity(disparity_left)
    inside = (u_right >= 0) & (u_right <= rig.width - 1)
    return inside & (np.abs(depth_right - depth_left) < 1e-4 * depth_left)
