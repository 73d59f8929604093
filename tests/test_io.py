"""Safe I/O: atomic writes, temporaries named after their writer and swept once it is gone,
writability checks, the metrics file, PNG checks and the environment values."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from pset4 import atomic, metrics, reads  # noqa: E402
from pset4.atomic import save_figure
from pset4.device import MAX_THREADS, threads_value  # noqa: E402
from pset4.errors import (  # noqa: E402
    BadEnvironmentError,
    BadInputError,
    MissingInputError,
    UnwritableError,
    UserError,
)
from pset4.paths import check_environment, fast_value, work_root  # noqa: E402

SMALL = settings(max_examples=40, deadline=None)


def dead_pid() -> int:
    """The pid of a process that has exited and been reaped."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


# ---------------------------------------------------------------- temporaries and the sweep


def test_temporary_names_its_writer(tmp_path):
    with atomic.atomic_path(tmp_path / "a.npy") as tmp:
        match = atomic.TEMP_PATTERN.match(tmp.name)
        assert match and match["name"] == "a.npy"
        assert int(match["pid"]) == os.getpid()
        assert int(match["start"]) == (atomic.process_start_ticks(os.getpid()) or 0)
        assert atomic.sweep_stale_temporaries(tmp_path) == []  # our own live temporary stays
        assert tmp.exists()
        tmp.write_bytes(b"x")
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]


def test_start_ticks_match_proc(tmp_path):
    if not Path("/proc/self/stat").exists():
        pytest.skip("no /proc")
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        ticks = atomic.process_start_ticks(child.pid)
        # ps reports the same start time in seconds after boot (lstart is coarser): compare
        # with an independent reading of the field by its position.
        fields = Path(f"/proc/{child.pid}/stat").read_text().split(") ")[1].split()
        assert ticks == int(fields[19]) and ticks >= atomic.process_start_ticks(os.getpid())
    finally:
        child.kill()
        child.wait()


def test_sweep_removes_only_temporaries_of_gone_writers(tmp_path):
    gone = dead_pid()
    me, my_start = os.getpid(), atomic.process_start_ticks(os.getpid()) or 0
    sub = tmp_path / "Q4A_data" / "training_set"
    sub.mkdir(parents=True)
    stale = [tmp_path / f".Q2E_state.npy.pset4-{gone}-123.0123abcd.tmp",
             sub / f".img_001_train.png.pset4-{gone}-5.deadbeef.tmp",
             # our pid, but another start time: a reused pid, its writer is gone
             tmp_path / f".m.json.pset4-{me}-{my_start + 1}.00000000.tmp"]
    live = [tmp_path / f".metrics.json.pset4-{me}-{my_start}.abcdef01.tmp"]
    others = [tmp_path / "user.tmp", tmp_path / f".notes.{gone}.tmp", tmp_path / "a.npy"]
    for path in stale + live + others:
        path.write_bytes(b"")
    if not atomic.process_start_ticks(me):
        stale.remove(tmp_path / f".m.json.pset4-{me}-{my_start + 1}.00000000.tmp")
        live.append(tmp_path / f".m.json.pset4-{me}-{my_start + 1}.00000000.tmp")
    removed = atomic.sweep_stale_temporaries(tmp_path, tmp_path / "missing")
    assert sorted(removed) == sorted(stale)
    assert all(p.exists() for p in live + others)
    assert not any(p.exists() for p in stale)


def test_sweep_treats_a_zombie_writer_as_gone(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.time() + 20
    while Path(f"/proc/{child.pid}").exists() and not atomic._process_is_zombie(child.pid):
        assert time.time() < deadline
        time.sleep(0.02)
    start = atomic.process_start_ticks(child.pid) or 0
    path = tmp_path / f".a.npy.pset4-{child.pid}-{start}.01234567.tmp"
    path.write_bytes(b"")
    try:
        assert atomic.sweep_stale_temporaries(tmp_path) == [path]  # exited, not yet reaped
    finally:
        child.wait()


def test_sweep_never_removes_a_users_hidden_tmp_files(tmp_path):
    """Ordinary hidden files, however old, and names of the earlier mkstemp
    naming or of a pid without the project's marker, are the user's: the sweep keeps them."""
    files = [tmp_path / "data" / ".backup.20240101.tmp",
             tmp_path / "outputs" / ".draft.20240101.tmp",
             tmp_path / "p1" / ".notes.20240101.tmp",
             tmp_path / "data" / ".Q2E_state.npy.k3j_x9qa.tmp",
             tmp_path / "data" / f".log.{dead_pid()}-1.0123abcd.tmp"]
    past = time.time() - 30 * 86400
    for path in files:
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(b"mine")
        os.utime(path, (past, past))
    assert atomic.sweep_stale_temporaries(*(tmp_path / d for d in ("data", "outputs", "p1"))) == []
    assert all(path.read_bytes() == b"mine" for path in files)


def test_sweep_never_follows_or_removes_links(tmp_path):
    target = tmp_path / "keep.npy"
    target.write_bytes(b"data")
    link = tmp_path / f".x.npy.pset4-{dead_pid()}-1.01234567.tmp"
    link.symlink_to(target)
    assert atomic.sweep_stale_temporaries(tmp_path) == []
    assert link.is_symlink() and target.read_bytes() == b"data"


# ---------------------------------------------------------------- atomic writes


def test_without_force_a_file_that_appears_meanwhile_is_not_replaced(tmp_path):
    path = tmp_path / "a.npy"
    with pytest.raises(atomic.ExistsError, match="appeared while"):
        with atomic.atomic_path(path) as tmp:
            tmp.write_bytes(b"mine")
            path.write_bytes(b"theirs")  # another process finished first, other content
    assert path.read_bytes() == b"theirs"
    with atomic.atomic_path(tmp_path / "b.npy") as tmp:
        tmp.write_bytes(b"same")
        (tmp_path / "b.npy").write_bytes(b"same")  # identical bytes: the work is done
    assert (tmp_path / "b.npy").read_bytes() == b"same"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npy"]


def test_exists_error_is_a_user_error_and_a_file_exists_error(tmp_path):
    (tmp_path / "a").write_text("x")
    with pytest.raises(FileExistsError) as info:
        atomic.refuse_overwrite(tmp_path / "a", force=False)
    assert isinstance(info.value, UserError) and "--force" in str(info.value)


def test_a_file_in_the_way_of_a_folder_is_unwritable(tmp_path):
    (tmp_path / "figures").write_text("not a folder")
    with pytest.raises(UnwritableError, match="figures"):
        with atomic.atomic_path(tmp_path / "figures" / "a.png", force=True):
            pass
    with pytest.raises(UnwritableError, match="is a file"):
        atomic.check_writable(tmp_path / "figures" / "sub")
    atomic.check_writable(tmp_path / "new" / "deeper")  # creatable: fine, and nothing created
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures"]
    errors = []
    for folder in (tmp_path / "figures" / "a", tmp_path / "figures" / "b" / "c"):
        with pytest.raises(UnwritableError) as info:
            atomic.check_writable(folder)
        errors.append(str(info.value))
    assert errors[0] == errors[1]  # one blocking file, one message (listed once by the CLI)


def _mount_tmpfs(folder: Path, size: str) -> bool:
    """Mount a tmpfs of ``size`` on ``folder``; False where this user may not."""
    folder.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                               str(folder)], capture_output=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def test_a_full_disk_is_a_user_error_and_keeps_the_old_file(tmp_path):
    """A full disk used to end in a traceback ("OSError: 500000 requested and 121840
    written" from numpy, no errno). On a real 256 KiB tmpfs: one user error naming the
    file, the old file kept whole, no temporary left."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "256k"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        old = atomic.save_npy(disk / "a.npy", np.arange(10.0))
        before = old.read_bytes()
        import torch

        def torch_save():
            with atomic.atomic_path(disk / "c.pt", force=True) as tmp:
                torch.save({"w": torch.zeros(100_000)}, tmp)  # a RuntimeError when full

        for write in (lambda: atomic.save_npy(disk / "a.npy", np.zeros(100_000), force=True),
                      lambda: metrics.update_metrics("p2", {"x": "y" * 400_000}, disk / "m.json"),
                      torch_save):
            with pytest.raises(UnwritableError, match="no space left") as info:
                write()
            assert str(disk) in str(info.value) and "\n" not in str(info.value)
        assert old.read_bytes() == before
        assert sorted(p.name for p in disk.iterdir()) == [".m.json.lock", "a.npy"]
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True, timeout=20)


@pytest.mark.parametrize("error, user", [
    (OSError(28, "No space left on device"), True),  # what file.write raises: no filename
    (OSError(122, "Disk quota exceeded"), True),
    (OSError(30, "Read-only file system"), True),
    (OSError(2, "No such file or directory"), False),  # a bug: kept as it is
    (OSError("500000 requested and 121840 written"), None),  # numpy: full disk, or not
    (RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 832"), None),
])
def test_write_errors_of_the_disk_are_user_errors_and_others_are_not(tmp_path, monkeypatch,
                                                                    error, user):
    def fail(tmp):
        raise error

    for full in (True, False):
        monkeypatch.setattr(atomic.shutil, "disk_usage",
                            lambda folder, full=full: type("U", (), {"free": 0 if full else 1e9}))
        expected = UnwritableError if (user if user is not None else full) else type(error)
        with pytest.raises(expected) as info:
            with atomic.atomic_path(tmp_path / "a.npy", force=True) as tmp:
                fail(tmp)
        assert type(info.value) is expected
        assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- figures


def test_save_figure_exception_half_way_keeps_the_old_png(tmp_path, monkeypatch):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    path = save_figure(fig, "a", directory=tmp_path)
    old = path.read_bytes()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])

    def half_then_fail(target, **kwargs):
        Path(target).write_bytes(old[: len(old) // 2])  # the first half of a PNG...
        raise RuntimeError("killed half way")  # ...then the writer dies

    monkeypatch.setattr(fig, "savefig", half_then_fail)
    with pytest.raises(RuntimeError, match="half way"):
        save_figure(fig, "a", directory=tmp_path)
    assert path.read_bytes() == old  # the old figure, complete
    with pytest.raises(RuntimeError):
        save_figure(fig, "b", directory=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]  # no b.png, no temporary
    assert not plt.fignum_exists(fig.number)  # closed even so


def test_saved_figure_is_a_complete_png(tmp_path):
    from PIL import Image

    fig, ax = plt.subplots(figsize=(2, 1))
    path = save_figure(fig, "c", directory=tmp_path, dpi=50)
    assert reads.check_png(path, command="pset4 figures") == path
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size[0] > 0
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(BadInputError, match="not a complete PNG.*pset4 figures"):
        reads.check_png(path, command="pset4 figures")
    with pytest.raises(MissingInputError):
        reads.check_png(tmp_path / "none.png", command="pset4 figures")


# ---------------------------------------------------------------- metrics


@pytest.mark.parametrize("text", ["{\"p2\": {\"a\": 1", "[1, 2]", "{\"p2\": 5}", "\xff\xfe"])
def test_corrupt_metrics_are_refused_and_kept(tmp_path, text):
    path = tmp_path / "metrics.json"
    path.write_bytes(text.encode("latin-1"))
    for call in (lambda: metrics.load_metrics(path),
                 lambda: metrics.update_metrics("p3", {"b": 1}, path)):
        with pytest.raises(BadInputError, match="mv .*metrics.json.bad"):
            call()
    assert path.read_bytes() == text.encode("latin-1")  # the user's numbers are not dropped
    assert sorted(p.name for p in tmp_path.iterdir()) == [".metrics.json.lock", "metrics.json"]


METRICS_WRITER = """
import sys, time
from pathlib import Path
from pset4.metrics import update_metrics
path, section, go = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
while not go.exists():
    time.sleep(0.005)
for i in range(300):
    update_metrics(section, {f"k{i}": i}, path)
"""


def test_concurrent_metrics_updates_are_all_kept(tmp_path):
    """Two processes, 300 updates each to their own section: all are kept (without the
    lock only 176 and 142 keys survived)."""
    path, go = tmp_path / "metrics.json", tmp_path / "go"
    writers = [subprocess.Popen([sys.executable, "-c", METRICS_WRITER, str(path), section,
                                 str(go)]) for section in ("a", "b")]
    time.sleep(0.5)  # both importing; the go file starts them together
    go.write_text("")
    for writer in writers:
        assert writer.wait(timeout=120) == 0
    expected = {f"k{i}": i for i in range(300)}
    assert json.loads(path.read_text()) == {"a": expected, "b": expected}


def test_metrics_default_path_is_read_at_call_time(tmp_path, monkeypatch):
    import pset4.paths

    monkeypatch.setattr(pset4.paths, "METRICS_PATH", tmp_path / "m.json")
    metrics.update_metrics("p2", {"a": np.float64(2.0)})
    assert json.loads((tmp_path / "m.json").read_text()) == {"p2": {"a": 2.0}}


# ---------------------------------------------------------------- environment values


def test_work_root_expands_home_and_refuses_empty_and_files(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert work_root("~/x") == tmp_path / "x"
    assert work_root(" ~/x ") == tmp_path / "x"
    monkeypatch.chdir(tmp_path)
    assert work_root("rel") == tmp_path / "rel"
    for empty in ("", "  "):
        with pytest.raises(BadEnvironmentError, match="empty"):
            work_root(empty)
    (tmp_path / "f").write_text("")
    with pytest.raises(BadEnvironmentError, match="is a file"):
        work_root(str(tmp_path / "f"))
    with pytest.raises(BadEnvironmentError, match=f"inside {tmp_path / 'f'}, which is a file"):
        work_root(str(tmp_path / "f" / "deeper"))


def test_work_root_expands_no_environment_variables(tmp_path, monkeypatch):
    """A folder literally named "... $HOME" is that folder, never the home folder."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("PSET4_TEST_VAR", str(tmp_path / "elsewhere"))
    monkeypatch.chdir(tmp_path)
    assert work_root("runs $HOME") == tmp_path / "runs $HOME"
    assert work_root("$PSET4_TEST_VAR/x") == tmp_path / "$PSET4_TEST_VAR" / "x"
    assert work_root(str(tmp_path / "${HOME}")) == tmp_path / "${HOME}"
    assert work_root("~/$HOME") == tmp_path / "home" / "$HOME"  # ~ alone is expanded


@SMALL
@given(st.integers(min_value=1, max_value=MAX_THREADS), st.sampled_from(["", " ", "\t"]))
def test_threads_value_accepts_positive_whole_numbers(n, pad):
    assert threads_value(f"{pad}{n}{pad}") == n


@pytest.mark.parametrize("text", [str(MAX_THREADS + 1), "99999999999999999999", "9" * 5000],
                         ids=["max+1", "1e20", "5000 digits"])
def test_threads_value_refuses_counts_no_machine_has(text):
    """Counts beyond MAX_THREADS are refused (99999999999999999999 used to pass the check
    and then overflow in torch)."""
    with pytest.raises(BadEnvironmentError, match=f"from 1 to {MAX_THREADS}"):
        threads_value(text)


@SMALL
@given(st.one_of(st.integers(max_value=0).map(str),
                 st.floats(allow_nan=True).map(repr),
                 st.text(min_size=1).filter(lambda t: t.strip() and not t.strip().isdigit())))
def test_threads_value_refuses_anything_else(text):
    try:
        value = int(text.strip())
    except ValueError:
        value = None
    if value is not None and 1 <= value <= MAX_THREADS:  # "+3" or "٣" are whole numbers
        assert threads_value(text) == value
        return
    with pytest.raises(BadEnvironmentError, match="PSET4_THREADS"):
        threads_value(text)


@SMALL
@given(st.text(max_size=8))
def test_fast_value_is_on_off_or_refused(text):
    key = text.strip().lower()
    if key in {"1", "true", "yes", "on"}:
        assert fast_value(text) is True
    elif key in {"", "0", "false", "no", "off"}:
        assert fast_value(text) is False
    else:
        with pytest.raises(BadEnvironmentError, match="PSET4_FAST"):
            fast_value(text)


def test_check_environment_reports_every_bad_value_at_once():
    assert threads_value(None) is None and fast_value(None) is False
    check_environment({})
    with pytest.raises(UserError) as info:
        check_environment({"PSET4_ROOT": "", "PSET4_FAST": "x", "PSET4_THREADS": "-1"})
    text = str(info.value)
    assert all(name in text for name in ("PSET4_ROOT", "PSET4_FAST", "PSET4_THREADS"))
    assert "\n" not in text


_DEAD_PID = dead_pid()
NAMES = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_.-", min_size=1, max_size=20)


@SMALL
@given(st.lists(st.tuples(NAMES, st.sampled_from(["live", "dead", "reused", "other", "young"]),
                          st.integers(0, 2)), min_size=1, max_size=12, unique_by=lambda e: e[0]))
def test_sweep_removes_exactly_the_temporaries_of_gone_writers(entries):
    import tempfile

    me = os.getpid()
    start = atomic.process_start_ticks(me) or 0
    names = {"live": lambda n: f".{n}.pset4-{me}-{start}.0123abcd.tmp",
             "dead": lambda n: f".{n}.pset4-{_DEAD_PID}-{start}.0123abcd.tmp",
             "reused": lambda n: f".{n}.pset4-{me}-{start + 7}.0123abcd.tmp",
             "other": lambda n: f"{n}.npy",
             "young": lambda n: f".{n}.abcd_123.tmp"}
    with tempfile.TemporaryDirectory() as folder:
        expected = set()
        for name, kind, depth in entries:
            directory = Path(folder, *[f"sub{i}" for i in range(depth)])
            directory.mkdir(parents=True, exist_ok=True)
            path = directory / names[kind](name)
            path.write_bytes(b"")
            if kind == "dead" or (kind == "reused" and start):
                expected.add(path)
        removed = set(atomic.sweep_stale_temporaries(Path(folder)))
        assert removed == expected
        left = {p for p in Path(folder).rglob("*") if p.is_file()}
        assert not (left & expected) and len(left) == len(entries) - len(expected)


def test_save_npy_refuses_to_overwrite(tmp_path):
    path = tmp_path / "a.npy"
    atomic.save_npy(path, np.arange(3))
    with pytest.raises(FileExistsError, match="--force"):
        atomic.save_npy(path, np.arange(4))
    np.testing.assert_array_equal(np.load(path), np.arange(3))
    atomic.save_npy(path, np.arange(4), force=True)
    np.testing.assert_array_equal(np.load(path), np.arange(4))
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]  # no temporary left behind


def test_failed_write_leaves_the_old_file(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("old")
    with pytest.raises(RuntimeError), atomic.atomic_path(path, force=True) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_update_metrics_merges(tmp_path):
    path = tmp_path / "metrics.json"
    metrics.update_metrics("p2", {"a": np.float64(1.5), "b": np.arange(2)}, path)
    metrics.update_metrics("p2", {"c": 3}, path)
    assert metrics.load_metrics(path) == {"p2": {"a": 1.5, "b": [0, 1], "c": 3}}


def test_atomic_write_gets_the_usual_permissions(tmp_path):
    import os

    path = atomic.save_npy(tmp_path / "p.npy", np.zeros(2))
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask



def test_a_log_gets_a_progress_line_every_interval_with_the_remaining_time(monkeypatch, capsys):
    """Outside a terminal (CI, a file) a long step prints a plain line every LOG_INTERVAL
    seconds: what, how far, elapsed and remaining, and the latest postfix; no \\r redraws."""
    from common import progress

    now = [0.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(progress, "bars_wanted", lambda stream=None: False)
    bar = progress.progress_bar(range(4), desc="training the ball detector")
    assert isinstance(bar, progress.LogProgress)
    for epoch in bar:  # each epoch takes 16 s
        bar.set_postfix(train_mse=f"{0.1 / (epoch + 1):.2e}")
        now[0] += 16.0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "  training the ball detector: 2/4 (50 %), 32 s elapsed, about 32 s left "
        "(train_mse=5.00e-02)",
        "  training the ball detector: 4/4 (100 %), 1 min 04 s elapsed (train_mse=2.50e-02)",
        "  training the ball detector: 4/4 (100 %), 1 min 04 s done (train_mse=2.50e-02)"]
    short = progress.progress_bar(range(3), desc="quick")
    list(short)  # no time passes: nothing printed for a step under the interval
    assert capsys.readouterr().out == ""
