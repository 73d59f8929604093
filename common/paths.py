"""Where the project reads and writes: data under ``data/``, results under ``outputs/``."""

from __future__ import annotations

import os
from pathlib import Path

#: The repository: the folder holding p2.py, p1/, common/ and report/.
CODE_ROOT = Path(__file__).resolve().parents[1]
#: Where data/ and outputs/ live: the repository, unless ``PSET4_ROOT`` names another folder.
WORK_ROOT = Path(os.environ.get("PSET4_ROOT", CODE_ROOT))
DATA_DIR = WORK_ROOT / "data"
OUTPUT_DIR = WORK_ROOT / "outputs"
FIGURE_DIR = OUTPUT_DIR / "figures"
METRICS_PATH = OUTPUT_DIR / "metrics.json"


def fast_mode() -> bool:
    """True when ``PSET4_FAST=1``: the small configuration used by CI and the notebooks' tests."""
    return os.environ.get("PSET4_FAST", "0").strip().lower() in {"1", "true", "yes"}
