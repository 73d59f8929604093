"""The notebooks run top to bottom in the fast configuration, and the report builds from them.

Everything is written under a temporary PSET4_ROOT, so a user's data and outputs are untouched.
"""

import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from pypdf import PdfReader

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
#: In the order a user runs them: the detector notebook writes the predictions PSET4 uses.
ORDER = ["LearnedObservationModel.ipynb", "PSET4.ipynb"]


@pytest.fixture(scope="module")
def fast_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("pset4_root")
    patch = pytest.MonkeyPatch()
    patch.setenv("PSET4_ROOT", str(root))
    patch.setenv("PSET4_FAST", "1")
    patch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    yield root
    patch.undo()


def execute(name: str):
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    assert all(not cell.get("outputs") for cell in notebook.cells if cell.cell_type == "code"), \
        f"{name} must be committed with its outputs stripped"
    NotebookClient(notebook, timeout=900, kernel_name="python3",
                   resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    return notebook


@pytest.mark.parametrize("name", ORDER)
def test_notebook_runs(fast_root, name):
    notebook = execute(name)
    errors = [o for c in notebook.cells for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    images = [o for c in notebook.cells for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, f"{name} showed no figure"


def pset4(*args):
    return subprocess.run([sys.executable, "-m", "pset4.cli", *args], capture_output=True,
                          text=True, env=os.environ.copy())


def test_report_builds_with_every_problem_and_answer(fast_root):
    result = pset4("report", "--fast")
    assert result.returncode == 0, result.stdout + result.stderr
    reader = PdfReader(fast_root / "outputs" / "pset4_report.pdf")
    pages = [page.extract_text() for page in reader.pages]
    first_page = {}
    for problem in ("Problem 1", "Problem 2", "Problem 3", "Problem 4"):
        found = [i for i, text in enumerate(pages) if problem + ":" in text]
        assert found, f"{problem} missing from the report"
        first_page[problem] = found[0]
    starts = sorted(first_page.values())
    assert len(set(starts)) == 4 and starts[-1] < len(pages), "one page or more per problem"
    text = "\n".join(pages)
    for heading in ("1b.", "1e.", "2f.", "3e.", "4a.", "4c.", "4d."):
        assert heading in text, f"answer {heading} missing"


def test_report_refuses_without_metrics(tmp_path, monkeypatch):
    monkeypatch.setenv("PSET4_ROOT", str(tmp_path))
    result = pset4("report")
    assert result.returncode == 2
    assert "pset4 figures" in result.stdout


def test_figures_check_every_input_before_writing_anything(tmp_path, monkeypatch):
    monkeypatch.setenv("PSET4_ROOT", str(tmp_path))
    monkeypatch.delenv("PSET4_FAST", raising=False)
    result = pset4("figures")
    assert result.returncode == 2
    assert "run `pset4 data` for Q2E_state.npy" in result.stdout
    assert "run `pset4 train` for Q4_detector.pt" in result.stdout
    assert not (tmp_path / "outputs").exists()  # no figure, no metrics: nothing half done


@pytest.mark.parametrize("name", ORDER)
@pytest.mark.parametrize("colab", [False, True])
def test_the_setup_cell_names_what_to_fix_when_the_repository_is_not_found(name, colab,
                                                                           tmp_path):
    # The setup cell run outside any repository (locally), or with a wrong
    # REPOSITORY_IN_COLAB (Colab, Drive not mounted): a FileNotFoundError that says what to
    # set, not a bare StopIteration.
    from IPython.core.inputtransformer2 import TransformerManager

    setup = nbformat.read(NOTEBOOKS / name, as_version=4).cells[1].source
    setup = setup[:setup.index("sys.path.insert")]
    setup = setup.replace("MOUNT_DRIVE = True", "MOUNT_DRIVE = False")
    setup = setup.replace('"/content/drive/MyDrive/pset4"', repr(str(tmp_path / "nowhere")))
    code = TransformerManager().transform_cell(setup)
    script = tmp_path / "setup.py"
    fake = "import sys, types; sys.modules['google.colab'] = types.ModuleType('colab')\n"
    script.write_text((fake if colab else "") + "get_ipython = None\n" + code)
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                            cwd=tmp_path)
    assert result.returncode == 1
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("FileNotFoundError")
    assert ("REPOSITORY_IN_COLAB" in last) if colab else ("start Jupyter" in last)
