"""Problem 4's input files: caches keyed on the PNGs' content, one image format, the noise
file checked field by field (also in the autograder's archive), nothing of a user's
overwritten by ``pset4 data``, and every hint naming the command that works.

Tiny data sets (sizes patched, as in test_p4_layout). The references are independent of
the code under test: PIL's own decoding of the PNGs, byte snapshots, hand-written JSON.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from archive_only import ARCHIVE_ONLY
from PIL import Image

import ball.render as br
from ball import dataset as ball_dataset
from ball.detector import load_small_images
from common.noise_file import NoiseFileError
from common.observation_noise import sha256
from pset4 import paths
from pset4.errors import BadInputError, MissingInputError
from stages import p4_ball as p4_stage

SIZES = {"TRAIN_SIZE": 4, "TEST_SIZE": 2, "TRAJECTORY_LENGTH": 12, "BLANK_FRAME_COUNT": 4,
         "BLANK_RUN_COUNT": 2, "BLANK_RUN_LENGTHS": (1, 3)}
FORCE = "pset4 data --force --only p4"


@pytest.fixture
def tiny(monkeypatch, tmp_path):
    """Tiny data sets; p4 reads tmp_path/data, whose trajectories have 12 frames."""
    for name, value in SIZES.items():
        monkeypatch.setattr(br, name, value)
    monkeypatch.setattr(p4_stage, "TRAJECTORY_FRAMES", 12)
    monkeypatch.setattr(paths, "DATA_DIR", tmp_path / "data")
    return tmp_path / "data"


def snapshot(root: Path) -> dict:
    """relative path -> (bytes, mtime_ns) of every file under ``root``."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def pil_small(path: Path) -> np.ndarray:
    """The reference downsampled copy: PIL decodes the PNG and box-averages it 4 x 4."""
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB").reduce(4))


def course_data(data: Path, seed: int = 7) -> None:
    """A course-format data folder made by someone else (other positions, PIL's encoder)."""
    rng = np.random.default_rng(seed)
    for name, (images, positions_path, _) in ball_dataset.dataset_layout(data).items():
        positions = np.stack([rng.uniform(-1, 1, len(images)), rng.uniform(-1, 1, len(images)),
                              rng.uniform(5, 8, len(images))], axis=-1)
        positions_path.parent.mkdir(parents=True, exist_ok=True)
        np.save(positions_path, positions)
        for i, path in enumerate(images):
            white = name == "D" and i in (2, 5)
            image = br.blank_image() if white else br.render_label(positions[i])
            Image.fromarray(image).save(path, format="PNG")


# ----------------------------------------------------------------------------- caches


def replace_with_older_copies(tmp_path: Path, data: Path) -> None:
    """Unpack a course data folder over ``data`` the way unzip / cp -p do: older times."""
    theirs = tmp_path / "theirs"
    course_data(theirs)
    for path in theirs.rglob("*"):
        os.utime(path, ns=(10**18, 10**18))  # 2001: older than anything rendered here
    shutil.copytree(theirs, data, dirs_exist_ok=True)


def test_images_replaced_by_older_copies_are_read_not_the_cache(tiny, tmp_path):
    ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    replace_with_older_copies(tmp_path, tiny)
    for name, (images, _, cache) in ball_dataset.dataset_layout(tiny).items():
        assert cache.exists()
        expected = np.stack([pil_small(p) for p in images])
        assert np.array_equal(load_small_images(images, cache, progress=False), expected), name
    planned = br.planned_blank_frames(12)
    assert planned.sum() == 4
    truth = np.zeros(12, dtype=bool)
    truth[[2, 5]] = True
    assert np.array_equal(ball_dataset.blank_frames(tiny), truth)


def test_pset4_data_refreshes_a_stale_cache(tiny, tmp_path):
    ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    replace_with_older_copies(tmp_path, tiny)
    ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    for images, _, cache in ball_dataset.dataset_layout(tiny).values():
        with np.load(cache) as archive:
            assert np.array_equal(archive["images"], np.stack([pil_small(p) for p in images]))
        assert ball_dataset.valid_cache(images, cache) is not None


def test_a_cache_without_its_key_or_of_other_files_is_not_used(tmp_path):
    image = br.render_label(np.array([0.0, 0.0, 5.0]))
    ball_dataset.write_png(tmp_path / "a.png", image)
    cache = tmp_path / "cache.npy"
    np.save(cache, np.zeros((1, 120, 160, 3), np.uint8))  # newer than the PNG, but no key
    assert np.array_equal(load_small_images([tmp_path / "a.png"], cache, progress=False)[0],
                          pil_small(tmp_path / "a.png"))
    keyed = ball_dataset.save_cache(tmp_path / "c.npz", np.zeros((1, 120, 160, 3), np.uint8),
                          ball_dataset.source_key([tmp_path / "a.png"]))
    assert ball_dataset.valid_cache([tmp_path / "a.png"], keyed) is not None
    ball_dataset.write_png(tmp_path / "a.png", br.blank_image(), force=True)  # same name, new bytes
    assert ball_dataset.valid_cache([tmp_path / "a.png"], keyed) is None


# ----------------------------------------------------------------------------- one format


def png_16bit_rgb(width: int = 640, height: int = 480) -> bytes:
    """A 16-bit RGB PNG (colour type 2, depth 16), all white: PIL reads it as 8-bit RGB."""
    raw = b"".join(b"\x00" + b"\xff" * (6 * width) for _ in range(height))

    def chunk(tag, payload):
        return (struct.pack(">I", len(payload)) + tag + payload
                + struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", width, height, 16, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


def other_format(kind: str) -> bytes:
    """Bytes of a 640 x 480 image of ``kind`` (white with a dark square), not 8-bit RGB PNG."""
    rgb = np.full((480, 640, 3), 255, np.uint8)
    rgb[200:260, 300:360] = (200, 0, 0)
    if kind == "rgb16":
        return png_16bit_rgb()
    image = {"grey16": Image.fromarray((rgb[..., 0].astype(np.uint16) * 257)),
             "grey": Image.fromarray(rgb).convert("L"), "grey+alpha": Image.fromarray(rgb)
             .convert("LA"), "rgba": Image.fromarray(rgb).convert("RGBA"),
             "palette": Image.fromarray(rgb).convert("P"), "jpeg": Image.fromarray(rgb),
             "small": Image.fromarray(rgb[:240, :320])}[kind]
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG" if kind == "jpeg" else "PNG")
    return buffer.getvalue()


KINDS = {"grey16": "16-bit greyscale PNG", "grey": "8-bit greyscale PNG",
         "grey+alpha": "8-bit greyscale+alpha PNG", "rgba": "8-bit RGBA PNG",
         "palette": "8-bit palette PNG", "jpeg": "JPEG image", "rgb16": "16-bit RGB PNG",
         "small": "8-bit RGB PNG of 320 x 240"}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_an_image_of_another_format_is_refused_naming_what_it_is(tmp_path, kind):
    path = tmp_path / "img_000.png"
    path.write_bytes(other_format(kind))
    with Image.open(path) as img:  # PIL alone would convert it without a word
        assert np.asarray(img.convert("RGB")).shape[-1] == 3
    for read in (ball_dataset.read_png, ball_dataset.read_checked,
                 lambda p: load_small_images([p], progress=False)):
        with pytest.raises(BadInputError) as caught:
            read(path)
        text = str(caught.value)
        assert "\n" not in text and str(path) in text and KINDS[kind] in text
        assert "expected an 8-bit RGB PNG of 640 x 480" in text and FORCE in text
    assert not ball_dataset.png_is_sound(path)


def test_train_and_figures_check_every_image_before_writing(tiny):
    course_data(tiny)
    for name in p4_stage.TRAJECTORIES:  # stand-ins for what pset4 train writes
        np.save(p4_stage.prediction_path(name), np.zeros((12, 3), np.float32))
    p4_stage.checkpoint_path(True).write_bytes(b"not read before the images are checked")
    p4_stage.noise_path().write_text(json.dumps({"R_diagonal_m2": [1, 1, 1]}))
    before = snapshot(tiny)
    test_image = ball_dataset.dataset_layout(tiny)["test"][0][1]
    test_image.write_bytes(other_format("small"))
    with pytest.raises(BadInputError, match=r"img_001_test.png: is an 8-bit RGB PNG of 320 x 240"
                       r".* \(1 of the 2 test images are not\)"):
        p4_stage.checked_checkpoint(fast=True)
    train_image = ball_dataset.dataset_layout(tiny)["B"][0][7]
    train_image.write_bytes(other_format("jpeg"))
    test_image.write_bytes(before["Q4A_data/testing_set/img_001_test.png"][0])
    with pytest.raises(BadInputError, match="img_007.png: is a JPEG image"):
        p4_stage.validate_training_inputs(fast=True)
    after = snapshot(tiny)  # nothing was written but the two images changed here
    assert after.keys() == before.keys()
    assert {k for k in after if after[k][0] != before[k][0]} == {"Q4B_data/img_007.png"}


@pytest.mark.parametrize("kind", ["jpeg", "small", "rgba"])
def test_pset4_data_keeps_a_users_image_in_a_set_of_ours(tiny, kind, capsys):
    ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    image = ball_dataset.dataset_layout(tiny)["train"][0][1]
    image.write_bytes(other_format(kind))
    # A missing one of ours is not rendered first.
    ball_dataset.dataset_layout(tiny)["B"][0][3].unlink()
    before = snapshot(tiny)
    with pytest.raises(BadInputError) as caught:
        ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    assert caught.value.path == image and caught.value.command == FORCE
    assert KINDS[kind] in str(caught.value)
    assert snapshot(tiny) == before  # not one byte, not one time stamp
    ball_dataset.generate_datasets(force=True, data_dir=tiny, workers=1)  # the named command works
    assert ball_dataset.png_is_sound(image)
    assert ball_dataset.dataset_layout(tiny)["B"][0][3].exists()


# ----------------------------------------------------------------------------- noise file


SHA = "0" * 64
BAD_FIELDS = [
    ("predictions_sha256", ["x"]), ("predictions_sha256", {"B": "x"}),
    ("predictions_sha256", {"B": 3}), ("R_diagonal_m2", "abc"), ("R_diagonal_m2", [1, 2]),
    ("R_diagonal_m2", [1, True, 1]), ("R_diagonal_m2", {"a": 1}), ("gate", [40.0]),
    ("gate", {"nis": "40"}), ("gate", {"nis": 40.0, "images": "100"}), ("gate", 40.0),
    ("model", 3), ("model", ["a.pt"]), ("note", {"a": 1}), ("baseline_test_mse", "0.1"),
    ("baseline_test_mse", -1.0), ("baseline_test_mse", None), ("something", [1, 2]),
]


@pytest.mark.parametrize("field, value", BAD_FIELDS, ids=[f"{k}={v!r}" for k, v in BAD_FIELDS])
def test_every_field_of_the_noise_file_is_checked(tiny, field, value):
    tiny.mkdir(parents=True)
    np.save(p4_stage.prediction_path("B"), np.zeros((12, 3), np.float32))
    good = {"R_diagonal_m2": [0.01, 0.02, 0.03], "gate": {"nis": 50.0, "images": 87},
            "model": "Q4_detector.pt", "note": "n", "predictions_sha256": {"B": SHA},
            "baseline_test_mse": 0.2}
    p4_stage.noise_path().write_text(json.dumps(good))
    assert p4_stage.foreign_predictions("B")  # the sha256 differs: not ours
    good["predictions_sha256"]["B"] = sha256(p4_stage.prediction_path("B"))
    p4_stage.noise_path().write_text(json.dumps(good))
    assert not p4_stage.foreign_predictions("B")
    assert p4_stage.solution().observation_noise_covariance()[2, 2] == 0.03
    p4_stage.noise_path().write_text(json.dumps({**good, field: value}))
    tracker = p4_stage.solution()
    for read in (lambda: p4_stage.foreign_predictions("B"), tracker.observation_noise_covariance,
                 tracker.outlier_gate):
        with pytest.raises((BadInputError, NoiseFileError)) as caught:
            read()
        text = str(caught.value)
        assert "\n" not in text and caught.value.path == p4_stage.noise_path()
        assert text.startswith(f"{p4_stage.noise_path()}: {field}")
        assert "pset4 train --force" in text


def test_noise_file_is_parsed_once_per_content(tmp_path, monkeypatch):
    from ball.noise import read_noise_file, save_noise
    from common import noise_file

    path = tmp_path / "noise.json"
    save_noise(np.diag([1.0, 2.0, 3.0]), path, model="a.pt", gate={"nis": 50.0})
    calls = []
    parse = noise_file.parse_noise
    monkeypatch.setattr(noise_file, "parse_noise", lambda *a: calls.append(a) or parse(*a))
    for _ in range(5):
        read_noise_file(path)["R"][0, 0] = -1.0  # a caller's change does not reach the cache
    assert len(calls) == 1 and read_noise_file(path)["R"][0, 0] == 1.0
    stat = path.stat()
    path.write_text(path.read_text().replace("a.pt", "b.pt"))  # same size, same time
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert read_noise_file(path)["model"] == "b.pt" and len(calls) == 2
    with pytest.raises(ValueError, match="gate.nis"):
        save_noise(np.eye(3), tmp_path / "x.json", gate={"nis": 0.5})  # never written
    assert not (tmp_path / "x.json").exists()


ARCHIVE_CALLS = """
import importlib.util, json, pathlib, sys, warnings
import numpy as np
root = pathlib.Path(sys.argv[1]).resolve()
sys.path.insert(0, str(root))
""" + ARCHIVE_ONLY + """from p4 import Q4_solution
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    try:
        tracker = Q4_solution()
        R, gate = tracker.observation_noise_covariance(), tracker.outlier_gate()
    except ValueError as error:
        print("error:", error)
        raise SystemExit(0)
print(json.dumps({"R": np.diag(R).tolist(), "gate": gate, "source": tracker.noise().source,
                  "warnings": [str(w.message) for w in caught]}))
"""


def run_archive(tmp_path: Path, noise_text: str | None) -> str:
    from pset4.autograder import build_zip

    unzipped = tmp_path / "unzipped"
    shutil.rmtree(unzipped, ignore_errors=True)
    (tmp_path / "no_data").mkdir(exist_ok=True)
    zipfile.ZipFile(build_zip(tmp_path / "a.zip", data_dir=tmp_path / "no_data")).extractall(
        unzipped)
    assert not (unzipped / "ball").exists() and not (unzipped / "pset4").exists()
    if noise_text is not None:
        (unzipped / "data").mkdir()
        (unzipped / "data" / "Q4_observation_noise.json").write_text(noise_text)
    result = subprocess.run([sys.executable, "-I", "-c", ARCHIVE_CALLS, str(unzipped)],
                            cwd=tmp_path, capture_output=True, text=True,
                            env={"PATH": "", "MPLBACKEND": "Agg"}, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip().splitlines()[-1]


def test_the_archives_q4_reads_its_r_and_gate(tmp_path):
    text = json.dumps({"R_diagonal_m2": [0.011, 0.022, 0.033], "gate": {"nis": 77.5},
                       "model": "Q4_detector.pt"})
    out = json.loads(run_archive(tmp_path, text))
    assert out["R"] == [0.011, 0.022, 0.033] and out["gate"] == 77.5 and not out["warnings"]
    assert "Q4_observation_noise.json (pset4 train" in out["source"]
    absent = json.loads(run_archive(tmp_path, None))
    assert absent["gate"] > 30 and not absent["warnings"]
    assert "default R" in absent["source"] and "pset4 train" in absent["source"]
    corrupt = run_archive(tmp_path, '{"R_diagonal_m2": [0.01, 0.01], "gate": {"nis": 50}}')
    assert corrupt.startswith("error: ") and "Q4_observation_noise.json: R_diagonal_m2" in corrupt
    assert "not found" not in corrupt


# ----------------------------------------------------------------------------- hints


def test_a_transposed_positions_file_names_the_command_that_mends_it(tiny):
    course_data(tiny)
    for name in p4_stage.TRAJECTORIES:
        np.save(p4_stage.prediction_path(name), np.zeros((12, 3), np.float32))
    p4_stage.checkpoint_path(True).write_bytes(b"x")
    p4_stage.noise_path().write_text(json.dumps({"R_diagonal_m2": [1, 1, 1]}))
    positions = ball_dataset.dataset_layout(tiny)["test"][1]
    np.save(positions, np.load(positions).T)
    for check in (p4_stage.checked_checkpoint, p4_stage.validate_training_inputs):
        with pytest.raises(BadInputError) as caught:
            check(fast=True)
        assert caught.value.path == positions and caught.value.command == FORCE
    with pytest.raises(BadInputError):  # the plain command does not mend it ...
        ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    ball_dataset.generate_datasets(force=True, data_dir=tiny, workers=1)  # ... the named one does
    p4_stage.validate_training_inputs(fast=True)


@pytest.mark.parametrize("whose", ["ours", "theirs"])
def test_a_missing_image_names_the_command_that_makes_it(tiny, whose):
    if whose == "ours":
        ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    else:
        course_data(tiny)
    image = ball_dataset.dataset_layout(tiny)["D"][0][4]
    image.unlink()
    expected = "pset4 data" if whose == "ours" else FORCE
    assert (image, expected) in p4_stage.missing_inputs(fast=True)
    with pytest.raises(MissingInputError) as caught:
        p4_stage.validate_training_inputs(fast=True)
    assert caught.value.path == image and caught.value.command == expected
    ball_dataset.generate_datasets(force=expected == FORCE, data_dir=tiny, workers=1)
    assert image.exists()
    p4_stage.validate_training_inputs(fast=True)


def test_bad_detections_name_the_configurations_training(tiny):
    ball_dataset.generate_datasets(data_dir=tiny, workers=1)
    np.save(p4_stage.prediction_path("B"), np.zeros((12, 2)))
    with pytest.raises(BadInputError) as caught:
        p4_stage.load_trajectory_inputs("B", fast=True)
    assert caught.value.command == "pset4 train --fast --force"
    p4_stage.noise_path().write_text("{")
    np.save(p4_stage.prediction_path("B"), np.zeros((12, 3)))
    np.save(p4_stage.prediction_path("D"), np.zeros((12, 3)))
    p4_stage.checkpoint_path(True).write_bytes(b"x")
    with pytest.raises(BadInputError) as caught:
        p4_stage.checked_checkpoint(fast=True)
    assert caught.value.path == p4_stage.noise_path()
    assert caught.value.command == "pset4 train --fast --force"


def test_a_label_behind_the_camera_is_refused_before_training(tiny):
    course_data(tiny)
    positions_path = ball_dataset.dataset_layout(tiny)["train"][1]
    positions = np.load(positions_path)
    positions[2, 2] = -1.0
    np.save(positions_path, positions)
    before = snapshot(tiny)
    with pytest.raises(BadInputError, match=r"z > 0 m\), got z = -1 at row 2"):
        p4_stage.validate_training_inputs(fast=True)
    assert snapshot(tiny) == before


def test_a_truncated_frame_stops_train_before_it_trains(tiny):
    course_data(tiny)
    frame = ball_dataset.dataset_layout(tiny)["B"][0][-1]
    frame.write_bytes(frame.read_bytes()[:-200])  # header intact, image data cut
    before = snapshot(tiny)
    with pytest.raises(BadInputError, match="img_011.png"):
        p4_stage.train(fast=True)
    assert snapshot(tiny) == before  # no checkpoint, no detections
