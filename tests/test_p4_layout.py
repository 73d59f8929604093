"""Problem 4's data layout: the course's folders, migration of the old layout, course-format
data used unchanged, blank frames read from the images, broken PNGs, worker cleanup after
kill -9 and bytes independent of the number of workers. Tiny data sets (sizes patched)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import ball.render as br
from ball import dataset as ball_dataset
from ball import pool as ball_pool
from pset4.errors import BadInputError, MissingInputError
from stages import p4_ball as p4_stage

SIZES = {"TRAIN_SIZE": 4, "TEST_SIZE": 2, "TRAJECTORY_LENGTH": 12, "BLANK_FRAME_COUNT": 4,
         "BLANK_RUN_COUNT": 2, "BLANK_RUN_LENGTHS": (1, 3)}


@pytest.fixture
def tiny(monkeypatch):
    """Patch the data set sizes: 4 + 2 training / test images, 12-frame B and D."""
    for name, value in SIZES.items():
        monkeypatch.setattr(br, name, value)


def snapshot(root: Path) -> dict:
    """relative path -> (bytes, mtime_ns) of every file under ``root``."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def no_rendering(monkeypatch):
    def refuse(job):
        raise AssertionError(f"rendered {job[0]}")

    monkeypatch.setattr(ball_dataset, "render_job", refuse)


def course_png(image: np.ndarray) -> bytes:
    """PNG bytes as another tool writes them (PIL's default encoder, not ours)."""
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def make_course_data(data: Path) -> dict:
    """A course-format data folder made by someone else: other positions (labels y up),
    other bytes, D with blank frames 3 and 7-8; no cache. Returns the blank mask of D."""
    rng = np.random.default_rng(123)
    blank = np.zeros(12, dtype=bool)
    blank[[3, 7, 8]] = True
    for name, (paths, positions_path, _) in ball_dataset.dataset_layout(data).items():
        positions = np.stack([rng.uniform(-1, 1, len(paths)), rng.uniform(-1, 1, len(paths)),
                              rng.uniform(5, 8, len(paths))], axis=-1)
        positions_path.parent.mkdir(parents=True, exist_ok=True)
        np.save(positions_path, positions)
        for i, path in enumerate(paths):
            white = name == "D" and blank[i]
            image = br.blank_image() if white else br.render_label(positions[i])
            path.write_bytes(course_png(image))
    return {"D": blank}


# ----------------------------------------------------------------------------- our own data


def test_fresh_data_is_in_the_courses_layout_with_nothing_else(tiny, tmp_path):
    data = tmp_path / "data"
    summary = ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert {name: s["rendered"] for name, s in summary.items()} == {
        "train": 4, "test": 2, "B": 12, "D": 12}
    expected = ball_dataset.expected_positions()
    for name, (paths, positions_path, cache) in ball_dataset.dataset_layout(data).items():
        folder = paths[0].parent
        assert positions_path.parent == folder  # the positions file is inside the image folder
        assert {p.name for p in folder.iterdir()} == {p.name for p in paths} | {positions_path.name}
        assert np.array_equal(np.load(positions_path), expected[name])
        assert cache.parent == data / ".cache" and cache.exists()
    assert (data / "Q4A_data" / "training_set" / "Q4A_positions_train.npy").exists()
    assert (data / "Q4A_data" / "testing_set" / "Q4A_positions_test.npy").exists()
    assert not ball_dataset.blank_mask_path(data).exists()
    assert sorted(p.name for p in (data / "Q4A_data").iterdir()) == ["testing_set", "training_set"]
    # D: the planned frames are pure white, the others are B's frames byte for byte.
    planned = br.planned_blank_frames(12)
    assert planned.sum() == 4 and len(br.blank_runs(planned)) == 2
    assert np.array_equal(ball_dataset.blank_frames(data), planned)
    layout = ball_dataset.dataset_layout(data)
    b_paths, d_paths = layout["B"][0], layout["D"][0]
    for i in range(12):
        if planned[i]:
            assert br.is_blank(ball_dataset.read_png(d_paths[i]))
        else:
            assert d_paths[i].read_bytes() == b_paths[i].read_bytes()
    # The label convention of the files: v = 240 - 500 y / z.
    paths, positions_path, _ = ball_dataset.dataset_layout(data)["B"]
    x, y, z = np.load(positions_path)[0]
    rows, cols = np.nonzero(ball_dataset.read_png(paths[0])[..., 1] < 128)
    assert cols.mean() == pytest.approx(320 + 500 * x / z, abs=1)
    assert rows.mean() == pytest.approx(240 - 500 * y / z, abs=1)


def test_a_rerun_renders_and_changes_nothing(tiny, tmp_path, monkeypatch):
    data = tmp_path / "data"
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    before = snapshot(data)
    no_rendering(monkeypatch)
    summary = ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert all(s["rendered"] == 0 for s in summary.values())
    assert snapshot(data) == before


def test_a_truncated_png_of_ours_is_rerendered(tiny, tmp_path, capsys):
    data = tmp_path / "data"
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    layout = ball_dataset.dataset_layout(data)
    before = snapshot(data)
    broken = [layout["train"][0][2], layout["D"][0][5]]
    for path in broken:
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    capsys.readouterr()
    summary = ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert summary["train"]["broken"] == 1 and summary["D"]["broken"] == 1
    assert summary["train"]["rendered"] == 1 and summary["test"]["rendered"] == 0
    assert "re-rendering" in capsys.readouterr().out
    after = snapshot(data)
    for key, (content, mtime) in before.items():
        assert after[key][0] == content  # the broken ones are back, byte for byte
        if not key.endswith(tuple(p.name for p in broken)) and ".cache" not in key:
            assert after[key][1] == mtime  # nothing else was rewritten
    for paths, _, cache in ball_dataset.dataset_layout(data).values():  # and each cache is current
        expected = np.stack([br.downsample(ball_dataset.read_png(p)) for p in paths])
        assert np.array_equal(ball_dataset.valid_cache(paths, cache), expected)


def test_missing_images_of_ours_are_rendered_alone(tiny, tmp_path):
    data = tmp_path / "data"
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    paths = ball_dataset.dataset_layout(data)["B"][0]
    content = paths[4].read_bytes()
    paths[4].unlink()
    summary = ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert summary["B"] == {"rendered": 1, "broken": 0, "kept": 11}
    assert paths[4].read_bytes() == content


def test_the_bytes_do_not_depend_on_the_number_of_workers(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(ball_pool, "POOL_MIN_JOBS", 1)
    ball_dataset.generate_datasets(data_dir=tmp_path / "one" / "data", workers=1)
    ball_dataset.generate_datasets(data_dir=tmp_path / "two" / "data", workers=2)
    one, two = snapshot(tmp_path / "one"), snapshot(tmp_path / "two")
    assert one.keys() == two.keys()
    assert all(one[k][0] == two[k][0] for k in one)


# ----------------------------------------------------------------------------- old layout


def to_old_layout(data: Path) -> None:
    """Rewrite a fresh data folder the way the old version left it."""
    old = ball_dataset.old_layout(data)
    for name, path in old["positions"].items():
        os.replace(ball_dataset.dataset_layout(data)[name][1], path)
    for name, path in old["caches"].items():
        os.replace(ball_dataset.cache_path(path.parent, name), path)
    np.save(old["blank"], br.planned_blank_frames(12))


def test_the_old_layout_is_read_and_then_migrated_without_rendering(tiny, tmp_path, monkeypatch):
    data = tmp_path / "data"
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    images = {k: v for k, v in snapshot(data).items() if k.endswith(".png")}
    expected = ball_dataset.expected_positions()
    to_old_layout(data)
    # Reading the old layout still works.
    layout = ball_dataset.dataset_layout(data)
    assert layout["train"][1] == data / "Q4A_data" / "Q4A_positions_train.npy"
    assert np.array_equal(np.load(layout["test"][1]), expected["test"])
    assert np.array_equal(ball_dataset.blank_frames(data), br.planned_blank_frames(12))
    # pset4 data migrates it and renders nothing.
    no_rendering(monkeypatch)
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    layout = ball_dataset.dataset_layout(data)
    assert layout["train"][1] == data / "Q4A_data" / "training_set" / "Q4A_positions_train.npy"
    for name in ("train", "test"):
        assert np.array_equal(np.load(layout[name][1]), expected[name])
        assert not ball_dataset.old_layout(data)["positions"][name].exists()
    assert not any(p.exists() for p in ball_dataset.old_layout(data)["caches"].values())
    assert not ball_dataset.blank_mask_path(data).exists()
    assert all(layout[name][2].parent == data / ".cache" for name in layout)
    after = snapshot(data)
    assert all(after[k] == v for k, v in images.items())


def test_an_old_layout_of_an_older_renderer_is_moved_and_kept(tiny, tmp_path, monkeypatch):
    """Old data with other positions (an older renderer) is not ours to re-render: moved, kept."""
    data = tmp_path / "data"
    make_course_data(data)
    for name, path in ball_dataset.old_layout(data)["positions"].items():
        os.replace(ball_dataset.dataset_layout(data)[name][1], path)
    np.save(ball_dataset.blank_mask_path(data), np.zeros(12, dtype=bool))
    images = {k: v for k, v in snapshot(data).items() if k.endswith(".png")}
    no_rendering(monkeypatch)
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert all(ball_dataset.dataset_layout(data)[name][1].parent.name.endswith("_set")
               for name in ("train", "test"))
    after = snapshot(data)
    assert all(after[k] == v for k, v in images.items())


# ----------------------------------------------------------------------------- course's data


def test_course_format_data_is_used_unchanged(tiny, tmp_path, monkeypatch):
    data = tmp_path / "data"
    truth = make_course_data(data)
    before = snapshot(data)
    no_rendering(monkeypatch)
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    after = snapshot(data)
    assert all(after[k] == v for k, v in before.items())  # not one byte, not one mtime
    assert {k for k in after if k not in before} == {
        f".cache/{f}_{n}_160x120.npz" for f, n in [("Q4A_data", "train"), ("Q4A_data", "test"),
                                                   ("Q4B_data", "B"), ("Q4D_data", "D")]}
    assert np.array_equal(ball_dataset.blank_frames(data), truth["D"])
    # Without any cache too: every PNG is read.
    for path in (data / ".cache").iterdir():
        path.unlink()
    assert np.array_equal(ball_dataset.blank_frames(data), truth["D"])


def test_blank_frames_confirms_the_cache_on_the_png(tiny, tmp_path):
    """A frame whose downsampled copy rounds to white but whose PNG is not is not blank."""
    data = tmp_path / "data"
    make_course_data(data)
    path = ball_dataset.dataset_layout(data)["D"][0][3]
    image = br.blank_image()
    image[10, 10] = 250  # a 4 x 4 block mean of 254.7 rounds to 255
    path.write_bytes(course_png(image))
    ball_dataset.generate_datasets(data_dir=data, workers=1)
    small = np.load(ball_dataset.dataset_layout(data)["D"][2])["images"]
    assert br.is_blank(small[3]) and not ball_dataset.blank_frames(data)[3]


@pytest.mark.parametrize("fault", ["missing", "truncated"])
def test_a_broken_course_image_is_refused_not_rerendered(tiny, tmp_path, monkeypatch, fault):
    data = tmp_path / "data"
    make_course_data(data)
    path = ball_dataset.dataset_layout(data)["B"][0][6]
    if fault == "missing":
        path.unlink()
    else:
        path.write_bytes(path.read_bytes()[:100])
    before = snapshot(data)
    no_rendering(monkeypatch)
    error = MissingInputError if fault == "missing" else BadInputError
    with pytest.raises(error, match="not made by this version") as caught:
        ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert caught.value.path == path and "--force" in str(caught.value)
    after = snapshot(data)
    assert all(after[k] == v for k, v in before.items())
    if fault == "missing":
        with pytest.raises(MissingInputError, match="missing"):
            ball_dataset.blank_frames(data.parent / "nowhere")


def test_images_without_their_positions_file_are_not_given_ours(tiny, tmp_path, monkeypatch):
    data = tmp_path / "data"
    make_course_data(data)
    positions_path = ball_dataset.dataset_layout(data)["test"][1]
    positions_path.unlink()
    no_rendering(monkeypatch)
    with pytest.raises(MissingInputError, match="positions file is missing"):
        ball_dataset.generate_datasets(data_dir=data, workers=1)
    assert not positions_path.exists()


def test_force_rerenders_someone_elses_data(tiny, tmp_path):
    data = tmp_path / "data"
    make_course_data(data)
    ball_dataset.generate_datasets(force=True, data_dir=data, workers=1)
    fresh = tmp_path / "fresh" / "data"
    ball_dataset.generate_datasets(data_dir=fresh, workers=1)
    mine, theirs = snapshot(fresh), snapshot(data)
    assert all(theirs[k][0] == mine[k][0] for k in mine if ".cache" not in k)


# ----------------------------------------------------------------------------- kill -9


KILL_SCRIPT = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np
    from ball import dataset as ball_dataset
    from ball import pool as ball_pool
    out, mode = Path(sys.argv[1]), sys.argv[2]
    if mode == "fallback":  # as where prctl does not exist: the getppid watcher alone
        import types
        ball_pool.sys = types.SimpleNamespace(platform="other")
    elif mode == "no-fix":  # the control: workers without the parent-death setup survive
        ball_pool.exit_with_parent = lambda parent_pid: None
    jobs = [(str(out / f"img_{i:04d}.png"), np.array([0.0, 0.0, 4.0 + i % 5]), False, None)
            for i in range(4000)]
    ball_pool.run_jobs(ball_dataset.render_job, jobs, "kill test", workers=2)
""")


def children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (a /proc scan, Linux)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                status = (entry / "status").read_text()
            except OSError:
                continue
            if f"\nPPid:\t{pid}\n" in status:
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (ProcessLookupError, FileNotFoundError):
        return False
    return state not in ("Z", "X")


def kill_while_rendering(out: Path, mode: str) -> list[int]:
    """Start the rendering script, kill -9 it once it writes images; its workers' pids.

    ``mode``: "prctl" (as shipped), "fallback" (the getppid watcher only) or "no-fix" (no
    initializer: run by hand, 2 of 2 workers stay hung on the pipe).
    """
    root = Path(__file__).resolve().parents[1]
    process = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(out), mode], cwd=root,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(out.glob("img_*.png")):
            assert process.poll() is None, "the rendering script ended early"
            time.sleep(0.05)
        workers = children(process.pid)
        assert len(workers) >= 2, f"expected the pool's workers, found {workers}"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    return workers


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a /proc scan (Linux)")
@pytest.mark.parametrize("mode", ["prctl", "fallback"])
def test_workers_exit_when_the_renderer_is_killed(tmp_path, mode):
    workers = kill_while_rendering(tmp_path, mode)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(pid) for pid in workers):
        time.sleep(0.05)
    survivors = [pid for pid in workers if alive(pid)]
    for pid in survivors:  # do not leave them behind even when the test fails
        os.kill(pid, signal.SIGKILL)
    assert not survivors, f"workers {survivors} outlived their parent"


def test_migration_keeps_an_unreadable_old_positions_file(tmp_path):
    """A truncated old-layout positions file beside a good new one: no traceback, both kept."""
    from ball.dataset import migrate_old_layout

    good = np.zeros((100, 3))
    new = tmp_path / "Q4A_data" / "testing_set" / "Q4A_positions_test.npy"
    new.parent.mkdir(parents=True)
    np.save(new, good)
    old = tmp_path / "Q4A_data" / "Q4A_positions_test.npy"
    np.save(old, good)
    old.write_bytes(old.read_bytes()[:60])  # truncated: np.load raises
    migrate_old_layout(tmp_path)
    assert old.exists() and np.array_equal(np.load(new), good)


def test_train_checks_every_positions_file_before_writing(tmp_path, monkeypatch):
    """A truncated Q4D positions file stops `pset4 train` before it trains or writes."""
    from ball.dataset import dataset_layout
    from pset4 import paths
    from pset4.errors import BadInputError

    monkeypatch.setattr(paths, "DATA_DIR", tmp_path)
    for images, positions, _ in dataset_layout(tmp_path).values():
        positions.parent.mkdir(parents=True, exist_ok=True)
        np.save(positions, np.tile([0.0, 0.0, 6.0], (len(images), 1)))  # in front of it
    broken = dataset_layout(tmp_path)["D"][1]
    broken.write_bytes(broken.read_bytes()[:60])
    with pytest.raises(BadInputError, match="Q4D_positions_gt.npy"):
        p4_stage.validate_training_inputs(fast=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Q4A_data", "Q4B_data", "Q4D_data"]
