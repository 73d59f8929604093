"""The stage of problem 1e: the disparity network, its training and its figures and metrics.

``make_figures`` loads the SHIPPED checkpoint ``p1/depth_checkpoint.pt`` (and the ablation
without left-right consistency, ``p1/depth_checkpoint_no_lr.pt``, when present), renders the
held-out synthetic pairs afresh (deterministic, seed ``TEST_SEED``), evaluates both networks
on them and draws the figures. ``train`` (``pset4 train``, or ``pset4 train-depth``)
trains the configuration's network (:mod:`p1.train_depth`): the full run keeps the
shipped checkpoint unless ``--force``, the fast one writes outputs/depth/ only;
``pset4 train-depth-ablation`` trains the run without left-right consistency. The seed
study (:mod:`p1.depth_seed_study`), when its JSON exists, is quoted under ``seed_study``.
"""

from __future__ import annotations

import json
import pickle
import time
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from p1.depth_eval import EDGE_FRACTION, INTERIOR, evaluate_depth
from p1.depth_seed_study import STUDY_PATH, load_study
from p1.problems import generate_image_left
from p1.synthetic import TEST_SEED, make_dataset
from p1.train_depth import (
    ABLATION_CHECKPOINT,
    CONFIGS,
    SHIPPED_CHECKPOINT,
    checkpoints,
    fast_dir,
    load_depth_checkpoint,
    train_and_save,
)
from p1.train_depth import HELD_OUT_PAIRS as TRAIN_HELD_OUT_PAIRS
from p1.units import pixels_per_unit
from pset4 import paths
from pset4.atomic import save_figure
from pset4.device import free_cpu_threads
from pset4.errors import BadInputError, MissingInputError, UserError, raise_all
from stages import Command, Stage

#: Held-out pairs evaluated at figure time, by ``fast``: the full run evaluates the same
#: pairs as the end of training (``train_depth.HELD_OUT_PAIRS``).
HELD_OUT_PAIRS = {False: TRAIN_HELD_OUT_PAIRS, True: 16}
#: Held-out pairs shown in Figure 3.
FIGURE3_EXAMPLES = (0, 1, 2)


def _image(array):
    """(3, H, W) -> (H, W, 3) for imshow."""
    return np.clip(np.moveaxis(np.asarray(array), 0, -1), 0, 1)


def figure3_predictions(data, pred, pixels, examples=FIGURE3_EXAMPLES):
    """Figure 3 of the handout on synthetic pairs: input, predicted and true disparities."""
    fig, axes = plt.subplots(len(examples), 5, figsize=(17, 1.75 * len(examples) + 0.7),
                             squeeze=False, layout="constrained")
    vmax = float(np.percentile(data["disparities"][list(examples)], 99.5) * pixels)
    titles = ("input: left image", "predicted left disparity", "predicted right disparity",
              "true left disparity", "true right disparity")
    for row, i in enumerate(examples):
        panels = (pred["left"][i], pred["right"][i], data["disparities"][i, 0],
                  data["disparities"][i, 1])
        axes[row, 0].imshow(_image(data["left_image"][i]))
        for col, panel in enumerate(panels, start=1):
            shown = axes[row, col].imshow(panel * pixels, cmap="magma", vmin=0, vmax=vmax)
        for col in range(5):
            axes[row, col].set_xticks([])
            axes[row, col].set_yticks([])
            if row == 0:
                axes[row, col].set_title(titles[col])
        axes[row, 0].set_ylabel(f"held-out pair {i}")
    bar = fig.colorbar(shown, ax=axes, shrink=0.9, pad=0.01)
    bar.set_label("disparity (px)")
    fig.suptitle("Figure 3 reproduced: a network trained on synthetic stereo (left image in, "
                 "both disparities out)")
    return fig


def edge_error_figure(results: dict, width: int, band: int):
    """Mean |d - d*| (px) against the column for the left and the right disparity."""
    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(13, 4.2), sharey=True)
    columns = np.arange(width)
    styles = {"default": {"color": "tab:blue"}, "no_lr": {"color": "tab:orange"}}
    for name, result in results.items():
        label = "with LR consistency" if name == "default" else "without LR consistency"
        profiles = result["profiles"]
        ax_l.plot(columns, profiles["left_plain"], lw=1.3, label=f"{label}, plain",
                  **styles[name])
        ax_l.plot(columns, profiles["left_post_processed"], lw=1.3, ls="--",
                  label=f"{label}, post-processed", **styles[name])
        ax_r.plot(columns, profiles["right_plain"], lw=1.3, label=f"{label}, plain",
                  **styles[name])
    for ax, side in ((ax_l, "left"), (ax_r, "right")):
        start = 0 if side == "left" else width - band
        ax.axvspan(start - 0.5, start + band - 0.5, color="tab:red", alpha=0.12,
                   label=f"{side} border band ({band} px)")
        ax.axvspan(INTERIOR[0] * width, INTERIOR[1] * width, color="tab:green", alpha=0.08,
                   label="interior")
        ax.set_xlabel("column u (px)")
        ax.set_xlim(0, width - 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", loc="upper center")
    ax_l.set_ylabel("mean |predicted - true disparity| (px)")
    ax_l.set_title("left disparity (its left border has no match in the right view)")
    ax_r.set_title("right disparity (its right border is not in the input left image)")
    fig.suptitle(f"The boundary artifacts of 1e, measured on {results['default']['pairs']} "
                 "held-out synthetic pairs (mean over rows and pairs)")
    return fig


def post_processing_figure(data, pred, pixels, i=0):
    """One example: the plain, the mirrored and the post-processed left disparity and errors
    (``pixels``: pixels per unit of disparity, W - 1)."""
    truth = data["disparities"][i, 0] * pixels
    maps = (pred["left"][i] * pixels, pred["left_flipped"][i] * pixels,
            pred["left_post_processed"][i] * pixels)
    fig, axes = plt.subplots(2, 4, figsize=(17, 4.6))
    vmax = float(np.percentile(truth, 99.5))
    axes[0, 0].imshow(_image(data["left_image"][i]))
    axes[0, 0].set_title("input: left image")
    axes[1, 0].imshow(truth, cmap="magma", vmin=0, vmax=vmax)
    axes[1, 0].set_title("true left disparity")
    titles = ("plain prediction", "mirrored prediction of the mirrored image", "post-processed")
    errors = [np.abs(m - truth) for m in maps]
    emax = float(np.percentile(np.stack(errors), 99))
    for col, (m, e, title) in enumerate(zip(maps, errors, titles), start=1):
        shown = axes[0, col].imshow(m, cmap="magma", vmin=0, vmax=vmax)
        axes[0, col].set_title(title)
        err = axes[1, col].imshow(e, cmap="viridis", vmin=0, vmax=emax)
        axes[1, col].set_title(f"|error|, mean {e.mean():.2f} px")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(shown, ax=axes[0], shrink=0.85, pad=0.01).set_label("disparity (px)")
    fig.colorbar(err, ax=axes[1], shrink=0.85, pad=0.01).set_label("|error| (px)")
    fig.suptitle(f"Monodepth post-processing of the left disparity (held-out pair {i})")
    return fig


def training_curve_figure(infos: dict):
    """Training loss (total and appearance) against the step for each run."""
    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {"default": "tab:blue", "no_lr": "tab:orange"}
    for name, info in infos.items():
        history = info["history"]
        label = "with LR consistency" if name == "default" else "without LR consistency"
        ax.plot(history["step"], history["total"], color=colours[name], lw=1.0,
                label=f"{label}: total")
        ax.plot(history["step"], history["appearance"], color=colours[name], lw=1.0, ls=":",
                label=f"{label}: appearance")
    ax.set_xlabel("training step (batches of 8 pairs)")
    ax.set_ylabel("training loss (one batch)")
    ax.set_title("Training on synthetic stereo")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def synthetic_pair_figure(data, pixels, i=0):
    """The generator's ground truth at work: a pair, its disparities and the rebuilt left view."""
    right = torch.from_numpy(data["right_image"][i:i + 1])
    disp_l = torch.from_numpy(data["disparities"][i:i + 1, :1])
    rebuilt = generate_image_left(right, disp_l)[0].numpy()
    error = np.abs(rebuilt - data["left_image"][i]).mean(axis=0)
    fig, axes = plt.subplots(2, 3, figsize=(14, 4.6), layout="constrained")
    axes[0, 0].imshow(_image(data["left_image"][i]))
    axes[0, 0].set_title("left view")
    axes[0, 1].imshow(_image(data["right_image"][i]))
    axes[0, 1].set_title("right view")
    axes[0, 2].imshow(_image(rebuilt))
    axes[0, 2].set_title("left view rebuilt from the right (true disparity)")
    vmax = float(data["disparities"][i].max() * pixels)
    for col, (channel, name) in enumerate(((0, "left"), (1, "right"))):
        shown = axes[1, col].imshow(data["disparities"][i, channel] * pixels, cmap="magma",
                                    vmin=0, vmax=vmax)
        axes[1, col].set_title(f"true {name} disparity")
    fig.colorbar(shown, ax=axes[1, 1], shrink=0.9, pad=0.01).set_label("disparity (px)")
    err = axes[1, 2].imshow(error, cmap="viridis", vmin=0, vmax=0.3)
    axes[1, 2].set_title(f"|rebuilt - left|, mean {error.mean():.3f} (occlusions, left border)")
    fig.colorbar(err, ax=axes[1, 2], shrink=0.9, pad=0.01).set_label("|error| (intensity)")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("A synthetic stereo pair (road plane, boxes, backdrop at 18 m) and its exact "
                 "ground truth")
    return fig


def headline_numbers(result: dict) -> dict:
    """The metrics of an evaluation without the arrays and the per-column profiles."""
    return {"plain": result["plain"], "post_processed": result["post_processed"],
            "right": result["right"], "edge_px": result["edges"]}


#: What remakes each input of this stage (the checkpoints ship with the repository).
CHECKPOINT_COMMANDS = {SHIPPED_CHECKPOINT: "pset4 train-depth --force",
                       ABLATION_CHECKPOINT: "pset4 train-depth-ablation --force"}
STUDY_COMMAND = "python -m p1.depth_seed_study"
#: The entries of each seed-study row that ``make_figures`` quotes (nested keys).
STUDY_KEYS = (("seed",), ("lr_weight",), ("plain", "abs_rel"), ("post_processed", "abs_rel"),
              ("edge_px", "left_plain", "edge"), ("edge_px", "left_plain", "opposite_edge"),
              ("edge_px", "left_plain", "interior"), ("edge_px", "left_post_processed", "edge"),
              ("edge_px", "right_plain", "edge"))


def missing_inputs(fast: bool = False) -> list[tuple[Path, str]]:
    """(path, command that makes it) of each required input of ``make_figures`` that is
    missing: the shipped checkpoint (the ablation and the seed study are optional)."""
    return [] if SHIPPED_CHECKPOINT.exists() else [(SHIPPED_CHECKPOINT,
                                                    CHECKPOINT_COMMANDS[SHIPPED_CHECKPOINT])]


def read_checkpoint(path: Path):
    """``load_depth_checkpoint(path)`` on the CPU, with a ``pset4.errors`` kind naming the file
    and the command that remakes it when it is missing, corrupt or of another format."""
    command = CHECKPOINT_COMMANDS.get(Path(path), "pset4 train-depth --force")
    if not Path(path).exists():
        raise MissingInputError("checkpoint is missing (restore it from the repository, or "
                                "retrain it)", path=path, command=command)
    try:
        return load_depth_checkpoint(path, device="cpu")
    except UserError as error:  # the loader's own words name the entry; add the restore
        raise BadInputError(f"{error.message}; restore the shipped one with `git checkout -- "
                            f"{shown_path(path)}` or retrain it", path=path,
                            command=command) from None
    except (RuntimeError, OSError, EOFError, KeyError, TypeError, ValueError, AttributeError,
            pickle.UnpicklingError) as error:
        # torch's own text can advise weights_only=False, which would run a planted file.
        raise BadInputError(f"not a readable depth checkpoint ({type(error).__name__}: "
                            "truncated, corrupt or not written by pset4 train-depth); restore "
                            f"the shipped one with `git checkout -- {shown_path(path)}` or retrain "
                            "it", path=path, command=command) from None


def shown_path(path: Path) -> str:
    """``path`` relative to the repository when inside it (as git wants it)."""
    try:
        return str(Path(path).resolve().relative_to(paths.CODE_ROOT))
    except ValueError:
        return str(path)


def check_study(rows, path: Path) -> None:
    """Raise ``BadInputError`` unless ``rows`` is a list of seed-study rows (``STUDY_KEYS``
    present, numbers where numbers are quoted)."""
    if not isinstance(rows, list):
        raise BadInputError(f"expected a JSON list of rows, got {type(rows).__name__}",
                            path=path, command=STUDY_COMMAND)
    for i, row in enumerate(rows):
        for keys in STUDY_KEYS:
            value = row
            for key in keys:
                value = value.get(key) if isinstance(value, dict) else None
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise BadInputError(f"row {i}: expected a number at {'.'.join(keys)}, got "
                                    f"{value!r}", path=path, command=STUDY_COMMAND)


def validate_inputs(fast: bool = False) -> None:
    """Read and check every input of ``make_figures``: the shipped checkpoint, the ablation
    (if present, and trained on the same rig) and the seed study JSON (if present)."""


    problems = []
    rigs = {}
    for path in (SHIPPED_CHECKPOINT, ABLATION_CHECKPOINT):
        if path == ABLATION_CHECKPOINT and not path.exists():
            continue
        try:
            rigs[path] = read_checkpoint(path)[2]
        except UserError as error:
            problems.append(error)
    if len(rigs) == 2 and rigs[SHIPPED_CHECKPOINT] != rigs[ABLATION_CHECKPOINT]:
        problems.append(BadInputError(
            f"trained on another rig than {SHIPPED_CHECKPOINT.name}: "
            f"{rigs[ABLATION_CHECKPOINT]} != {rigs[SHIPPED_CHECKPOINT]}",
            path=ABLATION_CHECKPOINT, command=CHECKPOINT_COMMANDS[ABLATION_CHECKPOINT]))
    if STUDY_PATH.exists():
        try:
            check_study(json.loads(STUDY_PATH.read_text(encoding="utf-8")), STUDY_PATH)
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            problems.append(BadInputError(f"not a readable JSON file ({error})",
                                          path=STUDY_PATH, command=STUDY_COMMAND))
        except UserError as error:
            problems.append(error)
    raise_all("the problem-1e inputs are unusable", problems)


def make_figures(fast: bool) -> dict:
    """Evaluate the shipped checkpoint(s) on held-out pairs; draw the 1e figures; metrics."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(free_cpu_threads())
    try:
        return draw_figures(fast)
    finally:
        torch.set_num_threads(previous_threads)  # other stages run in the same process


def draw_figures(fast: bool) -> dict:
    start = time.perf_counter()
    model, config, rig, info = load_depth_checkpoint(SHIPPED_CHECKPOINT)
    pairs = HELD_OUT_PAIRS[fast]
    data = make_dataset(pairs, TEST_SEED, rig)
    result = evaluate_depth(model, data, rig) | {"pairs": pairs}
    results, infos = {"default": result}, {"default": info}
    if ABLATION_CHECKPOINT.exists():
        ablation, _, ablation_rig, ablation_info = load_depth_checkpoint(ABLATION_CHECKPOINT)
        if ablation_rig != rig:
            raise ValueError(f"{ABLATION_CHECKPOINT} was trained on another rig: "
                             f"{ablation_rig} != {rig}")
        results["no_lr"] = evaluate_depth(ablation, data, rig) | {"pairs": pairs}
        infos["no_lr"] = ablation_info
    pred, width = result["predictions"], rig.width
    band = result["edges"]["band_columns"]
    pixels = pixels_per_unit(width)  # disparities are pixels / (W - 1)
    save_figure(figure3_predictions(data, pred, pixels), "1e_figure3")
    save_figure(edge_error_figure(results, width, band), "1e_edge_error")
    save_figure(post_processing_figure(data, pred, pixels), "1e_post_processing")
    save_figure(training_curve_figure(infos), "1e_training_curve")
    save_figure(synthetic_pair_figure(data, pixels), "1e_synthetic_pair")
    metrics = headline_numbers(result) | {
        "held_out_pairs": pairs,
        "edge_band_fraction": EDGE_FRACTION,
        "interior_fraction": list(INTERIOR),
        "training": {k: info[k] for k in ("train_seconds", "threads", "device", "parameters")}
        | {"steps": config.steps, "batch_size": config.batch_size,
           "train_pairs": config.train_pairs, "image_size": [rig.height, rig.width]},
    }
    if "no_lr" in results:
        metrics["no_lr"] = headline_numbers(results["no_lr"]) | {
            "training": {k: infos["no_lr"][k] for k in ("train_seconds", "threads")}}
    study = load_study()
    if study:
        metrics["seed_study"] = [
            {"seed": row["seed"], "lr_weight": row["lr_weight"],
             "abs_rel_plain": row["plain"]["abs_rel"],
             "abs_rel_post_processed": row["post_processed"]["abs_rel"],
             "left_edge_px_plain": row["edge_px"]["left_plain"]["edge"],
             "left_edge_px_post_processed": row["edge_px"]["left_post_processed"]["edge"],
             "left_opposite_edge_px_plain": row["edge_px"]["left_plain"]["opposite_edge"],
             "left_interior_px_plain": row["edge_px"]["left_plain"]["interior"],
             "right_edge_px_plain": row["edge_px"]["right_plain"]["edge"]}
            for row in study]
    metrics["figure_seconds"] = time.perf_counter() - start
    return metrics


def written_folders(checkpoint: Path, force: bool) -> list[Path]:
    """The folders that training into ``checkpoint`` writes in: none when it keeps an
    existing checkpoint (no ``force``), else the checkpoint's own folder, and outputs/depth/
    too when it backs an existing one up there."""
    checkpoint = Path(checkpoint)
    if checkpoint.exists() and not force:
        return []
    return [checkpoint.parent] + ([fast_dir()] if checkpoint.exists() else [])


def train(force: bool, fast: bool, ablation: bool = False) -> dict:
    """Train the ``fast`` or full configuration (``ablation``: without the left-right
    consistency term) into its checkpoint, kept unless ``force``; returns
    ``{"checkpoint": path, "trained": bool}`` and, when trained, the held-out abs rel and
    the seconds of training (``ablation_`` in front of each key for the ablation)."""
    checkpoint = checkpoints(fast)[int(ablation)]
    config = replace(CONFIGS[fast], lr_weight=0.0) if ablation else CONFIGS[fast]
    label = (f"the {'fast ' if fast else ''}run without left-right consistency" if ablation
             else "the fast run" if fast else "the default run")
    summary = train_and_save(checkpoint, config, force, label)
    metrics = {"checkpoint": shown_path(checkpoint), "trained": summary is not None}
    if summary is not None:
        metrics |= {"held_out_abs_rel": summary["evaluation"]["plain"]["abs_rel"],
                    "train_seconds": summary["train_seconds"]}
    return {f"{'ablation_' if ablation else ''}{key}": value for key, value in metrics.items()}


def writes(command: str, force: bool, fast: bool) -> list[Path]:
    """The folders that ``command`` writes in (``written_folders`` for train)."""
    if command == "train":
        return written_folders(checkpoints(fast)[0], force)
    return [paths.figure_dir()] if command == "figures" else []


STAGE = Stage(
    name="p1_depth",
    train=train,
    make_figures=make_figures,
    missing_inputs=missing_inputs,
    validate_inputs=validate_inputs,
    writes=writes,
    headlines={"1e  abs rel of the Monodepth network, plain / post-processed":
               lambda m: f"{m['plain']['abs_rel']:.3f} / {m['post_processed']['abs_rel']:.3f}"},
    commands={
        "train-depth": Command(
            run=train, writes=lambda force, fast: written_folders(checkpoints(fast)[0], force)),
        "train-depth-ablation": Command(
            run=lambda force, fast: train(force, fast, ablation=True),
            writes=lambda force, fast: written_folders(checkpoints(fast)[1], force)),
    },
)
