"""The stages of the ``pset4`` command: what each problem needs beyond its graded file.

A stage makes a problem's data, trains its learned model, draws its figures and returns
its metrics, and checks each step's inputs before the step writes anything. Each stage
module defines one :class:`Stage`, ``STAGE``; :data:`MODULES` is the one list of them,
in the handout's order. The ``pset4`` command, ``pset4 all``, the notebooks and the
report reach every stage through :func:`stage` and :func:`selected`, and no other code
names one.

Every field but ``name`` is optional: a stage without training has no ``train``, and
the checks of a stage without inputs find nothing. Folders are read at call time
(``pset4.paths``), so ``writes`` is a function of the command and its options.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

#: Stage name -> the module that defines its ``STAGE``, in the handout's order. The name
#: is the stage's section of outputs/metrics.json and its value of ``--only``.
MODULES = {
    "p1": "stages.p1_warping",
    "p1_depth": "stages.p1_depth",
    "p2": "stages.p2_mono",
    "p3": "stages.p3_stereo",
    "p4": "stages.p4_ball",
}
#: The commands of a stage's own: ``pset4 <name>`` -> (the stage, one line of help). The
#: stage's ``commands`` says what each does; the help is here so that ``pset4 --help``
#: imports no stage.
COMMANDS = {
    "train-depth": ("p1_depth", "train the problem-1 disparity network on synthetic stereo "
                                "(keeps p1/depth_checkpoint.pt unless --force; --fast writes "
                                "outputs/depth/): the train of p1_depth"),
    "train-depth-ablation": ("p1_depth", "the same without the left-right consistency term "
                                         "(p1/depth_checkpoint_no_lr.pt)"),
}


def _nothing_missing(fast: bool) -> list[tuple[Path, str]]:
    return []


def _nothing_to_check(fast: bool) -> None:
    return None


def _writes_nothing(command: str, force: bool, fast: bool) -> list[Path]:
    return []


@dataclass(frozen=True)
class Command:
    """A command of its own that a stage adds to ``pset4`` (``pset4 <name>``, listed with
    its help in :data:`COMMANDS`)."""

    #: ``run(force, fast)`` does the work.
    run: Callable[[bool, bool], object]
    #: ``writes(force, fast)``: the folders it writes in, checked before it starts.
    writes: Callable[[bool, bool], list[Path]]


@dataclass(frozen=True)
class Stage:
    """One problem's steps for ``pset4 data``, ``train`` and ``figures``.

    ``generate_data(force, fast)`` writes the data (existing files kept unless ``force``);
    ``train(force, fast) -> metrics`` trains and writes what the figures read;
    ``make_figures(fast) -> metrics`` draws the figures. Before a step runs, the command
    calls ``missing_inputs(fast) -> [(path, command that makes it)]`` and
    ``validate_inputs(fast)`` (figures) or ``validate_training_inputs(fast)`` (train),
    which raise a :class:`pset4.errors.UserError` kind for a bad input and write nothing;
    ``writes(command, force, fast)`` names the folders that ``command`` ("data", "train"
    or "figures") writes in. ``headlines`` maps a label to the text of one headline number
    of the stage's metrics (``pset4 all`` prints them); ``report_sources`` maps a name the
    report template reads (``sys.inputs``) to a function returning its text; ``commands``
    adds commands of the stage's own (named in :data:`COMMANDS`).
    """

    name: str
    generate_data: Callable[[bool, bool], None] | None = None
    train: Callable[[bool, bool], dict] | None = None
    make_figures: Callable[[bool], dict] | None = None
    missing_inputs: Callable[[bool], list[tuple[Path, str]]] = _nothing_missing
    validate_inputs: Callable[[bool], None] = _nothing_to_check
    validate_training_inputs: Callable[[bool], None] = _nothing_to_check
    writes: Callable[[str, bool, bool], list[Path]] = _writes_nothing
    headlines: dict[str, Callable[[dict], str]] = field(default_factory=dict)
    report_sources: dict[str, Callable[[], str]] = field(default_factory=dict)
    commands: dict[str, Command] = field(default_factory=dict)


def names() -> list[str]:
    """The stage names, in order."""
    return list(MODULES)


def stage(name: str) -> Stage:
    """The ``Stage`` called ``name`` (its module is imported now); ``KeyError`` for another name."""
    found = importlib.import_module(MODULES[name]).STAGE
    if not isinstance(found, Stage) or found.name != name:
        raise TypeError(f"{MODULES[name]}.STAGE: expected the Stage {name!r}, got {found!r}")
    listed = {command for command, (owner, _) in COMMANDS.items() if owner == name}
    if set(found.commands) != listed:
        raise TypeError(f"{MODULES[name]}.STAGE.commands: expected {sorted(listed)} "
                        f"(stages.COMMANDS), got {sorted(found.commands)}")
    return found


def selected(only=None) -> list[Stage]:
    """Every stage, or those named in ``only`` (in the registry's order)."""
    return [stage(name) for name in MODULES if not only or name in only]
