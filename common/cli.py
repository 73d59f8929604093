"""The ``pset4`` command: one entry point for data, training, figures, benchmarks and the report.

Each problem is a *stage* module that may define any of
``generate_data(force: bool, fast: bool) -> None`` (``pset4 data``),
``train(force: bool, fast: bool) -> dict`` (``pset4 train``; returns metrics) and
``make_figures(fast: bool) -> dict`` (``pset4 figures``; returns metrics).
Metrics go to ``outputs/metrics.json`` under the stage's name. Benchmarks are
modules of ``benchmarks/`` with ``run(fast: bool) -> (table: str, numbers: dict)``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time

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
]


def _stage_functions(function: str):
    for name, module_name in STAGES.items():
        module = importlib.import_module(module_name)
        if hasattr(module, function):
            yield name, getattr(module, function)


def _common_parent(paths):
    """The deepest folder that holds every one of ``paths``."""
    import os
    from pathlib import Path

    return Path(os.path.commonpath([Path(p).parent for p in paths]))


def _say(message: str) -> None:
    print(f"[pset4] {message}", flush=True)


def cmd_data(args) -> None:
    for name, generate in _stage_functions("generate_data"):
        _say(f"data: {name}")
        generate(force=args.force, fast=args.fast)


def cmd_train(args) -> None:
    from common.io import update_metrics

    for name, train in _stage_functions("train"):
        _say(f"train: {name}")
        update_metrics(name, train(force=args.force, fast=args.fast))


def cmd_figures(args) -> None:
    from common.io import update_metrics
    from common.paths import FIGURE_DIR, METRICS_PATH

    # Check every stage's inputs first, so that a missing file stops before anything is written.
    missing: dict[str, list] = {}
    for _, check in _stage_functions("missing_inputs"):
        for path, command in check(args.fast):
            missing.setdefault(command, []).append(path)
    if missing:
        needs = []
        for command, paths in missing.items():
            folder = _common_parent(paths)
            names = ", ".join(str(p.relative_to(folder)) for p in paths)
            needs.append(f"run `{command}` for {names} (in {folder})")
        raise FileNotFoundError("pset4 figures needs files that are missing: " + "; ".join(needs))
    for name, make in _stage_functions("make_figures"):
        _say(f"figures and metrics: {name}")
        update_metrics(name, make(fast=args.fast))
    _say(f"figures in {FIGURE_DIR}, metrics in {METRICS_PATH}")


def cmd_bench(args) -> None:
    from common.io import update_metrics

    for module_name in BENCHMARKS:
        _say(f"benchmark: {module_name}")
        table, numbers = importlib.import_module(module_name).run(fast=args.fast)
        print(table, flush=True)
        update_metrics("bench", {module_name.rsplit(".", 1)[-1]: numbers})


def cmd_zip(args) -> None:
    from common.autograder import build_zip

    _say(f"autograder archive: {build_zip()}")


def cmd_report(args) -> None:
    from common.report import build_report

    _say(f"report: {build_report()}")


#: Extra commands (name -> (function, help)); the report and the zip register here.
EXTRA_COMMANDS: dict = {
    "report": (cmd_report, "build outputs/pset4_report.pdf with every figure and written answer"),
    "zip": (cmd_zip, "write outputs/autograder.zip with the code for the course's autograder"),
    "train-depth": (lambda args: importlib.import_module("p1.train_depth").train_depth_command(args), "train the problem-1 disparity network on synthetic stereo (keeps p1/depth_checkpoint.pt unless --force; --fast writes outputs/depth/)"),  # noqa: E501
    "train-depth-ablation": (lambda args: importlib.import_module("p1.train_depth").train_ablation_command(args), "the same without the left-right consistency term (p1/depth_checkpoint_no_lr.pt)"),  # noqa: E501
}

#: The steps of ``pset4 all``, in order.
ALL_STEPS = ["data", "train", "figures", "bench", "report", "zip"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pset4",
                                     description=__doc__.splitlines()[0].replace("``", ""))
    sub = parser.add_subparsers(dest="command", required=True)
    commands = {
        "data": (cmd_data, "generate every data set (never overwrites without --force)"),
        "train": (cmd_train, "train the learned models and write their predictions"),
        "figures": (cmd_figures, "run the filters, draw every figure, write outputs/metrics.json"),
        "bench": (cmd_bench, "run the benchmarks and print their tables"),
        **EXTRA_COMMANDS,
        "all": (cmd_all, "every step in order: " + ", ".join(ALL_STEPS)),
    }
    for name, (function, help_text) in commands.items():
        p = sub.add_parser(name, help=help_text)
        p.add_argument("--fast", action="store_true",
                       help="small configuration (as PSET4_FAST=1), for CI and quick checks")
        p.add_argument("--force", action="store_true",
                       help="regenerate or retrain even where results exist")
        p.set_defaults(function=function)
    return parser


def cmd_all(args) -> None:
    commands = {"data": cmd_data, "train": cmd_train, "figures": cmd_figures, "bench": cmd_bench}
    commands.update({name: function for name, (function, _) in EXTRA_COMMANDS.items()})
    begin = time.perf_counter()
    for step in ALL_STEPS:
        start = time.perf_counter()
        _say(f"== {step} ==")
        commands[step](args)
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
    "4a  detector MSE, train / test (m²)":
        lambda m: f"{m['p4']['train_mse']:.5f} / {m['p4']['test_mse']:.5f}",
    "4d  filtered RMSE on D, without / with rejection (m)":
        lambda m: f"{m['p4']['D_no_rejection_filtered_rmse']:.3f} / "
                  f"{m['p4']['D_with_rejection_filtered_rmse']:.3f}",
    "4d  rejection precision / recall":
        lambda m: f"{m['p4']['rejection_precision']:.3f} / {m['p4']['rejection_recall']:.3f}",
}


def summary() -> str:
    """Where everything is, and the headline numbers of this run's metrics."""
    from common.io import load_metrics
    from common.paths import DATA_DIR, FIGURE_DIR, METRICS_PATH, OUTPUT_DIR

    lines = [f"  report      {OUTPUT_DIR / 'pset4_report.pdf'}",
             f"  autograder  {OUTPUT_DIR / 'autograder.zip'}",
             f"  figures     {FIGURE_DIR}",
             f"  metrics     {METRICS_PATH}",
             f"  data        {DATA_DIR}"]
    metrics = load_metrics()
    for label, text in HEADLINES.items():
        try:
            lines.append(f"  {label:60s} {text(metrics)}")
        except KeyError:
            continue
    return "\n".join(lines)


def main(argv=None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from common.errors import UserError
    from common.paths import fast_mode

    args = build_parser().parse_args(argv)
    args.fast = args.fast or fast_mode()
    try:
        args.function(args)
    except (UserError, FileExistsError, FileNotFoundError) as error:
        _say(f"error: {error}")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
