"""The graded files' mains run from the unpacked autograder archive, with data/ beside them.

Each main runs in a fresh interpreter (``python -I``) whose path holds the script's folder
and site-packages only: the editable install's finder, which maps ``pset4`` and ``ball``
to the repository, is removed, so an import of either fails as it would for a student.
"""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from archive_only import ARCHIVE_ONLY
from PIL import Image

import p2
import p3
from pset4.autograder import build_zip
from stages import p2_mono as p2_stage

#: Runs ``sys.argv[1]`` as ``python <file>`` would, without the editable install's finder.
RUN_AS_STUDENT = """
import importlib.util, runpy, sys
from pathlib import Path
script = Path(sys.argv[1]).resolve()
sys.path.insert(0, str(script.parent))
""" + ARCHIVE_ONLY + """sys.argv = [str(script)]
runpy.run_path(str(script), run_name="__main__")
"""

#: The PNGs each main writes, in the outputs/ folder beside it.
WRITES = {"p2.py": ["2c_simulation", "2e_predicted_measurements", "2e_estimated_positions"],
          "p3.py": ["3_simulation", "3d_predicted_measurements", "3d_estimated_positions"],
          "p4.py": ["4b_trajectory", "4c_no_rejection", "4d_with_rejection"],
          # the starter's 15
          "p1/problems.py": ["a_input_left", "a_input_right", "a_flipped_left",
                             "a_flipped_right", "b_input_img", "b_shift_left_half",
                             "b_shift_right_half", "c_input_left", "c_input_right",
                             "c_shift_image_left", "c_shift_image_right", "c_input_disp_left",
                             "c_input_disp_right", "c_shift_disp_left", "c_shift_disp_right"]}


def run_main(folder: Path, script: str, **environment):
    return subprocess.run([sys.executable, "-I", "-c", RUN_AS_STUDENT, script], cwd=folder,
                          capture_output=True, text=True, timeout=120,
                          env={"PATH": "", "MPLBACKEND": "Agg", **environment})


def write_data(folder: Path) -> None:
    """data/ as the course hands it out: Q2E/Q3D from the course's seeds, Q4 files of the
    course's shapes (a straight track with detections 0.1 m off, one frame in ten blank: the
    detector's one fixed answer there), and a small p1/data.npz."""
    data = folder / "data"
    (data / "Q4B_data").mkdir(parents=True)
    (data / "Q4D_data").mkdir()
    for module, model, stem in ((p2, p2.Q2_solution, "Q2E"), (p3, p3.Q3_solution, "Q3D")):
        states, observations = p2_stage.course_simulation(model, module.DATA_SEED, 100)
        np.save(data / f"{stem}_state.npy", states[1:])
        np.save(data / f"{stem}_measurement.npy", observations[1:])
    rng = np.random.default_rng(0)
    truth = np.c_[np.linspace(-1, 2, 1000), np.linspace(-2, 0, 1000), np.linspace(5, 8, 1000)]
    detections = (truth + rng.normal(scale=0.1, size=truth.shape)).astype(np.float32)
    detections[::10] = (0.0, 0.0, 0.2)
    for name in ("B", "D"):
        np.save(data / f"Q4{name}_data" / f"Q4{name}_positions_gt.npy", truth)
        np.save(data / f"Q4{name}_predictions.npy", detections)
    image = rng.random((1, 3, 12, 16), dtype=np.float32)
    disparities = np.full((1, 2, 12, 16), 0.1, np.float32)
    np.savez(folder / "p1" / "data.npz", left_image=image, right_image=image[..., ::-1],
             disparities=disparities, disparities_known=disparities > 0)


def course_copy(archive: Path, tmp_path: Path) -> Path:
    """A copy of the unpacked archive in ``tmp_path / "code"`` with the course's data
    (``write_data``), for a test to run or damage."""
    code = tmp_path / "code"
    subprocess.run(["cp", "-r", str(archive), str(code)], check=True)
    write_data(code)
    return code


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("archive")
    (folder / "no_data").mkdir()  # the archive's code alone, no noise file of this checkout's
    zipfile.ZipFile(build_zip(folder / "autograder.zip", data_dir=folder / "no_data")).extractall(
        folder / "code")
    return folder / "code"


@pytest.mark.parametrize("script", list(WRITES))
def test_each_main_writes_its_figures_from_the_archive(archive, script, tmp_path):
    code = course_copy(archive, tmp_path)
    result = run_main(code, script)
    assert result.returncode == 0, result.stderr
    outputs = code / Path(script).parent / "outputs"
    assert sorted(p.name for p in outputs.iterdir()) == sorted(f"{n}.png" for n in WRITES[script])
    for name in WRITES[script]:
        with Image.open(outputs / f"{name}.png") as png:
            assert png.format == "PNG" and min(png.size) > 10
            pixels = np.asarray(png.convert("RGB"))
        assert pixels.std() > 0, name  # something was drawn
        assert str(outputs / name) in result.stdout


@pytest.mark.parametrize("script, missing", [("p2.py", "Q2E_measurement.npy"),
                                             ("p3.py", "Q3D_measurement.npy"),
                                             ("p4.py", "Q4B_positions_gt.npy"),
                                             ("p1/problems.py", "data.npz")])
def test_each_main_without_its_data_says_so_in_one_line_and_exits_2(archive, script, missing):
    result = run_main(archive, script)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and missing in lines[0] and "error" in lines[0], result.stderr
    assert not (archive / Path(script).parent / "outputs").exists()


@pytest.mark.parametrize("name, command", [("Q4B_predictions.npy", "`pset4 train`"),
                                           ("Q4B_data/Q4B_positions_gt.npy", "`pset4 data`")])
def test_a_missing_file_of_p4_names_the_command_that_makes_it(archive, tmp_path, name, command):
    code = course_copy(archive, tmp_path)
    (code / "data" / name).unlink()
    result = run_main(code, "p4.py")
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert line.startswith(f"p4.py: error: {code / 'data' / name} is missing") and command in line


def test_a_text_file_named_npy_is_said_to_be_no_npy_file(archive, tmp_path):
    code = course_copy(archive, tmp_path)
    (code / "data" / "Q2E_state.npy").write_text("0.1 0.2 0.3\n")
    result = run_main(code, "p2.py")
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert "no .npy header" in line and "pickle" not in line


def test_a_state_file_of_another_shape_is_one_line_naming_it(archive, tmp_path):
    code = course_copy(archive, tmp_path)
    np.save(code / "data" / "Q2E_state.npy", np.zeros((99, 3)))
    result = run_main(code, "p2.py")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"p2.py: error: {code / 'data' / 'Q2E_state.npy'}: expected shape (N, 6), got (99, 3)"]



@pytest.mark.parametrize("script, outputs", [("p2.py", "outputs"), ("p4.py", "outputs"),
                                             ("p1/problems.py", "outputs/p1")])
def test_with_pset4_root_the_mains_read_its_data_and_write_its_outputs(archive, tmp_path,
                                                                       script, outputs):
    """One rule with the commands: PSET4_ROOT's data/ and outputs/ (p1/data.npz stays
    beside the code, where the course keeps it)."""
    code, root = course_copy(archive, tmp_path), tmp_path / "root"
    root.mkdir()
    (code / "data").rename(root / "data")
    result = run_main(code, script, PSET4_ROOT=str(root))
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (root / outputs).iterdir()) == sorted(
        f"{n}.png" for n in WRITES[script])
    assert not (code / Path(script).parent / "outputs").exists()


@pytest.mark.parametrize("script, png", [("p2.py", "outputs/2c_simulation.png"),
                                         ("p1/problems.py", "p1/outputs/a_flipped_left.png")])
def test_a_main_never_writes_through_a_link(archive, tmp_path, script, png):
    code = course_copy(archive, tmp_path)
    users = tmp_path / "users_file.txt"
    users.write_text("mine")
    (code / png).parent.mkdir(parents=True, exist_ok=True)
    (code / png).symlink_to(users)
    result = run_main(code, script)
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert str(code / png) in line and "link" in line
    assert users.read_text() == "mine"


def test_a_failed_figure_write_keeps_the_earlier_png(tmp_path):
    from common.main_files import save_atomically

    path = tmp_path / "2c.png"
    path.write_bytes(b"the earlier PNG")

    def fails(tmp):
        Path(tmp).write_bytes(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match=r"2c.png: cannot be written \(No space left on device\)"):
        save_atomically(path, fails)
    assert path.read_bytes() == b"the earlier PNG"
    assert [p.name for p in tmp_path.iterdir()] == ["2c.png"]  # no temporary left


@pytest.mark.parametrize("script, old, new, function", [
    ("p2.py", "return position_jacobian(x, project_jacobian)",
     "return np.swapaxes(position_jacobian(x, project_jacobian), -1, -2)",
     "Q2_solution.observation_state_jacobian(x) returned shape (6, 2)"),
    ("p4.py", 'return check_shape("x", x, (6,), allow_batch=True)[..., :3]',
     'return check_shape("x", x, (6,), allow_batch=True)[..., :2]',
     "Q4_solution.observation(x) returned shape (2,)"),
])
def test_a_students_mistake_in_a_graded_function_is_named_in_one_line(archive, tmp_path, script,
                                                                      old, new, function):
    """The graded files are what students edit: a wrong shape names the function, what it
    returned and what was expected, instead of a broadcasting error deep in the filter."""
    code = course_copy(archive, tmp_path)
    source = (code / script).read_text()
    assert old in source
    (code / script).write_text(source.replace(old, new))
    result = run_main(code, script)
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert function in line and "expected" in line, line


@pytest.mark.parametrize("script, file, change, message", [
    ("p2.py", "Q2E_measurement.npy", lambda a: a + [3000.0, 0.0],
     "lie more than 5 sigma (11.2 px) outside the 640 x 480 image"),
    ("p3.py", "Q3D_measurement.npy",  # five disparities with their sign flipped (and x 1.5)
     lambda a: a * np.where(np.arange(len(a))[:, None] % 20 == 3, [1.0, 1.0, -1.5], 1.0),
     "5 of 99 rows lie more than 5 sigma (11.2 px) outside the 640 x 480 image or have a "
     "disparity below -15.8 px (a point behind the cameras), the first row 3:"),
    ("p2.py", "Q2E_state.npy", lambda a: np.where(np.arange(len(a))[:, None] == 7, np.nan, a),
     "expected finite values, got [nan"),
    ("p2.py", "Q2E_state.npy", lambda a: a[:98], "got 98 rows here and 99 in Q2E_measurement.npy"),
])
def test_a_main_refuses_data_no_camera_could_make_in_one_line(archive, tmp_path, script, file,
                                                              change, message):
    code = course_copy(archive, tmp_path)
    np.save(code / "data" / file, change(np.load(code / "data" / file)))
    result = run_main(code, script)
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert message in line, line
    assert not (code / "outputs").exists()  # nothing written


@pytest.mark.parametrize("script, file, damage, message", [
    ("p2.py", "Q2E_measurement.npy", "empty", "not a readable .npy file"),
    ("p4.py", "Q4D_predictions.npy", "inf", "expected finite values (or a whole row of NaN"),
    ("p4.py", "Q4_observation_noise.json", "fifo", "expected a regular JSON file"),
    ("p4.py", "Q4_observation_noise.json", "nested", "not a readable JSON file"),
    ("p2.py", None, "data_is_a_file", "expected the data folder, got a file"),
])
def test_the_outside_probes_findings_are_one_line(archive, tmp_path, script, file, damage,
                                                  message):
    """Found by an outside probe: an empty .npy, inf in a predictions file, a pipe or a
    50,000-deep nesting in place of the noise file, a file named data: one line, no hang."""
    import os

    code = course_copy(archive, tmp_path)
    if damage == "empty":
        (code / "data" / file).write_bytes(b"")
    elif damage == "inf":
        array = np.load(code / "data" / file)
        array[9] = np.inf
        np.save(code / "data" / file, array)
    elif damage == "fifo":
        os.mkfifo(code / "data" / file)
    elif damage == "nested":
        (code / "data" / file).write_text("[" * 50_000 + "]" * 50_000)
    else:
        shutil.rmtree(code / "data")
        (code / "data").write_text("not a folder")
    result = run_main(code, script)  # run_main's timeout fails the test on a hang
    assert result.returncode == 2, result.stderr
    [line] = result.stderr.strip().splitlines()
    assert message in line, line
    if file and damage != "fifo":
        assert file in line


def test_a_truncated_data_npz_is_one_line_naming_the_fix(archive, tmp_path):
    code = course_copy(archive, tmp_path)
    npz = code / "p1" / "data.npz"
    npz.write_bytes(npz.read_bytes()[:200])
    result = run_main(code, "p1/problems.py")
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert "data.npz" in line and "pset4 data --force --only p1" in line


def test_a_killed_mains_temporary_is_swept_by_the_next_run(archive, tmp_path):
    code = course_copy(archive, tmp_path)
    (code / "outputs").mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()  # a pid now gone
    stale = code / "outputs" / f".2c_simulation.png.main-{dead}.abcd1234.tmp"
    stale.write_bytes(b"half a png")
    live = code / "outputs" / f".2c_simulation.png.main-{os.getpid()}.abcd1234.tmp"
    live.write_bytes(b"a running main's")
    users = code / "outputs" / ".my_notes.tmp"
    users.write_text("mine")
    assert run_main(code, "p2.py").returncode == 0
    assert not stale.exists() and live.exists() and users.read_text() == "mine"


@pytest.mark.parametrize("script", ["p2.py", "p3.py", "p4.py"])
def test_a_backend_matplotlib_does_not_know_is_one_line(archive, tmp_path, script):
    code = course_copy(archive, tmp_path)
    result = run_main(code, script, MPLBACKEND="bogus")
    assert result.returncode == 2
    [line] = result.stderr.strip().splitlines()
    assert "matplotlib cannot start" in line and "MPLBACKEND" in line
