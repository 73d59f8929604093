"""How much of a difference between two training runs is the seed? (problem 1e ablation)

The default run and the run without left-right consistency differ by one loss term; a
second seed of each tells whether their difference exceeds the seed-to-seed spread. Each run
is the full default configuration (about 4-5 minutes on two shared CPU cores), so the study
is not part of any ``pset4`` step: run ``python -m p1.depth_seed_study [seed ...]`` (default
seed 1; seed 0 is the shipped pair of checkpoints). It writes ``p1/depth_seed_study.json``,
which ``pset4 figures`` (stage ``p1_depth``) quotes under ``seed_study``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

from p1.synthetic import StereoRig
from p1.train_depth import (
    ABLATION_CHECKPOINT,
    DEFAULT,
    SHIPPED_CHECKPOINT,
    evaluation_summary,
    summary_path,
)
from p1.train_depth import train as train_network
from pset4.atomic import atomic_path

STUDY_PATH = Path(__file__).with_name("depth_seed_study.json")


def _row(seed: int, lr_weight: float, train_seconds: float, summary: dict) -> dict:
    return {"seed": seed, "lr_weight": lr_weight, "train_seconds": train_seconds,
            "plain": summary["plain"], "post_processed": summary["post_processed"],
            "edge_px": summary["edges"]}


def shipped_rows() -> list:
    """Seed 0: the evaluations written beside the shipped checkpoints."""
    rows = []
    for path, lr_weight in ((SHIPPED_CHECKPOINT, 1.0), (ABLATION_CHECKPOINT, 0.0)):
        summary_file = summary_path(path)
        if summary_file.exists():
            s = json.loads(summary_file.read_text(encoding="utf-8"))
            rows.append(_row(s["config"]["seed"], lr_weight, s["train_seconds"],
                             s["evaluation"]))
    return rows


def run_study(seeds=(1,)) -> list:
    """Train the default configuration with and without LR consistency for each seed."""
    rig = StereoRig()
    rows = shipped_rows()
    for seed in seeds:
        for lr_weight in (1.0, 0.0):
            config = replace(DEFAULT, seed=seed, lr_weight=lr_weight)
            model, info = train_network(config, rig)
            rows.append(_row(seed, lr_weight, info["train_seconds"],
                             evaluation_summary(model, rig)))
    with atomic_path(STUDY_PATH, force=True) as tmp:
        tmp.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return rows


def load_study() -> list | None:
    """The rows of ``p1/depth_seed_study.json``, or None when the study was not run."""
    return json.loads(STUDY_PATH.read_text(encoding="utf-8")) if STUDY_PATH.exists() else None


if __name__ == "__main__":
    run_study(tuple(int(s) for s in sys.argv[1:]) or (1,))
