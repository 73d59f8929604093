"""Small helpers for the notebooks: show saved figures and print metrics readably."""

from __future__ import annotations

import json

from pset4.errors import MissingInputError
from pset4.io import check_png, jsonable, update_metrics
from pset4.paths import FIGURE_DIR


def show(*names: str) -> None:
    """Display ``outputs/figures/<name>.png`` for each name, in order.

    A missing figure raises ``MissingInputError`` (a ``FileNotFoundError``), a truncated
    or corrupt one ``BadInputError``, each naming the file and what remakes it.
    """
    from IPython.display import Image, display

    for name in names:
        path = FIGURE_DIR / f"{name}.png"
        if not path.exists():
            raise MissingInputError("figure is missing: run the cell that makes the figures",
                                    path=path)
        display(Image(filename=str(check_png(path, command="pset4 figures"))))


def print_metrics(metrics: dict, digits: int = 4) -> None:
    """Print a metrics dict as indented JSON, floats rounded to ``digits`` significant digits."""

    def rounded(value):
        if isinstance(value, float):
            return float(f"{value:.{digits}g}")
        if isinstance(value, dict):
            return {k: rounded(v) for k, v in value.items()}
        if isinstance(value, list):
            return [rounded(v) for v in value]
        return value

    print(json.dumps(rounded(jsonable(metrics)), indent=2))


def record(section: str, metrics: dict) -> dict:
    """Store ``metrics`` under ``section`` of outputs/metrics.json (as ``pset4`` does, with the
    configuration of ``PSET4_FAST``); return them."""
    from pset4.cli import configuration
    from pset4.paths import fast_mode

    update_metrics(section, metrics | {"configuration": configuration(fast_mode())})
    return metrics
