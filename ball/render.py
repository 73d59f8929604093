"""Rendering the red-ball images of problem 4 and writing its data sets in the course's layout.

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
(``planned_blank_frames``). No file says which frames are blank: ``blank_frames`` reads
it from the images.

Bytes are deterministic: every random draw comes from a fixed seed, each image is
rendered on its own, independent of the number of worker processes.

Files (``generate_datasets``): a complete data set is kept, whoever made it (the course's
own files are used unchanged); the PNGs are verified first and a broken one is
re-rendered only when the set is ours (its positions file is ``expected_positions``).
The downsampled copies live in data/.cache, out of the image folders. An old-layout
folder (positions above the image folders, Q4D_blank.npy) is migrated without rendering.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import signal
import struct
import sys
import threading
import time
import zipfile
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from common import process
from common.camera import CAMERA, HEIGHT, WIDTH, project, sphere_extent
from common.camera import silhouette_ellipse as sphere_ellipse
from common.checks import check_shape
from common.progress import progress_bar
from pset4.atomic import atomic_path, save_npy
from pset4.errors import BadInputError, MissingInputError
from pset4.paths import DATA_DIR
from pset4.reads import PNG_SIGNATURE, load_array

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
#: zlib level of the PNGs (clean images: runs of white compress to a few kB).
PNG_COMPRESS_LEVEL = 6
#: Base seed of every data set, and the data set numbers in the seeds.
SEED = 2024
SET_TRAIN, SET_TEST, SET_TRAJECTORY = 0, 1, 2
#: Data set sizes, the course's: training and test images (Q4A), trajectory frames.
TRAIN_SIZE, TEST_SIZE, TRAJECTORY_LENGTH = 1000, 100, 1000
#: Q4D's blank frames: this many, in this many runs, each of length in BLANK_RUN_LENGTHS.
BLANK_FRAME_COUNT, BLANK_RUN_COUNT, BLANK_RUN_LENGTHS = 223, 33, (1, 14)
#: Resolution (width, height) of the downsampled copies the detector reads.
DETECTOR_SIZE = (160, 120)
#: Where the downsampled copies live, under the data folder (out of the image folders).
CACHE_FOLDER = ".cache"
#: Fewer jobs than this are rendered in this process (a pool costs more than it saves).
POOL_MIN_JOBS = 50
#: How many seeds of the trajectory sequence are tried before giving up.
MAX_TRAJECTORY_SEEDS = 100_000


# ----------------------------------------------------------------------------- frames


def label_to_camera(positions) -> np.ndarray:
    """Camera-frame points (..., 3) (y down) of label-frame points (..., 3) (y up), metres.

    The course's labels satisfy u = 320 + 500 x / z, v = 240 - 500 y / z: y is negated.
    The map is its own inverse (``camera_to_label`` is the same function).
    """
    p = check_shape("positions", positions, (3,), allow_batch=True).copy()
    p[..., 1] *= LABEL_Y_SIGN
    return p


camera_to_label = label_to_camera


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


def encode_png(image: np.ndarray, level: int = PNG_COMPRESS_LEVEL) -> bytes:
    """PNG bytes of a uint8 RGB image (H, W, 3): filter type None, zlib at ``level``.

    A minimal encoder (IHDR, one IDAT, IEND; PNG spec, ISO/IEC 15948): its bytes depend
    only on the pixels and zlib, not on PIL's version. On the clean white background the
    rows compress to a few kB.
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width = image.shape[:2]
    check_shape("image", image, (height, width, 3))
    raw = np.zeros((height, 1 + 3 * width), dtype=np.uint8)  # leading 0: filter None
    raw[:, 1:] = image.reshape(height, -1)
    data = zlib.compress(raw.tobytes(), level)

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


#: The command that re-renders every problem-4 data set, replacing what is there.
RERENDER = "pset4 data --force --only p4"
#: PNG colour types (IHDR byte 25, ISO/IEC 15948) by name; problem 4's images are 2 (RGB).
PNG_COLOUR_TYPES = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}
#: What every problem-4 image must be, as the errors say it.
IMAGE_FORMAT = f"an 8-bit RGB PNG of {WIDTH} x {HEIGHT}"


def image_format_problem(path: Path) -> str | None:
    """None when the header of ``path`` says 8-bit RGB PNG of 640 x 480, else what it is.

    Reads the first 33 bytes only (signature and IHDR: width, height, bit depth, colour
    type), so it is cheap enough for every image before a command writes anything. Says
    e.g. "a 16-bit greyscale PNG of 640 x 480", "a JPEG image, not a PNG", "an empty
    file"; a missing file is "missing". PIL would convert any of them to RGB silently
    (and read a 16-bit RGB PNG as 8-bit RGB).
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(33)
    except FileNotFoundError:
        return "missing"
    except OSError as error:
        return f"unreadable ({error.strerror or error})"
    if head[:8] == PNG_SIGNATURE and head[12:16] == b"IHDR" and len(head) == 33:
        width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
        if (width, height, depth, colour) == (WIDTH, HEIGHT, 8, 2):
            return None
        kind = PNG_COLOUR_TYPES.get(colour, f"colour type {colour}")
        article = "an" if depth == 8 else "a"  # PNG bit depths: 1, 2, 4, 8, 16
        return f"{article} {depth}-bit {kind} PNG of {width} x {height}"
    if not head:
        return "an empty file"
    try:
        with Image.open(path) as img:
            return f"a {img.format} image ({img.mode}, {img.size[0]} x {img.size[1]}), not a PNG"
    except Exception:  # PIL raises many kinds (UnidentifiedImageError, OSError, ...)
        return "not an image (no PNG signature)"


def format_error(path: Path, problem: str, also: str = "") -> BadInputError:
    """The one-line refusal of an image of another format (``image_format_problem``)."""
    return BadInputError(f"is {problem}; expected {IMAGE_FORMAT}{also}: replace it, or "
                         "re-render every data set, replacing these files", path=path,
                         command=RERENDER)


def check_image_formats(paths, what: str) -> None:
    """``BadInputError`` for the first existing image of ``paths`` that is not 8-bit RGB
    640 x 480 PNG (``image_format_problem``; missing ones are left to the caller), with
    how many of the ``what`` images are not."""
    problems = [(p, problem) for p in paths
                if (problem := image_format_problem(p)) not in (None, "missing")]
    if problems:
        path, problem = problems[0]
        raise format_error(path, problem, f" ({len(problems)} of the {len(paths)} {what} "
                                          "images are not)")


def read_png(path: Path) -> np.ndarray:
    """Read a problem-4 image, an 8-bit RGB PNG of 640 x 480, as uint8 (480, 640, 3).

    Anything else (another size, bit depth or colour type, or not a PNG) is a
    ``BadInputError`` naming the file, what it is and what is expected: never converted.
    A missing file is ``FileNotFoundError``; a corrupt one PIL's own error.
    """
    problem = image_format_problem(path)
    if problem == "missing":
        raise FileNotFoundError(f"{path}: no such image")
    if problem is not None:
        raise format_error(path, problem)
    with Image.open(path) as img:
        image = np.asarray(img)
    if image.shape != (HEIGHT, WIDTH, 3) or image.dtype != np.uint8:  # the header lied
        raise format_error(path, f"decoded as {image.dtype} {image.shape}")
    return image


def png_is_sound(path: Path) -> bool:
    """Whether ``path`` is a complete, uncorrupted 8-bit RGB PNG of 640 x 480 (its header,
    then PIL ``verify``: every chunk's CRC through IEND, without decoding the pixels; a
    truncated file fails)."""
    if image_format_problem(path) is not None:
        return False
    try:
        with Image.open(path) as img:
            img.verify()
        return True
    except Exception:  # PIL raises many kinds (SyntaxError, OSError, struct.error, ...)
        return False


# ----------------------------------------------------------------------------- layout


def cache_path(folder: Path, name: str, size: tuple[int, int] = DETECTOR_SIZE) -> Path:
    """Path of the downsampled uint8 copy (N, h, w, 3) of data set ``name``.

    ``folder`` is the data set's folder under the data folder (data/Q4A_data,
    data/Q4B_data, data/Q4D_data); the copy lives beside those folders, in
    data/.cache/<folder>_<name>_<w>x<h>.npz, never inside an image folder. The .npz holds
    the images and the key of the PNGs they were made from (``source_key``).
    """
    folder = Path(folder)
    return folder.parent / CACHE_FOLDER / f"{folder.name}_{name}_{size[0]}x{size[1]}.npz"


def _folders(data_dir: Path) -> dict:
    """name -> (data-set folder, image folder, image name pattern, count)."""
    a, b, d = data_dir / "Q4A_data", data_dir / "Q4B_data", data_dir / "Q4D_data"
    return {"train": (a, a / "training_set", "img_{:03d}_train.png", TRAIN_SIZE),
            "test": (a, a / "testing_set", "img_{:03d}_test.png", TEST_SIZE),
            "B": (b, b, "img_{:03d}.png", TRAJECTORY_LENGTH),
            "D": (d, d, "img_{:03d}.png", TRAJECTORY_LENGTH)}


#: The positions file of each data set, inside its image folder (the course's layout).
POSITIONS_NAMES = {"train": "Q4A_positions_train.npy", "test": "Q4A_positions_test.npy",
                   "B": "Q4B_positions_gt.npy", "D": "Q4D_positions_gt.npy"}


def old_layout(data_dir: Path = DATA_DIR) -> dict:
    """Files of the project's OLD layout: {"positions": {name: path}, "caches": {name: path},
    "blank": path}. Q4A's positions were one level above the image folders, every cache
    sat in the data-set folder and Q4D_data held Q4D_blank.npy (the blank mask)."""
    data_dir = Path(data_dir)
    folders = _folders(data_dir)
    positions = {name: folders[name][0] / POSITIONS_NAMES[name] for name in ("train", "test")}
    caches = {name: folder / f"cache_{name}_{DETECTOR_SIZE[0]}x{DETECTOR_SIZE[1]}.npy"
              for name, (folder, *_) in folders.items()}
    return {"positions": positions, "caches": caches, "blank": blank_mask_path(data_dir)}


def dataset_layout(data_dir: Path = DATA_DIR) -> dict:
    """The files of problem 4, in the course's layout: name -> (image paths, positions path,
    cache).

    Names: "train", "test" (Q4A_data/training_set, testing_set), "B" (Q4B_data), "D"
    (Q4D_data). Positions files are inside the image folders, as in the course
    (Q4A_data/training_set/Q4A_positions_train.npy, ...); positions are in the LABEL frame
    (u = 320 + 500 x / z, v = 240 - 500 y / z). The old layout is still read: where only
    its positions file or cache exists (``old_layout``), that path is returned instead;
    ``pset4 data`` moves them (``migrate_old_layout``).
    """
    data_dir = Path(data_dir)
    old = old_layout(data_dir)
    layout = {}
    for name, (folder, images, pattern, count) in _folders(data_dir).items():
        positions = images / POSITIONS_NAMES[name]
        if not positions.exists() and name in old["positions"] and old["positions"][name].exists():
            positions = old["positions"][name]
        cache = cache_path(folder, name)
        if not cache.exists() and old["caches"][name].exists():
            cache = old["caches"][name]
        layout[name] = ([images / pattern.format(i) for i in range(count)], positions, cache)
    return layout


def blank_mask_path(data_dir: Path = DATA_DIR) -> Path:
    """Where the OLD layout kept its blank-frame mask (no longer written: ``blank_frames``)."""
    return Path(data_dir) / "Q4D_data" / "Q4D_blank.npy"


def _same_array(first: Path, second: Path) -> bool:
    """Whether two .npy files hold equal arrays (False when either cannot be read)."""
    try:
        return bool(np.array_equal(np.load(first, allow_pickle=False),
                                   np.load(second, allow_pickle=False)))
    except (OSError, ValueError, EOFError):
        return False


def migrate_old_layout(data_dir: Path = DATA_DIR) -> list[str]:
    """Move an old-layout data folder to the course's layout, without re-rendering.

    Q4A's positions files move into their image folders (when the course's path is
    free; an identical duplicate of the old one is removed, a differing one left alone),
    old caches move to data/.cache (or are removed when a new one exists), and the old
    blank mask Q4D_blank.npy is removed (our own file; blank frames are read from the
    images). Returns one line per change. Nothing of the course's layout is overwritten.
    """
    data_dir = Path(data_dir)
    old = old_layout(data_dir)
    done = []
    for name, source in old["positions"].items():
        target = _folders(data_dir)[name][1] / POSITIONS_NAMES[name]
        if not source.exists():
            continue
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
            done.append(f"moved {source} -> {target} (the course's layout)")
        elif _same_array(source, target):
            source.unlink()
            done.append(f"removed {source} (a copy of {target})")
        else:  # different, or one of them unreadable: keep both, the user decides
            done.append(f"left {source}: it differs from {target}, which is used")
    for name, source in old["caches"].items():
        if not source.exists():
            continue
        target = cache_path(_folders(data_dir)[name][0], name)
        if target.exists():
            source.unlink()
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
        done.append(f"moved the cache {source.name} out of the image folders ({target.parent})")
    if old["blank"].exists():
        old["blank"].unlink()
        done.append(f"removed {old['blank']}: blank frames are read from the images now")
    return done


def source_key(paths) -> dict:
    """What a downsampled cache is keyed on: each source file's name and the sha256 of its
    bytes, as arrays (N,) "names" and "sha256" (hex).

    The content itself, compared for equality: images replaced by copies that keep older
    times (unzip, ``cp -p``, ``rsync -t``) change the key, and the cache's own bytes do
    not depend on when the PNGs were written (reruns stay byte-identical). About 0.1 s
    per 1000 of our PNGs (5 kB each). ``OSError`` for a file that cannot be read.
    """
    return {"names": np.array([Path(p).name for p in paths], dtype=str),
            "sha256": np.array([hashlib.sha256(Path(p).read_bytes()).hexdigest()
                                for p in paths], dtype=str)}


def save_cache(cache: Path, images: np.ndarray, key: dict) -> Path:
    """Write the downsampled ``images`` (N, h, w, 3) uint8 and their ``source_key`` to the
    .npz ``cache`` atomically (one file: the copy and its key cannot part). ``key`` must
    be taken before the images were read, so that a PNG changed meanwhile mismatches."""
    with atomic_path(Path(cache), force=True) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, images=np.asarray(images, dtype=np.uint8), **key)
    return Path(cache)


def valid_cache(paths, cache: Path, size=DETECTOR_SIZE) -> np.ndarray | None:
    """The cache's images (N, h, w, 3) uint8 when it was made from exactly the PNGs
    ``paths`` as they are now (its ``source_key`` equals theirs: names and the sha256 of
    the bytes) at ``size``; else None (absent, unreadable, of the old key-less format,
    or stale)."""
    try:
        key = source_key(paths)
        archive = np.load(Path(cache), mmap_mode="r", allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            return None  # a key-less .npy of an earlier version (memory-mapped, not read)
        with archive:
            if set(archive.files) != {"images", *key}:
                return None
            if not all(np.array_equal(archive[name], value) for name, value in key.items()):
                return None
            small = archive["images"]
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    if small.dtype != np.uint8 or small.shape != (len(paths), size[1], size[0], 3):
        return None
    return small


def read_checked(path: Path) -> np.ndarray:
    """``read_png`` with user errors: a missing file is a ``MissingInputError`` naming
    ``pset4 data``, one of another format (``image_format_problem``) or a corrupt one a
    ``BadInputError`` naming ``pset4 data --force --only p4``."""
    if not Path(path).exists():
        raise MissingInputError("image is missing", path=path, command="pset4 data")
    try:
        return read_png(path)
    except BadInputError:
        raise
    except Exception as error:  # PIL: OSError, SyntaxError, ValueError, ...
        raise BadInputError(f"not a readable PNG ({error})", path=path,
                            command=RERENDER) from None


def blank_frames(data_dir: Path = DATA_DIR) -> np.ndarray:
    """Which frames (1000,) bool of Q4D_data are pure white, read from the images.

    A frame is blank when its PNG is all 255 (``is_blank``). With a valid downsampled
    cache (``dataset_layout``; made from these very PNGs: ``valid_cache``) only frames
    whose copy is all 255 are decoded to confirm it; otherwise every PNG is read. Works
    on any course-format Q4D_data. Raises ``MissingInputError`` / ``BadInputError`` for
    a missing, unreadable or other-format image (``read_checked``).
    """
    paths, _, cache = dataset_layout(data_dir)["D"]
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise MissingInputError(f"{len(missing)} of the {len(paths)} Q4D images are missing",
                                path=missing[0], command="pset4 data")
    small = valid_cache(paths, cache)
    candidates = (range(len(paths)) if small is None
                  else np.flatnonzero((np.asarray(small) == 255).all(axis=(1, 2, 3))))
    blank = np.zeros(len(paths), dtype=bool)
    for i in candidates:
        blank[i] = is_blank(read_checked(paths[i]))
    return blank


# ----------------------------------------------------------------------------- data sets


def expected_positions() -> dict:
    """The label-frame positions (N, 3) float64 this version renders: name -> array.

    "train", "test": ``sample_positions`` from seeds (SEED, SET_TRAIN), (SEED, SET_TEST);
    "B" and "D": the positions of ``sample_trajectory()`` (the same array).
    """
    trajectory = sample_trajectory(TRAJECTORY_LENGTH)[0][:, :3]
    return {"train": sample_positions(np.random.default_rng([SEED, SET_TRAIN]), TRAIN_SIZE),
            "test": sample_positions(np.random.default_rng([SEED, SET_TEST]), TEST_SIZE),
            "B": trajectory, "D": trajectory.copy()}


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _watch_parent(parent_pid: int, period: float = 0.5) -> None:
    while True:
        time.sleep(period)
        if os.getppid() != parent_pid:
            os._exit(1)


def _exit_with_parent(parent_pid: int) -> None:
    """Pool initializer: the worker dies with the process that started it (even on kill -9).

    Linux: prctl(PR_SET_PDEATHSIG, SIGKILL) through ctypes. Then, everywhere, a check of
    os.getppid() (the parent may have died before the prctl); where prctl is missing a
    daemon thread repeats that check every 0.5 s.
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _render_job(job):
    """Worker: render (or blank, or copy) one frame, write it, return its downsampled copy.

    ``job`` = (path, camera-frame position (3,) m, blank, source PNG to copy or None).
    Jobs exist only for missing or broken images or under --force: replacing is intended.
    """
    path, position, blank, source = job
    if source is not None and not blank:
        data = Path(source).read_bytes()
        with atomic_path(Path(path), force=True) as tmp:
            Path(tmp).write_bytes(data)
        return downsample(read_png(Path(path)))
    image = blank_image() if blank else render_ball(position)
    write_png(Path(path), image, force=True)
    return downsample(image)


def _run_jobs(jobs, description: str, workers: int) -> list:
    """Render ``jobs`` (in order) with ``workers`` processes; their small copies, in order.

    Workers exit with this process (``_exit_with_parent``), also when it is killed -9.
    PR_SET_PDEATHSIG fires when the *thread* that forked a worker ends; the pool forks its
    workers from this (the calling) thread, and no worker is replaced later
    (no max_tasks_per_child), so that is this process's end.
    """
    if workers > 1 and len(jobs) >= POOL_MIN_JOBS:
        with ProcessPoolExecutor(workers, initializer=_exit_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            return list(progress_bar(pool.map(_render_job, jobs, chunksize=16),
                                     total=len(jobs), desc=description, unit="img"))
    return [_render_job(job) for job in progress_bar(jobs, desc=description, unit="img")]


def _not_ours(name: str, folder: Path, what: str, path: Path, count: int, missing: bool):
    error = MissingInputError if missing else BadInputError
    return error(f"{count} {what} image(s) of {name} ({folder}); this data set was not made by "
                 "this version of `pset4 data` (its positions differ), so they are not "
                 "re-rendered alone: restore them, or re-render every data set, replacing "
                 "these files", path=path, command="pset4 data --force --only p4")


def _images_are_ours(paths, positions, blank) -> bool:
    """Whether the first existing image of ``paths`` is what this version renders there
    (label-frame ``positions`` (N, 3), ``blank`` (N,) bool); True when none exists."""
    for path, position, white in zip(paths, positions, blank):
        if Path(path).exists():
            try:
                image = read_png(path)
            except Exception:
                return False
            return np.array_equal(image, blank_image() if white
                                  else render_ball(label_to_camera(position)))
    return True


def _plan(name: str, paths, positions_path: Path, expected: np.ndarray, blank: np.ndarray,
          force: bool) -> tuple[list[int], list[int], bool]:
    """What ``generate_datasets`` does to one data set, decided before anything is written:
    (indices to render, indices of broken images among them, whether the set is ours).

    Without ``force``: a positions file that cannot be read, an image of another format
    (``image_format_problem``: a user's file, never replaced) and, in a set that is not
    ours, a missing or broken image are each a ``UserError`` naming ``--force``.
    """
    if force:
        return list(range(len(paths))), [], True
    folder = Path(paths[0]).parent
    if positions_path.exists():
        labels = load_array(positions_path, (len(paths), 3), command=RERENDER,
                            what="positions file")
        ours = np.array_equal(labels, expected)
    else:
        ours = _images_are_ours(paths, expected, blank)
        if not ours:
            raise MissingInputError(
                f"positions file is missing beside images of {name} that this version of "
                "`pset4 data` did not make, so it cannot write it: restore it, or "
                "re-render every data set, replacing these files", path=positions_path,
                command=RERENDER)
    missing = [i for i, p in enumerate(paths) if not Path(p).exists()]
    check_image_formats([p for p in paths if Path(p).exists()], f"existing {name}")
    broken = [i for i, p in enumerate(paths) if Path(p).exists() and not png_is_sound(p)]
    if not ours and missing:
        raise _not_ours(name, folder, "missing", paths[missing[0]], len(missing), True)
    if not ours and broken:
        raise _not_ours(name, folder, "broken", paths[broken[0]], len(broken), False)
    return sorted(missing + broken), broken, ours


def data_command(data_dir: Path = DATA_DIR) -> str:
    """The command that makes problem 4's missing data files and works: ``pset4 data``
    when a plain run would complete (every set passes ``_plan`` without ``force``), else
    ``pset4 data --force --only p4`` (which replaces the sets that are not ours). For
    error messages only: it computes ``expected_positions`` (about 2 s)."""
    from pset4.errors import UserError

    layout = dataset_layout(data_dir)
    expected = expected_positions()
    planned = planned_blank_frames(TRAJECTORY_LENGTH)
    try:
        for name, (paths, positions_path, _) in layout.items():
            blank = planned if name == "D" else np.zeros(len(paths), dtype=bool)
            _plan(name, paths, positions_path, expected[name], blank, force=False)
    except UserError:
        return RERENDER
    return "pset4 data"


def generate_datasets(force: bool = False, data_dir: Path = DATA_DIR,
                      workers: int | None = None) -> dict:
    """Render Q4A_data (train, test), Q4B_data and Q4D_data under ``data_dir``.

    Course layout (``dataset_layout``); an old-layout folder is migrated first without
    re-rendering (``migrate_old_layout``). Every data set is checked before any file is
    written (``_plan``). Without ``force`` a complete data set is kept whoever made it:
    its images are verified (header and ``png_is_sound``, cheap); an image of another
    format than 8-bit RGB 640 x 480 PNG is refused (a user's file); a missing or broken
    image is re-rendered when the set is ours (its positions file equals
    ``expected_positions``: the renders are deterministic) and refused otherwise; a
    positions file is never overwritten. The downsampled copies go to data/.cache
    (``cache_path``), rewritten unless their key matches the PNGs (``valid_cache``).
    ``workers``: rendering processes, by default the free cores (the bytes do not
    depend on it). Returns name -> {"rendered": n, "broken": n, "kept": n}.
    """
    from pset4.errors import UserError, raise_all

    data_dir = Path(data_dir)
    for line in migrate_old_layout(data_dir):
        print(f"  {line}", flush=True)
    if workers is None:
        from pset4.device import free_cpu_threads

        workers = free_cpu_threads()
    layout = dataset_layout(data_dir)
    expected = expected_positions()
    planned_blank = planned_blank_frames(TRAJECTORY_LENGTH)
    blanks, plans, problems = {}, {}, []
    for name, (paths, positions_path, _) in layout.items():
        blanks[name] = planned_blank if name == "D" else np.zeros(len(paths), dtype=bool)
        try:
            plans[name] = _plan(name, paths, positions_path, expected[name], blanks[name], force)
        except UserError as error:
            problems.append(error)
    raise_all("pset4 data", problems)
    summary = {}
    for name, (paths, positions_path, cache) in layout.items():
        todo, broken, _ = plans[name]
        folder = paths[0].parent
        if broken:
            print(f"  {folder}: {len(broken)} broken image(s) (first {paths[broken[0]].name}, "
                  "PIL verify failed): re-rendering them (the renders are deterministic)",
                  flush=True)
        if todo and len(todo) < len(paths):
            print(f"  {folder} ({name}): keeping {len(paths) - len(todo)} existing images "
                  "(pass --force to re-render them)", flush=True)
        # D's visible frames are B's: copied when B is ours (rendered or verified above).
        copy = name == "D" and plans["B"][2]
        jobs = [(str(paths[i]), label_to_camera(expected[name][i]), bool(blanks[name][i]),
                 str(layout["B"][0][i]) if copy else None) for i in todo]
        rendered = dict(zip(todo, _run_jobs(jobs, f"rendering {folder.name} ({name})", workers)
                            if jobs else []))
        _refresh_cache(paths, cache, cache_path(_folders(data_dir)[name][0], name), rendered)
        if force or not positions_path.exists():
            course_positions = _folders(data_dir)[name][1] / POSITIONS_NAMES[name]
            save_npy(course_positions, expected[name].astype(np.float64), force=True)
        summary[name] = {"rendered": len(rendered), "broken": len(broken),
                         "kept": len(paths) - len(rendered)}
    return summary


def _refresh_cache(paths, cache: Path, target: Path, rendered: dict) -> None:
    """Rewrite the downsampled copy at ``target`` unless ``cache`` is valid and nothing was
    ``rendered`` ({index: small copy}); the others are read from their PNGs. A key-less
    .npy of an earlier version at the same place is removed (it is ours, and stale)."""
    if rendered or valid_cache(paths, cache) is None:
        key = source_key(paths)  # before reading: a PNG changed meanwhile will mismatch
        small = np.stack([rendered[i] if i in rendered else downsample(read_checked(p))
                          for i, p in enumerate(paths)])
        save_cache(target, small, key)
    target.with_suffix(".npy").unlink(missing_ok=True)
