"""``pset4 report``: the PDF with every figure and written answer, built with Typst.

The template ``report/pset4_report.typ`` reads ``metrics.json`` and the figures of
this run, so a rerun updates every quoted number. Typst only reads files under its
root, so the template is compiled from a copy placed in ``outputs/``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from pset4.io import atomic_path, check_png, load_metrics, scratch_path
from pset4.paths import CODE_ROOT, OUTPUT_DIR

TEMPLATE = CODE_ROOT / "report" / "pset4_report.typ"
REPORT_PATH = OUTPUT_DIR / "pset4_report.pdf"
#: Metric sections the report quotes, and the command that writes each.
SECTIONS = {"p1": "pset4 figures", "p1_depth": "pset4 figures", "p2": "pset4 figures",
            "p3": "pset4 figures", "p4": "pset4 train && pset4 figures"}


def figures_in_template(template: Path = TEMPLATE) -> list[str]:
    """The figure names (without .png) that the template shows."""
    import re

    return sorted(set(re.findall(r'fig\("([^"]+)"', template.read_text())))


def outlier_code() -> str:
    """The source of problem 4's outlier rejection, for the report (4d asks for it)."""
    import inspect
    import textwrap

    import p4
    from common import kalman

    parts = (p4.measurements_for_filter, p4.calibrate_gate, p4.Q4_solution.filter, kalman.update)
    return "\n\n".join(textwrap.dedent(inspect.getsource(part)).rstrip() for part in parts)


def check_inputs(template: Path = TEMPLATE) -> None:
    """Read and check every input of the report before anything is written.

    Raises ``MissingInputError`` (a ``FileNotFoundError``) naming the command that makes
    whatever is missing, ``BadInputError`` for a corrupt metrics.json (see
    :func:`pset4.io.load_metrics`) or a figure that is not a complete PNG (a killed writer
    of an earlier version), and ``MissingInputError`` for a template that is gone.
    """
    from pset4 import paths
    from pset4.errors import BadInputError, MissingInputError

    if not Path(template).exists():
        raise MissingInputError("report template is missing (restore it from the repository)",
                                path=template)
    metrics = load_metrics(paths.METRICS_PATH)
    by_command: dict[str, list[str]] = {}
    for section, command in SECTIONS.items():
        if section not in metrics:
            by_command.setdefault(command, []).append(section)
    missing = [f"metrics of {', '.join(sections)} (run `{command}`)"
               for command, sections in by_command.items()]
    figure_dir = paths.FIGURE_DIR
    names = figures_in_template(template)
    figures = [name for name in names if not (figure_dir / f"{name}.png").exists()]
    if len(figures) > 3:
        missing.append(f"{len(figures)} figures in {figure_dir}, such as {figures[0]}.png "
                       "(run `pset4 figures`)")
    else:
        missing += [f"{figure_dir / name}.png (run `pset4 figures`)" for name in figures]
    if missing:
        raise MissingInputError("the report needs: " + "; ".join(missing))
    made = {section: metrics[section].get("configuration") for section in SECTIONS}
    if len(set(made.values()) - {None}) > 1:
        listing = ", ".join(f"{section} {value}" for section, value in made.items() if value)
        raise BadInputError(f"expected the metrics of one configuration, got a mix ({listing}); "
                            "rerun every stage in one", path=paths.METRICS_PATH,
                            command="pset4 figures [--fast]")
    for name in names:
        check_png(figure_dir / f"{name}.png", command="pset4 figures")


def build_report(output: Path = REPORT_PATH, template: Path = TEMPLATE) -> Path:
    """Compile the report to ``output`` (atomically) and return its path."""
    import typst

    check_inputs(template)
    # The copy is a temporary of this process (removed after; swept if a kill leaves it), so
    # that two reports built at once in one root do not delete each other's source.
    with scratch_path(OUTPUT_DIR / template.name) as source:
        shutil.copyfile(template, source)
        with atomic_path(output, force=True) as tmp:
            typst.compile(str(source), output=str(tmp), root=str(OUTPUT_DIR),
                          sys_inputs={"outlier_code": outlier_code()})
    return Path(output)

