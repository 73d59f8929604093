"""The layout of the code: the shared mathematics in common/ stands alone.

``common/`` imports only itself and third-party packages: never the tooling (``pset4``),
problem 4's renderer and detector (``ball``), a problem (``p1`` .. ``p4``) or
``plot_helper``; and ``import p4`` loads neither torch nor matplotlib.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Top-level names of this project's code that common/ must not import.
FORBIDDEN = {"pset4", "ball", "p1", "p2", "p3", "p4", "plot_helper", "benchmarks", "tests"}


def imported_roots(source: str) -> set[str]:
    """The top-level package of every import in ``source``, at any depth (lazy ones too)."""
    roots = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # a relative import stays inside common/
                continue
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("path", sorted((ROOT / "common").glob("*.py")), ids=lambda p: p.name)
def test_common_imports_no_tooling_detector_or_problem(path):
    bad = imported_roots(path.read_text()) & FORBIDDEN
    assert not bad, f"{path.name} imports {sorted(bad)}"


def test_import_p4_loads_neither_torch_nor_matplotlib():
    script = ("import sys, p4, p3, p2\n"
              "heavy = ('torch', 'matplotlib', 'ball', 'pset4')\n"
              "print(sorted(m for m in heavy if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                            text=True, check=True)
    assert result.stdout.strip() == "[]"
