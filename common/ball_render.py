"""Rendering the red-ball images of problem 4 and writing its three data sets.

Camera frame as everywhere (x right, y down, z forward, metres); a ball of radius
``BALL_RADIUS`` = 0.2 m at camera-frame centre c is ray-traced through K: each pixel
of the ball's bounding box casts 3 x 3 sub-pixel rays d = K⁻¹ (u, v, 1) and the
nearest intersection with the sphere is shaded (ambient + Lambert + Blinn-Phong
highlight). The silhouette is therefore the exact perspective projection of the
sphere: its centroid is ``common.camera.project(c)`` (up to the small off-axis
stretch of a sphere's image, < 1 px here) and its radius f r / sqrt(|c|² - r²) px.

Every image is then corrupted: with probability ``STRIPE_PROBABILITY`` a thin white
occluding stripe (a pole or a wire in front of the ball) crosses the ball, and all
pixels get Gaussian noise of standard deviation ``PIXEL_NOISE`` (on [0, 1]). A
*blank* frame of ``Q4D_data`` is pure white (255): the ball is hidden behind a
white object.

The *volume* of the data sets: the ball centre projects inside ``U_RANGE`` x
``V_RANGE`` pixels (the whole ball stays in view) at depth z in ``Z_RANGE``. That set
is convex (linear constraints for z > 0). Training and test positions are drawn
uniformly in (u, v, z) and back-projected. The 1000-frame trajectory follows the
problem-2 process model from p0 = (0.5, 0, 5) at rest, with one rule that keeps it
inside the volume: the process noise w_t ~ N(0, Q) of a step is redrawn (rejection
sampling) whenever the *rest point* p + dt v / (1 - 0.8) (where the ball would come
to rest if no further noise came) would leave the volume. Since every next
position is a convex combination of the current position and the rest point,
p_{t+1} = 0.8 p_t + 0.2 rest_t, the trajectory never leaves the volume; away from
its walls the noise is exactly the model's.

Each image has its own seed (``SEED``, data-set number, index), so the bytes do not
depend on the number of worker processes, and reruns are byte-identical.
"""

from __future__ import annotations

import struct
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from common import process
from common.camera import CX, CY, FOCAL, HEIGHT, WIDTH
from common.checks import check_shape
from common.io import atomic_path, keep_existing, save_npy
from common.paths import DATA_DIR

#: Radius of the ball (m).
BALL_RADIUS = 0.2
#: Linear RGB albedo of the ball on [0, 1].
BALL_COLOUR = np.array([0.9, 0.08, 0.06], dtype=np.float32)
#: Unit vector from the surface towards the light (upper left, in front of the ball).
LIGHT_DIRECTION = np.array([-0.45, -0.65, -0.6]) / np.linalg.norm([-0.45, -0.65, -0.6])
AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.45, 0.55, 0.35, 30.0
#: Standard deviation of the Gaussian pixel noise, on the [0, 1] intensity scale.
PIXEL_NOISE = 0.05
#: Probability that a thin white stripe partially occludes the ball, and its width (px).
STRIPE_PROBABILITY = 0.3
STRIPE_WIDTH = (2.0, 7.0)
#: The volume of ball centres: pixel ranges of the projected centre and depth (m).
U_RANGE = (50.0, 590.0)
V_RANGE = (50.0, 430.0)
Z_RANGE = (3.5, 7.0)
#: Sub-pixel rays per pixel along each axis (anti-aliasing).
SUPERSAMPLING = 3
#: zlib level of the PNGs (Huffman-only coding; see ``encode_png``).
PNG_COMPRESS_LEVEL = 1
#: Base seed of every data set.
SEED = 2024
#: Data set numbers in the per-image seed.
SET_TRAIN, SET_TEST, SET_TRAJECTORY = 0, 1, 2
#: Data set sizes (CONVENTIONS.md) and the fraction of blank frames in Q4D_data.
TRAIN_SIZE, TEST_SIZE, TRAJECTORY_LENGTH = 1000, 100, 1000
BLANK_PROBABILITY = 0.2
#: Resolution (width, height) of the downsampled copies the detector reads.
DETECTOR_SIZE = (160, 120)


# ----------------------------------------------------------------------------- geometry


def silhouette_ellipse(position) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ball's image, an ellipse: (centre (..., 2) px, semi-major (...), semi-minor (...)).

    For a centre c (..., 3) m at angle theta from the optical axis, subtending the
    half-angle alpha (sin alpha = r / |c|), the extreme rays of the radial plane meet
    the image at radial distances f tan(theta ∓ alpha) from the principal point, so
    the centre lies at f (tan(theta + alpha) + tan(theta - alpha)) / 2 along the radial
    direction (slightly outside project(c)), the semi-major axis is
    f (tan(theta + alpha) - tan(theta - alpha)) / 2 and the semi-minor axis
    f sin(alpha) / sqrt(cos² theta - sin² alpha).
    """
    c = check_shape("position", position, (3,), allow_batch=True)
    distance = np.linalg.norm(c, axis=-1)
    lateral = np.hypot(c[..., 0], c[..., 1])
    theta, alpha = np.arctan2(lateral, c[..., 2]), np.arcsin(BALL_RADIUS / distance)
    radial = 0.5 * FOCAL * (np.tan(theta + alpha) + np.tan(theta - alpha))
    direction = np.where(lateral[..., None] > 0, c[..., :2] / np.maximum(lateral, 1e-12)[..., None],
                         0.0)
    centre = np.array([CX, CY]) + radial[..., None] * direction
    major = 0.5 * FOCAL * (np.tan(theta + alpha) - np.tan(theta - alpha))
    minor = FOCAL * np.sin(alpha) / np.sqrt(np.cos(theta) ** 2 - np.sin(alpha) ** 2)
    return centre, major, minor


def apparent_radius(position) -> np.ndarray:
    """Equivalent radius sqrt(a b) (px) of the ball's elliptic image, centres (..., 3) m.

    Its area is pi a b (``silhouette_ellipse``); on the optical axis it is f tan(alpha),
    close to f r / z, and off axis it grows about as 1 / sqrt(cos theta).
    """
    _, major, minor = silhouette_ellipse(position)
    return np.sqrt(major * minor)


def in_volume(position) -> np.ndarray:
    """Whether camera-frame points (..., 3) lie in the data sets' volume (bool (...))."""
    p = check_shape("position", position, (3,), allow_batch=True)
    z = p[..., 2]
    u = FOCAL * p[..., 0] / np.where(z > 0, z, np.nan) + CX
    v = FOCAL * p[..., 1] / np.where(z > 0, z, np.nan) + CY
    with np.errstate(invalid="ignore"):
        return ((z >= Z_RANGE[0]) & (z <= Z_RANGE[1]) & (u >= U_RANGE[0]) & (u <= U_RANGE[1])
                & (v >= V_RANGE[0]) & (v <= V_RANGE[1]))


def sample_positions(rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` ball centres (count, 3) in metres, uniform in (u, v, z) over the volume."""
    u = rng.uniform(*U_RANGE, count)
    v = rng.uniform(*V_RANGE, count)
    z = rng.uniform(*Z_RANGE, count)
    return np.stack([(u - CX) * z / FOCAL, (v - CY) * z / FOCAL, z], axis=-1)


def sample_trajectory(rng: np.random.Generator, steps: int = TRAJECTORY_LENGTH,
                      initial_state=process.INITIAL_MEAN, max_redraws: int = 10_000) -> np.ndarray:
    """States (steps, 6) of the process model from ``initial_state``, kept in the volume.

    Row 0 is t = 0. x_{t+1} = A x_t + w_t with w_t ~ N(0, Q), where a draw of w_t is
    rejected and redrawn while the rest point p + dt v / (1 - damping) of x_{t+1}
    leaves the volume (see the module docstring: then every position stays inside).
    """
    A = process.system_matrix()
    Q_sqrt = process.gaussian_sqrt(process.process_noise_covariance())
    rest_gain = process.DT / (1.0 - process.VELOCITY_DAMPING)
    states = np.empty((steps, 6))
    states[0] = check_shape("initial_state", initial_state, (6,))
    if not in_volume(states[0, :3] + rest_gain * states[0, 3:]):
        raise ValueError("initial_state: its rest point must lie in the volume")
    for t in range(1, steps):
        mean = A @ states[t - 1]
        for _ in range(max_redraws):
            candidate = mean + Q_sqrt @ rng.standard_normal(6)
            if in_volume(candidate[:3] + rest_gain * candidate[3:]):
                break
        else:
            raise RuntimeError(f"no admissible process noise at step {t}")
        states[t] = candidate
    return states


# ----------------------------------------------------------------------------- rendering


def projected_box(centre) -> tuple[float, float, float, float]:
    """Exact pixel extent (u_min, u_max, v_min, v_max) of the sphere's image (unclipped).

    The extreme rays in the x–z (y–z) plane are the tangents from the camera centre to
    the circle of radius r around (x, z) ((y, z)): angles atan2(x, z) ± asin(r / |(x, z)|).
    """
    c = check_shape("centre", centre, (3,))
    extents = []
    for lateral, principal in ((c[0], CX), (c[1], CY)):
        mid, spread = np.arctan2(lateral, c[2]), np.arcsin(BALL_RADIUS / np.hypot(lateral, c[2]))
        extents += [FOCAL * np.tan(mid - spread) + principal,
                    FOCAL * np.tan(mid + spread) + principal]
    return tuple(extents)


def _sphere_patch(centre: np.ndarray, u0: int, v0: int, width: int, height: int):
    """Shaded colour (h, w, 3) and coverage (h, w) of the ball over a pixel box.

    The box's top-left pixel centre is (u0, v0). Coverage is the fraction of the
    SUPERSAMPLING² sub-pixel rays hitting the sphere; the colour averages the hits.
    A ray d = (dx, dy, 1) hits where |t d - c|² = r² has a root: (d·c)² >= |d|² (|c|² - r²).
    """
    s = SUPERSAMPLING
    offsets = (np.arange(s) + 0.5) / s - 0.5
    dx = ((u0 + np.arange(width)[:, None] + offsets[None, :]).ravel() - CX) / FOCAL
    dy = ((v0 + np.arange(height)[:, None] + offsets[None, :]).ravel() - CY) / FOCAL
    k = centre @ centre - BALL_RADIUS**2
    a = dy[:, None] ** 2 + (dx[None, :] ** 2 + 1.0)  # (h s, w s)
    b = (centre[1] * dy)[:, None] + (centre[0] * dx + centre[2])[None, :]
    disc = b**2 - a * k
    hit = disc >= 0
    rows, cols = np.nonzero(hit)
    d = np.stack([dx[cols], dy[rows], np.ones(len(rows))], axis=-1)  # hit rays only
    a_hit = a[rows, cols]
    t = (b[rows, cols] - np.sqrt(disc[rows, cols])) / a_hit
    normal = (t[:, None] * d - centre) / BALL_RADIUS
    half = LIGHT_DIRECTION - d / np.sqrt(a_hit)[:, None]
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    lambert = np.clip(normal @ LIGHT_DIRECTION, 0.0, None)
    highlight = np.clip(np.einsum("ij,ij->i", normal, half), 0.0, None) ** SHININESS
    shade = np.zeros(hit.shape + (3,))
    shade[rows, cols] = np.clip(BALL_COLOUR * (AMBIENT + DIFFUSE * lambert)[:, None]
                                + SPECULAR * highlight[:, None], 0.0, 1.0)
    colour = shade.reshape(height, s, width, s, 3).sum(axis=(1, 3))
    coverage = hit.reshape(height, s, width, s).sum(axis=(1, 3)).astype(float)
    colour = colour / np.maximum(coverage, 1.0)[..., None]
    return colour, coverage / s**2


def render_ball(position, rng: np.random.Generator, *, noise: float = PIXEL_NOISE,
                stripe_probability: float = STRIPE_PROBABILITY) -> np.ndarray:
    """Render the ball centred at camera-frame ``position`` (3,) m: uint8 RGB (480, 640, 3).

    White background, shaded red ball seen through K, then (with ``rng``) an optional
    thin white occluding stripe across the ball and Gaussian pixel noise of std
    ``noise`` on [0, 1]. Parts of the ball outside the image are cut off.
    """
    c = check_shape("position", position, (3,))
    if c[2] <= BALL_RADIUS:
        raise ValueError(f"position: expected the ball in front of the camera, got z = {c[2]}")
    image = np.ones((HEIGHT, WIDTH, 3), dtype=np.float32)
    u_c, v_c = FOCAL * c[0] / c[2] + CX, FOCAL * c[1] / c[2] + CY
    u_lo, u_hi, v_lo, v_hi = projected_box(c)
    u0, u1 = max(int(np.floor(u_lo)) - 1, 0), min(int(np.ceil(u_hi)) + 1, WIDTH - 1)
    v0, v1 = max(int(np.floor(v_lo)) - 1, 0), min(int(np.ceil(v_hi)) + 1, HEIGHT - 1)
    draw_stripe = rng.random() < stripe_probability
    if u1 >= u0 and v1 >= v0:
        colour, coverage = _sphere_patch(c, u0, v0, u1 - u0 + 1, v1 - v0 + 1)
        if draw_stripe:
            radius_px = apparent_radius(c)
            angle = rng.uniform(0.0, np.pi)
            offset = rng.uniform(-radius_px, radius_px)
            width = rng.uniform(*STRIPE_WIDTH)
            vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
            distance = (uu - u_c) * np.sin(angle) - (vv - v_c) * np.cos(angle) - offset
            coverage = coverage * np.clip(np.abs(distance) - width / 2 + 0.5, 0.0, 1.0)
        patch = image[v0:v1 + 1, u0:u1 + 1]
        patch[:] = (1.0 - coverage[..., None]) + coverage[..., None] * colour
    if noise > 0:
        image += noise * rng.standard_normal(image.shape, dtype=np.float32)
    return to_uint8(image)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Intensities on [0, 1] (any shape) to uint8, clipped and rounded."""
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def blank_image() -> np.ndarray:
    """A pure white frame (480, 640, 3) uint8: the ball hidden behind a white object."""
    return np.full((HEIGHT, WIDTH, 3), 255, dtype=np.uint8)


def downsample(image: np.ndarray, size: tuple[int, int] = DETECTOR_SIZE) -> np.ndarray:
    """Box-average a uint8 image (480, 640, 3) to (height, width, 3) uint8 (PIL ``reduce``).

    ``size`` = (width, height) must divide 640 x 480 by the same integer factor; each
    output pixel is the rounded mean of a factor x factor block.
    """
    width, height = size
    factor = WIDTH // width
    if width * factor != WIDTH or height * factor != HEIGHT:
        raise ValueError(f"size: expected (640, 480) divided by an integer, got {size}")
    check_shape("image", image, (HEIGHT, WIDTH, 3))
    return np.asarray(Image.fromarray(np.asarray(image, dtype=np.uint8)).reduce(factor))


def image_seed(set_number: int, index: int) -> np.random.Generator:
    """The generator of one image: seeded by (SEED, set_number, index)."""
    return np.random.default_rng([SEED, set_number, index])


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 RGB image (H, W, 3): filter type None, zlib Huffman-only.

    Pixel noise makes PNG's prediction filters and LZ77 matching useless, so this
    minimal encoder (IHDR, one IDAT, IEND; PNG spec, ISO/IEC 15948) is both smaller
    and about three times faster than PIL's default, and its bytes are deterministic.
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width = image.shape[:2]
    check_shape("image", image, (height, width, 3))
    raw = np.zeros((height, 1 + 3 * width), dtype=np.uint8)  # leading 0: filter None
    raw[:, 1:] = image.reshape(height, -1)
    compressor = zlib.compressobj(PNG_COMPRESS_LEVEL, zlib.DEFLATED, 15, 9, zlib.Z_HUFFMAN_ONLY)
    data = compressor.compress(raw.tobytes()) + compressor.flush()

    def chunk(tag: bytes, payload: bytes) -> bytes:
        crc = zlib.crc32(tag + payload) & 0xFFFFFFFF
        return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", data)
            + chunk(b"IEND", b""))


def write_png(path: Path, image: np.ndarray, force: bool = False) -> None:
    """Write a uint8 RGB image (H, W, 3) as PNG (``encode_png``) atomically."""
    with atomic_path(path, force) as tmp:
        Path(tmp).write_bytes(encode_png(image))


def read_png(path: Path) -> np.ndarray:
    """Read an RGB PNG as uint8 (H, W, 3)."""
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


# ----------------------------------------------------------------------------- data sets


def _render_job(job):
    """Worker: render (or blank, or copy) one frame, write it, return its downsampled copy."""
    path, position, set_number, index, blank, source = job
    if source is not None and not blank:
        # Jobs exist only for missing files or under --force, so replacing is intended.
        with atomic_path(Path(path), force=True) as tmp:
            Path(tmp).write_bytes(Path(source).read_bytes())
        return downsample(read_png(Path(path)))
    image = blank_image() if blank else render_ball(position, image_seed(set_number, index))
    write_png(Path(path), image, force=True)
    return downsample(image)


def _run_jobs(jobs, description: str, workers: int) -> np.ndarray:
    """Render ``jobs`` (in order) with ``workers`` processes; stack the small copies."""
    if workers > 1 and len(jobs) > 50:
        with ProcessPoolExecutor(workers) as pool:
            small = list(tqdm(pool.map(_render_job, jobs, chunksize=16), total=len(jobs),
                              desc=description, unit="img"))
    else:
        small = [_render_job(job) for job in tqdm(jobs, desc=description, unit="img")]
    return np.stack(small)


def cache_path(folder: Path, name: str, size: tuple[int, int] = DETECTOR_SIZE) -> Path:
    """Path of the downsampled uint8 copy (N, h, w, 3) of a folder's images."""
    return Path(folder) / f"cache_{name}_{size[0]}x{size[1]}.npy"


def dataset_layout(data_dir: Path = DATA_DIR) -> dict:
    """The files of problem 4 (CONVENTIONS.md): name -> (image paths, positions path, cache).

    Names: "train", "test" (Q4A_data), "B" (Q4B_data), "D" (Q4D_data).
    """
    data_dir = Path(data_dir)
    a, b, d = data_dir / "Q4A_data", data_dir / "Q4B_data", data_dir / "Q4D_data"
    return {
        "train": ([a / "training_set" / f"img_{i:03d}_train.png" for i in range(TRAIN_SIZE)],
                  a / "Q4A_positions_train.npy", cache_path(a, "train")),
        "test": ([a / "testing_set" / f"img_{i:03d}_test.png" for i in range(TEST_SIZE)],
                 a / "Q4A_positions_test.npy", cache_path(a, "test")),
        "B": ([b / f"img_{i:03d}.png" for i in range(TRAJECTORY_LENGTH)],
              b / "Q4B_positions_gt.npy", cache_path(b, "B")),
        "D": ([d / f"img_{i:03d}.png" for i in range(TRAJECTORY_LENGTH)],
              d / "Q4D_positions_gt.npy", cache_path(d, "D")),
    }


def blank_frames(steps: int = TRAJECTORY_LENGTH) -> np.ndarray:
    """Which frames (steps,) of Q4D_data are blank: Bernoulli(BLANK_PROBABILITY); t = 0 never."""
    blank = np.random.default_rng([SEED, SET_TRAJECTORY, 10**6]).random(steps) < BLANK_PROBABILITY
    blank[0] = False
    return blank


def blank_mask_path(data_dir: Path = DATA_DIR) -> Path:
    """Where the known blank-frame mask (1000,) bool of Q4D_data is stored."""
    return Path(data_dir) / "Q4D_data" / "Q4D_blank.npy"


def generate_datasets(force: bool = False, data_dir: Path = DATA_DIR,
                      workers: int | None = None) -> None:
    """Render Q4A_data (train, test), Q4B_data and Q4D_data under ``data_dir``.

    A data set whose positions file and images all exist is kept unless ``force``.
    Writes, besides CONVENTIONS.md's files, the downsampled caches (``cache_path``)
    and Q4D_data/Q4D_blank.npy (the blank-frame mask, for the rejection's scores).
    ``workers``: rendering processes, by default the free cores (``free_cpu_threads``).
    """
    if workers is None:
        from common.device import free_cpu_threads

        workers = free_cpu_threads()  # the images are the same for any number of workers
    layout = dataset_layout(data_dir)
    positions = {
        "train": sample_positions(np.random.default_rng([SEED, SET_TRAIN]), TRAIN_SIZE),
        "test": sample_positions(np.random.default_rng([SEED, SET_TEST]), TEST_SIZE),
    }
    trajectory = sample_trajectory(np.random.default_rng([SEED, SET_TRAJECTORY]))[:, :3]
    positions["B"] = positions["D"] = trajectory
    blank = blank_frames()
    set_numbers = {"train": SET_TRAIN, "test": SET_TEST, "B": SET_TRAJECTORY, "D": SET_TRAJECTORY}
    for name, (paths, positions_path, cache) in layout.items():
        todo = [i for i, p in enumerate(paths) if force or not p.exists()]
        if not todo and cache.exists() and keep_existing(positions_path, force):
            continue
        if len(todo) < len(paths):
            print(f"  {positions_path.parent.name} ({name}): keeping {len(paths) - len(todo)} "
                  "existing images (pass --force to re-render them)", flush=True)
        is_blank = blank if name == "D" else np.zeros(len(paths), dtype=bool)
        # Q4D's visible frames are Q4B's (the same seeds give the same bytes): copy them.
        sources = layout["B"][0] if name == "D" else [None] * len(paths)
        jobs = [(str(paths[i]), positions[name][i], set_numbers[name], i, bool(is_blank[i]),
                 None if sources[i] is None or not sources[i].exists() else str(sources[i]))
                for i in todo]
        rendered = dict(zip(todo, _run_jobs(jobs, f"rendering {positions_path.parent.name} "
                                                  f"({name})", workers))) if todo else {}
        small = np.stack([rendered[i] if i in rendered else downsample(read_png(paths[i]))
                          for i in range(len(paths))])
        save_npy(cache, small, force=True)  # derived from the images: always refreshed
        if name == "D" and not keep_existing(blank_mask_path(data_dir), force):
            save_npy(blank_mask_path(data_dir), blank, force=True)
        if not keep_existing(positions_path, force):
            save_npy(positions_path, positions[name].astype(np.float64), force=True)
