"""Problem 4's data sets on disk: the PNGs, the course's layout, the downsampled caches, and
``generate_datasets``, which renders what is missing (``ball.render``) with a pool of
worker processes (``ball.pool``).

The layout is the course's (``dataset_layout``): data/Q4A_data/training_set and
testing_set (img_NNN_train.png, img_NNN_test.png, with Q4A_positions_train.npy and
Q4A_positions_test.npy inside), data/Q4B_data and data/Q4D_data (img_NNN.png with
Q4B_positions_gt.npy, Q4D_positions_gt.npy). Every PNG is 8-bit RGB 640 x 480; any other
is refused by its header, never converted (``image_format_problem``).

A complete data set is kept, whoever made it (the course's own files are used unchanged);
the PNGs are verified first and a broken one is re-rendered only when the set is ours (its
positions file is ``expected_positions``). The downsampled copies live in data/.cache, out
of the image folders, keyed on the sha256 of every source PNG (``source_key``). An
old-layout folder (positions above the image folders, Q4D_blank.npy) is migrated without
rendering. The folder defaults to the data folder, read at call time.
"""

from __future__ import annotations

import hashlib
import os
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from ball import render
from ball.pool import run_jobs
from common.camera import HEIGHT, WIDTH
from common.checks import check_shape
from pset4 import paths as work_paths
from pset4.atomic import atomic_path, save_npy
from pset4.device import free_cpu_threads
from pset4.errors import BadInputError, MissingInputError, UserError, raise_all
from pset4.reads import PNG_SIGNATURE, load_array

#: zlib level of the PNGs (clean images: runs of white compress to a few kB).
PNG_COMPRESS_LEVEL = 6


#: Where the downsampled copies live, under the data folder (out of the image folders).
CACHE_FOLDER = ".cache"


def encode_png(image: np.ndarray, level: int = PNG_COMPRESS_LEVEL) -> bytes:
    """PNG bytes of a uint8 RGB image (H, W, 3): filter type None, zlib at ``level``.

    A minimal encoder (IHDR, one IDAT, IEND; PNG spec, ISO/IEC 15948): its bytes depend
    only on the pixels and zlib, not on PIL's version. On the clean white background the
    rows compress to a few kB.
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width = image.shape[:2]
    check_shape("image", image, (height, width, 3))
    raw = np.zeros((height, 1 + 3 * width), dtype=np.uint8)  # leading 0: filter None
    raw[:, 1:] = image.reshape(height, -1)
    data = zlib.compress(raw.tobytes(), level)

    def chunk(tag: bytes, payload: bytes) -> bytes:
        crc = zlib.crc32(tag + payload) & 0xFFFFFFFF
        return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    return (PNG_SIGNATURE + chunk(b"IHDR", header) + chunk(b"IDAT", data)
            + chunk(b"IEND", b""))


def write_png(path: Path, image: np.ndarray, force: bool = False) -> None:
    """Write a uint8 RGB image (H, W, 3) as PNG (``encode_png``) atomically."""
    with atomic_path(path, force) as tmp:
        Path(tmp).write_bytes(encode_png(image))


#: The command that re-renders every problem-4 data set, replacing what is there.
RERENDER = "pset4 data --force --only p4"


#: PNG colour types (IHDR byte 25, ISO/IEC 15948) by name; problem 4's images are 2 (RGB).
PNG_COLOUR_TYPES = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale+alpha", 6: "RGBA"}


#: What every problem-4 image must be, as the errors say it.
IMAGE_FORMAT = f"an 8-bit RGB PNG of {WIDTH} x {HEIGHT}"


def image_format_problem(path: Path) -> str | None:
    """None when the header of ``path`` says 8-bit RGB PNG of 640 x 480, else what it is.

    Reads the first 33 bytes only (signature and IHDR: width, height, bit depth, colour
    type), so it is cheap enough for every image before a command writes anything. Says
    e.g. "a 16-bit greyscale PNG of 640 x 480", "a JPEG image, not a PNG", "an empty
    file"; a missing file is "missing". PIL would convert any of them to RGB silently
    (and read a 16-bit RGB PNG as 8-bit RGB).
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(33)
    except FileNotFoundError:
        return "missing"
    except OSError as error:
        return f"unreadable ({error.strerror or error})"
    if head[:8] == PNG_SIGNATURE and head[12:16] == b"IHDR" and len(head) == 33:
        width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
        if (width, height, depth, colour) == (WIDTH, HEIGHT, 8, 2):
            return None
        kind = PNG_COLOUR_TYPES.get(colour, f"colour type {colour}")
        article = "an" if depth == 8 else "a"  # PNG bit depths: 1, 2, 4, 8, 16
        return f"{article} {depth}-bit {kind} PNG of {width} x {height}"
    if not head:
        return "an empty file"
    try:
        with Image.open(path) as img:
            return f"a {img.format} image ({img.mode}, {img.size[0]} x {img.size[1]}), not a PNG"
    except Exception:  # PIL raises many kinds (UnidentifiedImageError, OSError, ...)
        return "not an image (no PNG signature)"


def format_error(path: Path, problem: str, also: str = "") -> BadInputError:
    """The one-line refusal of an image of another format (``image_format_problem``)."""
    return BadInputError(f"is {problem}; expected {IMAGE_FORMAT}{also}: replace it, or "
                         "re-render every data set, replacing these files", path=path,
                         command=RERENDER)


def check_image_formats(paths, what: str) -> None:
    """``BadInputError`` for the first existing image of ``paths`` that is not 8-bit RGB
    640 x 480 PNG (``image_format_problem``; missing ones are left to the caller), with
    how many of the ``what`` images are not."""
    problems = [(p, problem) for p in paths
                if (problem := image_format_problem(p)) not in (None, "missing")]
    if problems:
        path, problem = problems[0]
        raise format_error(path, problem, f" ({len(problems)} of the {len(paths)} {what} "
                                          "images are not)")


def read_png(path: Path) -> np.ndarray:
    """Read a problem-4 image, an 8-bit RGB PNG of 640 x 480, as uint8 (480, 640, 3).

    Anything else (another size, bit depth or colour type, or not a PNG) is a
    ``BadInputError`` naming the file, what it is and what is expected: never converted.
    A missing file is ``FileNotFoundError``; a corrupt one PIL's own error.
    """
    problem = image_format_problem(path)
    if problem == "missing":
        raise FileNotFoundError(f"{path}: no such image")
    if problem is not None:
        raise format_error(path, problem)
    with Image.open(path) as img:
        image = np.asarray(img)
    if image.shape != (HEIGHT, WIDTH, 3) or image.dtype != np.uint8:  # the header lied
        raise format_error(path, f"decoded as {image.dtype} {image.shape}")
    return image


def png_is_sound(path: Path) -> bool:
    """Whether ``path`` is a complete, uncorrupted 8-bit RGB PNG of 640 x 480 (its header,
    then PIL ``verify``: every chunk's CRC through IEND, without decoding the pixels; a
    truncated file fails)."""
    if image_format_problem(path) is not None:
        return False
    try:
        with Image.open(path) as img:
            img.verify()
        return True
    except Exception:  # PIL raises many kinds (SyntaxError, OSError, struct.error, ...)
        return False


def data_folder(data_dir=None) -> Path:
    """``data_dir`` as a Path; None: the data folder (``pset4.paths.data_dir``, now)."""
    return work_paths.data_dir() if data_dir is None else Path(data_dir)


def cache_path(folder: Path, name: str, size: tuple[int, int] = render.DETECTOR_SIZE) -> Path:
    """Path of the downsampled uint8 copy (N, h, w, 3) of data set ``name``.

    ``folder`` is the data set's folder under the data folder (data/Q4A_data,
    data/Q4B_data, data/Q4D_data); the copy lives beside those folders, in
    data/.cache/<folder>_<name>_<w>x<h>.npz, never inside an image folder. The .npz holds
    the images and the key of the PNGs they were made from (``source_key``).
    """
    folder = Path(folder)
    return folder.parent / CACHE_FOLDER / f"{folder.name}_{name}_{size[0]}x{size[1]}.npz"


def _folders(data_dir: Path) -> dict:
    """name -> (data-set folder, image folder, image name pattern, count)."""
    a, b, d = data_dir / "Q4A_data", data_dir / "Q4B_data", data_dir / "Q4D_data"
    return {"train": (a, a / "training_set", "img_{:03d}_train.png", render.TRAIN_SIZE),
            "test": (a, a / "testing_set", "img_{:03d}_test.png", render.TEST_SIZE),
            "B": (b, b, "img_{:03d}.png", render.TRAJECTORY_LENGTH),
            "D": (d, d, "img_{:03d}.png", render.TRAJECTORY_LENGTH)}


#: The positions file of each data set, inside its image folder (the course's layout).
POSITIONS_NAMES = {"train": "Q4A_positions_train.npy", "test": "Q4A_positions_test.npy",
                   "B": "Q4B_positions_gt.npy", "D": "Q4D_positions_gt.npy"}


def old_layout(data_dir: Path | None = None) -> dict:
    """Files of the project's OLD layout: {"positions": {name: path}, "caches": {name: path},
    "blank": path}. Q4A's positions were one level above the image folders, every cache
    sat in the data-set folder and Q4D_data held Q4D_blank.npy (the blank mask)."""
    data_dir = data_folder(data_dir)
    folders = _folders(data_dir)
    positions = {name: folders[name][0] / POSITIONS_NAMES[name] for name in ("train", "test")}
    caches = {name: folder / f"cache_{name}_{render.DETECTOR_SIZE[0]}x{render.DETECTOR_SIZE[1]}.npy"
              for name, (folder, *_) in folders.items()}
    return {"positions": positions, "caches": caches, "blank": blank_mask_path(data_dir)}


def dataset_layout(data_dir: Path | None = None) -> dict:
    """The files of problem 4, in the course's layout: name -> (image paths, positions path,
    cache).

    Names: "train", "test" (Q4A_data/training_set, testing_set), "B" (Q4B_data), "D"
    (Q4D_data). Positions files are inside the image folders, as in the course
    (Q4A_data/training_set/Q4A_positions_train.npy, ...); positions are in the LABEL frame
    (u = 320 + 500 x / z, v = 240 - 500 y / z). The old layout is still read: where only
    its positions file or cache exists (``old_layout``), that path is returned instead;
    ``pset4 data`` moves them (``migrate_old_layout``).
    """
    data_dir = data_folder(data_dir)
    old = old_layout(data_dir)
    layout = {}
    for name, (folder, images, pattern, count) in _folders(data_dir).items():
        positions = images / POSITIONS_NAMES[name]
        if not positions.exists() and name in old["positions"] and old["positions"][name].exists():
            positions = old["positions"][name]
        cache = cache_path(folder, name)
        if not cache.exists() and old["caches"][name].exists():
            cache = old["caches"][name]
        layout[name] = ([images / pattern.format(i) for i in range(count)], positions, cache)
    return layout


def blank_mask_path(data_dir: Path | None = None) -> Path:
    """Where the OLD layout kept its blank-frame mask (no longer written: ``blank_frames``)."""
    return data_folder(data_dir) / "Q4D_data" / "Q4D_blank.npy"


def _same_array(first: Path, second: Path) -> bool:
    """Whether two .npy files hold equal arrays (False when either cannot be read)."""
    try:
        return bool(np.array_equal(np.load(first, allow_pickle=False),
                                   np.load(second, allow_pickle=False)))
    except (OSError, ValueError, EOFError):
        return False


def migrate_old_layout(data_dir: Path | None = None) -> list[str]:
    """Move an old-layout data folder to the course's layout, without re-rendering.

    Q4A's positions files move into their image folders (when the course's path is
    free; an identical duplicate of the old one is removed, a differing one left alone),
    old caches move to data/.cache (or are removed when a new one exists), and the old
    blank mask Q4D_blank.npy is removed (our own file; blank frames are read from the
    images). Returns one line per change. Nothing of the course's layout is overwritten.
    """
    data_dir = data_folder(data_dir)
    old = old_layout(data_dir)
    done = []
    for name, source in old["positions"].items():
        target = _folders(data_dir)[name][1] / POSITIONS_NAMES[name]
        if not source.exists():
            continue
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
            done.append(f"moved {source} -> {target} (the course's layout)")
        elif _same_array(source, target):
            source.unlink()
            done.append(f"removed {source} (a copy of {target})")
        else:  # different, or one of them unreadable: keep both, the user decides
            done.append(f"left {source}: it differs from {target}, which is used")
    for name, source in old["caches"].items():
        if not source.exists():
            continue
        target = cache_path(_folders(data_dir)[name][0], name)
        if target.exists():
            source.unlink()
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
        done.append(f"moved the cache {source.name} out of the image folders ({target.parent})")
    if old["blank"].exists():
        old["blank"].unlink()
        done.append(f"removed {old['blank']}: blank frames are read from the images now")
    return done


def source_key(paths) -> dict:
    """What a downsampled cache is keyed on: each source file's name and the sha256 of its
    bytes, as arrays (N,) "names" and "sha256" (hex).

    The content itself, compared for equality: images replaced by copies that keep older
    times (unzip, ``cp -p``, ``rsync -t``) change the key, and the cache's own bytes do
    not depend on when the PNGs were written (reruns stay byte-identical). About 0.1 s
    per 1000 of our PNGs (5 kB each). ``OSError`` for a file that cannot be read.
    """
    return {"names": np.array([Path(p).name for p in paths], dtype=str),
            "sha256": np.array([hashlib.sha256(Path(p).read_bytes()).hexdigest()
                                for p in paths], dtype=str)}


def save_cache(cache: Path, images: np.ndarray, key: dict) -> Path:
    """Write the downsampled ``images`` (N, h, w, 3) uint8 and their ``source_key`` to the
    .npz ``cache`` atomically (one file: the copy and its key cannot part). ``key`` must
    be taken before the images were read, so that a PNG changed meanwhile mismatches."""
    with atomic_path(Path(cache), force=True) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, images=np.asarray(images, dtype=np.uint8), **key)
    return Path(cache)


def valid_cache(paths, cache: Path, size=render.DETECTOR_SIZE) -> np.ndarray | None:
    """The cache's images (N, h, w, 3) uint8 when it was made from exactly the PNGs
    ``paths`` as they are now (its ``source_key`` equals theirs: names and the sha256 of
    the bytes) at ``size``; else None (absent, unreadable, of the old key-less format,
    or stale)."""
    try:
        key = source_key(paths)
        archive = np.load(Path(cache), mmap_mode="r", allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            return None  # a key-less .npy of an earlier version (memory-mapped, not read)
        with archive:
            if set(archive.files) != {"images", *key}:
                return None
            if not all(np.array_equal(archive[name], value) for name, value in key.items()):
                return None
            small = archive["images"]
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    if small.dtype != np.uint8 or small.shape != (len(paths), size[1], size[0], 3):
        return None
    return small


def read_checked(path: Path) -> np.ndarray:
    """``read_png`` with user errors: a missing file is a ``MissingInputError`` naming
    ``pset4 data``, one of another format (``image_format_problem``) or a corrupt one a
    ``BadInputError`` naming ``pset4 data --force --only p4``."""
    if not Path(path).exists():
        raise MissingInputError("image is missing", path=path, command="pset4 data")
    try:
        return read_png(path)
    except BadInputError:
        raise
    except Exception as error:  # PIL: OSError, SyntaxError, ValueError, ...
        raise BadInputError(f"not a readable PNG ({error})", path=path,
                            command=RERENDER) from None


def blank_frames(data_dir: Path | None = None) -> np.ndarray:
    """Which frames (1000,) bool of Q4D_data are pure white, read from the images.

    A frame is blank when its PNG is all 255 (``render.is_blank``). With a valid downsampled
    cache (``dataset_layout``; made from these very PNGs: ``valid_cache``) only frames
    whose copy is all 255 are decoded to confirm it; otherwise every PNG is read. Works
    on any course-format Q4D_data. Raises ``MissingInputError`` / ``BadInputError`` for
    a missing, unreadable or other-format image (``read_checked``).
    """
    data_dir = data_folder(data_dir)
    paths, _, cache = dataset_layout(data_dir)["D"]
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise MissingInputError(f"{len(missing)} of the {len(paths)} Q4D images are missing",
                                path=missing[0], command="pset4 data")
    small = valid_cache(paths, cache)
    candidates = (range(len(paths)) if small is None
                  else np.flatnonzero((np.asarray(small) == 255).all(axis=(1, 2, 3))))
    blank = np.zeros(len(paths), dtype=bool)
    for i in candidates:
        blank[i] = render.is_blank(read_checked(paths[i]))
    return blank


def expected_positions() -> dict:
    """The label-frame positions (N, 3) float64 this version renders: name -> array.

    "train", "test": ``render.sample_positions`` from the seeds (SEED, SET_TRAIN) and
    (SEED, SET_TEST); "B" and "D": the positions of ``render.sample_trajectory()`` (the
    same array).
    """
    def sample(set_number: int, count: int) -> np.ndarray:
        return render.sample_positions(np.random.default_rng([render.SEED, set_number]), count)

    trajectory = render.sample_trajectory(render.TRAJECTORY_LENGTH)[0][:, :3]
    return {"train": sample(render.SET_TRAIN, render.TRAIN_SIZE),
            "test": sample(render.SET_TEST, render.TEST_SIZE),
            "B": trajectory, "D": trajectory.copy()}


def render_job(job):
    """Worker: render (or blank, or copy) one frame, write it, return its downsampled copy.

    ``job`` = (path, camera-frame position (3,) m, blank, source PNG to copy or None).
    Jobs exist only for missing or broken images or under --force: replacing is intended.
    """
    path, position, blank, source = job
    if source is not None and not blank:
        data = Path(source).read_bytes()
        with atomic_path(Path(path), force=True) as tmp:
            Path(tmp).write_bytes(data)
        return render.downsample(read_png(Path(path)))
    image = render.blank_image() if blank else render.render_ball(position)
    write_png(Path(path), image, force=True)
    return render.downsample(image)


def _not_ours(name: str, folder: Path, what: str, path: Path, count: int, missing: bool):
    error = MissingInputError if missing else BadInputError
    return error(f"{count} {what} image(s) of {name} ({folder}); this data set was not made by "
                 "this version of `pset4 data` (its positions differ), so they are not "
                 "re-rendered alone: restore them, or re-render every data set, replacing "
                 "these files", path=path, command=RERENDER)


def _images_are_ours(paths, positions, blank) -> bool:
    """Whether the first existing image of ``paths`` is what this version renders there
    (label-frame ``positions`` (N, 3), ``blank`` (N,) bool); True when none exists."""
    for path, position, white in zip(paths, positions, blank):
        if Path(path).exists():
            try:
                image = read_png(path)
            except Exception:
                return False
            return np.array_equal(image, render.blank_image() if white
                                  else render.render_ball(render.label_to_camera(position)))
    return True


def _plan(name: str, paths, positions_path: Path, expected: np.ndarray, blank: np.ndarray,
          force: bool) -> tuple[list[int], list[int], bool]:
    """What ``generate_datasets`` does to one data set, decided before anything is written:
    (indices to render, indices of broken images among them, whether the set is ours).

    Without ``force``: a positions file that cannot be read, an image of another format
    (``image_format_problem``: a user's file, never replaced) and, in a set that is not
    ours, a missing or broken image are each a ``UserError`` naming ``--force``.
    """
    if force:
        return list(range(len(paths))), [], True
    folder = Path(paths[0]).parent
    if positions_path.exists():
        labels = load_array(positions_path, (len(paths), 3), command=RERENDER,
                            what="positions file")
        ours = np.array_equal(labels, expected)
    else:
        ours = _images_are_ours(paths, expected, blank)
        if not ours:
            raise MissingInputError(
                f"positions file is missing beside images of {name} that this version of "
                "`pset4 data` did not make, so it cannot write it: restore it, or "
                "re-render every data set, replacing these files", path=positions_path,
                command=RERENDER)
    missing = [i for i, p in enumerate(paths) if not Path(p).exists()]
    check_image_formats([p for p in paths if Path(p).exists()], f"existing {name}")
    broken = [i for i, p in enumerate(paths) if Path(p).exists() and not png_is_sound(p)]
    if not ours and missing:
        raise _not_ours(name, folder, "missing", paths[missing[0]], len(missing), True)
    if not ours and broken:
        raise _not_ours(name, folder, "broken", paths[broken[0]], len(broken), False)
    return sorted(missing + broken), broken, ours


def data_command(data_dir: Path | None = None) -> str:
    """The command that makes problem 4's missing data files and works: ``pset4 data``
    when a plain run would complete (every set passes ``_plan`` without ``force``), else
    ``pset4 data --force --only p4`` (which replaces the sets that are not ours). For
    error messages only: it computes ``expected_positions`` (about 2 s)."""
    data_dir = data_folder(data_dir)

    layout = dataset_layout(data_dir)
    expected = expected_positions()
    planned = render.planned_blank_frames(render.TRAJECTORY_LENGTH)
    try:
        for name, (paths, positions_path, _) in layout.items():
            blank = planned if name == "D" else np.zeros(len(paths), dtype=bool)
            _plan(name, paths, positions_path, expected[name], blank, force=False)
    except UserError:
        return RERENDER
    return "pset4 data"


def generate_datasets(force: bool = False, data_dir: Path | None = None,
                      workers: int | None = None) -> dict:
    """Render Q4A_data (train, test), Q4B_data and Q4D_data under ``data_dir``.

    Course layout (``dataset_layout``); an old-layout folder is migrated first without
    re-rendering (``migrate_old_layout``). Every data set is checked before any file is
    written (``_plan``). Without ``force`` a complete data set is kept whoever made it:
    its images are verified (header and ``png_is_sound``, cheap); an image of another
    format than 8-bit RGB 640 x 480 PNG is refused (a user's file); a missing or broken
    image is re-rendered when the set is ours (its positions file equals
    ``expected_positions``: the renders are deterministic) and refused otherwise; a
    positions file is never overwritten. The downsampled copies go to data/.cache
    (``cache_path``), rewritten unless their key matches the PNGs (``valid_cache``).
    ``workers``: rendering processes, by default the free cores (the bytes do not
    depend on it). Returns name -> {"rendered": n, "broken": n, "kept": n}.
    """
    data_dir = data_folder(data_dir)

    data_dir = Path(data_dir)
    for line in migrate_old_layout(data_dir):
        print(f"  {line}", flush=True)
    if workers is None:

        workers = free_cpu_threads()
    layout = dataset_layout(data_dir)
    expected = expected_positions()
    planned_blank = render.planned_blank_frames(render.TRAJECTORY_LENGTH)
    blanks, plans, problems = {}, {}, []
    for name, (paths, positions_path, _) in layout.items():
        blanks[name] = planned_blank if name == "D" else np.zeros(len(paths), dtype=bool)
        try:
            plans[name] = _plan(name, paths, positions_path, expected[name], blanks[name], force)
        except UserError as error:
            problems.append(error)
    raise_all("pset4 data", problems)
    summary = {}
    for name, (paths, positions_path, cache) in layout.items():
        todo, broken, _ = plans[name]
        folder = paths[0].parent
        if broken:
            print(f"  {folder}: {len(broken)} broken image(s) (first {paths[broken[0]].name}, "
                  "PIL verify failed): re-rendering them (the renders are deterministic)",
                  flush=True)
        if todo and len(todo) < len(paths):
            print(f"  {folder} ({name}): keeping {len(paths) - len(todo)} existing images "
                  "(pass --force to re-render them)", flush=True)
        # D's visible frames are B's: copied when B is ours (rendered or verified above).
        copy = name == "D" and plans["B"][2]
        jobs = [(str(paths[i]), render.label_to_camera(expected[name][i]), bool(blanks[name][i]),
                 str(layout["B"][0][i]) if copy else None) for i in todo]
        description = f"rendering {folder.name} ({name})"
        rendered = dict(zip(todo, run_jobs(render_job, jobs, description, workers)
                            if jobs else []))
        _refresh_cache(paths, cache, cache_path(_folders(data_dir)[name][0], name), rendered)
        if force or not positions_path.exists():
            course_positions = _folders(data_dir)[name][1] / POSITIONS_NAMES[name]
            save_npy(course_positions, expected[name].astype(np.float64), force=True)
        summary[name] = {"rendered": len(rendered), "broken": len(broken),
                         "kept": len(paths) - len(rendered)}
    return summary


def _refresh_cache(paths, cache: Path, target: Path, rendered: dict) -> None:
    """Rewrite the downsampled copy at ``target`` unless ``cache`` is valid and nothing was
    ``rendered`` ({index: small copy}); the others are read from their PNGs. A key-less
    .npy of an earlier version at the same place is removed (it is ours, and stale)."""
    if rendered or valid_cache(paths, cache) is None:
        key = source_key(paths)  # before reading: a PNG changed meanwhile will mismatch
        small = np.stack([rendered[i] if i in rendered else render.downsample(read_checked(p))
                          for i, p in enumerate(paths)])
        save_cache(target, small, key)
    target.with_suffix(".npy").unlink(missing_ok=True)
