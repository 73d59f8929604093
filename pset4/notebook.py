"""Small helpers for the notebooks: run a stage's step, show saved figures, print metrics."""

from __future__ import annotations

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


def print_metrics(metrics: dict, digits: int = 4, items: int = 6) -> None:
    """Print a metrics dict one number per line, ``section.name: value``: floats to
    ``digits`` significant digits, a list inline (its first ``items`` entries and its
    length when longer), a multi-line text as its lines."""

    def shown(value) -> str:
        if isinstance(value, float):
            return f"{value:.{digits}g}"
        if isinstance(value, list):
            head = ", ".join(shown(v) for v in value[:items])
            return f"[{head}{f', ... ({len(value)} values)' if len(value) > items else ''}]"
        if isinstance(value, dict):
            return "{" + ", ".join(f"{k}: {shown(v)}" for k, v in value.items()) + "}"
        return str(value)

    def lines(value, prefix: str):
        if isinstance(value, dict) and not (prefix and all(
                not isinstance(v, (dict, list)) for v in value.values()) and len(value) <= 3):
            for key, item in value.items():
                yield from lines(item, f"{prefix}.{key}" if prefix else str(key))
        elif isinstance(value, str) and "\n" in value:
            yield f"{prefix}:"
            yield from (f"    {line}" for line in value.splitlines())
        else:
            yield f"{prefix}: {shown(value)}"

    print("\n".join(lines(jsonable(metrics), "")))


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
