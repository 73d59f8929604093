"""The ``pset4`` command under faults: every user error is one line naming the file and the
command that fixes it (exit 2, no traceback), found before anything is written; a kill
leaves nothing that the next run does not clean; concurrent runs in one root both succeed.

Each test runs the real command in a subprocess under a temporary PSET4_ROOT, restricted
to a few stages (``STAGES`` replaced before ``main`` runs): the real p2 and p4 where their
inputs are at stake, and ``fake_stage`` below, a tiny stage that writes through the
project's own I/O and logs each call, so a test can tell whether a stage ran at all.
Nothing trains or renders.
"""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stages import p2_mono as p2_stage
from stages import p3_stereo as p3_stage

REPO = Path(__file__).resolve().parents[1]

RUNNER = """
import json, sys
import pset4.cli as cli
import stages
stages.MODULES = json.loads(sys.argv[1])
sys.exit(cli.main(sys.argv[2:]))
"""

FAKE_STAGE = '''
"""A tiny stage: writes one data file, one figure and one metric through the project's I/O."""
import os
import time

from pset4 import paths
from pset4.atomic import atomic_path, keep_existing
from stages import Stage


def _log(what):
    with open(os.environ["FAKE_LOG"], "a") as fh:
        fh.write(f"{what} {os.getpid()}\\n")


def generate_data(force, fast):
    _log("data")
    path = paths.data_dir() / "fake.bin"
    if keep_existing(path, force):
        return
    with atomic_path(path, force=True) as tmp, open(tmp, "wb") as fh:
        fh.write(b"a" * 1000)
        fh.flush()
        _log("writing")
        time.sleep(float(os.environ.get("FAKE_WRITE_SECONDS", "0")))
        go = os.environ.get("FAKE_WAIT_FOR")  # hold the write open until this file exists
        deadline = time.time() + 60
        while go and not os.path.exists(go) and time.time() < deadline:
            time.sleep(0.02)
        fh.write(b"b" * 1000)


def train(force, fast):
    _log("train")
    if os.environ.get("FAKE_BUG"):
        return 1 / 0
    return {"trained": 1}


def make_figures(fast):
    import matplotlib.pyplot as plt

    from pset4.atomic import save_figure

    _log("figures")
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    save_figure(fig, "fake", directory=paths.figure_dir(), dpi=40)
    return {"drawn": 1}


def writes(command, force, fast):
    return {"data": [paths.data_dir()], "train": [paths.data_dir()],
            "figures": [paths.figure_dir()]}.get(command, [])


STAGE = Stage(name="fake", generate_data=generate_data, train=train, make_figures=make_figures,
              writes=writes)
'''
FAKE = {"fake": "fake_stage"}
#: The stages, by the name the CLI gives them (read here, not from the registry under test).
STAGE_MODULES = {"p1": "stages.p1_warping", "p1_depth": "stages.p1_depth", "p2": "stages.p2_mono",
                 "p3": "stages.p3_stereo", "p4": "stages.p4_ball"}


def fake_stage(monkeypatch, name: str, **fields):
    """Make the registry hold one stage ``name`` with ``fields`` (``stages.Stage``)."""
    import types

    import stages

    module = types.ModuleType(f"fake_{name}")
    module.STAGE = stages.Stage(name=name, **fields)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setattr(stages, "MODULES", {name: module.__name__})


@pytest.fixture
def world(tmp_path):
    """A scratch root, a folder for the fake stage, a log, and a clean environment."""
    stages = tmp_path / "stages"
    stages.mkdir()
    (stages / "fake_stage.py").write_text(FAKE_STAGE)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PSET4_", "TQDM_"))}
    env.update(PSET4_ROOT=str(tmp_path / "root"), FAKE_LOG=str(tmp_path / "log"),
               PYTHONPATH=os.pathsep.join([str(stages), str(REPO)]), MPLBACKEND="Agg")
    return {"root": tmp_path / "root", "env": env, "cwd": cwd, "log": tmp_path / "log",
            "tmp": tmp_path}


def command(world, stages, *args, prefix=(), **env):
    """The argv and environment that run ``pset4 <args>`` with only ``stages``."""
    full = dict(world["env"], **env)
    return [*prefix, sys.executable, "-c", RUNNER, json.dumps(stages), *args], full


def pset4(world, stages, *args, prefix=(), **env):
    argv, full = command(world, stages, *args, prefix=prefix, **env)
    return subprocess.run(argv, capture_output=True, text=True, env=full, cwd=world["cwd"],
                          timeout=120)


def calls(world) -> list[str]:
    """What the fake stage did, in order ("data", "train", "figures", ...)."""
    log = world["log"]
    return [line.split()[0] for line in log.read_text().splitlines()] if log.exists() else []


def snapshot(root: Path) -> dict:
    """Every file under ``root``: relative path -> (sha256, mtime in ns)."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(),
                                       p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def assert_one_line_error(result, *needles):
    """Exit 2, one line on stdout starting with the error marker, no traceback anywhere."""
    out = result.stdout + result.stderr
    assert result.returncode == 2, out
    assert "Traceback" not in out, out
    errors = [line for line in result.stdout.splitlines() if line.startswith("[pset4] error:")]
    assert len(errors) == 1, out
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


def old_outputs(root: Path) -> dict:
    """Outputs of an earlier run (a complete figure and metrics); their snapshot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures = root / "outputs" / "figures"
    figures.mkdir(parents=True)
    fig, ax = plt.subplots(figsize=(2, 2))
    fig.savefig(figures / "2c_simulation.png", dpi=30)
    plt.close(fig)
    (root / "outputs" / "metrics.json").write_text('{"p2": {"kept": 1}}\n')
    return snapshot(root)


# ---------------------------------------------------------------- inputs validated first


def test_truncated_state_file_stops_figures_before_anything_is_written(world):
    root = world["root"]
    (root / "data").mkdir(parents=True)
    rng = np.random.default_rng(0)
    np.save(root / "data" / "Q2E_measurement.npy", rng.normal(size=(99, 2)))
    state = root / "data" / "Q2E_state.npy"
    np.save(state, rng.normal(size=(99, 6)))
    state.write_bytes(state.read_bytes()[:300])  # truncated: the header and a few rows
    before = old_outputs(root)
    result = pset4(world, FAKE | {"p2": "stages.p2_mono"}, "figures")
    assert_one_line_error(result, "Q2E_state.npy", "pset4 data --force")
    assert snapshot(root) == before  # no figure, no metrics.json rewritten
    assert calls(world) == []  # the stage before p2 did not run either


@pytest.mark.parametrize("stage, scale", [("p2", 1e3), ("p2", 1e300), ("p3", 1e6)])
def test_finite_but_absurd_measurements_stop_figures_before_anything_is_written(world, stage,
                                                                               scale):
    """A Q2E file of finite but absurd values is one line before anything is written (it
    used to end in a FilterDivergenceError traceback after 2c_simulation.png was written).
    The course's own data, scaled."""
    import p3

    root = world["root"]
    (root / "data").mkdir(parents=True)
    if stage == "p2":  # rows t = 1..99 of the course's simulation, as the files hold them
        states, observations = p2_stage.DATA.simulate()
        names = ("Q2E_state.npy", "Q2E_measurement.npy")
    else:
        states, observations = p3_stage.DATA.simulate()
        names = (p3.STATE_FILE, p3.MEASUREMENT_FILE)
    np.save(root / "data" / names[0], states)
    np.save(root / "data" / names[1], observations * scale)
    before = old_outputs(root)
    result = pset4(world, FAKE | {stage: STAGE_MODULES[stage]}, "figures")
    assert_one_line_error(result, names[1], "expected measurements a camera can make",
                          f"pset4 data --force --only {stage}")
    assert snapshot(root) == before  # no figure, no metrics.json rewritten
    assert calls(world) == []  # the stage before it did not run either


def test_a_bad_input_stops_all_before_the_data_step_writes(world):
    """A command whose first step makes inputs (pset4 all) checks the inputs that exist
    before that step writes: here a truncated Q2E state file (kept by pset4 data without
    --force) and a missing measurement file that data would have made."""
    root = world["root"]
    (root / "data").mkdir(parents=True)
    state = root / "data" / "Q2E_state.npy"
    np.save(state, np.zeros((99, 6)))
    state.write_bytes(state.read_bytes()[:300])
    before = old_outputs(root)
    result = pset4(world, FAKE | {"p2": "stages.p2_mono"}, "all")
    assert_one_line_error(result, "Q2E_state.npy", "pset4 data --force --only p2")
    assert snapshot(root) == before  # Q2E_measurement.npy not written, nothing rewritten
    assert calls(world) == []  # the fake stage listed first made no data either


def test_early_checks_leave_what_a_step_of_the_run_mends(monkeypatch):
    import argparse

    from pset4 import cli
    from pset4.errors import BadInputError, MissingInputError

    found = []
    fake_stage(monkeypatch, "picky",
               validate_inputs=lambda fast: (_ for _ in ()).throw(found.pop()))
    cases = [(MissingInputError("missing", path="/d/a", command="pset4 data"), False, 0),
             (MissingInputError("missing", path="/d/a", command="pset4 train"), False, 0),
             (MissingInputError("missing", path="/p1/c.pt", command="pset4 train-depth"),
              False, 1),  # no step of the run trains the depth network
             (BadInputError("bad", path="/d/a", command="pset4 data --force"), False, 1),
             (BadInputError("bad", path="/d/a", command="pset4 data --force"), True, 0),
             (BadInputError("bad", path="/p1/c.pt", command="pset4 train-depth --force"),
              True, 1),
             (BadInputError("bad", path="/d/a"), True, 1)]
    for error, force, kept in cases:
        found.append(error)
        args = argparse.Namespace(fast=True, force=force, only=None)
        assert cli.early_input_problems(args) == [error] * kept, (error, force)


def test_the_course_data_passes_the_filter_check(tmp_path, monkeypatch):
    from pset4 import paths

    monkeypatch.setattr(paths, "DATA_DIR", tmp_path)
    for stage in (p2_stage, p3_stage):
        stage.generate_data()
        stage.validate_inputs()


def p4_inputs(root: Path, noise: str | None) -> None:
    """The files problem 4's figures read, without training or rendering: white frames,
    positions and detections of the right shapes, a checkpoint placeholder, ``noise``."""
    from PIL import Image

    from ball.dataset import dataset_layout

    data = root / "data"
    data.mkdir(parents=True)
    buffer = data / "white.png"
    Image.new("RGB", (640, 480), (255, 255, 255)).save(buffer)
    white = buffer.read_bytes()
    buffer.unlink()
    rng = np.random.default_rng(0)
    for name, (images, positions, _) in dataset_layout(data).items():
        if name == "train":
            continue
        images[0].parent.mkdir(parents=True, exist_ok=True)
        for image in images:
            image.write_bytes(white)
        truth = rng.uniform([-1, -1, 5], [1, 1, 8], (len(images), 3))
        np.save(positions, truth)
        if name in ("B", "D"):
            np.save(data / f"Q4{name}_predictions.npy", truth.astype(np.float32))
    (data / "Q4_detector.pt").write_bytes(b"placeholder")
    if noise is not None:
        (data / "Q4_observation_noise.json").write_text(noise)


@pytest.mark.parametrize("noise", ['{"R": [[0.01, 0, 0], [0, 0.01', None],
                         ids=["corrupt", "deleted"])
def test_noise_file_is_checked_before_any_figure(world, noise):
    root = world["root"]
    p4_inputs(root, noise)
    before = old_outputs(root)
    start = time.perf_counter()
    result = pset4(world, FAKE | {"p4": "stages.p4_ball"}, "figures")
    seconds = time.perf_counter() - start
    assert_one_line_error(result, "Q4_observation_noise.json", "pset4 train")
    assert calls(world) == []  # refused before the first stage drew anything
    assert snapshot(root) == before
    assert seconds < 60  # not after the figures of the stages before it (18 s before)


def test_corrupt_metrics_are_refused_before_figures_and_kept(world):
    root = world["root"]
    metrics = root / "outputs" / "metrics.json"
    metrics.parent.mkdir(parents=True)
    metrics.write_text('{"p2": {"rmse": 0.1}, "p3": {')
    before = snapshot(root)
    result = pset4(world, FAKE, "figures")
    assert_one_line_error(result, "metrics.json", "not valid JSON", "mv ")
    assert snapshot(root) == before and calls(world) == []


def test_a_bug_keeps_its_traceback(world):
    result = pset4(world, FAKE, "train", FAKE_BUG="1")
    assert result.returncode == 1
    assert "Traceback" in result.stderr and "ZeroDivisionError" in result.stderr


# ---------------------------------------------------------------- unwritable places


def read_only_prefix(folder: Path):
    """A command prefix that runs the command with ``folder`` read-only, and its undo.

    As root, permissions do not stop a write: there the folder is bind-mounted read-only
    in a private mount namespace of the command (``unshare -m``); otherwise chmod 555.
    """
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return (), lambda: folder.chmod(0o755)
    script = ('mount --bind "$1" "$1" && mount -o remount,bind,ro "$1" "$1" && shift && '
              'exec "$@"')
    prefix = ("unshare", "-m", "sh", "-c", script, "sh", str(folder))
    probe = subprocess.run([*prefix, "touch", str(folder / "probe")], capture_output=True)
    if probe.returncode == 0 or (folder / "probe").exists() or shutil.which("unshare") is None:
        pytest.skip("cannot make a folder read-only here (root without mount namespaces)")
    return prefix, lambda: None


@pytest.mark.parametrize("step, folder", [("train", "data"), ("data", "data"),
                                          ("figures", "outputs")])
def test_read_only_folder_is_refused_before_work(world, step, folder):
    root = world["root"]
    (root / "data").mkdir(parents=True)
    (root / "outputs").mkdir()
    prefix, undo = read_only_prefix(root / folder)
    try:
        result = pset4(world, FAKE, step, prefix=prefix)
    finally:
        undo()
    assert_one_line_error(result, str(root / folder), "cannot write")
    assert calls(world) == []  # checked before the stage started (training: 15 s before)
    assert not (root / "outputs" / "metrics.json").exists()


def test_figure_folder_that_is_a_file_is_refused_before_work(world):
    root = world["root"]
    (root / "outputs").mkdir(parents=True)
    (root / "outputs" / "figures").write_text("a file where the figures go")
    result = pset4(world, FAKE, "figures")
    assert_one_line_error(result, "figures", "is a file")
    assert calls(world) == []


DEPTH_RUNNER = """
import sys
import stages.p1_depth as depth_stage
import pset4.cli as cli
def train_and_save(checkpoint, config, force, label):  # says what it would write, trains nothing
    print("would write", checkpoint)
depth_stage.train_and_save = train_and_save
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.parametrize("args, written", [
    (["train-depth", "--fast"], "outputs/depth/fast_checkpoint.pt"),
    (["train-depth"], "p1/depth_checkpoint.pt"),  # exists: run keeps it, nothing written
    (["train-depth", "--force"], None)])  # writes p1/: refused in one line
def test_read_only_p1_refuses_only_what_writes_there(world, args, written):
    """A read-only p1/ refuses only what writes there: `pset4 train-depth --fast` writes
    only under outputs/depth/ and runs. The repository's p1/ is made read-only for the
    command alone."""
    if os.geteuid() != 0:
        pytest.skip("needs a private read-only mount: chmod would change the shared p1/")
    prefix, _ = read_only_prefix(REPO / "p1")
    result = subprocess.run([*prefix, sys.executable, "-c", DEPTH_RUNNER, *args],
                            capture_output=True, text=True, env=world["env"], cwd=world["cwd"],
                            timeout=120)
    if written is None:
        assert_one_line_error(result, str(REPO / "p1"), "writable")
        assert "would write" not in result.stdout
        return
    assert result.returncode == 0, result.stdout + result.stderr
    where = REPO if written.startswith("p1") else world["root"]
    assert f"would write {where / written}" in result.stdout


def test_a_full_disk_is_one_line(world):
    """A full disk is one line, not a traceback. The root on an 8 KiB tmpfs."""
    root = world["root"]
    root.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8k", "tmpfs", str(root)],
                             capture_output=True) if os.geteuid() == 0 else None
    if mounted is None or mounted.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        result = pset4(world, {"p2": "stages.p2_mono"}, "data")
        assert_one_line_error(result, "Q2E_", "no space left")
        assert [p for p in root.rglob("*") if p.name.endswith(".tmp")] == []
    finally:
        subprocess.run(["umount", "-l", str(root)], capture_output=True, timeout=20)


# ---------------------------------------------------------------- environment values


@pytest.mark.parametrize("name, value", [
    ("PSET4_THREADS", "abc"), ("PSET4_THREADS", "0"), ("PSET4_THREADS", "-1"),
    ("PSET4_ROOT", ""), ("PSET4_ROOT", "FILE"), ("PSET4_FAST", "maybe")])
def test_bad_environment_values_are_one_line(world, name, value):
    if value == "FILE":
        value = str(world["tmp"] / "a_file")
        Path(value).write_text("")
    result = pset4(world, FAKE, "figures", **{name: value})
    assert_one_line_error(result, name)
    assert calls(world) == []
    assert list(world["cwd"].iterdir()) == []  # an empty root did not mean the current folder


def test_root_with_a_tilde_is_the_home_folder(world):
    home = world["tmp"] / "home"
    home.mkdir()
    result = pset4(world, FAKE, "data", PSET4_ROOT="~/scratch", HOME=str(home))
    assert result.returncode == 0, result.stdout + result.stderr
    assert (home / "scratch" / "data" / "fake.bin").stat().st_size == 2000
    assert list(world["cwd"].iterdir()) == []  # no folder literally named "~"


# ---------------------------------------------------------------- kills and concurrent runs


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default, so that Python installs its
    KeyboardInterrupt handler. A suite run as a background job (``pytest ... &`` from a
    script, nohup) has SIGINT ignored, the child inherits that, and a Ctrl-C is lost."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(world, stages, *args, **env):
    """The command running in the background, with Ctrl-C (SIGINT) as on a terminal."""
    argv, full = command(world, stages, *args, **env)
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=full, cwd=world["cwd"], preexec_fn=_default_sigint)


def wait_for(predicate, what: str, seconds: float = 60.0):
    deadline = time.time() + seconds
    while not predicate():
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def temporaries(folder: Path) -> list[Path]:
    return sorted(folder.glob(".*.tmp"))


def test_kill_during_write_leaves_a_temporary_that_the_next_run_sweeps(world):
    data = world["root"] / "data"
    writer = start(world, FAKE, "data", FAKE_WRITE_SECONDS="60")
    try:
        wait_for(lambda: "writing" in calls(world), "the writer to start writing")
        left = temporaries(data)
        assert len(left) == 1 and left[0].stat().st_size == 1000  # half written
        writer.send_signal(signal.SIGKILL)
        writer.wait(timeout=30)
    finally:
        writer.kill()
    assert not (data / "fake.bin").exists()  # never a half-written file under the final name
    assert temporaries(data) == left  # the kill left it: the next run must clean it
    result = pset4(world, FAKE, "data")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "removed 1 temporary" in result.stdout
    assert temporaries(data) == []
    assert (data / "fake.bin").read_bytes() == b"a" * 1000 + b"b" * 1000


def test_concurrent_runs_keep_each_others_live_temporaries(world):
    """A slow writer is mid-write while a second run in the same root starts (and sweeps),
    writes the same file and ends; the first then finishes. Both succeed with the same bytes,
    and only a dead run's leftover is swept."""
    data = world["root"] / "data"
    data.mkdir(parents=True)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    leftover = data / f".fake.bin.pset4-{dead.pid}-1.0123abcd.tmp"
    leftover.write_bytes(b"a" * 10)
    go = world["tmp"] / "go"
    slow = start(world, FAKE, "data", FAKE_WAIT_FOR=str(go))
    try:
        wait_for(lambda: "writing" in calls(world), "the slow writer to start writing")
        live = [p for p in temporaries(data) if p != leftover]
        assert len(live) == 1 and str(slow.pid) in live[0].name
        fast = pset4(world, FAKE, "data", "--force")
        assert fast.returncode == 0, fast.stdout + fast.stderr
        assert live[0].exists(), "the second run swept the first one's live temporary"
        assert slow.poll() is None  # still writing
        first = (data / "fake.bin").read_bytes()
        go.write_text("")
        out, err = slow.communicate(timeout=60)
    finally:
        slow.kill()
    assert slow.returncode == 0, out + err
    assert (data / "fake.bin").read_bytes() == first == b"a" * 1000 + b"b" * 1000
    assert temporaries(data) == []  # the dead run's leftover went, the live one was renamed


def test_concurrent_real_data_runs_in_one_root_are_identical(world):
    stages = {"p2": "stages.p2_mono", "p3": "stages.p3_stereo"}
    alone = world["tmp"] / "alone"
    # Two runs in one root, and at the same time a reference run alone in another root.
    runs = [start(world, stages, "data") for _ in range(2)]
    runs.append(start(world, stages, "data", PSET4_ROOT=str(alone)))
    results = [run.communicate(timeout=120) for run in runs]
    for run, (out, err) in zip(runs, results):
        assert run.returncode == 0, out + err
    together = snapshot(world["root"] / "data")
    assert {k: v[0] for k, v in together.items()} == \
        {k: v[0] for k, v in snapshot(alone / "data").items()}
    assert sorted(together) == ["Q2E_measurement.npy", "Q2E_state.npy", "Q3D_measurement.npy",
                                "Q3D_state.npy"]


# ---------------------------------------------------------------- progress bars in logs


BARS = """
import sys, time
from tqdm import tqdm
from common.progress import progress_bar
bar = progress_bar(range(300)) if sys.argv[1] == "project" else tqdm(range(300), mininterval=60)
for i in bar:
    bar.set_postfix(step=i)  # refreshes by default: tqdm's mininterval does not hold it back
    time.sleep(0.001)
"""


def test_progress_bars_draw_nothing_off_a_terminal(world):
    import io

    from common.progress import bars_wanted, in_notebook

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    assert bars_wanted(Terminal()) and not bars_wanted(io.StringIO()) and not in_notebook()
    redraws = {}
    for mode in ("project", "tqdm"):
        result = subprocess.run([sys.executable, "-c", BARS, mode], capture_output=True,
                                env=world["env"], cwd=world["cwd"], timeout=60)  # bytes: "\r"
        assert result.returncode == 0, result.stderr
        redraws[mode] = result.stderr.count(b"\r")
    # stderr is a pipe, as in `pset4 all > log 2>&1`: no bar at all, where tqdm's own
    # mininterval still lets every set_postfix through.
    assert redraws["project"] == 0 and redraws["tqdm"] >= 300, redraws


# ---------------------------------------------------------------- the problem-1 inputs


def small_pair(rng, batch=1, height=4, width=6) -> dict:
    """A pair in the format of p1/data.npz with some unknown (NaN) disparities."""
    disparities = rng.uniform(0, 0.2, (batch, 2, height, width)).astype(np.float32)
    disparities[0, 0, 0, :2] = np.nan
    return {"left_image": rng.uniform(0, 1, (batch, 3, height, width)).astype(np.float32),
            "right_image": rng.uniform(0, 1, (batch, 3, height, width)).astype(np.float32),
            "disparities": disparities}


def test_p1_pair_is_read_and_checked(tmp_path):
    from p1.stereo_pair import read_pair, save_npz
    from pset4.errors import BadInputError, MissingInputError

    rng = np.random.default_rng(1)
    path = save_npz(tmp_path / "data.npz", small_pair(rng))
    arrays = read_pair(path)
    assert arrays["disparities"].shape == (1, 2, 4, 6)
    with pytest.raises(MissingInputError, match="pset4 data"):
        read_pair(tmp_path / "none.npz")
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(BadInputError, match="not a readable .npz.*pset4 data --force"):
        read_pair(path)
    bad_cases = {
        "missing": ({"left_image"}, "right_image"),
        "channels": ({"left_image": np.zeros((1, 1, 4, 6), np.float32)}, r"\(B, 3, H, W\)"),
        "size": ({"right_image": np.zeros((1, 3, 4, 5), np.float32)}, "like left_image"),
        "nan image": ({"left_image": np.full((1, 3, 4, 6), np.nan, np.float32)}, r"\[0, 1\]"),
        "inf disparity": ({"disparities": np.full((1, 2, 4, 6), np.inf, np.float32)}, ">= 0"),
        "negative": ({"disparities": -np.ones((1, 2, 4, 6), np.float32)}, ">= 0"),
        "strings": ({"disparities": np.full((1, 2, 4, 6), "a")}, "real"),
    }
    for name, (change, message) in bad_cases.items():
        arrays = small_pair(rng)
        if isinstance(change, set):
            for key in change:
                arrays.pop(key)
        else:
            arrays.update(change)
        save_npz(tmp_path / f"{name}.npz", arrays)
        with pytest.raises(BadInputError, match=message):
            read_pair(tmp_path / f"{name}.npz")


def test_depth_checkpoint_is_checked_without_unsafe_advice(tmp_path):
    from p1.train_depth import SHIPPED_CHECKPOINT
    from pset4.errors import BadInputError
    from stages import p1_depth as depth_pipeline

    depth_pipeline.validate_inputs()  # the shipped checkpoints and seed study are readable
    for content in (SHIPPED_CHECKPOINT.read_bytes()[:4000], b"not a checkpoint"):
        bad = tmp_path / "depth_checkpoint.pt"
        bad.write_bytes(content)
        with pytest.raises(BadInputError, match="not a.* depth checkpoint") as info:
            depth_pipeline.read_checkpoint(bad)
        assert "weights_only=False" not in str(info.value)
        assert "git checkout -- " in str(info.value)
    with pytest.raises(BadInputError, match="plain.abs_rel"):
        depth_pipeline.check_study([{"seed": 0, "lr_weight": 1.0}], tmp_path / "s.json")


def test_report_refuses_a_truncated_figure(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import pset4.paths
    from pset4 import report
    from pset4.errors import BadInputError

    monkeypatch.setattr(pset4.paths, "FIGURE_DIR", tmp_path / "figures")
    monkeypatch.setattr(pset4.paths, "METRICS_PATH", tmp_path / "metrics.json")
    (tmp_path / "metrics.json").write_text(json.dumps({s: {} for s in report.sections()}))
    (tmp_path / "figures").mkdir()
    fig, _ = plt.subplots(figsize=(1, 1))
    fig.savefig(tmp_path / "figures" / "one.png", dpi=20)
    plt.close(fig)
    png = (tmp_path / "figures" / "one.png").read_bytes()
    names = report.figures_in_template()
    for name in names:
        (tmp_path / "figures" / f"{name}.png").write_bytes(png)
    with pytest.raises(BadInputError, match="quotes numbers that are missing"):  # PNGs fine
        report.check_inputs()
    (tmp_path / "figures" / f"{names[-1]}.png").write_bytes(png[: len(png) // 2])
    with pytest.raises(BadInputError, match=f"{names[-1]}.png.*not a complete PNG"):
        report.check_inputs()


def test_missing_inputs_are_named_per_folder_and_command(tmp_path, monkeypatch):

    import pset4.paths
    from pset4 import cli
    from pset4.errors import MissingInputError

    data, code = tmp_path / "root" / "data", tmp_path / "code" / "p1"
    listed = [(code / "data.npz", "pset4 data"), (data / "Q2E_state.npy", "pset4 data"),
              (data / "Q4B_data" / "x.npy", "pset4 data"), (data / "Q4_detector.pt", "pset4 train")]
    fake_stage(monkeypatch, "m", missing_inputs=lambda fast: listed)
    monkeypatch.setattr(pset4.paths, "DATA_DIR", data)
    error = cli.missing_problem("pset4 figures", fast=False)
    assert isinstance(error, MissingInputError)
    assert str(error) == (
        "pset4 figures needs files that are missing: run `pset4 data` for Q2E_state.npy, "
        f"Q4B_data/x.npy (in {data}) and data.npz (in {code}); run `pset4 train` for "
        f"Q4_detector.pt (in {data})")
    listed.clear()
    assert cli.missing_problem("pset4 figures", fast=False) is None


@pytest.mark.parametrize("fast", [False, True], ids=["full", "fast"])
@pytest.mark.parametrize("stage", sorted(STAGE_MODULES))
def test_each_stage_lists_its_missing_inputs_until_they_exist(stage, fast, tmp_path,
                                                              monkeypatch):
    """In an empty root, a stage's ``missing_inputs`` names absent files with a ``pset4``
    command that makes them; once those files exist it names none of them again (problem 4
    names one image of each data set, the first one missing, so it may name the next)."""
    import importlib

    import pset4.paths

    module = importlib.import_module(STAGE_MODULES[stage])
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path / "data")
    if hasattr(module, "DATA_PATH"):  # p1's pair lives beside the code, in p1/
        monkeypatch.setattr(module, "DATA_PATH", tmp_path / "p1" / module.DATA_PATH.name)
    if hasattr(module, "SHIPPED_CHECKPOINT"):  # the depth network ships in p1/
        moved = tmp_path / "p1" / module.SHIPPED_CHECKPOINT.name
        monkeypatch.setitem(module.CHECKPOINT_COMMANDS, moved,
                            module.CHECKPOINT_COMMANDS[module.SHIPPED_CHECKPOINT])
        monkeypatch.setattr(module, "SHIPPED_CHECKPOINT", moved)
    listed = module.STAGE.missing_inputs(fast)
    assert listed
    for path, command in listed:
        assert isinstance(path, Path) and path.is_relative_to(tmp_path) and not path.exists()
        assert isinstance(command, str) and command.startswith("pset4 "), command
    for path, _ in listed:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()
    again = module.STAGE.missing_inputs(fast)
    assert not {path for path, _ in again} & {path for path, _ in listed}
    if stage != "p4":
        assert again == []


def test_train_checks_training_inputs_of_every_stage_first(world):
    stage = world["tmp"] / "stages" / "picky_stage.py"
    stage.write_text("from pset4.errors import BadInputError\n"
                     "from stages import Stage\n"
                     "def validate_training_inputs(fast):\n"
                     "    raise BadInputError('unreadable', path='/x/Q4A_positions_train.npy',"
                     " command='pset4 data --force')\n"
                     "STAGE = Stage(name='picky',\n"
                     "              validate_training_inputs=validate_training_inputs)\n")
    result = pset4(world, FAKE | {"picky": "picky_stage"}, "train")
    assert_one_line_error(result, "Q4A_positions_train.npy", "pset4 data --force")
    assert calls(world) == []  # the fake stage listed first did not train


def test_ctrl_c_during_a_write_leaves_nothing(world):
    data = world["root"] / "data"
    writer = start(world, FAKE, "data", FAKE_WAIT_FOR=str(world["tmp"] / "never"))
    try:
        wait_for(lambda: "writing" in calls(world), "the writer to start writing")
        assert len(temporaries(data)) == 1
        writer.send_signal(signal.SIGINT)
        writer.communicate(timeout=30)
    finally:
        writer.kill()
    assert writer.returncode != 0
    assert sorted(data.iterdir()) == []  # neither the temporary nor a partial fake.bin


def test_user_errors_and_bugs_are_told_apart():
    import errno

    from pset4.atomic import ExistsError
    from pset4.cli import user_error_text
    from pset4.errors import BadInputError

    assert user_error_text(BadInputError("bad", path="/d/a.npy", command="pset4 data")) == \
        "/d/a.npy: bad (run `pset4 data`)"
    assert user_error_text(ExistsError("/d/a.npy exists")) == "/d/a.npy exists"
    assert user_error_text(FileNotFoundError("/d/x is missing; run `pset4 train`")) == \
        "/d/x is missing; run `pset4 train`"
    denied = PermissionError(errno.EACCES, "Permission denied", "/d/outputs/a.png")
    assert user_error_text(denied).startswith("/d/outputs/a.png: Permission denied")
    full = OSError(errno.ENOSPC, "No space left on device", "/d/data/x.npy")
    assert "No space left" in user_error_text(full)
    # Bugs: a missing file of the code (errno set by the OS), a ValueError, an OSError
    # without a file, a KeyError.
    assert user_error_text(FileNotFoundError(errno.ENOENT, "No such file", "/code/x.py")) is None
    assert user_error_text(ValueError("shapes (3,) and (2,) not aligned")) is None
    assert user_error_text(OSError(errno.EACCES, "Permission denied")) is None
    assert user_error_text(KeyError("p4")) is None


def test_report_refuses_metrics_of_mixed_configurations(tmp_path, monkeypatch):
    """`pset4 figures --only p2` after a fast run leaves p2 full and p3 fast: no silent mix."""
    import json

    from pset4 import paths, report
    from pset4.errors import BadInputError

    monkeypatch.setattr(paths, "METRICS_PATH", tmp_path / "metrics.json")
    monkeypatch.setattr(paths, "FIGURE_DIR", tmp_path / "figures")
    sections = {name: {"configuration": "fast"} for name in report.sections()}
    sections["p2"]["configuration"] = "full"
    (tmp_path / "metrics.json").write_text(json.dumps(sections))
    (tmp_path / "figures").mkdir()
    for name in report.figures_in_template():
        (tmp_path / "figures" / f"{name}.png").write_bytes(b"")
    with pytest.raises(BadInputError, match=r"a mix \(p1 fast, p1_depth fast, p2 full"):
        report.check_inputs()
    sections["p2"]["configuration"] = "fast"
    (tmp_path / "metrics.json").write_text(json.dumps(sections))
    with pytest.raises(BadInputError, match="PNG"):  # past the configuration check
        report.check_inputs()


def test_ctrl_c_is_one_line_and_exit_status_130(capsys):
    from argparse import Namespace

    from pset4 import cli

    def interrupted(args):
        raise KeyboardInterrupt

    assert cli.run(Namespace(function=interrupted, fast=False)) == 130
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "interrupted" in out[0]


def test_an_ascii_locale_prints_a_message_with_m2(tmp_path):
    """LC_ALL=C gives Python an ASCII stdout: the message still prints (m² as m\\xb2)."""
    script = ("from argparse import Namespace\n"
              "from pset4 import cli\n"
              "from pset4.errors import BadInputError\n"
              "def fails(args):\n"
              "    raise BadInputError('expected R in m\\u00b2 (3 variances)', path='/x/n.json')\n"
              "raise SystemExit(cli.run(Namespace(function=fails, fast=False)))\n")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LC_", "LANG", "PYTHONIO"))}
    env.update(LC_ALL="C", PYTHONUTF8="0", PSET4_ROOT=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, env=env,
                            timeout=120)
    assert result.returncode == 2, result.stderr.decode(errors="replace")
    assert b"expected R in m" in result.stdout and b"Traceback" not in result.stderr


def test_metrics_are_strict_json_with_null_for_nan(tmp_path):
    import json

    from pset4.metrics import load_metrics, update_metrics

    path = tmp_path / "metrics.json"
    path.write_text('{"old": {"x": NaN}}')  # an earlier version's file
    update_metrics("p4", {"B_max_nis": float("nan"), "R": np.array([1.0, np.inf]),
                          "n": np.float64(2.0)}, path)
    text = path.read_text()
    json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in metrics.json"))
    assert load_metrics(path) == {"old": {"x": None}, "p4": {"B_max_nis": None,
                                                             "R": [1.0, None], "n": 2.0}}


def test_the_report_names_a_missing_or_null_number_instead_of_failing_in_typst(tmp_path):

    from pset4 import report

    template = tmp_path / "t.typ"
    template.write_text('#let m = json("/metrics.json")\n#let p4 = m.at("p4")\n'
                        '#let g = p4.gate\n'
                        'RMSE #p4.B_rmse m, gate #g.nis, R #p4.R.map(calc.sqrt), `p4.py`.\n')
    metrics = {"p4": {"B_rmse": 0.1, "gate": {"nis": 30.0}, "R": [1.0]}}
    assert report.missing_numbers(metrics, template) == []
    metrics["p4"]["B_rmse"] = None
    del metrics["p4"]["gate"]["nis"]
    assert report.missing_numbers(metrics, template) == ["p4.B_rmse", "p4.gate.nis"]


def test_a_checkpoint_write_torch_refuses_is_one_line_and_keeps_the_earlier_file(tmp_path,
                                                                              monkeypatch):
    import torch

    from pset4.atomic import save_torch
    from pset4.errors import UnwritableError

    path = tmp_path / "Q4_detector.pt"
    path.write_bytes(b"the earlier checkpoint")

    def refuses(payload, target):
        Path(target).write_bytes(b"half")
        raise RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", refuses)
    with pytest.raises(UnwritableError, match="cannot be written .* the earlier file is kept"):
        save_torch({"w": 1}, path, command="pset4 train")
    assert path.read_bytes() == b"the earlier checkpoint"
    assert [p.name for p in tmp_path.iterdir()] == ["Q4_detector.pt"]


def test_a_second_clone_is_told_it_runs_the_first_ones_code(tmp_path):
    from pset4 import cli

    clone = tmp_path / "clone2"
    (clone / "pset4").mkdir(parents=True)
    (clone / "pset4" / "cli.py").write_text("")
    (clone / "p2.py").write_text("")
    (clone / "notebooks").mkdir()
    assert cli.other_checkout(clone / "notebooks") == clone
    assert cli.other_checkout(cli.CODE_ROOT / "notebooks") is None
    assert cli.other_checkout(tmp_path) is None


def test_every_subcommand_has_a_description_and_only_the_options_it_uses():
    from pset4 import cli

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, command in sub.choices.items():
        assert command.description and command.description.startswith(f"pset4 {name}: ")
        options = {o for action in command._actions for o in action.option_strings}
        assert ("--force" in options) == (name not in ("figures", "bench", "report", "zip")), name
        assert ("--fast" in options) == (name != "zip"), name
    args = parser.parse_args(["zip"])
    assert args.fast is False and args.force is False


def test_a_fast_run_never_replaces_a_full_runs_results(tmp_path, monkeypatch):
    from ball.noise import save_noise
    from pset4.errors import BadInputError
    from stages import p4_ball

    (tmp_path / "outputs").mkdir()
    metrics = tmp_path / "outputs" / "metrics.json"
    metrics.write_text('{"p2": {"configuration": "full", "x": 1.0}}')
    env = {**os.environ, "PSET4_ROOT": str(tmp_path), "MPLBACKEND": "Agg"}
    result = subprocess.run([sys.executable, "-m", "pset4.cli", "figures", "--fast", "--only",
                             "p2"], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 2
    assert "holds the full run's numbers of p2" in result.stdout and "PSET4_ROOT" in result.stdout
    assert metrics.read_text() == '{"p2": {"configuration": "full", "x": 1.0}}'
    # The full detector's predictions and R are not replaced by a fast train either.
    monkeypatch.setattr("pset4.paths.DATA_DIR", tmp_path / "data")
    (tmp_path / "data").mkdir()
    save_noise(np.eye(3) * 0.01, p4_ball.noise_path(), model="Q4_detector.pt", gate={"nis": 40.0})
    with pytest.raises(BadInputError, match="holds the full detector's R"):
        p4_ball.check_fast_keeps_full(fast=True)
    p4_ball.check_fast_keeps_full(fast=False)  # a full run replaces its own
    save_noise(np.eye(3) * 0.01, p4_ball.noise_path(), model="Q4_detector_fast.pt")
    p4_ball.check_fast_keeps_full(fast=True)  # a fast run replaces a fast one


def test_a_backend_matplotlib_does_not_know_is_one_line_from_the_command(tmp_path):
    env = {**os.environ, "PSET4_ROOT": str(tmp_path), "MPLBACKEND": "bogus"}
    result = subprocess.run([sys.executable, "-m", "pset4.cli", "zip"], capture_output=True,
                            text=True, env=env, timeout=120)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "matplotlib cannot start" in result.stdout
