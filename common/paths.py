"""Where the project reads and writes: data under ``data/``, results under ``outputs/``."""

from __future__ import annotations

import os
from pathlib import Path

#: The repository root (the folder holding p2.py). ``PSET4_ROOT`` overrides it.
REPO_ROOT = Path(os.environ.get("PSET4_ROOT", Path(__file__).resolve().parents[1]))
DATA_DIR = REPO_ROOT / "data"
OUTPUT_DIR = REPO_ROOT / "outputs"
FIGURE_DIR = OUTPUT_DIR / "figures"
METRICS_PATH = OUTPUT_DIR / "metrics.json"


def fast_mode() -> bool:
    """True when ``PSET4_FAST=1``: the small configuration used by CI and the notebooks' tests."""
    return os.environ.get("PSET4_FAST", "0").strip().lower() in {"1", "true", "yes"}
