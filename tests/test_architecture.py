"""The import graph of the project's code: floors, no circles, one registry of stages.

Every import is read from the source (also those inside functions), between the modules of
this repository. A module imports only modules of its own floor or the floors below it
(:data:`FLOORS`, lowest first), the graph has no circle, and no code outside ``stages/``
imports a stage's module: the command, the notebooks and the report reach the stages
through ``stages.stage`` and ``stages.selected``.
"""

import ast
import functools
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "p1", "ball", "stages", "pset4", "benchmarks")
TOP_MODULES = ("p2", "p3", "p4", "plot_helper")
#: The floors, lowest first: (name, the module-name prefixes on it). A module belongs to
#: the floor of its longest matching prefix.
FLOORS = (
    ("the mathematics and the ground tooling",
     ("common", "pset4.errors", "pset4.paths", "pset4.device", "pset4.atomic", "pset4.reads",
      "pset4.metrics")),
    ("the graded files", ("p1.problems", "p2", "p3", "p4", "plot_helper")),
    ("the problems' machinery", ("p1", "ball")),
    ("the stages and the benchmarks", ("stages", "benchmarks")),
    ("the commands", ("pset4",)),
)


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project."""
    files = {name: ROOT / f"{name}.py" for name in TOP_MODULES}
    for package in PACKAGES:
        for path in sorted((ROOT / package).glob("*.py")):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            files[name] = path
    return files


def imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The project modules that the module ``name`` at ``path`` imports, anywhere in it
    (``from a import b`` counts ``a.b`` when that is a module, else ``a``)."""
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(filter(None, [*parts, base]))
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base
                       for alias in node.names]
        else:
            continue
        found |= {target for target in targets if target in known and target != name}
    return found


@functools.cache
def graph() -> dict[str, set[str]]:
    files = module_files()
    return {name: imports(path, name, set(files)) for name, path in files.items()}


def floor(name: str) -> int:
    """The index in :data:`FLOORS` of module ``name``."""
    best, level = -1, None
    for index, (_, prefixes) in enumerate(FLOORS):
        for prefix in prefixes:
            if (name == prefix or name.startswith(prefix + ".")) and len(prefix) > best:
                best, level = len(prefix), index
    assert level is not None, f"{name} is on no floor: add it to FLOORS"
    return level


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in edges[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in edges:
        if node not in index:
            visit(node)
    return found


def test_the_checker_finds_a_circle_and_an_import_up():
    edges = {"common.a": {"p2"}, "p2": {"common.a"}, "stages.x": set()}
    assert circles(edges) == [["common.a", "p2"]]
    assert floor("common.a") < floor("p2") < floor("ball.x") < floor("stages.x")
    assert floor("stages.x") < floor("pset4.cli")
    assert floor("pset4.errors") == floor("common")


def test_the_import_graph_has_no_circle():
    assert circles(graph()) == []


def test_every_import_goes_to_the_same_floor_or_below():
    upward = [f"{source} ({FLOORS[floor(source)][0]}) imports {target} "
              f"({FLOORS[floor(target)][0]})"
              for source, targets in graph().items() for target in sorted(targets)
              if floor(target) > floor(source)]
    assert upward == []


@pytest.mark.parametrize("name", ["p2", "p3", "p4", "p1.problems", "plot_helper"])
def test_a_graded_file_imports_only_the_mathematics(name):
    """What the autograder's archive holds: the graded files and common/ (p3 builds on p2)."""
    others = {target for target in graph()[name]
              if target.split(".")[0] != "common" and target not in ("p1", "p2")}
    assert others == set()


def test_only_the_registry_names_a_stage_module():
    named = [f"{source} imports {target}" for source, targets in graph().items()
             if not source.startswith("stages") for target in targets
             if target.startswith("stages.")]
    assert named == []
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        cells = json.loads(notebook.read_text())["cells"]
        code = "\n".join("".join(cell["source"]) for cell in cells if cell["cell_type"] == "code")
        assert "stages." not in code and "import stages" not in code, notebook.name


def test_the_registry_lists_every_stage_module_and_its_commands():
    import stages

    modules = {f"stages.{path.stem}" for path in (ROOT / "stages").glob("*.py")
               if path.stem not in ("__init__", "fly")}
    assert set(stages.MODULES.values()) == modules
    for name in stages.names():
        stage = stages.stage(name)
        assert stage.name == name
        listed = {command for command, (owner, _) in stages.COMMANDS.items() if owner == name}
        assert set(stage.commands) == listed
