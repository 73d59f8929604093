"""The learned ball detector of problem 4 (a CNN regressing the 3D position) and its yardstick.

Camera frame as everywhere (x right, y down, z forward, metres). The network
``BallNet`` reads an image downsampled to ``DETECTOR_SIZE`` = 160 x 120 (box average
of 4 x 4 pixels, ``common.ball_render.downsample``) and outputs the ball centre
(x, y, z) in metres. It is a *spatial-softmax keypoint* network:

* a small convolutional stem at 80 x 60 produces a keypoint logit map whose
  spatial softmax gives the expected pixel (u, v) of the ball (in full-resolution
  pixels, sub-pixel accurate);
* a depth head reads globally pooled features and the log of a soft "ball area"
  (the sum of a learned sigmoid mask: the apparent area falls as 1/z²) and
  predicts log z;
* the 3D point is the back-projection through K: x = (u - cx) z / f, y = (v - cy) z / f.

Training minimises the mean squared error of (x, y, z) in m² with Adam and a
one-cycle learning rate, from a fixed seed, on the best available device
(``common.device.choose_device``).

The classical baseline ``classical_detect`` segments the red pixels, takes their
centroid and apparent radius sqrt(area / pi) and back-projects through K with the
known ball radius.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage
from torch import nn
from tqdm.auto import tqdm

from common.ball_render import (
    BALL_RADIUS,
    DETECTOR_SIZE,
    dataset_layout,
    downsample,
    read_png,
)
from common.camera import CX, CY, FOCAL, HEIGHT, WIDTH
from common.checks import check_shape
from common.device import choose_device, free_cpu_threads
from common.io import atomic_path
from common.paths import DATA_DIR

#: Where ``pset4 train`` keeps the detector and the noise covariance estimated from it.
CHECKPOINT_PATH = DATA_DIR / "Q4_detector.pt"
NOISE_PATH = DATA_DIR / "Q4_observation_noise.json"
#: Printed when data is missing.
MAKE_DATA = "run `pset4 data` to render it"


# ----------------------------------------------------------------------------- data


def load_small_images(paths, cache: Path | None = None, size=DETECTOR_SIZE,
                      progress: bool = True) -> np.ndarray:
    """Downsampled uint8 images (N, h, w, 3) of the PNGs ``paths`` (each 640 x 480 RGB).

    Uses ``cache`` (written by ``pset4 data``) when it exists, holds N images and is
    newer than every PNG; otherwise decodes and downsamples each PNG. Raises
    ``FileNotFoundError`` naming ``pset4 data`` when an image is missing and
    ``ValueError`` when one is not 640 x 480 RGB.
    """
    paths = [Path(p) for p in paths]
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise FileNotFoundError(f"{len(missing)} image(s) missing, first {missing[0]}; {MAKE_DATA}")
    if cache is not None and Path(cache).exists():
        newest = max(p.stat().st_mtime for p in paths)
        if Path(cache).stat().st_mtime >= newest:
            small = np.load(cache, mmap_mode="r")
            if small.shape == (len(paths), size[1], size[0], 3):
                return np.asarray(small)
    out = np.empty((len(paths), size[1], size[0], 3), dtype=np.uint8)
    for i, path in enumerate(tqdm(paths, desc=f"reading {paths[0].parent.name}", unit="img",
                                  disable=not progress)):
        image = read_png(path)
        if image.shape != (HEIGHT, WIDTH, 3):
            raise ValueError(f"{path}: expected a {WIDTH} x {HEIGHT} RGB image "
                             f"(shape ({HEIGHT}, {WIDTH}, 3)), got shape {image.shape}")
        out[i] = downsample(image, size)
    return out


class BallImageDataset(torch.utils.data.Dataset):
    """Downsampled ball images with their camera-frame positions (m).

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
    def from_folder(cls, name: str, data_dir: Path = DATA_DIR, limit: int | None = None,
                    progress: bool = True) -> BallImageDataset:
        """The data set ``name`` ("train", "test", "B", "D") of ``data_dir`` (first ``limit``).

        Raises ``FileNotFoundError`` naming ``pset4 data`` when its files are missing.
        """
        layout = dataset_layout(data_dir)
        if name not in layout:
            raise ValueError(f"name: expected one of {sorted(layout)}, got {name!r}")
        paths, positions_path, cache = layout[name]
        if not positions_path.exists():
            raise FileNotFoundError(f"{positions_path} is missing; {MAKE_DATA}")
        positions = np.load(positions_path)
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


# ----------------------------------------------------------------------------- network


def _conv(cin: int, cout: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BallNet(nn.Module):
    """Spatial-softmax keypoint CNN: image (B, 3, h, w) -> ball centre (B, 3) in metres.

    The input is ``to_input`` of a ``DETECTOR_SIZE`` image; ``input_size`` = (w, h).

    * Keypoint: a per-pixel map at the input resolution, c = sigmoid(f(image)) with f
      a 1 x 1 convolution plus a small 3 x 3 residual CNN, estimates how much of each
      pixel the ball covers. The spatial softmax of log (c - floor)₊, i.e. the weights
      (c - floor)₊ / sum (c - floor)₊, gives the expected pixel (u, v), sub-pixel
      accurate; sum c is the apparent area. ``coverage_floor`` (0 for checkpoints that
      predate it) keeps the background's faint coverage out of the keypoint.
    * Depth: log z = log 5 + a (log area - log area_5) + MLP(features), with a
      (initialised to -1/2: the area falls as 1/z²) and the MLP learned; the MLP
      reads the ray direction, the coverage's area and second moments, globally
      pooled CNN features (a pixel-unshuffle by 4 and 3 x 3 convolutions) and the
      features at the keypoint, so that it can correct for occluding stripes and the
      stretched image of an off-axis ball.
    * The 3D point is the back-projection x = (u - cx) z / f, y = (v - cy) z / f.
    """

    def __init__(self, width: int = 16, input_size=DETECTOR_SIZE, coverage_floor: float = 0.0):
        super().__init__()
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
        self.stem = nn.Sequential(nn.PixelUnshuffle(4), _conv(48, width, 1), _conv(width, width),
                                  _conv(width, width))
        self.body = nn.Sequential(_conv(width, 2 * width, 3, 2), _conv(2 * width, 2 * width))
        self.depth = nn.Sequential(nn.Linear(5 * width + 6, 64), nn.ReLU(inplace=True),
                                   nn.Linear(64, 1))
        nn.init.zeros_(self.depth[2].weight)
        nn.init.zeros_(self.depth[2].bias)
        self.area_slope = nn.Parameter(torch.tensor(-0.5))
        #: log of the apparent area (input pixels) of the ball on the axis at z = 5 m.
        self.log_area_5 = float(np.log(np.pi * (FOCAL * BALL_RADIUS / 5.0 / self.factor) ** 2))
        # Full-resolution pixel coordinates of the input pixels' centres.
        self.register_buffer("u_grid", (torch.arange(input_size[0]) + 0.5) * self.factor - 0.5)
        self.register_buffer("v_grid", (torch.arange(input_size[1]) + 0.5) * self.factor - 0.5)

    def keypoints(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(u (B,), v (B,)) expected pixel of the ball (full resolution) and z (B,) metres."""
        coverage = torch.sigmoid(self.coverage(images) + self.refine(images))[:, 0]
        area = coverage.sum(dim=(1, 2)) + 1e-3
        weights = coverage / area[:, None, None]  # = spatial softmax of log(coverage)
        # The keypoint weighs only the coverage above a floor: the background's faint
        # coverage, about 1 % of the mass, would pull (u, v) about 1 % of the way to the
        # image centre.
        mass = torch.relu(coverage - self.coverage_floor)
        key = mass / (mass.sum(dim=(1, 2)) + 1e-3)[:, None, None]
        u = (key.sum(dim=1) * self.u_grid).sum(dim=1)
        v = (key.sum(dim=2) * self.v_grid).sum(dim=1)
        # Second moments of the coverage (input px²): with the area they tell a thin
        # occluding stripe (area lost, extent kept) from a farther ball.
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
        tan_u, tan_v = ((u.detach() - CX) / FOCAL)[:, None], ((v.detach() - CY) / FOCAL)[:, None]
        log_area = torch.log(area)[:, None] - self.log_area_5
        pooled = torch.cat([deep.mean(dim=(2, 3)), deep.amax(dim=(2, 3)), attended,
                            tan_u, tan_v, tan_u**2 + tan_v**2, log_area, moments], dim=1)
        log_z = np.log(5.0) + self.area_slope * log_area[:, 0] + self.depth(pooled)[:, 0]
        return u, v, torch.exp(log_z)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        u, v, z = self.keypoints(images)
        return torch.stack([(u - CX) * z / FOCAL, (v - CY) * z / FOCAL, z], dim=1)


# ----------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of ``train_detector`` (the default is ``pset4 train``'s)."""

    epochs: int = 25
    batch_size: int = 32
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    width: int = 16
    seed: int = 0
    train_limit: int | None = None
    augment: bool = True
    #: Coverage below this does not count for the keypoint (see ``BallNet.keypoints``).
    coverage_floor: float = 0.1


def random_flips(images: torch.Tensor, positions: torch.Tensor, generator: torch.Generator):
    """Flip each image (B, 3, h, w) left-right and/or up-down with probability 1/2 each.

    A flip maps the pixel u to (W - 1) - u (v to (H - 1) - v) of the full image, so
    the ball centre (B, 3) m becomes x' = ((W - 1 - u) - cx) z / f with z unchanged
    (likewise y'). Only the light now comes from another side. Returns new tensors.
    """
    images, positions = images.clone(), positions.clone()
    for axis, dim, size, centre in ((0, 3, WIDTH, CX), (1, 2, HEIGHT, CY)):
        flip = torch.rand(len(images), generator=generator) < 0.5
        if flip.any():
            images[flip] = torch.flip(images[flip], dims=(dim,))
            z = positions[flip, 2]
            pixel = positions[flip, axis] * FOCAL / z + centre
            positions[flip, axis] = ((size - 1 - pixel) - centre) * z / FOCAL
    return images, positions


def evaluate(model: nn.Module, images: torch.Tensor, positions: torch.Tensor | None = None,
             batch_size: int = 128, device=None):
    """Predictions (N, 3) float32 numpy of uint8 ``images`` (N, 3, h, w); with
    ``positions`` also the mean squared error (m², averaged over the 3 axes)."""
    device = device or next(model.parameters()).device
    model.eval()
    out = []
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            batch = to_input(images[start:start + batch_size].to(device))
            out.append(model(batch).cpu())
    predictions = torch.cat(out).numpy().astype(np.float32)
    if positions is None:
        return predictions
    return predictions, float(np.mean((predictions - positions.numpy()) ** 2))


def train_detector(train_set: BallImageDataset, test_set: BallImageDataset | None = None,
                   config: TrainConfig = TrainConfig(), device=None, progress: bool = True):
    """Train a ``BallNet`` on ``train_set``; return ``(model, history)``.

    ``history`` = {"epoch": [...], "train_mse": [...], "test_mse": [...], "seconds": [...]}:
    per epoch, the mean squared error (m², averaged over x, y, z) on the train set
    (the average of the epoch's mini-batch losses, in training mode) and on the test
    set (evaluation mode, after the epoch), and the elapsed seconds. A tqdm bar
    shows the epochs. Deterministic for a seed on the CPU.
    """
    device = choose_device() if device is None else torch.device(device)
    if device.type == "cpu":
        torch.set_num_threads(free_cpu_threads())
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    images, positions = train_set.tensors()
    if config.train_limit is not None:
        images, positions = images[:config.train_limit], positions[:config.train_limit]
    model = BallNet(config.width, input_size=(images.shape[3], images.shape[2]),
                    coverage_floor=config.coverage_floor).to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    steps_per_epoch = -(-len(images) // config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, config.learning_rate,
                                                   total_steps=config.epochs * steps_per_epoch)
    history = {"epoch": [], "train_mse": [], "test_mse": [], "seconds": []}
    start = time.perf_counter()
    bar = tqdm(range(1, config.epochs + 1), desc="training the ball detector", unit="epoch",
               disable=not progress)
    for epoch in bar:
        model.train()
        order = torch.randperm(len(images), generator=generator)
        total = 0.0
        for first in range(0, len(images), config.batch_size):
            index = order[first:first + config.batch_size]
            batch, target = images[index].to(device), positions[index].to(device)
            if config.augment:
                batch, target = random_flips(batch, target, generator)
            loss = torch.mean((model(to_input(batch)) - target) ** 2)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
            total += float(loss.detach()) * len(index)
        train_mse = total / len(images)
        test_mse = (evaluate(model, *test_set.tensors(), device=device)[1]
                    if test_set is not None else float("nan"))
        history["epoch"].append(epoch)
        history["train_mse"].append(train_mse)
        history["test_mse"].append(test_mse)
        history["seconds"].append(time.perf_counter() - start)
        bar.set_postfix(train_mse=f"{train_mse:.2e}", test_mse=f"{test_mse:.2e}")
    return model.cpu(), history


def save_checkpoint(path: Path, model: BallNet, config: TrainConfig, history: dict,
                    extra: dict | None = None) -> Path:
    """Write the model's weights, its config and training history to ``path`` atomically."""
    payload = {"state_dict": model.state_dict(), "config": asdict(config), "history": history,
               "input_size": list(model.input_size), **(extra or {})}
    with atomic_path(path, force=True) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load_checkpoint(path: Path = CHECKPOINT_PATH) -> tuple[BallNet, dict]:
    """``(model on the CPU in eval mode, the checkpoint's other entries)`` from ``path``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing; run `pset4 train` to train the detector")
    payload = torch.load(path, map_location="cpu", weights_only=False)
    # Checkpoints from before the coverage floor was introduced were trained without one.
    config = TrainConfig(**{"coverage_floor": 0.0, **payload["config"]})
    model = BallNet(config.width, input_size=tuple(payload["input_size"]),
                    coverage_floor=config.coverage_floor)
    model.load_state_dict(payload.pop("state_dict"))
    return model.eval(), payload


# ----------------------------------------------------------------------------- noise model


def residual_covariance(predictions, truth) -> np.ndarray:
    """Diagonal observation-noise covariance R (3, 3) in m² from detector residuals.

    ``predictions`` and ``truth`` (N, 3) in metres. R_kk = mean over the N samples
    of (prediction - truth)_k²: the per-axis mean squared residual, i.e. the
    variance about zero, so that a systematic bias of the detector counts as noise
    rather than making the filter over-confident. Rows with NaN are ignored.
    """
    p = check_shape("predictions", predictions, (None, 3))
    t = check_shape("truth", truth, (p.shape[0], 3))
    residual = p - t
    residual = residual[np.isfinite(residual).all(axis=1)]
    if len(residual) < 2:
        raise ValueError(f"predictions: expected at least 2 finite rows, got {len(residual)}")
    return np.diag(np.mean(residual**2, axis=0))


def normalized_errors(predictions, truth, R) -> np.ndarray:
    """rᵀ R⁻¹ r (N,) of the residuals r = predictions - truth (N, 3) m; R (3, 3) m²."""
    r = np.asarray(predictions, dtype=float) - np.asarray(truth, dtype=float)
    return np.einsum("ni,in->n", r, np.linalg.solve(R, r.T))


def save_noise(R: np.ndarray, path: Path = NOISE_PATH, note: str = "", model: str = "",
               gate: dict | None = None) -> Path:
    """Store the diagonal of R (3, 3) m², and the NIS gate, as JSON at ``path`` atomically.

    ``model`` names the checkpoint whose residuals (and predictions) these are; ``gate``
    (``{"nis": threshold, ...}``) is the outlier gate calibrated on the same detector.
    """
    R = check_shape("R", R, (3, 3))
    payload = {"R_diagonal_m2": np.diag(R).tolist(), "note": note, "model": model}
    if gate is not None:
        payload["gate"] = gate
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(json.dumps(payload, indent=2) + "\n")
    return Path(path)


def noise_model(path: Path = NOISE_PATH) -> str | None:
    """The checkpoint name recorded by ``save_noise`` (None when there is no file)."""
    path = Path(path)
    return json.loads(path.read_text()).get("model") if path.exists() else None


def load_noise(path: Path = NOISE_PATH) -> np.ndarray | None:
    """R (3, 3) from ``save_noise``'s file, or None when there is none."""
    path = Path(path)
    if not path.exists():
        return None
    return np.diag(json.loads(path.read_text())["R_diagonal_m2"])


def load_gate(path: Path = NOISE_PATH) -> dict | None:
    """The gate stored by ``save_noise`` (``{"nis": ..., ...}``), or None when there is none."""
    path = Path(path)
    return json.loads(path.read_text()).get("gate") if path.exists() else None


# ----------------------------------------------------------------------------- baseline


#: A (smoothed) pixel is the ball's when its green channel is below ``DARK_THRESHOLD``
#: (half way between the white background and the ball's rim, G ~ 0.05) and it is red.
DARK_THRESHOLD = 0.55
REDNESS_THRESHOLD = 0.2
#: Smallest connected region (px) kept by the baseline.
MIN_REGION = 10


def distance_from_radius(rho, theta) -> np.ndarray:
    """Distance |c| (m) of the ball centre from its image's equivalent radius ``rho`` (px).

    Inverts ``common.ball_render.apparent_radius`` (sqrt(a b) of the silhouette
    ellipse) for the angle ``theta`` (rad) of the centre from the optical axis, by
    bisection on the subtended half-angle alpha; shapes broadcast.
    """
    rho, theta = np.broadcast_arrays(np.asarray(rho, float), np.asarray(theta, float))
    lo, hi = np.full(rho.shape, 1e-6), np.full(rho.shape, 0.5)
    for _ in range(60):
        alpha = 0.5 * (lo + hi)
        major = 0.5 * FOCAL * (np.tan(theta + alpha) - np.tan(theta - alpha))
        minor = FOCAL * np.sin(alpha) / np.sqrt(np.cos(theta) ** 2 - np.sin(alpha) ** 2)
        small = np.sqrt(major * minor) < rho
        lo, hi = np.where(small, alpha, lo), np.where(small, hi, alpha)
    return BALL_RADIUS / np.sin(0.5 * (lo + hi))


def classical_detect(image: np.ndarray) -> np.ndarray:
    """Classical detector: ball centre (3,) m from a 640 x 480 uint8 RGB image; NaN if none.

    The image is smoothed (Gaussian, sigma 1 px); the ball's pixels are those whose
    green channel falls below ``DARK_THRESHOLD`` and whose redness R - G exceeds
    ``REDNESS_THRESHOLD``, in regions of at least ``MIN_REGION`` pixels. The convex
    hull of those pixels (which bridges a thin occluding stripe) gives the centroid
    (u, v) and the equivalent radius rho = sqrt(area / pi); ``distance_from_radius``
    turns rho into the distance along the ray K⁻¹ (u, v, 1), with the known radius
    r = 0.2 m.
    """
    from skimage.morphology import convex_hull_image

    image = check_shape("image", image, (HEIGHT, WIDTH, 3)) / 255.0
    smooth = ndimage.gaussian_filter(image, (1.0, 1.0, 0.0))
    mask = (smooth[..., 1] < DARK_THRESHOLD) & (smooth[..., 0] - smooth[..., 1] > REDNESS_THRESHOLD)
    labels, count = ndimage.label(mask)
    if count == 0:
        return np.full(3, np.nan)
    sizes = np.bincount(labels.ravel())[1:]
    keep = np.isin(labels, 1 + np.flatnonzero(sizes >= MIN_REGION))
    if not keep.any():
        return np.full(3, np.nan)
    rows, cols = np.nonzero(keep)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    hull = convex_hull_image(keep[r0:r1, c0:c1])
    hull_rows, hull_cols = np.nonzero(hull)
    u, v = hull_cols.mean() + c0, hull_rows.mean() + r0
    rho = np.sqrt(hull.sum() / np.pi)
    ray = np.array([(u - CX) / FOCAL, (v - CY) / FOCAL, 1.0])
    theta = np.arctan(np.hypot(ray[0], ray[1]))
    return distance_from_radius(rho, theta) * ray / np.linalg.norm(ray)


def classical_detect_files(paths, progress: bool = True) -> np.ndarray:
    """``classical_detect`` of each PNG in ``paths``: (N, 3) metres (NaN where none)."""
    return np.stack([classical_detect(read_png(p))
                     for p in tqdm(list(paths), desc="classical detector", unit="img",
                                   disable=not progress)])
