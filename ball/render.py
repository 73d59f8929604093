"""Rendering the red-ball images of problem 4: the frames, the trajectory and its blank runs,
and the ray-traced ball.

The images copy what was measured on the course's own files (``ball.stats.COURSE``): 640 x 480
RGB PNG, background exactly (255, 255, 255) with no pixel noise, a red ball of radius
``BALL_RADIUS`` = 0.2 m shaded darker toward its limb, about 200 distinct colours per
image and a *clearly red* radius of about 90 / z px (the geometric radius is
f r / z = 100 / z px).

Two frames. Rendering is in the camera frame (x right, y down, z forward, metres): a
ball at camera-frame centre c is ray-traced through K, each pixel of its bounding box
casting ``SUPERSAMPLING`` x ``SUPERSAMPLING`` sub-pixel rays d = K⁻¹ (u, v, 1); the
silhouette is the exact perspective projection of the sphere (centroid
``common.camera.project(c)`` up to the < 1 px off-axis stretch, ``silhouette_ellipse``).
The *labels* written to the positions files follow the course: u = 320 + 500 x / z but
v = 240 - 500 y / z, i.e. the label's y points UP the image. ``label_to_camera`` (y
negated, its own inverse) converts; every sampled position and the trajectory live in
label coordinates and are converted just before rendering.

Shading (no light direction, no ambient white, no highlight): a hit point whose normal
makes the angle acos(mu) with the ray back to the camera gets ``BALL_COLOUR`` = pure red
times ``shade(mu)``: 1 (saturated, (255, 0, 0) exactly) for mu >= ``SHADE_FULL_MU``, a
linear ramp down to ``SHADE_RAMP_END`` at mu = ``SHADE_RIM_MU``, and a flat dark rim
``SHADE_RIM`` beyond, out to the limb. Green and blue are 0 wherever the ball covers a
pixel wholly. Anti-aliasing is a separable tent filter of radius ``FILTER_REACH`` = 1 px
(bilinear reconstruction) over ``SUPERSAMPLING``² sub-pixel rays per pixel, so the rim
blends into white over about 2 px. The four shade constants are fitted to the course's
radial profile (``ball.stats.COURSE["profile"]``: mean colour per ring of r / R, R the
full radius sqrt(non-white area / pi) fitted as k / z, ``ball.stats.measure_images``).
The full radius is k ~ 106 / z px rather than f r / z = 100 / z because the filter's
footprint reaches ~1 px past the silhouette (a least-squares k of 100 / z + c over z
uniform in [4, 9] m is 100 + 5.8 c) and off-axis balls stretch by a few per cent; the
silhouette itself stays the exact image of the 0.2 m sphere, and the filter keeps its
area (a normalised kernel conserves coverage). A pixel is *clearly red*
(``ball.stats.clearly_red``) when its red excess R - max(G, B) is at least
``CLEARLY_RED_EXCESS`` = 128 of 255; the dark rim (``SHADE_RIM`` < 128 / 255) and the
anti-aliased edge fall below it, so the clearly red radius is about 90 / z px. Measured
numbers (ours against the course's): tests/test_p4_render.py and the figure
"4_render_vs_course".
Noise (``PIXEL_NOISE``) and thin white occluding stripes (``STRIPE_PROBABILITY``) are
options of ``render_ball``, off by default (the course's images have neither).

Data sets (``dataset_layout``, the course's layout): Q4A training and test positions
uniform in x, y in [-3, 3] m and z in [4, 9] m (label frame; some balls are partly or
wholly out of view: the course's data are so). Q4B and Q4D share one 1000-step
trajectory of the process model (``common.process``: A, Q) from p0 = (0.5, 0, 5) at rest
(label frame), row 0 is t = 0, *never bent*: trajectory k of the seed sequence
(``SEED``, ``SET_TRAJECTORY``, k), k = 0, 1, 2, ..., is the pure simulation, and the
first k whose every frame has z in ``Z_RANGE`` and the whole ball in view
(``trajectory_admissible``) is taken (k = 285 for 1000 frames; 34 of the first 4000
pure trajectories, 0.85 %, stay in view that long). Q4D's frames are Q4B's except
``BLANK_FRAME_COUNT`` = 223 pure white ones in ``BLANK_RUN_COUNT`` = 33 runs of 1 to 14
frames at seeded random, non-adjacent places, frame 0 visible
(``planned_blank_frames``). No file says which frames are blank: ``ball.dataset.blank_frames``
reads it from the images.

Bytes are deterministic: every random draw comes from a fixed seed, each image is
rendered on its own, independent of the number of worker processes.

The files (PNGs, the course's layout, the caches) are ``ball.dataset``'s; the worker
processes ``ball.pool``'s.
"""

from __future__ import annotations

import functools

import numpy as np
from PIL import Image

from common import process
from common.camera import CAMERA, HEIGHT, WIDTH, project, sphere_extent
from common.camera import silhouette_ellipse as sphere_ellipse
from common.checks import check_shape

#: Radius of the ball (m).
BALL_RADIUS = 0.2
#: RGB colour of the ball on [0, 1] where it is saturated: pure red (G = B = 0 on the ball).
BALL_COLOUR = np.array([1.0, 0.0, 0.0])
#: The shade profile over mu, the cosine between a surface normal and the ray back to the
#: camera (``shade``): saturated for mu >= SHADE_FULL_MU, a linear ramp down to
#: SHADE_RAMP_END at SHADE_RIM_MU, a flat dark rim SHADE_RIM below it (fitted to the
#: course's measured ring profile, ``ball.stats.COURSE["profile"]``).
SHADE_FULL_MU, SHADE_RIM_MU = 0.715, 0.43
SHADE_RAMP_END, SHADE_RIM = 0.66, 0.47
#: The clearly red threshold on R - max(G, B) (of 255) that the tuning uses.
CLEARLY_RED_EXCESS = 128
#: Options (off by default): Gaussian pixel noise std on [0, 1], stripe probability and width.
PIXEL_NOISE = 0.05
STRIPE_PROBABILITY = 0.3
STRIPE_WIDTH = (2.0, 7.0)
#: Q4A positions: uniform in this box of the label frame (m): x, y, z ranges.
POSITION_RANGE = ((-3.0, 3.0), (-3.0, 3.0), (4.0, 9.0))
#: Depth range (m) every frame of the trajectory must stay in.
Z_RANGE = (4.0, 9.0)
#: The label frame's y axis is the camera's times this sign (the course's labels point up).
LABEL_Y_SIGN = -1.0
#: x_0 of the trajectory in the label frame: p0 = (0.5, 0, 5) m at rest.
INITIAL_LABEL_STATE = process.INITIAL_MEAN.copy()
#: Sub-pixel rays per pixel along each axis (anti-aliasing).
SUPERSAMPLING = 3
#: Radius (px) of the separable tent filter that anti-aliases (a pixel sees +-1 px).
FILTER_REACH = 1
#: Base seed of every data set, and the data set numbers in the seeds.
SEED = 2024
SET_TRAIN, SET_TEST, SET_TRAJECTORY = 0, 1, 2
#: Data set sizes, the course's: training and test images (Q4A), trajectory frames.
TRAIN_SIZE, TEST_SIZE, TRAJECTORY_LENGTH = 1000, 100, 1000
#: Q4D's blank frames: this many, in this many runs, each of length in BLANK_RUN_LENGTHS.
BLANK_FRAME_COUNT, BLANK_RUN_COUNT, BLANK_RUN_LENGTHS = 223, 33, (1, 14)
#: Resolution (width, height) of the downsampled copies the detector reads.
DETECTOR_SIZE = (160, 120)
#: How many seeds of the trajectory sequence are tried before giving up.
MAX_TRAJECTORY_SEEDS = 100_000


# ----------------------------------------------------------------------------- frames


def label_to_camera(positions) -> np.ndarray:
    """Camera-frame points (..., 3) (y down) of label-frame points (..., 3) (y up), metres.

    The course's labels satisfy u = 320 + 500 x / z, v = 240 - 500 y / z: y is negated.
    The map is its own inverse: it also converts camera-frame positions to labels.
    """
    p = check_shape("positions", positions, (3,), allow_batch=True).copy()
    p[..., 1] *= LABEL_Y_SIGN
    return p


# ----------------------------------------------------------------------------- geometry


def silhouette_ellipse(position) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ball's image through K, an ellipse: (centre (..., 2) px, semi-major (...),
    semi-minor (...)) of camera-frame centres (..., 3) m (``common.camera.silhouette_ellipse``
    with the radius ``BALL_RADIUS``)."""
    return sphere_ellipse(check_shape("position", position, (3,), allow_batch=True), BALL_RADIUS)


def apparent_radius(position) -> np.ndarray:
    """Equivalent radius sqrt(a b) (px) of the ball's elliptic image, camera-frame (..., 3) m.

    Its area is pi a b (``silhouette_ellipse``); on the optical axis it is f tan(alpha),
    close to f r / z, and off axis it grows about as 1 / sqrt(cos theta).
    """
    _, major, minor = silhouette_ellipse(position)
    return np.sqrt(major * minor)


def image_extent(position) -> np.ndarray:
    """Exact pixel extent (..., 4) = (u_min, u_max, v_min, v_max) of the ball's image
    through K, camera-frame centres (..., 3) m, z > r (``common.camera.sphere_extent``)."""
    return sphere_extent(check_shape("position", position, (3,), allow_batch=True), BALL_RADIUS)


def projected_box(centre) -> tuple[float, float, float, float]:
    """``image_extent`` of one camera-frame centre (3,) as a tuple (u_min, u_max, v_min, v_max)."""
    return tuple(float(e) for e in image_extent(check_shape("centre", centre, (3,))))


def in_view(position) -> np.ndarray:
    """Whether the whole ball's image lies inside the 640 x 480 image (bool (...)).

    Camera-frame centres (..., 3) m; the image spans [-0.5, 639.5] x [-0.5, 479.5] px
    (pixel centres at integers). A ball behind or at the camera is not in view.
    """
    c = check_shape("position", position, (3,), allow_batch=True)
    with np.errstate(invalid="ignore"):
        e = image_extent(np.where(c[..., 2:3] > BALL_RADIUS, c, np.nan))
        return ((e[..., 0] >= -0.5) & (e[..., 1] <= WIDTH - 0.5)
                & (e[..., 2] >= -0.5) & (e[..., 3] <= HEIGHT - 0.5))


def in_volume(position) -> np.ndarray:
    """Whether camera-frame centres (..., 3) have z in ``Z_RANGE`` and the whole ball in view."""
    c = check_shape("position", position, (3,), allow_batch=True)
    return (c[..., 2] >= Z_RANGE[0]) & (c[..., 2] <= Z_RANGE[1]) & in_view(c)


def sample_positions(rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` label-frame ball centres (count, 3) m, uniform in ``POSITION_RANGE``.

    x, y in [-3, 3] m and z in [4, 9] m, drawn as x, y, z columns in that order
    (``rng.uniform`` three times). Some balls are partly or wholly out of view.
    """
    return np.stack([rng.uniform(lo, hi, count) for lo, hi in POSITION_RANGE], axis=-1)


# ----------------------------------------------------------------------------- trajectory


def simulate_trajectory(rng: np.random.Generator, steps: int = TRAJECTORY_LENGTH,
                        initial_state=INITIAL_LABEL_STATE) -> np.ndarray:
    """States (steps, 6) of the pure process model, row 0 = ``initial_state`` (t = 0).

    x_t = A x_{t-1} + w_t for t = 1..steps-1, A = ``process.system_matrix()``, w_t =
    (0, 0, 0, sqrt(q) n_t) with n_t the rows of ``rng.standard_normal((steps - 1, 3))`` and
    q the velocity variance of ``process.process_noise_covariance()`` (0.05): w_t ~ N(0, Q).
    Nothing is rejected or redrawn. Frame: that of ``initial_state`` (label frame here).
    """
    if steps < 1:
        raise ValueError(f"steps: expected at least 1, got {steps}")
    A = process.system_matrix()
    q = np.diag(process.process_noise_covariance())[3:]
    states = np.empty((steps, 6))
    states[0] = check_shape("initial_state", initial_state, (6,))
    noise = rng.standard_normal((steps - 1, 3)) * np.sqrt(q)
    for t in range(1, steps):
        states[t] = A @ states[t - 1]
        states[t, 3:] += noise[t - 1]
    return states


def trajectory_rng(index: int) -> np.random.Generator:
    """Generator of trajectory ``index`` of the seed sequence (SEED, SET_TRAJECTORY, index)."""
    return np.random.default_rng([SEED, SET_TRAJECTORY, index])


def trajectory_admissible(label_states) -> bool:
    """The acceptance rule for a whole trajectory (states (T, 6), label frame).

    True when every frame has z in ``Z_RANGE`` and the whole ball in view (``in_volume`` of
    its camera-frame position). Only whole trajectories are accepted or rejected.
    """
    states = check_shape("label_states", label_states, (None, 6))
    return bool(in_volume(label_to_camera(states[:, :3])).all())


@functools.lru_cache(maxsize=8)
def _chosen_trajectory(steps: int) -> tuple[np.ndarray, int]:
    for index in range(MAX_TRAJECTORY_SEEDS):
        states = simulate_trajectory(trajectory_rng(index), steps)
        if trajectory_admissible(states):
            states.setflags(write=False)
            return states, index
    raise RuntimeError(f"no admissible trajectory among the first {MAX_TRAJECTORY_SEEDS} seeds")


def sample_trajectory(steps: int = TRAJECTORY_LENGTH) -> tuple[np.ndarray, int]:
    """(label-frame states (steps, 6), seed index k) of the Q4B / Q4D trajectory.

    The first k = 0, 1, 2, ... whose pure process-model simulation
    ``simulate_trajectory(trajectory_rng(k), steps)`` from p0 = (0.5, 0, 5) at rest is
    ``trajectory_admissible`` (z in [4, 9] m and the whole ball in view in every frame).
    """
    states, index = _chosen_trajectory(int(steps))
    return states.copy(), index


# ----------------------------------------------------------------------------- blank frames


def blank_run_lengths(rng: np.random.Generator, total: int = BLANK_FRAME_COUNT,
                      runs: int = BLANK_RUN_COUNT, lengths=BLANK_RUN_LENGTHS,
                      max_batches: int = 1000) -> np.ndarray:
    """``runs`` integer run lengths (runs,) in [lengths[0], lengths[1]] summing to ``total``.

    Rejection sampling: batches of 4096 rows of independent uniform lengths are drawn and
    the first row that sums to ``total`` and reaches both the shortest and the longest
    length (the course's runs span exactly 1 to 14) is returned; slow for totals near the
    extremes (``RuntimeError`` after ``max_batches``). Raises ``ValueError`` for an
    impossible total.
    """
    lo, hi, runs, total = int(lengths[0]), int(lengths[1]), int(runs), int(total)
    if runs < 1 or lo < 1 or hi < lo:
        raise ValueError(f"runs, lengths: expected runs >= 1 and 1 <= lengths[0] <= lengths[1], "
                         f"got {runs} and {tuple(lengths)}")
    if runs == 1:
        if not lo <= total <= hi:
            raise ValueError(f"total: expected one run of {lo} to {hi} frames, got {total}")
        return np.array([total])
    least, most = (runs - 1) * lo + hi, lo + (runs - 1) * hi  # one run of each extreme length
    if not least <= total <= most:
        raise ValueError(f"total: expected {least} to {most} frames for {runs} runs of {lo} to "
                         f"{hi} reaching both, got {total}")
    for _ in range(max_batches):
        draws = rng.integers(lo, hi + 1, size=(4096, runs))
        good = ((draws.sum(axis=1) == total) & (draws.min(axis=1) == lo)
                & (draws.max(axis=1) == hi))
        if good.any():
            return draws[np.argmax(good)]
    raise RuntimeError(f"no run lengths found in {max_batches} batches")


def planned_blank_frames(steps: int = TRAJECTORY_LENGTH) -> np.ndarray:
    """Which frames (steps,) bool of Q4D_data are rendered blank (pure white).

    ``BLANK_RUN_COUNT`` runs with ``blank_run_lengths`` (seed [SEED, SET_TRAJECTORY, 10**6])
    summing to ``BLANK_FRAME_COUNT``, in that order, are
    separated by visible gaps: frame 0 and at least one frame between two runs are visible,
    and the 34 gaps (the last may be empty) are a uniformly random composition of the
    visible frames (stars and bars). So there are exactly that many runs.
    """
    rng = np.random.default_rng([SEED, SET_TRAJECTORY, 10**6])
    lengths = blank_run_lengths(rng, BLANK_FRAME_COUNT, BLANK_RUN_COUNT, BLANK_RUN_LENGTHS)
    runs = len(lengths)
    visible = steps - int(lengths.sum())
    spare = visible - runs  # each of the runs gaps before a run needs one visible frame
    if spare < 0:
        raise ValueError(f"steps: expected at least {runs + lengths.sum()}, got {steps}")
    # Stars and bars: gaps g_0..g_runs >= 0 summing to `spare`, uniformly.
    bars = np.sort(rng.choice(spare + runs, size=runs, replace=False))
    gaps = np.diff(np.concatenate([[-1], bars, [spare + runs]])) - 1
    blank = np.zeros(steps, dtype=bool)
    t = 0
    for gap, length in zip(gaps[:-1], lengths):
        t += gap + 1
        blank[t:t + length] = True
        t += length
    return blank


def blank_runs(blank) -> list[tuple[int, int]]:
    """(start, length) of each run of True in a bool array (N,), in order."""
    b = np.concatenate([[False], np.asarray(blank, dtype=bool), [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(b))
    return [(int(s), int(e - s)) for s, e in zip(edges[::2], edges[1::2])]


# ----------------------------------------------------------------------------- rendering


def shade(mu) -> np.ndarray:
    """Shade factor (...) on [0, 1] of surface points with cosine mu (...) to the camera.

    1 for mu >= ``SHADE_FULL_MU`` (saturated), linear from 1 down to ``SHADE_RAMP_END``
    as mu falls to ``SHADE_RIM_MU``, and ``SHADE_RIM`` (the dark rim) below it.
    """
    mu = np.asarray(mu, dtype=float)
    ramp = SHADE_RAMP_END + (1.0 - SHADE_RAMP_END) * (mu - SHADE_RIM_MU) / (
        SHADE_FULL_MU - SHADE_RIM_MU)
    return np.where(mu >= SHADE_RIM_MU, np.clip(ramp, 0.0, 1.0), SHADE_RIM)


def _tent_weights(s: int = SUPERSAMPLING, reach: int = FILTER_REACH) -> np.ndarray:
    """Weights (2 reach s,) of the 1-D tent filter at the sub-ray offsets (k + 1/2) / s -
    reach px from a pixel centre, summing to 1."""
    offsets = (np.arange(2 * reach * s) + 0.5) / s - reach
    weights = 1.0 - np.abs(offsets) / reach
    return weights / weights.sum()


def _filter_rows_cols(samples: np.ndarray, width: int, height: int) -> np.ndarray:
    """Tent-filter sub-ray samples (H', W', ...) to pixels (height, width, ...): pixel (j, i)
    weighs the 2 reach s x 2 reach s samples starting at (j s, i s)."""
    s, weights = SUPERSAMPLING, _tent_weights()
    window = len(weights)
    cols = np.lib.stride_tricks.sliding_window_view(samples, window, axis=1)[:, ::s][:, :width]
    cols = np.tensordot(cols, weights, axes=([-1], [0]))
    rows = np.lib.stride_tricks.sliding_window_view(cols, window, axis=0)[::s][:height]
    return np.tensordot(rows, weights, axes=([-1], [0]))


def _sphere_patch(centre: np.ndarray, u0: int, v0: int, width: int, height: int):
    """Shaded colour (h, w, 3) and coverage (h, w) of the ball over a pixel box.

    Camera-frame centre (3,) m. The box's top-left pixel centre is (u0, v0). Sub-pixel
    rays are cast on a grid of spacing 1 / SUPERSAMPLING px; a pixel's coverage is the
    tent-weighted (``_tent_weights``, radius FILTER_REACH px) fraction of the rays about
    it that hit the sphere, its colour the same weighted mean over the hits. A ray
    d = (dx, dy, 1) hits where |t d - c|² = r² has a root: (d·c)² >= |d|² (|c|² - r²); the
    colour is BALL_COLOUR shade(mu) with mu = n · (-d / |d|) at the nearest hit.
    """
    s, reach = SUPERSAMPLING, FILTER_REACH
    # One shared grid: pixel i's rays are samples i s .. i s + 2 reach s - 1.
    us = u0 - reach + (np.arange((width - 1) * s + 2 * reach * s) + 0.5) / s
    vs = v0 - reach + (np.arange((height - 1) * s + 2 * reach * s) + 0.5) / s
    dx, dy = CAMERA.back_project(us, vs, 1.0)  # the rays (dx, dy, 1) through the sub-pixels
    k = centre @ centre - BALL_RADIUS**2
    a = dy[:, None] ** 2 + (dx[None, :] ** 2 + 1.0)  # (H', W') = |d|²
    b = (centre[1] * dy)[:, None] + (centre[0] * dx + centre[2])[None, :]  # d · c
    disc = b**2 - a * k
    hit = disc >= 0
    # n · (-d/|d|) = (d·c - t |d|²) / (r |d|) with t = (b - sqrt(disc)) / a: sqrt(disc) / (r |d|).
    mu = np.where(hit, np.sqrt(np.clip(disc, 0.0, None) / a) / BALL_RADIUS, 0.0)
    shaded = np.where(hit, shade(np.clip(mu, 0.0, 1.0)), 0.0)
    coverage = _filter_rows_cols(hit.astype(float), width, height)
    colour = _filter_rows_cols(shaded, width, height)[..., None] * BALL_COLOUR
    colour = colour / np.maximum(coverage, 1e-12)[..., None]
    return colour, coverage


def render_ball(position, rng: np.random.Generator | None = None, *, noise: float = 0.0,
                stripe_probability: float = 0.0) -> np.ndarray:
    """Render the ball centred at CAMERA-frame ``position`` (3,) m: uint8 RGB (480, 640, 3).

    The default is the course's look: white (255, 255, 255) background, a red ball seen
    through K (saturated core, darker ramp, dark rim: ``shade``), nothing else, and no
    random draw (``rng`` unused). Options, each
    drawing from ``rng``: a thin white occluding stripe across the ball with probability
    ``stripe_probability`` and Gaussian pixel noise of std ``noise`` on [0, 1]
    (``PIXEL_NOISE``, ``STRIPE_PROBABILITY`` are the old defaults). Parts of the ball
    outside the image are cut off. For a label-frame position use ``label_to_camera``.
    """
    c = check_shape("position", position, (3,))
    if not np.isfinite(c).all() or c[2] <= BALL_RADIUS:
        raise ValueError(f"position: expected a finite point with z > {BALL_RADIUS}, got {c}")
    if (noise > 0 or stripe_probability > 0) and rng is None:
        raise ValueError("rng: expected a numpy Generator when noise or stripes are on, got None")
    image = np.ones((HEIGHT, WIDTH, 3), dtype=np.float64)
    u_lo, u_hi, v_lo, v_hi = projected_box(c)
    margin = FILTER_REACH + 1  # the filter reaches FILTER_REACH px past the silhouette
    u0, u1 = max(int(np.floor(u_lo)) - margin, 0), min(int(np.ceil(u_hi)) + margin, WIDTH - 1)
    v0, v1 = max(int(np.floor(v_lo)) - margin, 0), min(int(np.ceil(v_hi)) + margin, HEIGHT - 1)
    draw_stripe = stripe_probability > 0 and rng.random() < stripe_probability
    if u1 >= u0 and v1 >= v0:
        colour, coverage = _sphere_patch(c, u0, v0, u1 - u0 + 1, v1 - v0 + 1)
        if draw_stripe:
            u_c, v_c = project(c)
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
        image += noise * rng.standard_normal(image.shape)
    return to_uint8(image)


def render_label(position, rng: np.random.Generator | None = None, **options) -> np.ndarray:
    """``render_ball`` of a LABEL-frame position (3,) m (y up, as in the positions files)."""
    return render_ball(label_to_camera(position), rng, **options)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Intensities on [0, 1] (any shape) to uint8, clipped and rounded."""
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def blank_image() -> np.ndarray:
    """A pure white frame (480, 640, 3) uint8: the ball hidden behind a white object."""
    return np.full((HEIGHT, WIDTH, 3), 255, dtype=np.uint8)


def is_blank(image) -> bool:
    """Whether an RGB image (H, W, 3) (any size, e.g. a downsampled copy) is pure white.

    True iff every value is 255 (and the image is not empty). Only uint8 is accepted:
    ``ValueError`` for another dtype (a float image on [0, 1], say) or shape.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    return bool(image.size) and bool((image == 255).all())


def downsample(image: np.ndarray, size: tuple[int, int] = DETECTOR_SIZE) -> np.ndarray:
    """Box-average a uint8 image (480, 640, 3) to (height, width, 3) uint8 (PIL ``reduce``).

    ``size`` = (width, height) must divide 640 x 480 by the same integer factor; each
    output pixel is the rounded mean of a factor x factor block. A pure white image gives
    an all-255 copy, but so does any block whose mean rounds to 255 (>= 254.5): an all-255
    copy only makes a frame a candidate, ``blank_frames`` confirms it on the PNG.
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


# ----------------------------------------------------------------------------- layout


# ----------------------------------------------------------------------------- data sets
