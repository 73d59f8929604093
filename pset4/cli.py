"""The ``pset4`` command: one entry point for data, training, figures, benchmarks and the report.

The problems' work is done by the stages (:mod:`stages`, one registry): ``pset4 data``
runs each selected stage's ``generate_data``, ``pset4 train`` its ``train``, ``pset4
figures`` its ``make_figures``; a stage's own commands (``pset4 train-depth``) come from
its ``commands``. Before a step writes anything, the command checks every selected
stage's inputs (``missing_inputs``, ``validate_inputs``, ``validate_training_inputs``)
and the folders it writes (``writes``), and reports every problem together. Metrics go
to ``outputs/metrics.json`` under the stage's name. Benchmarks are modules of
``benchmarks/`` with ``run(fast: bool) -> (table: str, numbers: dict)``.

Every command first checks the environment (``PSET4_ROOT``, ``PSET4_FAST``,
``PSET4_THREADS``), removes the temporaries that killed runs left in the folders it
writes (never those of a run still going), and checks that those folders are writable and
``outputs/metrics.json`` is readable. A user's mistake is printed as one line naming
the file and the command that fixes it, exit status 2; a bug keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
import time
from pathlib import Path

import stages
from common.checks import GradedFunctionError
from common.noise_file import NoiseFileError
from common.observation_noise import NOISE_FILE
from pset4 import paths
from pset4.atomic import check_writable, sweep_stale_temporaries
from pset4.autograder import build_zip
from pset4.errors import BadInputError, MissingInputError, UserError, UserErrors, raise_all
from pset4.metrics import load_metrics, update_metrics
from pset4.paths import CODE_ROOT, check_environment, fast_mode
from pset4.report import build_report

#: Benchmark modules run by ``pset4 bench``.
BENCHMARKS = [
    "benchmarks.bench_sampler",
    "benchmarks.bench_filter",
    "benchmarks.bench_filters",
]


def _stage_steps(step: str, only=None):
    """(stage name, the stage's ``step`` function) of each selected stage that has one."""
    for stage in stages.selected(only):
        function = getattr(stage, step)
        if function is not None:
            yield stage.name, function


def say(message: str) -> None:
    print(f"[pset4] {message}", flush=True)


def _writes(step: str, args, force: bool | None = None) -> list[Path]:
    """The folders that ``step`` ("data", "train", "figures") of the selected stages writes
    in (each stage's ``writes``); with ``force=True``, every folder it may write in (where
    a killed run may have left a temporary)."""
    force = args.force if force is None else force
    return [folder for stage in stages.selected(args.only)
            for folder in stage.writes(step, force, args.fast)]


def _raise_all(command: str, problems: list) -> None:
    """Raise the one problem, or a ``UserErrors`` of all of them; nothing if none."""
    unique = list({str(p): p for p in problems}.values())
    raise_all(f"{command} cannot start, {len(unique)} problems", unique)


def preflight_problems(writes=(), metrics: bool = True) -> list:
    """The user errors that stop a command before it writes: each folder of ``writes`` that
    cannot be written (tried, see ``check_writable``; a folder inside one already reported is
    not tried), and an unreadable metrics.json."""
    problems, blocked = [], []
    for folder in dict.fromkeys(writes):
        if any(Path(folder).is_relative_to(b) for b in blocked):
            continue  # inside a folder already reported: one fix at a time
        try:
            check_writable(folder)
        except UserError as error:
            problems.append(error)
            blocked.append(Path(folder))
    if metrics:
        try:
            load_metrics()
        except UserError as error:
            problems.append(error)
    return problems


def missing_problem(command: str, fast: bool, only=None):
    """One ``MissingInputError`` naming every missing input by the command that makes it
    (from each stage's ``missing_inputs``), or None when nothing is missing."""
    missing: dict[str, list] = {}
    for _, check in _stage_steps("missing_inputs", only):
        for path, making in check(fast):
            missing.setdefault(making, []).append(path)
    if not missing:
        return None
    data_dir = paths.data_dir()
    needs = []
    for making, files in missing.items():
        # One group per place: data/ first, then each other folder (p1/ of the code).
        groups: dict = {}
        for path in sorted(files, key=lambda p: not Path(p).is_relative_to(data_dir)):
            folder = data_dir if Path(path).is_relative_to(data_dir) else Path(path).parent
            groups.setdefault(folder, []).append(Path(path).relative_to(folder))
        places = [f"{', '.join(map(str, names))} (in {folder})"
                  for folder, names in groups.items()]
        needs.append(f"run `{making}` for {' and '.join(places)}")
    return MissingInputError(f"{command} needs files that are missing: " + "; ".join(needs))


def validation_problems(fast: bool, only=None, function: str = "validate_inputs") -> list:
    """The user errors that each stage's ``validate_inputs(fast)`` raises (every stage runs).

    ``function`` names another check of the same form: ``pset4 train`` runs each stage's
    ``validate_training_inputs(fast)``, where a stage defines one.
    """
    problems = []
    for _, validate in _stage_steps(function, only):
        try:
            validate(fast)
        except UserErrors as errors:
            problems.extend(errors.errors)
        except UserError as error:
            problems.append(error)
    return problems


#: The steps that make or remake inputs of later steps (``pset4 all``).
MAKING_STEPS = ("data", "train")


def _mended_on_the_way(error, force: bool) -> bool:
    """Whether a step of this run fixes ``error``: its command is ``pset4 data`` or ``pset4
    train`` (steps of the run), and the file is missing (made) or ``force`` remakes it."""
    words = (getattr(error, "command", None) or "").split()
    step_fixes_it = len(words) > 1 and words[0] == "pset4" and words[1] in MAKING_STEPS
    return step_fixes_it and (force or isinstance(error, MissingInputError))


def early_input_problems(args) -> list:
    """For a command whose first steps make inputs of its later ones (``pset4 all``):
    every problem of the selected stages' training and figure inputs
    (``validate_training_inputs``, ``validate_inputs``) that no step of this run mends, found
    before its first step writes. Without ``--force`` an existing bad file is kept by every
    step, so it is reported now; a missing one that ``pset4 data`` or ``train`` makes is not."""
    problems = (validation_problems(args.fast, args.only, "validate_training_inputs")
                + validation_problems(args.fast, args.only))
    return [p for p in problems if not _mended_on_the_way(p, args.force)]


def cmd_data(args) -> None:
    sweep(_writes("data", args, force=True))
    writes = _writes("data", args)
    _raise_all("pset4 data", preflight_problems(writes, metrics=False))
    for name, generate in _stage_steps("generate_data", args.only):
        say(f"data: {name}")
        generate(args.force, args.fast)


def cmd_train(args) -> None:
    # Check before training (minutes) that its checkpoints, predictions and metrics can be
    # saved, and the training inputs of each stage.
    sweep([*_writes("train", args, force=True), paths.output_dir()])
    writes = [*_writes("train", args), paths.output_dir()]
    problems = preflight_problems(writes)
    problems += validation_problems(args.fast, args.only, "validate_training_inputs")
    _raise_all("pset4 train", problems)
    for name, train in _stage_steps("train", args.only):
        say(f"train: {name}")
        update_metrics(name, train(args.force, args.fast))


def fast_over_full_problems(args) -> list[UserError]:
    """A fast run never replaces a full run's results: with ``--fast``, each selected stage
    whose numbers in metrics.json are the full configuration's is a problem naming the way
    (a root of its own for fast runs). A corrupt metrics.json is left to the other checks."""
    if not args.fast:
        return []
    try:
        metrics = load_metrics()
    except UserError:
        return []
    full = [name for name in (args.only or stages.names())
            if metrics.get(name, {}).get("configuration") == "full"]
    if not full:
        return []
    return [BadInputError(
        f"holds the full run's numbers of {', '.join(full)}; a fast run would replace them and "
        "their figures: run the fast configuration in a folder of its own (PSET4_ROOT=/tmp/fast "
        "pset4 ... --fast), or move outputs/ aside", path=paths.metrics_path())]


def configuration(fast: bool) -> str:
    """The name stored with every stage's figure metrics: "fast" or "full" (the report
    refuses to mix them)."""
    return "fast" if fast else "full"


def cmd_figures(args) -> None:
    # Read and check every stage's inputs first: a problem stops before anything is written.
    writes = [paths.output_dir(), *_writes("figures", args)]
    sweep(writes)
    problems = preflight_problems(writes) + fast_over_full_problems(args)
    missing = missing_problem("pset4 figures", args.fast, args.only)
    if missing is not None:
        problems.append(missing)
    else:
        problems += validation_problems(args.fast, args.only)
    _raise_all("pset4 figures", problems)
    for name, make in _stage_steps("make_figures", args.only):
        say(f"figures and metrics: {name}")
        update_metrics(name, make(args.fast) | {"configuration": configuration(args.fast)})
    say(f"figures in {paths.figure_dir()}, metrics in {paths.metrics_path()}")


def cmd_bench(args) -> None:
    sweep([paths.output_dir()])
    _raise_all("pset4 bench", preflight_problems([paths.output_dir()]))
    for module_name in BENCHMARKS:
        say(f"benchmark: {module_name}")
        table, numbers = importlib.import_module(module_name).run(fast=args.fast)
        print(table, flush=True)
        update_metrics("bench", {module_name.rsplit(".", 1)[-1]: numbers})


def cmd_zip(args) -> None:
    sweep([paths.output_dir()])
    _raise_all("pset4 zip", preflight_problems([paths.output_dir()], metrics=False))
    say(f"autograder archive: {build_zip()}")
    noise = paths.data_dir() / NOISE_FILE
    if not noise.is_file():
        say(f"note: without {noise} (run `pset4 train`) the archive holds no R: its p4.py "
            "refits R from data/Q4B_predictions.npy or uses the default")


def cmd_report(args) -> None:
    sweep([paths.output_dir()])
    _raise_all("pset4 report", preflight_problems([paths.output_dir()]))
    say(f"report: {build_report()}")


def stage_commands() -> dict:
    """The commands of the stages' own (name -> (function, help), ``stages.COMMANDS``): each
    checks the folders it writes, then runs the stage's ``Command``."""
    def runner(name: str, stage_name: str):
        def run(args):
            command = stages.stage(stage_name).commands[name]
            sweep(command.writes(True, args.fast))
            writes = command.writes(args.force, args.fast)
            _raise_all(f"pset4 {name}", preflight_problems(writes, metrics=False))
            command.run(args.force, args.fast)
        return run

    return {name: (runner(name, stage_name), help_text)
            for name, (stage_name, help_text) in stages.COMMANDS.items()}


#: The steps of ``pset4 all``, in order.
ALL_STEPS = ["data", "train", "figures", "bench", "report", "zip"]


def commands() -> dict:
    """The command table: name -> (function, help), the one list that the parser and
    ``pset4 all`` (its ``ALL_STEPS``) both read."""
    return {
        "data": (cmd_data, "generate every data set (never overwrites without --force)"),
        "train": (cmd_train, "train the learned models and write their predictions"),
        "figures": (cmd_figures, "run the filters, draw every figure, write outputs/metrics.json"),
        "bench": (cmd_bench, "run the benchmarks and print their tables"),
        "report": (cmd_report, "build outputs/pset4_report.pdf with every figure and written "
                               "answer"),
        "zip": (cmd_zip, "write outputs/autograder.zip with the code for the course's autograder"),
        **stage_commands(),
        "all": (cmd_all, "every step in order: " + ", ".join(ALL_STEPS)),
    }


#: What ``--fast`` and ``--force`` mean for each command that takes them (None: it has no
#: such option; ``zip`` has neither, ``report`` and ``bench`` no ``--force``).
RUN_OPTIONS = {
    "data": ("the same data (the data sets are one size)",
             "regenerate data files that exist (a file you made is replaced: name the stage "
             "with --only)"),
    "train": ("train the small configuration into its own checkpoint (as PSET4_FAST=1)",
              "retrain even where a checkpoint of this configuration and data exists"),
    "figures": ("the small configuration's filters and detector (as PSET4_FAST=1)", None),
    "bench": ("small sizes and few repeats, for a quick look", None),
    "report": ("build from the small configuration's metrics", None),
    "zip": (None, None),
}
#: The options of the stages' own commands and of ``all``.
DEFAULT_OPTIONS = ("the small configuration (as PSET4_FAST=1), for CI and quick checks",
                   "regenerate or retrain even where results exist")


def add_run_options(parser: argparse.ArgumentParser, name: str) -> None:
    """``--fast`` and ``--force`` where command ``name`` takes them (``RUN_OPTIONS``), each
    with what it means there; absent ones default to False."""
    fast, force = RUN_OPTIONS.get(name, DEFAULT_OPTIONS)
    if fast is not None:
        parser.add_argument("--fast", action="store_true", help=fast)
    if force is not None:
        parser.add_argument("--force", action="store_true", help=force)
    parser.set_defaults(**{option: False for option, text in (("fast", fast), ("force", force))
                           if text is None})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pset4",
                                     description=__doc__.splitlines()[0].replace("``", ""))
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (function, help_text) in commands().items():
        p = sub.add_parser(name, help=help_text,
                           description=f"pset4 {name}: {help_text}.")
        add_run_options(p, name)
        if name in ("data", "train", "figures"):
            p.add_argument("--only", type=_stage_list, default=None, metavar="STAGE[,STAGE]",
                           help="only these stages: " + ", ".join(stages.names()))
        p.set_defaults(function=function, only=None)
    return parser


def _stage_list(text: str) -> list[str]:
    """``--only p2,p3`` -> ["p2", "p3"]; an unknown stage is a usage error."""
    names = [name.strip() for name in text.split(",")]
    unknown = [repr(name) if not name else name for name in names
               if name not in stages.names()]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown stage {', '.join(unknown) or repr(text)}; "
                                         f"the stages are {', '.join(stages.names())}")
    return names


def cmd_all(args) -> None:
    table = commands()
    # Every folder that some step writes, checked before the first step writes anything.
    sweep([*_writes("data", args, force=True), *_writes("train", args, force=True),
           paths.output_dir(), *_writes("figures", args)])
    writes = [*_writes("data", args), *_writes("train", args), paths.output_dir(),
              *_writes("figures", args)]
    _raise_all("pset4 all", preflight_problems(writes) + early_input_problems(args))
    begin = time.perf_counter()
    for step in ALL_STEPS:
        start = time.perf_counter()
        say(f"== {step} ==")
        table[step][0](args)
        say(f"{step} done in {time.perf_counter() - start:.1f} s")
    say(f"all done in {time.perf_counter() - begin:.0f} s")
    print(summary(), flush=True)


def summary() -> str:
    """Where everything this run made is (what exists), and the headline numbers of every
    stage's metrics (each stage's ``headlines``)."""
    output = paths.output_dir()
    places = [("report", output / "pset4_report.pdf"), ("autograder", output / "autograder.zip"),
              ("figures", paths.figure_dir()), ("metrics", paths.metrics_path()),
              ("data", paths.data_dir())]
    lines = [f"  {label:11s} {path}" for label, path in places if path.exists()]
    metrics = load_metrics()
    for stage in stages.selected():
        for label, text in stage.headlines.items():
            try:
                lines.append(f"  {label:60s} {text(metrics[stage.name])}")
            except KeyError:
                continue
    return "\n".join(lines)


#: errno values of an ``OSError`` that come from the user's files or machine, not from a bug.
USER_ERRNOS = {"EACCES", "EPERM", "EROFS", "ENOSPC", "EDQUOT", "ENOTDIR", "EISDIR"}


def user_error_text(error: BaseException) -> str | None:
    """The one line to print when ``error`` is a user's mistake, or None when it is a bug.

    User errors: every :class:`~pset4.errors.UserError`, a bad noise file of problem 4
    (``common.noise_file.NoiseFileError``, read by the graded ``Q4_solution``), a graded
    function that returned the wrong shape (``common.checks.GradedFunctionError``); a
    ``FileNotFoundError`` or ``FileExistsError`` raised with only a message (the stages' own
    "run `...`" errors); an ``OSError`` about a file of the user that cannot be written
    (permissions, read-only or full file system, a file in the way of a folder). Anything
    else keeps its traceback.
    """
    if isinstance(error, (UserError, NoiseFileError, GradedFunctionError)):
        return str(error)
    if isinstance(error, (FileNotFoundError, FileExistsError)) and error.errno is None:
        return str(error)
    if isinstance(error, OSError) and error.filename is not None and \
            errno.errorcode.get(error.errno) in USER_ERRNOS:
        return (f"{error.filename}: {error.strerror}; make it writable, free space, or point "
                "PSET4_ROOT at another folder")
    return None


def sweep(folders) -> list:
    """Remove the stale temporaries that killed runs left in ``folders`` (the folders the
    command writes: only those, so that a command imports no stage it does not run); say
    so. Temporaries of a run still going are kept."""
    folders = list(dict.fromkeys(Path(folder) for folder in folders))
    removed = sweep_stale_temporaries(*folders)
    if removed:
        say(f"removed {len(removed)} temporary file(s) left by killed runs, such as "
            f"{removed[0]}")
    return removed


def other_checkout(folder: Path) -> Path | None:
    """The checkout of this project that holds ``folder``, when it is not the one this
    ``pset4`` runs from (a second clone tied to the first one's editable install); else None."""
    for candidate in (folder, *folder.parents):
        if (candidate / "pset4" / "cli.py").is_file() and (candidate / "p2.py").is_file():
            return None if candidate.resolve() == CODE_ROOT.resolve() else candidate
    return None


def run(args) -> int:
    """Run the parsed command ``args.function(args)`` as ``pset4`` does; its exit status.

    The environment is checked (each command sweeps the stale temporaries of the folders
    it writes before it checks them); a user's mistake is printed as
    one line (exit status 2), a bug keeps its traceback. The progress bars draw only on a
    terminal or in a notebook (``common.progress.progress_bar``).
    """
    for stream in (sys.stdout, sys.stderr):  # an ASCII locale (LC_ALL=C) prints m² as m\xb2
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    other = other_checkout(Path.cwd())
    if other is not None:
        say(f"note: this pset4 runs the code of {CODE_ROOT} (where it was installed with pip "
            f"install -e), not of {other} where you are: data/ and outputs/ are {CODE_ROOT}'s "
            "unless PSET4_ROOT is set; run `pip install -e .` in this clone to use it")
    try:
        import matplotlib  # here, not at the top: MPLBACKEND naming no backend raises in it
    except (ValueError, ImportError) as error:
        say(f"error: matplotlib cannot start ({' '.join(str(error).split())[:200]}); unset "
            "MPLBACKEND or name one of its backends")
        return 2
    try:
        matplotlib.use("Agg")

        check_environment()
        args.fast = args.fast or fast_mode()
        args.function(args)
    except KeyboardInterrupt:
        say("interrupted: every file is written whole or not at all, so what was written is "
            "complete; rerun the command to finish")
        return 130
    except Exception as error:
        text = user_error_text(error)
        if text is None:
            raise
        say(f"error: {text}")
        return 2
    return 0


def main(argv=None) -> int:
    """The ``pset4`` command (``python -m pset4``): parse ``argv`` and :func:`run` it."""
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
