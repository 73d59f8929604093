"""The autograder zip holds exactly the code, and its modules import from an empty folder."""

import subprocess
import sys
import zipfile

from common.autograder import build_zip


def test_zip_content_is_exactly_the_code(tmp_path):
    names = zipfile.ZipFile(build_zip(tmp_path / "a.zip")).namelist()
    top_level = {"p2.py", "p3.py", "p4.py", "plot_helper.py"}
    assert top_level | {"p1/problems.py", "common/__init__.py"} <= set(names)
    for name in names:
        top = name.split("/")[0]
        assert name.endswith(".py"), name
        assert top in {"p1", "common"} or name in top_level, name
        assert "__pycache__" not in name
    assert len(names) == len(set(names))


def test_zip_modules_import_in_isolation(tmp_path):
    zipfile.ZipFile(build_zip(tmp_path / "a.zip")).extractall(tmp_path / "unzipped")
    modules = ["p1.problems", "p2", "p3", "p4", "common", "plot_helper"]
    script = (
        "import importlib, sys, pathlib\n"
        f"root = pathlib.Path({str(tmp_path / 'unzipped')!r}).resolve()\n"
        "sys.path.insert(0, str(root))\n"
        f"for name in {modules!r}:\n"
        "    module = importlib.import_module(name)\n"
        "    assert root in pathlib.Path(module.__file__).resolve().parents, module.__file__\n"
        "from p2 import Q2_solution\n"
        "from p3 import Q3_solution\n"
        "from p4 import Q4_solution\n"
        "from p1.problems import StereoRandomFlip, bilinear_sampler\n"
        "from common import draw_2d, draw_3d\n"
        "import plot_helper\n"
        "assert plot_helper.draw_2d is draw_2d and plot_helper.draw_3d is draw_3d\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                            text=True, env={"PATH": "", "MPLBACKEND": "Agg"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
