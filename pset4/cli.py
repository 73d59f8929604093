"""The ``pset4`` command: one entry point for data, training, figures, benchmarks and the report.

Each problem is a *stage* module that may define any of
``generate_data(force: bool, fast: bool) -> None`` (``pset4 data``),
``train(force: bool, fast: bool) -> dict`` (``pset4 train``; returns metrics) and
``make_figures(fast: bool) -> dict`` (``pset4 figures``; returns metrics).
A stage may also define ``missing_inputs(fast) -> [(path, command)]`` and
``validate_inputs(fast: bool = False) -> None``, which reads and checks every input of its
``make_figures`` and raises a :class:`pset4.errors.UserError` kind: ``pset4 figures`` runs
every stage's checks, and reports every problem together, before it writes anything
(``validate_training_inputs(fast)``, the same for ``train``, runs before ``pset4 train``).
Metrics go to ``outputs/metrics.json`` under the stage's name. Benchmarks are
modules of ``benchmarks/`` with ``run(fast: bool) -> (table: str, numbers: dict)``.

Every command first checks the environment (``PSET4_ROOT``, ``PSET4_FAST``,
``PSET4_THREADS``), removes the temporaries that killed runs left in data/ and outputs/
(never those of a run still going), and checks that the folders it writes are writable and
that ``outputs/metrics.json`` is readable. A user's mistake is printed as one line naming
the file and the command that fixes it, exit status 2; a bug keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

#: Stage name -> module, in the handout's order.
STAGES = {
    "p1": "p1.pipeline",
    "p1_depth": "p1.depth_pipeline",
    "p2": "p2",
    "p3": "p3",
    "p4": "p4",
}
#: Benchmark modules run by ``pset4 bench``.
BENCHMARKS = [
    "benchmarks.bench_sampler",
    "benchmarks.bench_filter",
    "benchmarks.bench_filters",
]


def _stage_functions(function: str, only=None):
    """(stage name, ``module.function``) of each stage (or of those in ``only``) that has it."""
    for name, module_name in STAGES.items():
        if only and name not in only:
            continue
        module = importlib.import_module(module_name)
        if hasattr(module, function):
            yield name, getattr(module, function)


def _say(message: str) -> None:
    print(f"[pset4] {message}", flush=True)


def _paths():
    """:mod:`pset4.paths`, read at call time (tests point its folders elsewhere)."""
    from pset4 import paths

    return paths


def _p1_folder():
    """Where ``pset4 data`` writes ``p1/data.npz`` (and train-depth the checkpoints)."""
    return _paths().CODE_ROOT / "p1"


def _p1_writes(args) -> list:
    """[the p1 folder] when ``pset4 data`` would write ``p1/data.npz`` there (missing, or
    ``--force``), else []: a read-only installation with the pair in place is fine."""
    if not _selected("p1", args):
        return []
    needed = args.force or not (_p1_folder() / "data.npz").exists()
    return [_p1_folder()] if needed else []


def _raise_all(command: str, problems: list) -> None:
    """Raise the one problem, or a ``UserErrors`` of all of them; nothing if none."""
    from pset4.errors import raise_all

    unique = list({str(p): p for p in problems}.values())
    raise_all(f"{command} cannot start, {len(unique)} problems", unique)


def preflight_problems(writes=(), metrics: bool = True) -> list:
    """The user errors that stop a command before it writes: each folder of ``writes`` that
    cannot be written (tried, see ``check_writable``; a folder inside one already reported is
    not tried), and an unreadable metrics.json."""
    from pset4.errors import UserError
    from pset4.io import check_writable, load_metrics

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
    from pset4.errors import MissingInputError

    missing: dict[str, list] = {}
    for _, check in _stage_functions("missing_inputs", only):
        for path, making in check(fast):
            missing.setdefault(making, []).append(path)
    if not missing:
        return None
    data_dir = _paths().DATA_DIR
    needs = []
    for making, paths in missing.items():
        # One group per place: data/ first, then each other folder (p1/ of the code).
        groups: dict = {}
        for path in sorted(paths, key=lambda p: not Path(p).is_relative_to(data_dir)):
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
    from pset4.errors import UserError, UserErrors

    problems = []
    for _, validate in _stage_functions(function, only):
        try:
            validate(fast=fast)
        except UserErrors as errors:
            problems.extend(errors.errors)
        except UserError as error:
            problems.append(error)
    return problems


#: The steps that make or remake inputs of later steps (``pset4 all``, ``python pN.py``).
MAKING_STEPS = ("data", "train")


def _mended_on_the_way(error, force: bool) -> bool:
    """Whether a step of this run fixes ``error``: its command is ``pset4 data`` or ``pset4
    train`` (steps of the run), and the file is missing (made) or ``force`` remakes it."""
    from pset4.errors import MissingInputError

    words = (getattr(error, "command", None) or "").split()
    step_fixes_it = len(words) > 1 and words[0] == "pset4" and words[1] in MAKING_STEPS
    return step_fixes_it and (force or isinstance(error, MissingInputError))


def early_input_problems(args) -> list:
    """For a command whose first steps make inputs of its later ones (``pset4 all``,
    ``python pN.py``): every problem of the selected stages' training and figure inputs
    (``validate_training_inputs``, ``validate_inputs``) that no step of this run mends, found
    before its first step writes. Without ``--force`` an existing bad file is kept by every
    step, so it is reported now; a missing one that ``pset4 data`` or ``train`` makes is not."""
    problems = (validation_problems(args.fast, args.only, "validate_training_inputs")
                + validation_problems(args.fast, args.only))
    return [p for p in problems if not _mended_on_the_way(p, args.force)]


def cmd_data(args) -> None:
    paths = _paths()
    _raise_all("pset4 data", preflight_problems([paths.DATA_DIR, *_p1_writes(args)],
                                                metrics=False))
    for name, generate in _stage_functions("generate_data", args.only):
        _say(f"data: {name}")
        generate(force=args.force, fast=args.fast)


def _selected(stage: str, args) -> bool:
    """Whether ``stage`` runs in this command (it is a stage and ``--only`` allows it)."""
    return stage in STAGES and (not args.only or stage in args.only)


def cmd_train(args) -> None:
    from pset4.io import update_metrics

    paths = _paths()
    # Check before training (minutes) that its checkpoints, predictions and metrics can be
    # saved, and the training inputs of each stage that can check them.
    problems = preflight_problems([paths.DATA_DIR, paths.OUTPUT_DIR])
    problems += validation_problems(args.fast, args.only, "validate_training_inputs")
    _raise_all("pset4 train", problems)
    for name, train in _stage_functions("train", args.only):
        _say(f"train: {name}")
        update_metrics(name, train(force=args.force, fast=args.fast))


def configuration(fast: bool) -> str:
    """The name stored with every stage's figure metrics: "fast" or "full" (the report
    refuses to mix them)."""
    return "fast" if fast else "full"


def cmd_figures(args) -> None:
    from pset4.io import update_metrics

    paths = _paths()
    # Read and check every stage's inputs first: a problem stops before anything is written.
    problems = preflight_problems([paths.OUTPUT_DIR, paths.FIGURE_DIR])
    missing = missing_problem("pset4 figures", args.fast, args.only)
    if missing is not None:
        problems.append(missing)
    else:
        problems += validation_problems(args.fast, args.only)
    _raise_all("pset4 figures", problems)
    for name, make in _stage_functions("make_figures", args.only):
        _say(f"figures and metrics: {name}")
        update_metrics(name, make(fast=args.fast) | {"configuration": configuration(args.fast)})
    _say(f"figures in {paths.FIGURE_DIR}, metrics in {paths.METRICS_PATH}")


def cmd_bench(args) -> None:
    from pset4.io import update_metrics

    _raise_all("pset4 bench", preflight_problems([_paths().OUTPUT_DIR]))
    for module_name in BENCHMARKS:
        _say(f"benchmark: {module_name}")
        table, numbers = importlib.import_module(module_name).run(fast=args.fast)
        print(table, flush=True)
        update_metrics("bench", {module_name.rsplit(".", 1)[-1]: numbers})


def cmd_zip(args) -> None:
    from pset4.autograder import build_zip

    _raise_all("pset4 zip", preflight_problems([_paths().OUTPUT_DIR], metrics=False))
    _say(f"autograder archive: {build_zip()}")


def cmd_report(args) -> None:
    from pset4.report import build_report

    _raise_all("pset4 report", preflight_problems([_paths().OUTPUT_DIR]))
    _say(f"report: {build_report()}")


#: Extra commands (name -> (function, help)); the report and the zip register here.
EXTRA_COMMANDS: dict = {
    "report": (cmd_report, "build outputs/pset4_report.pdf with every figure and written answer"),
    "zip": (cmd_zip, "write outputs/autograder.zip with the code for the course's autograder"),
    "train-depth": (lambda args: _train_depth("train_depth_command", args), "train the problem-1 disparity network on synthetic stereo (keeps p1/depth_checkpoint.pt unless --force; --fast writes outputs/depth/)"),  # noqa: E501
    "train-depth-ablation": (lambda args: _train_depth("train_ablation_command", args), "the same without the left-right consistency term (p1/depth_checkpoint_no_lr.pt)"),  # noqa: E501
}


def _train_depth(function: str, args) -> None:
    """Run ``p1.train_depth.<function>(args)`` once the folders it writes in (exactly those:
    ``--fast`` writes only under outputs/depth/, so a read-only p1/ is fine) are known to be
    writable."""
    train_depth = importlib.import_module("p1.train_depth")
    checkpoint = train_depth.command_checkpoint(args.fast, function == "train_ablation_command")
    _raise_all("pset4 train-depth", preflight_problems(
        train_depth.written_folders(checkpoint, args.force), metrics=False))
    getattr(train_depth, function)(args)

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
        **EXTRA_COMMANDS,
        "all": (cmd_all, "every step in order: " + ", ".join(ALL_STEPS)),
    }


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """``--fast`` and ``--force``, the options of every command (and of ``python pN.py``)."""
    parser.add_argument("--fast", action="store_true",
                        help="small configuration (as PSET4_FAST=1), for CI and quick checks")
    parser.add_argument("--force", action="store_true",
                        help="regenerate or retrain even where results exist")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pset4",
                                     description=__doc__.splitlines()[0].replace("``", ""))
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (function, help_text) in commands().items():
        p = sub.add_parser(name, help=help_text)
        add_run_options(p)
        if name in ("data", "train", "figures"):
            p.add_argument("--only", type=_stage_list, default=None, metavar="STAGE[,STAGE]",
                           help="only these stages: " + ", ".join(STAGES))
        p.set_defaults(function=function, only=None)
    return parser


def _stage_list(text: str) -> list[str]:
    """``--only p2,p3`` -> ["p2", "p3"]; an unknown stage is a usage error."""
    names = [name.strip() for name in text.split(",")]
    unknown = [repr(name) if not name else name for name in names if name not in STAGES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown stage {', '.join(unknown) or repr(text)}; "
                                         f"the stages are {', '.join(STAGES)}")
    return names


def cmd_all(args) -> None:
    table = commands()
    paths = _paths()
    # Every folder that some step writes, checked before the first step writes anything.
    _raise_all("pset4 all", preflight_problems(
        [paths.DATA_DIR, *_p1_writes(args), paths.OUTPUT_DIR, paths.FIGURE_DIR])
        + early_input_problems(args))
    begin = time.perf_counter()
    for step in ALL_STEPS:
        start = time.perf_counter()
        _say(f"== {step} ==")
        table[step][0](args)
        _say(f"{step} done in {time.perf_counter() - start:.1f} s")
    _say(f"all done in {time.perf_counter() - begin:.0f} s")
    print(summary(), flush=True)


#: Headline numbers of ``pset4 all``: label -> text from the metrics (skipped if absent).
HEADLINES = {
    "1d  L1 of the rebuilt / the unwarped left view":
        lambda m: f"{m['p1']['l1_rebuilt_left']:.3f} / {m['p1']['l1_unwarped_left']:.3f}",
    "1e  abs rel of the Monodepth network, plain / post-processed":
        lambda m: f"{m['p1_depth']['plain']['abs_rel']:.3f} / "
                  f"{m['p1_depth']['post_processed']['abs_rel']:.3f}",
    "2f  mono EKF posterior std, x / z (m)":
        lambda m: f"{m['p2']['monte_carlo']['mean_std']['x']:.3f} / "
                  f"{m['p2']['monte_carlo']['mean_std']['z']:.3f}",
    "3e  position RMSE z, mono / stereo EKF (m)":
        lambda m: f"{m['p3']['mono_rmse']['z']:.3f} / {m['p3']['stereo_rmse']['z']:.3f}",
    "4a  detector MSE over every image, train / test (m²)":
        lambda m: f"{m['p4']['train_mse']:.5f} / {m['p4']['test_mse']:.5f}",
    "4d  filtered RMSE on D, without / with rejection (m)":
        lambda m: f"{m['p4']['D_no_rejection_filtered_rmse']:.3f} / "
                  f"{m['p4']['D_with_rejection_filtered_rmse']:.3f}",
    "4d  rejection precision / recall":
        lambda m: f"{m['p4']['rejection_precision']:.3f} / {m['p4']['rejection_recall']:.3f}",
}


def summary(stage: str | None = None) -> str:
    """Where everything this run made is (what exists), and the headline numbers of its
    metrics (of problem ``stage`` alone when given: "p1" .. "p4")."""
    from pset4.io import load_metrics
    from pset4.paths import DATA_DIR, FIGURE_DIR, METRICS_PATH, OUTPUT_DIR

    places = [("report", OUTPUT_DIR / "pset4_report.pdf"),
              ("autograder", OUTPUT_DIR / "autograder.zip"), ("figures", FIGURE_DIR),
              ("metrics", METRICS_PATH), ("data", DATA_DIR)]
    lines = [f"  {label:11s} {path}" for label, path in places if path.exists()]
    metrics = load_metrics()
    for label, text in HEADLINES.items():
        if stage is not None and label[0] != stage[-1]:
            continue
        try:
            lines.append(f"  {label:60s} {text(metrics)}")
        except KeyError:
            continue
    return "\n".join(lines)


#: errno values of an ``OSError`` that come from the user's files or machine, not from a bug.
USER_ERRNOS = {"EACCES", "EPERM", "EROFS", "ENOSPC", "EDQUOT", "ENOTDIR", "EISDIR"}


def user_error_text(error: BaseException) -> str | None:
    """The one line to print when ``error`` is a user's mistake, or None when it is a bug.

    User errors: every :class:`~pset4.errors.UserError`; a ``FileNotFoundError`` or
    ``FileExistsError`` raised with only a message (the stages' own "run `...`" errors);
    an ``OSError`` about a file of the user that cannot be written (permissions, read-only
    or full file system, a file in the way of a folder). Anything else keeps its traceback.
    """
    import errno

    from pset4.errors import UserError

    if isinstance(error, UserError):
        return str(error)
    if isinstance(error, (FileNotFoundError, FileExistsError)) and error.errno is None:
        return str(error)
    if isinstance(error, OSError) and error.filename is not None and \
            errno.errorcode.get(error.errno) in USER_ERRNOS:
        return (f"{error.filename}: {error.strerror}; make it writable, free space, or point "
                "PSET4_ROOT at another folder")
    return None


def sweep(folders=None) -> list:
    """Remove the stale temporaries of killed runs under data/, outputs/ and p1/; say so."""
    from pset4.io import sweep_stale_temporaries

    paths = _paths()
    folders = folders or (paths.DATA_DIR, paths.OUTPUT_DIR, _p1_folder())
    removed = sweep_stale_temporaries(*folders)
    if removed:
        _say(f"removed {len(removed)} temporary file(s) left by killed runs, such as "
             f"{removed[0]}")
    return removed


def run(args) -> int:
    """Run the parsed command ``args.function(args)`` as ``pset4`` does; its exit status.

    The environment is checked, stale temporaries swept; a user's mistake is printed as
    one line (exit status 2), a bug keeps its traceback. The progress bars draw only on a
    terminal or in a notebook (``common.progress.progress_bar``).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        from pset4.paths import check_environment, fast_mode  # a bad PSET4_ROOT stops here

        check_environment()
        args.fast = args.fast or fast_mode()
        sweep()
        args.function(args)
    except Exception as error:
        text = user_error_text(error)
        if text is None:
            raise
        _say(f"error: {text}")
        return 2
    return 0


def main(argv=None) -> int:
    """The ``pset4`` command (``python -m pset4``): parse ``argv`` and :func:`run` it."""
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
