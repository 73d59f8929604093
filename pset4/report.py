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
    return sorted(set(re.findall(r'fig\("([^"]+)"', template.read_text(encoding="utf-8"))))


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
    absent = missing_numbers(metrics, template)
    if absent:
        shown = ", ".join(absent[:4]) + (f" and {len(absent) - 4} more" if len(absent) > 4 else "")
        sections_to_run = sorted({name.split(".")[0] for name in absent})
        raise BadInputError(f"the report quotes numbers that are missing or empty (null): "
                            f"{shown}; rerun the stages that write them",
                            path=paths.metrics_path(),
                            command=f"pset4 figures --only {','.join(sections_to_run)}")


#: ``#let name = m.at("section")`` and ``#let name = other.path`` in the template.
_NAME, _PATH = r"([A-Za-z][\w-]*)", r"((?:\.[A-Za-z_]\w*)*)"
_SECTION_ALIAS = re.compile(rf'#let\s+{_NAME}\s*=\s*m\.at\("(\w+)"\){_PATH}')
_PATH_ALIAS = re.compile(rf"#let\s+{_NAME}\s*=\s*{_NAME}{_PATH}\s*$", re.MULTILINE)


def missing_numbers(metrics: dict, template: Path = TEMPLATE) -> list[str]:
    """The dotted names (``p4.D_gate_only_precision``) that the template quotes but
    ``metrics`` lacks or holds as null, so that the report says which number is missing
    instead of failing inside Typst.

    The template names a section through ``#let p4 = m.at("p4")`` (or a path below one,
    ``#let d = p2.data_run``); each ``alias.a.b`` it uses is followed through the metrics
    until a value that is not an object (``.map(...)`` and the like are Typst's methods).
    """
    text = Path(template).read_text(encoding="utf-8")
    roots: dict[str, tuple[str, ...]] = {}
    for name, section, rest in _SECTION_ALIAS.findall(text):
        roots[name] = (section, *filter(None, rest.split(".")))
    for name, base, rest in _PATH_ALIAS.findall(text):
        if base in roots and name not in roots:
            roots[name] = roots[base] + tuple(filter(None, rest.split(".")))
    absent = []
    if not roots:
        return absent
    uses = re.compile(r"(?<![\w.-])(" + "|".join(map(re.escape, roots)) + r")((?:\.[A-Za-z_]\w*)+)")
    code = re.sub(r"`[^`\n]*`", "", text)  # `p4.py` in raw text names a file, not a number
    for name, rest in uses.findall(code):
        path, value = [], metrics
        for key in roots[name] + tuple(filter(None, rest.split("."))):
            if not isinstance(value, dict):
                break  # a method of the value (.map, .at, .len ...)
            path.append(key)
            value = value.get(key)
            if value is None:
                absent.append(".".join(path))
                break
    return sorted(set(absent))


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
