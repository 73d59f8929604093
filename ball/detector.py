"""Problem 4's learned ball detector: a CNN giving the ball's 3D position and its visibility.

**Label frame.** The detector never assumes a camera. Its positions are in the frame
of the training labels, whatever that is (the course's labels have y pointing *up*
the image, ours too; problems 1 to 3 use y down). The mapping from a label
p = (x, y, z) m to the image is *fitted* from the training set (``fit_label_camera``):

    u = fx x / z + cx,   v = fy y / z + cy,   rho = k / z,

u the column, v the row of the ball's centroid in the 640 x 480 image (pixel centres
at integers) and rho its equivalent radius sqrt(area / pi) in pixels, measured on the
downsampled training images whose ball is wholly in view (``blob_measurements``: a
robust least-squares fit). The course's files give fx = 500, fy = -500; problems 1 to
3's convention gives fy = +500. The fit is stored in the checkpoint (``camera``) and
used for back-projection, for the flips of the augmentation and for the plots.

**Network.** ``BallNet`` reads an image downsampled to ``DETECTOR_SIZE`` = 160 x 120
(box average of 4 x 4 pixels, ``ball.render.downsample``). It is a
*spatial-softmax keypoint* network:

* a per-pixel coverage map whose weights give the expected pixel (u, v) of the ball
  (full-resolution pixels, sub-pixel accurate);
* a depth head reading globally pooled features and the log of the coverage's sum
  (the apparent area, about pi k² / z²) predicts log z;
* the 3D point is the back-projection through the fitted mapping:
  x = (u - cx) z / fx, y = (v - cy) z / fy;
* a visibility head gives the logit of "a ball is visible in this image".

**Training** minimises the mean squared error of (x, y, z) (m²) over the images whose
ball is wholly in view plus a small weight times the binary cross-entropy of
visibility over all images, including the training set's out-of-view balls and
synthetic white frames (``DetectorConfig.blank_fraction``): positions of balls not wholly
in view are *not* regressed (their image does not show the centre). AdamW, a
one-cycle learning rate, a fixed seed, on ``pset4.device.choose_device``.

The classical baseline ``classical_estimate`` back-projects the blob measurements
through the same fitted mapping.
"""

from __future__ import annotations

import pickle
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from torch import nn

from ball import silhouette
from ball.dataset import dataset_layout, read_checked, valid_cache
from ball.render import DETECTOR_SIZE, downsample
from common.camera import HEIGHT, WIDTH, PinholeCamera, fit_pinhole, robust_line
from common.checks import check_shape
from common.progress import progress_bar
from pset4.atomic import save_torch
from pset4.device import choose_device, free_cpu_threads
from pset4.errors import BadInputError, MissingInputError
from pset4.reads import load_array

#: Version of the checkpoint's contents; older checkpoints (no fitted camera, no
#: ``locator`` for the balls the CNN does not see whole) are refused.
CHECKPOINT_FORMAT = 3


# ----------------------------------------------------------------------------- data


def load_small_images(paths, cache: Path | None = None, size=DETECTOR_SIZE,
                      progress: bool = True) -> np.ndarray:
    """Downsampled uint8 images (N, h, w, 3) of the PNGs ``paths`` (each 640 x 480 RGB).

    Uses ``cache`` (written by ``pset4 data``) when it was made from exactly these PNGs
    as they are now (``ball.dataset.valid_cache``: each file's name and the sha256 of its
    bytes recorded in the cache and compared for equality); otherwise decodes and
    downsamples each PNG (the cache is never written here). Raises ``MissingInputError``
    naming ``pset4 data`` when an image is missing and ``BadInputError`` when one is not
    an 8-bit RGB PNG of 640 x 480 (``ball.dataset.read_checked``).
    """
    paths = [Path(p) for p in paths]
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise MissingInputError(f"{len(missing)} image(s) missing, first {missing[0].name}",
                                path=missing[0].parent, command="pset4 data")
    small = None if cache is None else valid_cache(paths, cache, size)
    if small is not None:
        return np.asarray(small)
    out = np.empty((len(paths), size[1], size[0], 3), dtype=np.uint8)
    for i, path in enumerate(progress_bar(paths, desc=f"reading {paths[0].parent.name}",
                                          unit="img", enabled=progress)):
        out[i] = downsample(read_checked(path), size)
    return out


class BallImageDataset(torch.utils.data.Dataset):
    """Downsampled ball images with their label-frame positions (m).

    ``images`` uint8 (N, h, w, 3); ``positions`` (N, 3) or None. Item i is
    ``(image float32 (3, h, w) on [0, 1] inverted so the white background is 0,
    position float32 (3,))``; ``tensors()`` gives all of them at once.
    """

    def __init__(self, images: np.ndarray, positions=None):
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"images: expected uint8 (N, h, w, 3), got {images.dtype} "
                             f"{images.shape}")
        # A memory-mapped cache is read-only; torch wants a writable array to share.
        images = images if images.flags.writeable else np.array(images)
        self.images = torch.from_numpy(images).permute(0, 3, 1, 2).contiguous()
        if positions is None:
            positions = np.full((len(images), 3), np.nan)
        positions = check_shape("positions", positions, (len(images), 3))
        self.positions = torch.from_numpy(positions.astype(np.float32))

    @classmethod
    def from_folder(cls, name: str, data_dir: Path | None = None, limit: int | None = None,
                    progress: bool = True) -> BallImageDataset:
        """The data set ``name`` ("train", "test", "B", "D") of ``data_dir`` (first ``limit``;
        default: the data folder).

        The positions file is checked (shape (N, 3), finite: ``pset4.reads.load_array``).
        Raises ``MissingInputError`` naming ``pset4 data`` when its files are missing.
        """
        layout = dataset_layout(data_dir)
        if name not in layout:
            raise ValueError(f"name: expected one of {sorted(layout)}, got {name!r}")
        paths, positions_path, cache = layout[name]
        positions = load_array(positions_path, (len(paths), 3), command="pset4 data",
                               what="ball positions")
        images = load_small_images(paths, cache, progress=progress)
        if limit is not None:
            images, positions = images[:limit], positions[:limit]
        return cls(images, positions)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, index):
        return to_input(self.images[index]), self.positions[index]

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """All images uint8 (N, 3, h, w) and positions float32 (N, 3)."""
        return self.images, self.positions


def to_input(images: torch.Tensor) -> torch.Tensor:
    """uint8 images (..., 3, h, w) to the network's input: 1 - image / 255 (background 0)."""
    return 1.0 - images.float() / 255.0


# ----------------------------------------------------------------------------- camera fit

#: A downsampled pixel is the ball's core when its "ink" 1 - (G + B) / 510 exceeds this
#: (white background 0, the red ball's body about 0.9; a box average mixes linearly).
INK_THRESHOLD = 0.5
#: Pixels of the ball's blob beyond its core: this many (downsampled) pixels around it.
BLOB_MARGIN = 2
#: Fewest wholly-in-view training images ``fit_label_camera`` accepts.
MIN_FIT_IMAGES = 8


def blob_measurements(images, factor: float = WIDTH / DETECTOR_SIZE[0]) -> dict:
    """The red blob of each downsampled image (N, h, w, 3) uint8 (or (N, 3, h, w) tensor).

    The ink 1 - (G + B) / 510 of a pixel; the blob's core is where it exceeds
    ``INK_THRESHOLD`` (holes, e.g. a highlight, filled); its weights are 1 on the core
    and ink / (the core's median ink) within ``BLOB_MARGIN`` pixels of it (the partly
    covered rim), 0 elsewhere. Returns ``{"uv": (N, 2) weighted centroid in
    full-resolution pixels (u column, v row; NaN when no blob), "rho": (N,) equivalent
    radius sqrt(area / pi) in full-resolution pixels, "found": (N,) bool (a core
    exists), "complete": (N,) bool (found and the blob touches no image border)}``.
    ``factor`` = full width / downsampled width.
    """
    images = images.permute(0, 2, 3, 1).numpy() if isinstance(images, torch.Tensor) else images
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images: expected (N, h, w, 3), got shape {images.shape}")
    count, height, width = images.shape[:3]
    ink = 1.0 - (images[..., 1].astype(np.float32) + images[..., 2]) / 510.0
    uv = np.full((count, 2), np.nan)
    rho = np.zeros(count)
    found = np.zeros(count, dtype=bool)
    complete = np.zeros(count, dtype=bool)
    cols, rows = np.arange(width), np.arange(height)
    for i in range(count):
        core = ndimage.binary_fill_holes(ink[i] > INK_THRESHOLD)
        if not core.any():
            continue
        found[i] = True
        near = ndimage.binary_dilation(core, iterations=BLOB_MARGIN)
        level = float(np.median(ink[i][core]))
        weight = np.where(core, 1.0, np.where(near, np.clip(ink[i] / level, 0.0, 1.0), 0.0))
        total = weight.sum()
        uv[i] = [((weight.sum(axis=0) @ cols) / total + 0.5) * factor - 0.5,
                 ((weight.sum(axis=1) @ rows) / total + 0.5) * factor - 0.5]
        rho[i] = np.sqrt(total * factor**2 / np.pi)
        complete[i] = not (near[0].any() or near[-1].any() or near[:, 0].any()
                           or near[:, -1].any())
    return {"uv": uv, "rho": rho, "found": found, "complete": complete}


def fit_label_camera(measurements: dict, positions) -> dict:
    """Fit u = fx x/z + cx, v = fy y/z + cy, rho = k / z from blob measurements and labels.

    ``measurements`` from ``blob_measurements`` of N images and their label positions
    (N, 3) m; only images whose blob is ``complete`` (the ball wholly in view) count,
    and points beyond 4 robust sigmas of each fit are left out (``common.camera.fit_pinhole``,
    ``robust_line``).
    Returns plain floats (stored in checkpoints): ``{"fx", "cx", "fy", "cy" (px), "k"
    (px m), "images": used, "rms_u", "rms_v", "rms_rho" (px, of the inliers)}``.
    Raises ``ValueError`` with fewer than ``MIN_FIT_IMAGES`` usable images.
    """
    p = check_shape("positions", positions, (len(measurements["uv"]), 3))
    use = measurements["complete"] & np.isfinite(p).all(axis=1) & (p[:, 2] > 0)
    if use.sum() < MIN_FIT_IMAGES:
        raise ValueError(f"positions: expected at least {MIN_FIT_IMAGES} training images "
                         f"with the ball wholly in view to fit the camera, got {int(use.sum())}")
    p, uv, rho = p[use], measurements["uv"][use], measurements["rho"][use]
    camera, inliers = fit_pinhole(uv, p, rounds=4)
    (k, _), in_r = robust_line(1.0 / p[:, 2], rho, intercept=False)

    def rms(residual, keep):
        return float(np.sqrt(np.mean(residual[keep] ** 2)))

    residual = uv - camera.project(p)
    return {"fx": camera.fx, "cx": camera.cx, "fy": camera.fy, "cy": camera.cy, "k": float(k),
            "images": int(use.sum()),
            "rms_u": rms(residual[:, 0], inliers[:, 0]),
            "rms_v": rms(residual[:, 1], inliers[:, 1]),
            "rms_rho": rms(rho - k / p[:, 2], in_r)}


def project_labels(camera: dict, positions):
    """Pixels (u, v) (..., 2) and radius rho (...) px of label positions (..., 3) m (numpy)."""
    p = np.asarray(positions, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return PinholeCamera.from_mapping(camera).project(p), camera["k"] / p[..., 2]


def view_status(camera: dict, positions, margin: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(wholly in view (N,), visible at all (N,)) of label positions (N, 3) m, bool.

    The ball's image is taken as the disc of radius k / z around the fitted projection.
    Wholly in view: the disc lies inside the 640 x 480 image at least ``margin`` px
    from its edge. Visible: the disc overlaps the image. z <= 0 is neither.
    """
    p = check_shape("positions", positions, (None, 3))
    uv, r = project_labels(camera, p)
    u, v = uv[:, 0], uv[:, 1]
    front = p[:, 2] > 0
    lo_u, hi_u, lo_v, hi_v = -0.5, WIDTH - 0.5, -0.5, HEIGHT - 0.5
    with np.errstate(invalid="ignore"):
        inside = (front & (u - r >= lo_u + margin) & (u + r <= hi_u - margin)
                  & (v - r >= lo_v + margin) & (v + r <= hi_v - margin))
        overlap = front & (u + r > lo_u) & (u - r < hi_u) & (v + r > lo_v) & (v - r < hi_v)
    return inside, overlap


def classical_estimate(measurements: dict, camera: dict) -> np.ndarray:
    """Classical detector: positions (N, 3) m from blob measurements, NaN where no blob.

    z = k / rho, then the back-projection of the blob's centroid through the fitted
    ``PinholeCamera``.
    """
    z = np.where(measurements["found"], camera["k"] / np.maximum(measurements["rho"], 1e-9),
                 np.nan)
    return PinholeCamera.from_mapping(camera).unproject(measurements["uv"], z)


# ----------------------------------------------------------------------------- network


def _conv_bn_relu(cin: int, cout: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    """kernel x kernel convolution (zero padding, no bias), batch norm, ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


CAMERA_KEYS = ("fx", "cx", "fy", "cy", "k")


class BallNet(nn.Module):
    """Spatial-softmax keypoint CNN: image (B, 3, h, w) -> (position (B, 3) m, visible logit (B,)).

    The input is ``to_input`` of a ``DETECTOR_SIZE`` image; ``input_size`` = (w, h);
    ``camera`` the fitted label mapping (``fit_label_camera``: fx, cx, fy, cy, k).

    * Keypoint: a per-pixel map at the input resolution, c = sigmoid(f(image)) with f
      a 1 x 1 convolution plus a small 3 x 3 residual CNN, estimates how much of each
      pixel the ball covers. The weights (c - floor)₊ / sum (c - floor)₊ give the
      expected pixel (u, v), sub-pixel accurate; sum c is the apparent area.
    * Depth: log z = log 5 + a (log area - log area_5) + b log(1 + tan² theta)
      + MLP(features), with a initialised to -1/2 (the area falls as 1/z²), b to 1/4
      (an off-axis ball looks larger), theta the ray's angle from the fitted principal
      point and area_5 = pi (k / 5)² the fitted area at 5 m; the MLP reads the ray
      direction, the coverage's area and second moments, pooled CNN features and the
      features at the keypoint.
    * The position is the back-projection ``pinhole.back_project(u, v, z)`` through the
      fitted ``PinholeCamera``.
    * Visibility: a linear head on the same pooled features, initialised to a rule on
      the log area (a white frame's coverage is ~1e-4 of a ball's).
    """

    def __init__(self, width: int = 16, input_size=DETECTOR_SIZE, coverage_floor: float = 0.0,
                 camera: dict | None = None, locator: dict | None = None):
        super().__init__()
        if camera is None or any(key not in camera for key in CAMERA_KEYS):
            raise ValueError(f"camera: expected a fitted mapping with keys {CAMERA_KEYS} "
                             f"(fit_label_camera), got {camera}")
        self.camera = {key: float(camera[key]) for key in CAMERA_KEYS}
        if not all(np.isfinite(list(self.camera.values()))) or 0 in (self.camera["fx"],
                                                                      self.camera["fy"]):
            raise ValueError(f"camera: expected finite values and fx, fy != 0, got {self.camera}")
        #: What ``locate`` needs beyond the CNN (``fit_locator``); None before it is fitted.
        self.locator = None if locator is None else checked_locator(locator)
        #: The fitted label-to-pixel mapping (``camera`` without k).
        self.pinhole = PinholeCamera.from_mapping(self.camera)
        self.input_size = tuple(input_size)
        self.coverage_floor = coverage_floor
        self.factor = WIDTH / input_size[0]
        # Coverage logits, initialised to "dark in green and blue" (the red ball).
        self.coverage = nn.Conv2d(3, 1, 1)
        with torch.no_grad():
            self.coverage.weight.copy_(torch.tensor([0.0, 8.0, 8.0]).view(1, 3, 1, 1))
            self.coverage.bias.fill_(-12.0)
        self.refine = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(inplace=True),
                                    nn.Conv2d(8, 1, 3, padding=1))
        nn.init.zeros_(self.refine[2].weight)
        nn.init.zeros_(self.refine[2].bias)
        self.stem = nn.Sequential(nn.PixelUnshuffle(4), _conv_bn_relu(48, width, 1),
                                  _conv_bn_relu(width, width), _conv_bn_relu(width, width))
        self.body = nn.Sequential(_conv_bn_relu(width, 2 * width, 3, 2),
                                  _conv_bn_relu(2 * width, 2 * width))
        features = 5 * width + 6
        self.depth = nn.Sequential(nn.Linear(features, 64), nn.ReLU(inplace=True),
                                   nn.Linear(64, 1))
        nn.init.zeros_(self.depth[2].weight)
        nn.init.zeros_(self.depth[2].bias)
        self.visibility = nn.Linear(features, 1)
        with torch.no_grad():  # logit = 2 (log area - log area_5) + 8: a white frame is ~ -5
            self.visibility.weight.zero_()
            self.visibility.weight[0, 5 * width + 3] = 2.0
            self.visibility.bias.fill_(8.0)
        self.area_slope = nn.Parameter(torch.tensor(-0.5))
        # An off-axis ball's image is larger (about 1 / sqrt(cos theta) in radius, i.e.
        # rho ~ k (1 + tan² theta)^(1/4) / z): log z gains a quarter of log(1 + tan² theta).
        self.ray_slope = nn.Parameter(torch.tensor(0.25))
        #: log of the apparent area (input pixels) of the ball at z = 5 m (the fitted k).
        self.log_area_5 = float(np.log(np.pi * (abs(self.camera["k"]) / 5.0 / self.factor) ** 2))
        # Full-resolution pixel coordinates of the input pixels' centres.
        self.register_buffer("u_grid", (torch.arange(input_size[0]) + 0.5) * self.factor - 0.5)
        self.register_buffer("v_grid", (torch.arange(input_size[1]) + 0.5) * self.factor - 0.5)

    def keypoints(self, images: torch.Tensor):
        """(u (B,), v (B,)) expected pixel (full resolution), z (B,) m, visibility logit (B,)."""
        # The 1 x 1 convolution as a weighted channel sum: the same numbers, about twice as
        # fast on the CPU as a one-output-channel convolution (forward and backward).
        linear = ((images * self.coverage.weight.view(1, -1, 1, 1)).sum(dim=1)
                  + self.coverage.bias.view(1, 1, 1))
        coverage = torch.sigmoid(linear + self.refine(images)[:, 0])
        area = coverage.sum(dim=(1, 2)) + 1e-3
        weights = coverage / area[:, None, None]
        # The keypoint weighs only the coverage above a floor: the background's faint
        # coverage would pull (u, v) toward the image centre.
        mass = torch.relu(coverage - self.coverage_floor)
        key = mass / (mass.sum(dim=(1, 2)) + 1e-3)[:, None, None]
        u = (key.sum(dim=1) * self.u_grid).sum(dim=1)
        v = (key.sum(dim=2) * self.v_grid).sum(dim=1)
        # Second moments of the coverage (input px²): with the area they tell a cut-off
        # or occluded ball (area lost, extent kept) from a farther ball.
        du = (self.u_grid - u[:, None]) / self.factor
        dv = (self.v_grid - v[:, None]) / self.factor
        var_u = (weights.sum(dim=1) * du**2).sum(dim=1)
        var_v = (weights.sum(dim=2) * dv**2).sum(dim=1)
        cov_uv = (weights * dv[:, :, None] * du[:, None, :]).sum(dim=(1, 2))
        half_trace = 0.5 * (var_u + var_v)
        spread = torch.sqrt(((var_u - var_v) / 2) ** 2 + cov_uv**2 + 1e-9)
        moments = torch.stack([torch.log(half_trace + spread + 1e-3),
                               torch.log(torch.clamp(half_trace - spread, min=0) + 1e-3)], dim=1)
        moments = moments - (self.log_area_5 - np.log(4 * np.pi))  # a disc: rho² / 4
        features = self.stem(images)
        cell_weights = nn.functional.avg_pool2d(weights[:, None], 4)[:, 0] * 16
        attended = (features * cell_weights[:, None]).sum(dim=(2, 3))
        deep = self.body(features)
        scale = abs(self.camera["fx"])
        tan_u = ((u.detach() - self.camera["cx"]) / scale)[:, None]
        tan_v = ((v.detach() - self.camera["cy"]) / scale)[:, None]
        log_area = torch.log(area)[:, None] - self.log_area_5
        pooled = torch.cat([deep.mean(dim=(2, 3)), deep.amax(dim=(2, 3)), attended,
                            tan_u, tan_v, tan_u**2 + tan_v**2, log_area, moments], dim=1)
        log_z = (np.log(5.0) + self.area_slope * log_area[:, 0]
                 + self.ray_slope * torch.log1p(tan_u**2 + tan_v**2)[:, 0]
                 + self.depth(pooled)[:, 0])
        return u, v, torch.exp(log_z), self.visibility(pooled)[:, 0]

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(positions (B, 3) m in the label frame, visibility logits (B,))."""
        u, v, z, visible = self.keypoints(images)
        x, y = self.pinhole.back_project(u, v, z)
        return torch.stack([x, y, z], dim=1), visible


# ----------------------------------------------------------------------------- training


@dataclass(frozen=True)
class DetectorConfig:
    """Hyper-parameters of ``train_detector`` (the default is ``pset4 train``'s)."""

    #: 15 epochs: about 1 min on 2 idle CPU cores, under 3 min with the machine shared.
    epochs: int = 15
    batch_size: int = 32
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    width: int = 16
    seed: int = 0
    train_limit: int | None = None
    augment: bool = True
    #: Coverage below this does not count for the keypoint (see ``BallNet.keypoints``).
    coverage_floor: float = 0.1
    #: Fraction of each mini-batch replaced by white frames (visibility target 0).
    blank_fraction: float = 0.1
    #: Weight of the visibility cross-entropy against the position MSE (m²).
    visibility_weight: float = 0.01

    def __post_init__(self):
        """Refuse a value of another type or out of its range (ValueError naming the field)."""
        integers = {"epochs": 1, "batch_size": 1, "width": 1, "seed": 0}
        for name, least in integers.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name}: expected an integer >= {least}, got {value!r}")
        limit = self.train_limit
        if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int)
                                  or limit < 1):
            raise ValueError(f"train_limit: expected None or an integer >= 1, got {limit!r}")
        if not isinstance(self.augment, bool):
            raise ValueError(f"augment: expected a bool, got {self.augment!r}")
        ranges = {"learning_rate": (0.0, np.inf, False), "weight_decay": (0.0, np.inf, True),
                  "coverage_floor": (0.0, 1.0, True), "blank_fraction": (0.0, 1.0, True),
                  "visibility_weight": (0.0, np.inf, True)}
        for name, (low, high, closed) in ranges.items():
            value = getattr(self, name)
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not number or not np.isfinite(value) or not (
                    (low <= value if closed else low < value) and value < high):
                bracket = "[" if closed else "("
                raise ValueError(f"{name}: expected a finite number in {bracket}{low}, {high}),"
                                 f" got {value!r}")


def random_flips(images: torch.Tensor, positions: torch.Tensor, generator: torch.Generator,
                 camera: dict):
    """Flip each image (B, 3, h, w) left-right and/or up-down with probability 1/2 each.

    A flip maps the pixel u to (W - 1) - u (v to (H - 1) - v) of the full image; the
    label (B, 3) m moves with it through the fitted ``camera``:
    x' = unproject((W - 1) - (fx x / z + cx)) with z unchanged (likewise y), for either
    sign of fx, fy. Only the light now comes from another side. Returns new tensors.
    """
    images, positions = images.clone(), positions.clone()
    for axis, dim, size, f, c in ((0, 3, WIDTH, "fx", "cx"), (1, 2, HEIGHT, "fy", "cy")):
        flip = torch.rand(len(images), generator=generator) < 0.5
        if flip.any():
            images[flip] = torch.flip(images[flip], dims=(dim,))
            z = positions[flip, 2]
            pixel = camera[f] * positions[flip, axis] / z + camera[c]
            positions[flip, axis] = ((size - 1 - pixel) - camera[c]) * z / camera[f]
    return images, positions


def detect(model: nn.Module, images: torch.Tensor, batch_size: int = 128, device=None):
    """(positions (N, 3) float32 m, visibility probability (N,) float32) of uint8 images
    (N, 3, h, w); evaluation mode, no gradients."""
    device = device or next(model.parameters()).device
    model.eval()
    positions, visible = [], []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            p, logit = model(to_input(images[start:start + batch_size].to(device)))
            positions.append(p.cpu())
            visible.append(torch.sigmoid(logit).cpu())
    return (torch.cat(positions).numpy().astype(np.float32),
            torch.cat(visible).numpy().astype(np.float32))


def detection_mse(model: nn.Module, images: torch.Tensor, positions, in_view=None,
                  batch_size: int = 128, device=None) -> tuple[np.ndarray, float]:
    """(predictions (N, 3) float32, mean squared error (m², averaged over the 3 axes)) of
    ``model`` on uint8 ``images`` (N, 3, h, w) against label ``positions`` (N, 3), the error
    over the rows ``in_view`` (bool (N,); default all; NaN when none)."""
    predictions, _ = detect(model, images, batch_size, device)
    keep = np.ones(len(predictions), bool) if in_view is None else np.asarray(in_view, bool)
    error = predictions[keep] - np.asarray(positions)[keep]
    return predictions, float(np.mean(error**2)) if len(error) else float("nan")


def label_masks(images: torch.Tensor, positions, camera: dict,
                blobs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Training targets (in view (N,), visible (N,)) of uint8 images (N, 3, h, w) with labels.

    In view: ``view_status``'s wholly-in-view disc and a complete blob in the image.
    Visible: the disc overlaps the image and the image has a blob core. ``blobs``: the
    images' ``blob_measurements`` when already made.
    """
    inside, overlap = view_status(camera, np.asarray(positions, dtype=float))
    blobs = blob_measurements(images) if blobs is None else blobs
    return inside & blobs["complete"], overlap & blobs["found"]


# ----------------------------------------------------------------------------- every image

#: Wholly-in-view training images on which ``fit_locator`` calibrates the sphere's radius.
RADIUS_CALIBRATION_IMAGES = 60
#: The silhouette fit's box: the training labels' box widened by this share of its size.
LABEL_BOX_PAD = 0.02
#: A partly visible ball counts as "a quarter in view" from this fraction of its disc on.
QUARTER = 0.25


def pure_white(images) -> np.ndarray:
    """(N,) bool: which uint8 images (N, ...) hold no pixel below 255 (no ball to see)."""
    images = np.asarray(images)
    return images.reshape(len(images), -1).min(axis=1) == 255


def _channels_last(images) -> np.ndarray:
    """uint8 images (N, 3, h, w) (tensor or array) as a numpy array (N, h, w, 3)."""
    array = images.numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
    return np.ascontiguousarray(array.transpose(0, 2, 3, 1))


def fit_locator(images, positions, camera: dict, blobs: dict | None = None) -> dict:
    """What ``locate`` needs beyond the CNN, fitted on training images (N, 3, h, w) uint8
    with their label positions (N, 3) m and the fitted ``camera``.

    Returns plain data (stored in checkpoints): ``{"radius": the sphere radius m that
    makes silhouette fits match the labels' depths (``silhouette.calibrate_radius``, on
    the first RADIUS_CALIBRATION_IMAGES images whose blob is complete), "lower", "upper":
    the labels' box (3,) m (``silhouette.label_bounds``), "white_guess": (3,) m the mean
    label of the pure white images, "white_images": their count}``. A white image
    shows nothing, so under squared error the best guess for it is that mean (the labels'
    mean when the training set holds no white image).
    """
    p = check_shape("positions", positions, (len(images), 3))
    blobs = blob_measurements(images) if blobs is None else blobs
    images = _channels_last(images)
    pinhole = PinholeCamera.from_mapping(camera)
    lower, upper = silhouette.label_bounds(p, pad=LABEL_BOX_PAD)
    whole = np.flatnonzero(blobs["complete"])[:RADIUS_CALIBRATION_IMAGES]
    radius = silhouette.calibrate_radius(images[whole], p[whole], pinhole,
                                         camera["k"] / abs(camera["fx"]), (lower, upper),
                                         silhouette.image_size_factor(images[0]))
    white = pure_white(images)
    guess = p[white].mean(axis=0) if white.any() else p.mean(axis=0)
    return {"radius": radius, "lower": lower.tolist(), "upper": upper.tolist(),
            "white_guess": guess.tolist(), "white_images": int(white.sum())}


def checked_locator(locator) -> dict:
    """``locator`` (``fit_locator``'s dict) with its values checked; ``ValueError`` naming
    the entry that is missing, of another shape or not finite."""
    if not isinstance(locator, dict):
        raise ValueError(f"locator: expected a dict of radius, lower, upper, white_guess, "
                         f"got {type(locator).__name__}")
    out = {}
    for key, shape in (("radius", ()), ("lower", (3,)), ("upper", (3,)), ("white_guess", (3,))):
        if key not in locator:
            raise ValueError(f"locator: expected an entry {key!r}, got keys {sorted(locator)}")
        value = check_shape(f"locator[{key!r}]", locator[key], shape)
        if not np.isfinite(value).all():
            raise ValueError(f"locator[{key!r}]: expected finite values, got {value}")
        out[key] = float(value) if shape == () else value.tolist()
    if out["radius"] <= 0 or not np.all(np.less(out["lower"], out["upper"])):
        raise ValueError(f"locator: expected radius > 0 and lower < upper, got {out}")
    out["white_images"] = int(locator.get("white_images", 0))
    return out


def image_routes(images, blobs: dict | None = None) -> np.ndarray:
    """Which estimate ``locate`` gives each uint8 image (N, 3, h, w): (N,) str, "cnn" (the
    blob is complete: the CNN sees the whole ball), "silhouette" (the blob touches the
    border, or only a sliver too faint for a blob core holds ink: the ball is partly in
    view) or "guess" (a pure white image: nothing to see). ``blobs``: the images'
    ``blob_measurements`` when already made."""
    complete = (blob_measurements(images) if blobs is None else blobs)["complete"]
    return np.where(complete, "cnn", np.where(pure_white(images), "guess", "silhouette"))


def locate(model: BallNet, images, batch_size: int = 128, device=None,
           progress: bool = True, blobs: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The detector on every image: (positions (N, 3) float32 m, visibility (N,) float32).

    uint8 images (N, 3, h, w). A ball seen whole (``image_routes`` "cnn") is the CNN's
    ``detect``; a ball cut by the border ("silhouette") is located by the sphere whose
    image matches what the image shows (``silhouette.fit_silhouette``: its centre may
    lie outside the frame); an image without a ball ("guess") gets the training set's
    mean white-image position, the MSE-optimal guess. The visibility is the CNN's head
    on every image (a filter makes a frame without a visible ball a missing measurement).
    ``blobs``: the images' ``blob_measurements`` when already made.
    """
    if model.locator is None:
        raise ValueError("model: expected a detector with a fitted locator (fit_locator), "
                         "got none")
    positions, visible = detect(model, images, batch_size, device)
    routes = image_routes(images, blobs)
    cut = np.flatnonzero(routes == "silhouette")
    if len(cut):
        small = _channels_last(images[cut])
        pinhole = PinholeCamera.from_mapping(model.camera)
        box = (np.array(model.locator["lower"]), np.array(model.locator["upper"]))
        factor = silhouette.image_size_factor(small[0])
        bar = progress_bar(range(len(cut)), desc="locating balls cut by the border",
                           unit="img", enabled=progress and len(cut) >= 20)
        for k in bar:
            positions[cut[k]] = silhouette.fit_silhouette(small[k], pinhole,
                                                          model.locator["radius"], box, factor)[0]
    positions[routes == "guess"] = model.locator["white_guess"]
    return positions, visible


def visible_fraction(camera: dict, positions, samples: int = 64) -> np.ndarray:
    """Fraction (N,) of each ball's disc (radius k / z around its projection through the
    fitted ``camera``) that lies inside the 640 x 480 image, of label positions (N, 3) m
    (``silhouette.disc_in_image``; 0 behind the camera)."""
    p = check_shape("positions", positions, (None, 3))
    uv, r = project_labels(camera, p)
    front = p[:, 2] > 0
    fraction = np.zeros(len(p))
    fraction[front] = silhouette.disc_in_image(uv[front], r[front], samples)
    return fraction


def view_parts(images, truth, camera: dict) -> dict:
    """The parts of a set in ``mse_breakdown`` (each (N,) bool) of uint8 ``images``
    (N, 3, h, w) with label positions ``truth`` (N, 3) m, and the visible fraction (N,):

    * ``not_in_view``: pure white images (no pixel below 255 in the downsampled copy);
    * ``in_view``: the others whose disc lies wholly in the image (``view_status``);
    * ``partly_in_view``: the rest, and ``partly_in_view_quarter`` those of them with at
      least a quarter of the disc in the image (``visible_fraction``).
    """
    truth = check_shape("truth", truth, (len(images), 3))
    white = pure_white(images)
    inside = view_status(camera, truth)[0]
    fraction = visible_fraction(camera, truth)
    return {"in_view": inside & ~white, "partly_in_view": ~inside & ~white,
            "partly_in_view_quarter": ~inside & ~white & (fraction >= QUARTER),
            "not_in_view": white, "fraction": fraction}


def mse_breakdown(prefix: str, predictions, truth, images, camera: dict,
                  white_guess) -> dict:
    """The handout's MSE over every image and its parts (m², mean over x, y, z).

    ``predictions``, ``truth`` (N, 3) m of uint8 ``images`` (N, 3, h, w); the parts are
    ``view_parts``'s, each with its count (an MSE is None for an empty part), and
    ``floor``: the share of the whole MSE that the white images force on any detector
    guessing ``white_guess`` (3,) m for them (the training set's mean white position):
    their squared error summed, over N.

    Keys ``{prefix}_mse``, ``{prefix}_images`` and ``{prefix}_mse_<part>``,
    ``{prefix}_<part>_count``, ``{prefix}_mse_floor``.
    """
    truth = check_shape("truth", truth, (None, 3))
    predictions = check_shape("predictions", predictions, truth.shape)
    parts = view_parts(images, truth, camera)
    parts.pop("fraction")
    squared = np.mean((predictions - truth) ** 2, axis=1)
    out = {f"{prefix}_mse": float(squared.mean()), f"{prefix}_images": len(truth)}
    for part, mask in parts.items():
        out[f"{prefix}_mse_{part}"] = float(squared[mask].mean()) if mask.any() else None
        out[f"{prefix}_{part}_count"] = int(mask.sum())
    white = parts["not_in_view"]
    forced = np.mean((np.asarray(white_guess, dtype=float) - truth[white]) ** 2, axis=1)
    out[f"{prefix}_mse_floor"] = float(forced.sum() / len(truth))
    return out


def train_detector(train_set: BallImageDataset, test_set: BallImageDataset | None = None,
                   config: DetectorConfig = DetectorConfig(), device=None, progress: bool = True):
    """Fit the label camera, then train a ``BallNet`` on ``train_set``; return ``(model, history)``.

    ``history`` = {"epoch", "train_mse", "test_mse", "seconds", "epoch_seconds",
    "train_in_view", "train_visible", "test_in_view"}: per epoch, the MSE (m², averaged
    over x, y, z) on the train set's wholly-in-view images (the mean of the epoch's
    mini-batch position losses, training mode) and on the test set's (evaluation mode,
    after the epoch), the elapsed seconds, and the counts of images used. A tqdm bar
    shows the epochs. Deterministic for a seed on the CPU. ``model.camera`` holds the fit.
    """
    device = choose_device() if device is None else torch.device(device)
    if device.type == "cpu":
        torch.set_num_threads(free_cpu_threads())
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    images, positions = train_set.tensors()
    if config.train_limit is not None:
        images, positions = images[:config.train_limit], positions[:config.train_limit]
    blobs = blob_measurements(images)
    camera = fit_label_camera(blobs, positions.numpy().astype(float))
    locator = fit_locator(images, positions.numpy().astype(float), camera, blobs)
    in_view, visible = label_masks(images, positions.numpy(), camera, blobs)
    in_view_t, visible_t = torch.from_numpy(in_view), torch.from_numpy(visible).float()
    test_in_view = None
    if test_set is not None:
        test_in_view = label_masks(test_set.images, test_set.positions.numpy(), camera)[0]
    model = BallNet(config.width, input_size=(images.shape[3], images.shape[2]),
                    coverage_floor=config.coverage_floor, camera=camera,
                    locator=locator).to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    steps_per_epoch = -(-len(images) // config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, config.learning_rate,
                                                   total_steps=config.epochs * steps_per_epoch)
    bce = nn.BCEWithLogitsLoss()
    history = {"epoch": [], "train_mse": [], "test_mse": [], "seconds": [], "epoch_seconds": [],
               "train_in_view": int(in_view.sum()), "train_visible": int(visible.sum()),
               "test_in_view": None if test_in_view is None else int(test_in_view.sum())}
    start = time.perf_counter()
    bar = progress_bar(range(1, config.epochs + 1), desc="training the ball detector",
                       unit="epoch", enabled=progress)
    for epoch in bar:
        epoch_start = time.perf_counter()
        model.train()
        order = torch.randperm(len(images), generator=generator)
        total, counted = 0.0, 0
        for first in range(0, len(images), config.batch_size):
            index = order[first:first + config.batch_size]
            batch, target = images[index], positions[index]
            mask, seen = in_view_t[index].clone(), visible_t[index].clone()
            if config.augment:
                batch, target = random_flips(batch, target, generator, camera)
            blank = torch.rand(len(index), generator=generator) < config.blank_fraction
            if blank.any():
                batch = batch.clone()
                batch[blank] = 255
                mask[blank], seen[blank] = False, 0.0
            predicted, logit = model(to_input(batch.to(device)))
            weight = mask.to(device).float()
            squared = ((predicted - torch.nan_to_num(target.to(device))) ** 2).mean(dim=1)
            position_loss = (squared * weight).sum() / weight.sum().clamp(min=1.0)
            loss = position_loss + config.visibility_weight * bce(logit, seen.to(device))
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
            total += float(position_loss.detach()) * float(weight.sum())
            counted += int(weight.sum())
        train_mse = total / max(counted, 1)
        test_mse = (detection_mse(model, *test_set.tensors(), test_in_view, device=device)[1]
                    if test_set is not None else float("nan"))
        history["epoch"].append(epoch)
        history["train_mse"].append(train_mse)
        history["test_mse"].append(test_mse)
        history["seconds"].append(time.perf_counter() - start)
        history["epoch_seconds"].append(time.perf_counter() - epoch_start)
        bar.set_postfix(train_mse=f"{train_mse:.2e}", test_mse=f"{test_mse:.2e}")
    return model.cpu(), history


def save_detector(path: Path, model: BallNet, config: DetectorConfig, history: dict,
                  extra: dict | None = None) -> Path:
    """Write the model's weights, config, fitted camera and history to ``path`` atomically.

    Only tensors and plain lists, dicts, numbers and strings: it loads with
    ``torch.load(..., weights_only=True)``.
    """
    if model.locator is None:
        raise ValueError("model: expected a detector with a fitted locator (fit_locator), got "
                         "none")
    payload = {"format": CHECKPOINT_FORMAT, "state_dict": model.state_dict(),
               "config": asdict(config), "history": history, "camera": dict(model.camera),
               "locator": dict(model.locator),
               "input_size": list(model.input_size), **(extra or {})}
    return save_torch(payload, path, command="pset4 train")


def read_checkpoint(path: Path) -> dict:
    """The checkpoint's contents, loaded with ``weights_only=True`` (nothing in it runs).

    Raises ``MissingInputError`` when absent and ``BadInputError`` when it is corrupt,
    holds anything but tensors and plain data (a pickled callable is refused, not run)
    or predates the fitted camera; both name ``pset4 train``.
    """
    path = Path(path)
    if not path.exists():
        raise MissingInputError("the ball detector's checkpoint is missing", path=path,
                                command="pset4 train")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise BadInputError(f"refused: not a weights-only checkpoint, it holds other objects "
                            f"({_unpickling_reason(error)}); nothing in it was run", path=path,
                            command="pset4 train --force") from None
    except (OSError, RuntimeError, EOFError, ValueError) as error:
        raise BadInputError(f"not a readable checkpoint ({type(error).__name__}: "
                            f"{str(error)[:160]})", path=path,
                            command="pset4 train --force") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise BadInputError(f"expected a detector checkpoint of format {CHECKPOINT_FORMAT} "
                            f"(with the fitted camera), got format {found}", path=path,
                            command="pset4 train --force")
    return payload


def _unpickling_reason(error: Exception) -> str:
    """The line of torch's weights-only refusal that names the object (no ANSI codes)."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    named = [line for line in lines if "Unsupported" in line or "GLOBAL" in line]
    reason = (named or lines or [type(error).__name__])[0]
    return reason.split(" Please use")[0].rstrip(".")[:160]


def load_detector(path: Path) -> tuple[BallNet, dict]:
    """``(model on the CPU in eval mode, the checkpoint's other entries)`` from ``path``
    (``read_checkpoint``: weights only)."""
    return detector_from_checkpoint(read_checkpoint(path), path)


def detector_from_checkpoint(payload: dict, path: Path) -> tuple[BallNet, dict]:
    """``load_detector`` of contents already read from ``path`` by ``read_checkpoint``
    (``path`` names the file in errors); the weights are taken out of ``payload``.

    A configuration with a missing or an unknown key, a camera or locator entry that is
    missing, of another type or not finite, or weights of another shape: ``BadInputError``
    naming ``pset4 train --force``.
    """
    payload = dict(payload)
    try:
        config = DetectorConfig(**payload["config"])
        model = BallNet(config.width, input_size=tuple(payload["input_size"]),
                        coverage_floor=config.coverage_floor, camera=payload["camera"],
                        locator=payload["locator"])
        model.load_state_dict(payload.pop("state_dict"))
    except KeyError as error:
        raise BadInputError(f"not a complete detector checkpoint: no entry {error}", path=path,
                            command="pset4 train --force") from None
    except (TypeError, ValueError, RuntimeError) as error:
        raise BadInputError(f"not a valid detector checkpoint ({type(error).__name__}: "
                            f"{str(error)[:160]})", path=path,
                            command="pset4 train --force") from None
    return model.eval(), payload


# ----------------------------------------------------------------------------- noise model
