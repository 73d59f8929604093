"""The autograder zip holds what the problems import and none of the tooling, and works alone.

The archive: p1/problems.py, p2.py, p3.py, p4.py, plot_helper.py and common/*.py (the
shared mathematics); no pset4/ (the tooling), no ball/ (problem 4's renderer and
detector), nothing else of p1/. Unpacked into an empty folder and run with only that
folder on the path (``python -I``), every module imports and the starter's calls run.
"""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from archive_only import ARCHIVE_ONLY

from pset4.autograder import build_zip
from pset4.errors import BadInputError

ROOT = Path(__file__).resolve().parents[1]


def imported_common_modules(files) -> set[str]:
    """An independent reference: the ``common`` modules that python itself loads when it
    runs every import statement of ``files`` that names ``common`` (those inside functions
    too), in a fresh interpreter with the repository on the path."""
    script = ("import ast, sys\n"
              "for f in sys.argv[1:]:\n"
              "    for node in ast.walk(ast.parse(open(f).read())):\n"
              "        named = [a.name for a in getattr(node, 'names', [])]\n"
              "        if isinstance(node, ast.ImportFrom):\n"
              "            named = [node.module or '']\n"
              "        if isinstance(node, (ast.Import, ast.ImportFrom)) and \\\n"
              "                any(n.split('.')[0] == 'common' for n in named):\n"
              "            try:\n"
              "                exec(compile(ast.Module([node], []), f, 'exec'), {})\n"
              "            except ImportError:\n"
              "                pass\n"
              "print(' '.join(m for m in sys.modules if m.split('.')[0] == 'common'))\n")
    out = subprocess.run([sys.executable, "-c", script, *map(str, files)], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_zip_content_is_exactly_the_code_the_problems_import(tmp_path):
    names = zipfile.ZipFile(build_zip(tmp_path / "a.zip", data_dir=tmp_path)).namelist()
    modules = {"p1/problems.py", "p2.py", "p3.py", "p4.py", "plot_helper.py"}
    loaded = imported_common_modules([ROOT / m for m in modules])
    expected = modules | {"common/__init__.py" if m == "common" else
                          m.replace(".", "/") + ".py" for m in loaded}
    assert sorted(names) == sorted(expected)
    assert "common/kalman.py" in names and "common/camera.py" in names
    assert len(names) == len(set(names))


def test_zip_carries_the_noise_file_the_graded_p4_reads(tmp_path):
    from ball.noise import save_noise
    from common.observation_noise import NOISE_FILE

    save_noise(np.diag([0.01, 0.02, 0.03]), tmp_path / NOISE_FILE, model="m.pt",
               gate={"nis": 80.0})
    archive = zipfile.ZipFile(build_zip(tmp_path / "a.zip", data_dir=tmp_path))
    assert archive.read(f"data/{NOISE_FILE}") == (tmp_path / NOISE_FILE).read_bytes()
    (tmp_path / NOISE_FILE).write_text('{"R_diagonal_m2": [1, 2]}')
    with pytest.raises(BadInputError, match="R_diagonal_m2"):
        build_zip(tmp_path / "b.zip", data_dir=tmp_path)
    assert not (tmp_path / "b.zip").exists()


def project_copy(tmp_path) -> Path:
    """The archive's files copied into a scratch tree (the real ones, not links)."""
    root = tmp_path / "tree"
    for name in zipfile.ZipFile(build_zip(tmp_path / "real.zip")).namelist():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, root / name)
    return root


def test_zip_takes_no_stray_hidden_or_linked_file(tmp_path):
    """An untracked common/creds_local.py, a hidden common/.secret.py and a link
    common/zz_link.py -> /etc/hostname (which used to be followed) stay out of the archive."""
    root = project_copy(tmp_path)
    secret = tmp_path / "outside.txt"
    secret.write_text("SECRET-CONTENT\n")
    (root / "common" / "creds_local.py").write_text("TOKEN = 'SECRET-CONTENT'\n")
    (root / "common" / ".secret.py").write_text("TOKEN = 'SECRET-CONTENT'\n")
    (root / "common" / "zz_link.py").symlink_to(secret)
    archive = zipfile.ZipFile(build_zip(tmp_path / "a.zip", root=root))
    names = archive.namelist()
    assert not [n for n in names if "creds" in n or "secret" in n or "zz_link" in n], names
    assert not [n for n in names if b"SECRET-CONTENT" in archive.read(n)]


def test_zip_refuses_a_module_that_is_a_link(tmp_path):
    root = project_copy(tmp_path)
    (root / "common" / "camera.py").unlink()
    (root / "common" / "camera.py").symlink_to(ROOT / "common" / "camera.py")
    with pytest.raises(BadInputError, match=r"camera.py: is a symbolic link"):
        build_zip(tmp_path / "a.zip", root=root)
    (root / "common" / "camera.py").unlink()
    shutil.copy(ROOT / "common" / "camera.py", root / "common" / "camera.py")
    (root / "p2.py").unlink()
    (root / "p2.py").symlink_to("/etc/hostname")
    with pytest.raises(BadInputError, match=r"p2.py: is a symbolic link"):
        build_zip(tmp_path / "a.zip", root=root)
    assert not (tmp_path / "a.zip").exists()  # refused before anything was written


STARTER_CALLS = """
import importlib, importlib.util, pathlib, sys, warnings
import numpy as np
root = pathlib.Path(sys.argv[1]).resolve()
sys.path.insert(0, str(root))
""" + ARCHIVE_ONLY + """for name in ["p1.problems", "p2", "p3", "p4", "common"]:
    module = importlib.import_module(name)
    assert root in pathlib.Path(module.__file__).resolve().parents, module.__file__
heavy = [m for m in ("matplotlib", "ball", "pset4") if m in sys.modules]
assert not heavy, heavy
from p2 import Q2_solution
from p3 import Q3_solution
from p4 import Q4_solution
from p1.problems import StereoRandomFlip, bilinear_sampler
from common import draw_2d, draw_3d
import plot_helper
assert root in pathlib.Path(plot_helper.__file__).resolve().parents
assert plot_helper.draw_2d is draw_2d and plot_helper.draw_3d is draw_3d
rng = np.random.default_rng(0)
for solution in (Q2_solution(), Q3_solution()):
    states, observations = solution.simulation(T=20)
    means, covs, obs_means, obs_covs = solution.EKF(observations[1:])
    assert means.shape[-1] == 6 and np.all(np.isfinite(means))
with warnings.catch_warnings(record=True):  # no detector trained here: the default R
    warnings.simplefilter("always")
    kf = Q4_solution().KF(rng.normal(size=(30, 3)) + [0, 0, 5], np.r_[0, 0, 5, 0, 0, 0],
                          np.eye(6), True)
assert kf[0].shape == (31, 6) and np.all(np.isfinite(kf[0]))
assert not [m for m in ("ball", "pset4") if m in sys.modules]
import torch
disparity = torch.zeros(1, 1, 4, 5)
image = torch.rand(1, 3, 4, 5)
assert torch.allclose(bilinear_sampler(image, disparity), image)
print("ok")
"""


def test_zip_modules_import_and_run_in_isolation(tmp_path):
    unzipped = tmp_path / "unzipped"
    zipfile.ZipFile(build_zip(tmp_path / "a.zip")).extractall(unzipped)
    result = subprocess.run([sys.executable, "-I", "-c", STARTER_CALLS, str(unzipped)],
                            cwd=tmp_path, capture_output=True, text=True,
                            env={"PATH": "", "MPLBACKEND": "Agg"})
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "ok"
