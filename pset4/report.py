"""``pset4 report``: the PDF with every figure and written answer, built with Typst.

The template ``report/pset4_report.typ`` reads ``metrics.json`` and the figures of
this run, so a rerun updates every quoted number. Typst only reads files under its
root, so the template is compiled from a copy placed in ``outputs/``.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import stages
from pset4 import paths
from pset4.atomic import atomic_path, scratch_path
from pset4.errors import BadInputError, MissingInputError
from pset4.metrics import load_metrics
from pset4.reads import check_png

#: The template, in the repository.
TEMPLATE = paths.CODE_ROOT / "report" / "pset4_report.typ"


def report_path() -> Path:
    """Where the report goes: outputs/pset4_report.pdf."""
    return paths.output_dir() / "pset4_report.pdf"


def sections() -> dict[str, str]:
    """The metric sections the report quotes (every stage's), and the command that writes each."""
    return {stage.name: "pset4 train && pset4 figures" if stage.train else "pset4 figures"
            for stage in stages.selected()}


def sources() -> dict[str, str]:
    """The texts the template reads as ``sys.inputs``: every stage's ``report_sources``."""
    return {name: source() for stage in stages.selected()
            for name, source in stage.report_sources.items()}


def figures_in_template(template: Path = TEMPLATE) -> list[str]:
    """The figure names (without .png) that the template shows."""
    return sorted(set(re.findall(r'fig\("([^"]+)"', template.read_text())))


def check_inputs(template: Path = TEMPLATE) -> None:
    """Read and check every input of the report before anything is written.

    Raises ``MissingInputError`` (a ``FileNotFoundError``) naming the command that makes
    whatever is missing, ``BadInputError`` for a corrupt metrics.json (see
    :func:`pset4.metrics.load_metrics`) or a figure that is not a complete PNG (a killed writer
    of an earlier version), and ``MissingInputError`` for a template that is gone.
    """
    if not Path(template).exists():
        raise MissingInputError("report template is missing (restore it from the repository)",
                                path=template)
    metrics = load_metrics(paths.metrics_path())
    by_command: dict[str, list[str]] = {}
    for section, command in sections().items():
        if section not in metrics:
            by_command.setdefault(command, []).append(section)
    missing = [f"metrics of {', '.join(sections)} (run `{command}`)"
               for command, sections in by_command.items()]
    figure_dir = paths.figure_dir()
    names = figures_in_template(template)
    figures = [name for name in names if not (figure_dir / f"{name}.png").exists()]
    if len(figures) > 3:
        missing.append(f"{len(figures)} figures in {figure_dir}, such as {figures[0]}.png "
                       "(run `pset4 figures`)")
    else:
        missing += [f"{figure_dir / name}.png (run `pset4 figures`)" for name in figures]
    if missing:
        raise MissingInputError("the report needs: " + "; ".join(missing))
    made = {section: metrics[section].get("configuration") for section in sections()}
    if len(set(made.values()) - {None}) > 1:
        listing = ", ".join(f"{section} {value}" for section, value in made.items() if value)
        raise BadInputError(f"expected the metrics of one configuration, got a mix ({listing}); "
                            "rerun every stage in one", path=paths.metrics_path(),
                            command="pset4 figures [--fast]")
    for name in names:
        check_png(figure_dir / f"{name}.png", command="pset4 figures")


def build_report(output: Path | None = None, template: Path = TEMPLATE) -> Path:
    """Compile the report to ``output`` (atomically; default :func:`report_path`) and
    return its path."""
    import typst  # the report's own dependency, imported when a report is built

    output = report_path() if output is None else output
    check_inputs(template)
    # The copy is a temporary of this process (removed after; swept if a kill leaves it), so
    # that two reports built at once in one root do not delete each other's source.
    with scratch_path(paths.output_dir() / template.name) as source:
        shutil.copyfile(template, source)
        with atomic_path(output, force=True) as tmp:
            typst.compile(str(source), output=str(tmp), root=str(paths.output_dir()),
                          sys_inputs=sources())
    return Path(output)
