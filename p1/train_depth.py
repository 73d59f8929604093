"""Training the small Monodepth network on synthetic stereo pairs (``pset4 train-depth``,
the ``train`` of the stage ``p1_depth``).

The network sees the left image only and predicts both disparities; the loss is the
problem-1 Monodepth loss (:func:`p1.losses.monodepth_loss`: appearance, left-right
consistency, edge-aware smoothness, the paper's weights) at every output scale, each
disparity upsampled to the input size first (Monodepth2-style), the smoothness weight
divided by 2^s at scale s (Monodepth). The training pairs are flipped with
:class:`p1.problems.StereoRandomFlip` (mirror both views and swap them).

Keeping the shipped checkpoint safe. ``pset4 train-depth`` (the default, ~5 minutes on two
CPU cores) writes ``p1/depth_checkpoint.pt`` and its evaluation ``p1/depth_checkpoint.json``
only when they are absent or ``--force`` is given; without ``--force`` an existing
checkpoint is kept and nothing is trained. With ``--force`` the old checkpoint is first
copied to ``outputs/depth/depth_checkpoint.previous.pt``, the new one is written atomically
(an interrupted run leaves the old file), and the shipped file is in git anyway
(``git checkout p1/depth_checkpoint.pt`` restores it). ``--fast`` (under a minute, for CI)
never touches ``p1/``: it writes ``outputs/depth/fast_checkpoint.pt``.
``pset4 train-depth-ablation`` does the same for the run without the left-right
consistency term (``p1/depth_checkpoint_no_lr.pt``, fast: ``outputs/depth/``).
"""

from __future__ import annotations

import json
import math
import pickle
import shutil
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import torch

from common.progress import progress_bar
from p1.depth_eval import evaluate_depth
from p1.depth_net import DEFAULT_CHANNELS, DepthNet, count_parameters, upsample
from p1.losses import ALPHA, APPEARANCE_WEIGHT, LR_WEIGHT, SMOOTHNESS_WEIGHT, monodepth_loss
from p1.problems import StereoRandomFlip
from p1.synthetic import TEST_SEED, TRAIN_SEED, StereoRig, make_dataset
from pset4 import paths
from pset4.atomic import atomic_path, keep_existing, save_torch
from pset4.device import choose_device, free_cpu_threads
from pset4.errors import BadInputError, MissingInputError

#: The shipped checkpoints (committed) and their evaluation summaries.
SHIPPED_CHECKPOINT = Path(__file__).with_name("depth_checkpoint.pt")
ABLATION_CHECKPOINT = Path(__file__).with_name("depth_checkpoint_no_lr.pt")
#: Held-out pairs evaluated at the end of training and at figure time (``stages.p1_depth``).
HELD_OUT_PAIRS = 64


@dataclass(frozen=True)
class DepthTrainConfig:
    """Hyper-parameters of one training run (the loss weights are Godard et al.'s)."""
    steps: int = 1000
    batch_size: int = 8
    learning_rate: float = 2e-3
    lr_drop_at: float = 0.8  # the learning rate drops tenfold after this fraction of steps
    train_pairs: int = 400
    appearance_weight: float = APPEARANCE_WEIGHT
    lr_weight: float = LR_WEIGHT
    smoothness_weight: float = SMOOTHNESS_WEIGHT
    alpha: float = ALPHA
    flip: bool = True
    seed: int = 0
    channels: tuple = DEFAULT_CHANNELS
    scales: int = 1  # three scales cost about twice as much per CPU step (the loss dominates)
    norm: bool = True


#: The default run (the shipped checkpoint) and the CI run, by ``fast``; where each writes
#: (its plain run, and the run without left-right consistency).
DEFAULT = DepthTrainConfig()
FAST = replace(DEFAULT, steps=50, train_pairs=48)
CONFIGS = {False: DEFAULT, True: FAST}


def fast_dir() -> Path:
    """Where fast runs and backups go (never p1/): outputs/depth/."""
    return paths.output_dir() / "depth"


def checkpoints(fast: bool) -> tuple[Path, Path]:
    """(the plain run's checkpoint, the run's without left-right consistency) by ``fast``."""
    if fast:
        return fast_dir() / "fast_checkpoint.pt", fast_dir() / "fast_checkpoint_no_lr.pt"
    return SHIPPED_CHECKPOINT, ABLATION_CHECKPOINT


def summary_path(checkpoint: Path) -> Path:
    """The JSON evaluation summary written beside a checkpoint."""
    return Path(checkpoint).with_suffix(".json")


def multiscale_loss(outputs: list, left: torch.Tensor, right: torch.Tensor,
                    config: DepthTrainConfig) -> dict:
    """Mean over scales of :func:`monodepth_loss` with each disparity upsampled to (H, W).

    outputs: the network's list of (B, 2, h, w) disparities, finest first; left, right:
    (B, 3, H, W). The smoothness weight is divided by 2^s at scale s (Monodepth).
    """
    totals: dict = {}
    for s, disp in enumerate(outputs):
        full = upsample(disp, left.shape[-2:])
        terms = monodepth_loss(left, right, full[:, :1], full[:, 1:],
                               appearance_weight=config.appearance_weight,
                               lr_weight=config.lr_weight,
                               smoothness_weight=config.smoothness_weight / 2 ** s,
                               alpha=config.alpha)
        for name, value in terms.items():
            totals[name] = totals.get(name, 0.0) + value / len(outputs)
    return totals


def make_model(config: DepthTrainConfig) -> DepthNet:
    """The network of a configuration."""
    return DepthNet(channels=tuple(config.channels), scales=config.scales, norm=config.norm)


def _batch(left, right, indices, flip):
    """Stack the pairs ``indices``, each flipped (mirrored and swapped) at random."""
    pairs = [{"left_image": left[i], "right_image": right[i]} for i in indices.tolist()]
    if flip is not None:
        pairs = [flip(p) for p in pairs]
    return (torch.stack([p["left_image"] for p in pairs]),
            torch.stack([p["right_image"] for p in pairs]))


def train(config: DepthTrainConfig = DEFAULT, rig: StereoRig | None = None, device=None,
          progress: bool = True, data: dict | None = None):
    """Train a network; return (model, info) with the loss history and the timing.

    ``data`` (make_dataset format) replaces the generated training pairs (tests). The run
    is seeded by ``config.seed`` (initial weights, batches, flips).
    """
    rig = rig or StereoRig()
    device = device or choose_device()
    threads = free_cpu_threads()
    torch.set_num_threads(threads)
    start = time.perf_counter()
    if data is None:
        data = make_dataset(config.train_pairs, TRAIN_SEED, rig, progress=progress)
    left = torch.from_numpy(data["left_image"])
    right = torch.from_numpy(data["right_image"])
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    model = make_model(config).to(device)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    flip = StereoRandomFlip(generator=generator) if config.flip else None
    history = {"step": [], "total": [], "appearance": [], "lr_consistency": [], "smoothness": []}
    drop_step = int(config.lr_drop_at * config.steps)
    bar = progress_bar(range(config.steps), enabled=progress,
                       desc=f"training the disparity network ({device}, {threads} thread(s))")
    model.train()
    for step in bar:
        if step == drop_step:
            for group in optimiser.param_groups:
                group["lr"] = config.learning_rate / 10
        indices = torch.randint(0, left.shape[0], (config.batch_size,), generator=generator)
        img_l, img_r = _batch(left, right, indices, flip)
        img_l, img_r = img_l.to(device), img_r.to(device)
        terms = multiscale_loss(model(img_l), img_l, img_r, config)
        optimiser.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimiser.step()
        if step % 10 == 0 or step == config.steps - 1:
            history["step"].append(step)
            for name in ("total", "appearance", "lr_consistency", "smoothness"):
                history[name].append(float(terms[name].detach()))
            bar.set_postfix(loss=f"{history['total'][-1]:.4f}")
    info = {"history": history, "train_seconds": time.perf_counter() - start,
            "threads": threads, "device": str(device), "parameters": count_parameters(model),
            "torch_version": str(torch.__version__)}
    return model, info


def save_depth_checkpoint(path: Path, model: DepthNet, config: DepthTrainConfig,
                          rig: StereoRig, info: dict) -> Path:
    """Write the weights, configuration, rig and training info to ``path`` atomically."""
    payload = {"state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "config": asdict(config) | {"channels": list(config.channels)},
               "rig": asdict(rig), "info": info}
    return save_torch(payload, path, command=checkpoint_command(path))


def checkpoint_command(path: Path) -> str:
    """The command that remakes the checkpoint ``path`` (``--force``: it exists)."""
    for fast in (False, True):
        plain, ablation = checkpoints(fast)
        option = " --fast" if fast else ""
        if Path(path) == plain:
            return f"pset4 train-depth{option} --force"
        if Path(path) == ablation:
            return f"pset4 train-depth-ablation{option} --force"
    return "pset4 train-depth --force"


def _bad(path: Path, message: str):
    return BadInputError(f"not a depth checkpoint of pset4 train-depth: {message}", path=path,
                         command=checkpoint_command(path))


def _check_keys(path: Path, where: str, value, expected) -> None:
    """``value`` must be a dict with exactly the keys ``expected``."""
    if not isinstance(value, dict):
        raise _bad(path, f"expected {where} to be a dict, got {type(value).__name__}")
    missing, extra = sorted(set(expected) - set(value)), sorted(set(value) - set(expected))
    if missing or extra:
        raise _bad(path, f"{where}: expected the keys {', '.join(sorted(expected))}; "
                         + "; ".join(f"{label} {', '.join(map(str, keys))}" for label, keys
                                     in (("missing", missing), ("unknown", extra)) if keys))


def _check_number(path: Path, where: str, value, kind: type, low=None, high=None) -> None:
    """``value`` must be a ``kind`` (int: a whole number, float: any finite real; never a
    bool unless ``kind`` is bool) within [low, high]."""
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value)
    ok = ok and (low is None or value >= low) and (high is None or value <= high)
    if not ok:
        bounds = "" if low is None else f" in [{low}, {'inf' if high is None else high}]"
        raise _bad(path, f"expected {where} a {kind.__name__}{bounds}, got {value!r}")


#: StereoRig fields: (type, low, high). The network needs H and W multiples of 32, >= 64.
RIG_FIELDS = {"height": (int, 64, None), "width": (int, 64, None),
              "focal_fraction": (float, 1e-6, None), "baseline": (float, 1e-6, None),
              "camera_height": (float, 1e-6, None), "horizon_fraction": (float, 0.0, 1.0),
              "wall_depth": (float, 1e-6, None)}


def checked_payload(payload, path: Path) -> tuple[DepthTrainConfig, StereoRig]:
    """Check a loaded checkpoint ``payload`` (the dict of :func:`save_depth_checkpoint`):
    exactly its keys, a configuration of exactly :class:`DepthTrainConfig`'s fields with
    values of their types, a rig of :class:`StereoRig`'s fields (sizes multiples of 32,
    positive lengths). Returns (config, rig); ``BadInputError`` naming the file, the entry,
    the expected and the actual value, and the command that remakes it, otherwise."""
    _check_keys(path, "the checkpoint", payload, ("state_dict", "config", "rig", "info"))
    config, rig = payload["config"], payload["rig"]
    _check_keys(path, "config", config, [f.name for f in fields(DepthTrainConfig)])
    for field in fields(DepthTrainConfig):
        default = getattr(DEFAULT, field.name)
        if field.name == "channels":
            channels = config["channels"]
            if not (isinstance(channels, (list, tuple)) and len(channels) == len(default)):
                raise _bad(path, f"expected config.channels a list of {len(default)} widths, "
                                 f"got {channels!r}")
            for i, width in enumerate(channels):
                _check_number(path, f"config.channels[{i}]", width, int, 1, 4096)
        elif field.name == "scales":
            _check_number(path, "config.scales", config["scales"], int, 1, 3)
        else:
            _check_number(path, f"config.{field.name}", config[field.name], type(default),
                          *((0, None) if type(default) in (int, float) else ()))
    _check_keys(path, "rig", rig, RIG_FIELDS)
    for name, (kind, low, high) in RIG_FIELDS.items():
        _check_number(path, f"rig.{name}", rig[name], kind, low, high)
        if name in ("height", "width") and rig[name] % 32:
            raise _bad(path, f"expected rig.{name} a multiple of 32, got {rig[name]}")
    if not isinstance(payload["info"], dict):
        raise _bad(path, f"expected info to be a dict, got {type(payload['info']).__name__}")
    return (DepthTrainConfig(**(config | {"channels": tuple(config["channels"])})),
            StereoRig(**rig))


def load_depth_checkpoint(path: Path, device=None):
    """Load a checkpoint: returns (model in eval mode, DepthTrainConfig, StereoRig, info).

    Raises ``MissingInputError`` when ``path`` does not exist and ``BadInputError`` (one
    line naming the file, what is wrong and the command that remakes it) when it cannot be
    read, is not a checkpoint of :func:`save_depth_checkpoint` (:func:`checked_payload`), or
    its weights do not fit its configuration. Only tensors and plain values are unpickled
    (``weights_only``): a planted object is refused, never run.
    """


    path = Path(path)
    if not path.exists():
        raise MissingInputError("depth checkpoint is missing", path=path,
                                command=checkpoint_command(path).replace(" --force", ""))
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as error:
        # torch's own text can advise weights_only=False, which would run a planted file.
        raise _bad(path, f"cannot be read ({type(error).__name__}: truncated, corrupt or "
                         "holding objects other than tensors)") from None
    config, rig = checked_payload(payload, path)
    model = make_model(config)
    try:
        model.load_state_dict(payload["state_dict"])
    except (RuntimeError, TypeError, AttributeError) as error:
        first = str(error).strip().splitlines()
        raise _bad(path, "the weights do not fit its configuration "
                         f"({first[1].strip() if len(first) > 1 else type(error).__name__})"
                   ) from None
    model.to(device or choose_device()).eval()
    return model, config, rig, payload["info"]


def evaluation_summary(model, rig: StereoRig, pairs: int = HELD_OUT_PAIRS) -> dict:
    """Evaluate on ``pairs`` held-out pairs (TEST_SEED); the numbers without the arrays."""
    data = make_dataset(pairs, TEST_SEED, rig)
    result = evaluate_depth(model, data, rig)
    result.pop("predictions")
    return result | {"held_out_pairs": pairs}


def train_and_save(checkpoint: Path, config: DepthTrainConfig, force: bool,
                   label: str) -> dict | None:
    """Train ``config`` and write ``checkpoint`` + its JSON summary, keeping existing files.

    Returns the summary, or None when an existing checkpoint was kept (no ``force``).
    """
    checkpoint = Path(checkpoint)
    if keep_existing(checkpoint, force):
        return None
    if checkpoint.exists():
        fast_dir().mkdir(parents=True, exist_ok=True)
        backup = fast_dir() / f"{checkpoint.stem}.previous.pt"
        shutil.copy2(checkpoint, backup)
        print(f"  the previous {checkpoint.name} is saved as {backup}", flush=True)
    print(f"  training {label}: {config.steps} steps of {config.batch_size} pairs "
          f"(lr_weight={config.lr_weight})", flush=True)
    rig = StereoRig()
    model, info = train(config, rig)
    start = time.perf_counter()
    summary = evaluation_summary(model, rig)
    info["eval_seconds"] = time.perf_counter() - start
    save_depth_checkpoint(checkpoint, model, config, rig, info)
    summary = {"config": asdict(config) | {"channels": list(config.channels)},
               "train_seconds": info["train_seconds"], "threads": info["threads"],
               "device": info["device"], "parameters": info["parameters"],
               "history": info["history"], "evaluation": summary}
    with atomic_path(summary_path(checkpoint), force=True) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    plain = summary["evaluation"]["plain"]
    print(f"  {label}: {info['train_seconds']:.0f} s of training, held-out abs rel "
          f"{plain['abs_rel']:.3f}, a1 {plain['a1']:.3f}; wrote {checkpoint}", flush=True)
    return summary
