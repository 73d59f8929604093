"""The notebooks run top to bottom in the fast configuration, and the report builds from them.

Everything is written under a temporary PSET4_ROOT, so a user's data and outputs are untouched.
"""

import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from archive_only import ARCHIVE_ONLY
from nbclient import NotebookClient
from pypdf import PdfReader

#: Minutes of end-to-end runs: `python -m pytest -m slow` (and CI) runs them.
pytestmark = pytest.mark.slow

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


#: The course's p4 main, run from the unpacked archive (``python -I``, without PSET4_ROOT):
#: its prior and its call, on the predictions file alone.
COURSE_P4_CALLS = """
import json, pathlib, sys
import numpy as np
root = pathlib.Path(sys.argv[1]).resolve()
sys.path.insert(0, str(root))
""" + ARCHIVE_ONLY + """from p4 import Q4_solution
out = {}
for name, flag, key in (("B", False, "B_filtered_rmse"),
                        ("D", False, "D_no_rejection_filtered_rmse"),
                        ("D", True, "D_with_rejection_filtered_rmse")):
    state_positions = np.load(root / "data" / f"Q4{name}_data" / f"Q4{name}_positions_gt.npy")
    observations = np.load(root / "data" / f"Q4{name}_predictions.npy")
    state_0 = np.concatenate([state_positions[0], np.zeros(3)])
    sigma_0 = np.eye(6) * 0.01
    sigma_0[3:, 3:] = 0.0
    state_mean, _, _, _ = Q4_solution().KF(observations[1:], state_0, sigma_0, flag)
    error = np.asarray(state_mean)[1:, :3] - state_positions[1:]
    out[key] = float(np.sqrt(np.mean(np.sum(error ** 2, axis=1))))
print(json.dumps(out))
"""


def test_the_unpacked_archive_reproduces_problem_4s_numbers(fast_root, tmp_path):
    """``pset4 zip``'s archive, unpacked beside the data files alone, gives the numbers of
    metrics.json (what the report quotes) through the course's own call, to 1e-9."""
    import json
    import shutil
    import zipfile

    assert pset4("zip").returncode == 0
    bare = tmp_path / "bare"
    zipfile.ZipFile(fast_root / "outputs" / "autograder.zip").extractall(bare)
    data = fast_root / "data"
    for name in ("Q4B_predictions.npy", "Q4D_predictions.npy",
                 "Q4B_data/Q4B_positions_gt.npy", "Q4D_data/Q4D_positions_gt.npy"):
        (bare / "data" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(data / name, bare / "data" / name)
    result = subprocess.run([sys.executable, "-I", "-c", COURSE_P4_CALLS, str(bare)],
                            cwd=tmp_path, capture_output=True, text=True,
                            env={"PATH": "", "MPLBACKEND": "Agg"}, timeout=120)
    assert result.returncode == 0, result.stderr
    archive = json.loads(result.stdout.strip().splitlines()[-1])
    report = json.loads((fast_root / "outputs" / "metrics.json").read_text())["p4"]
    for key, value in archive.items():
        assert value == pytest.approx(report[key], rel=1e-9, abs=1e-12), key
