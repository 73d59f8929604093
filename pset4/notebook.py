"""Small helpers for the notebooks: run a stage's step, show saved figures, print metrics."""

from __future__ import annotations

import json
from argparse import Namespace

import stages
from pset4 import cli, paths
from pset4.errors import MissingInputError
from pset4.metrics import jsonable, load_metrics
from pset4.reads import check_png


def show(*names: str) -> None:
    """Display ``outputs/figures/<name>.png`` for each name, in order.

    A missing figure raises ``MissingInputError`` (a ``FileNotFoundError``), a truncated
    or corrupt one ``BadInputError``, each naming the file and what remakes it.
    """
    from IPython.display import Image, display

    for name in names:
        path = paths.figure_dir() / f"{name}.png"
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


def run_step(step: str, stage: str, fast: bool, force: bool = False) -> dict:
    """``pset4 <step> --only <stage>`` ("data", "train" or "figures") in the notebook, as the
    command runs it (its inputs checked first, its metrics stored in outputs/metrics.json);
    returns the stage's metrics. A user's mistake is raised, with its one-line message."""
    commands = {"data": cli.cmd_data, "train": cli.cmd_train, "figures": cli.cmd_figures}
    if step not in commands:
        raise ValueError(f"step: expected one of {', '.join(commands)}, got {step!r}")
    if stage not in stages.names():
        raise ValueError(f"stage: expected one of {', '.join(stages.names())}, got {stage!r}")
    paths.check_environment()
    commands[step](Namespace(only=[stage], fast=fast, force=force))
    return load_metrics().get(stage, {})
