"""The files of the starter's mains (``python p2.py`` .. ``python p4.py``) and of the graded
``Q4_solution``: the course's arrays in data/, the PNGs into outputs/.

One rule, the commands' own: with ``PSET4_ROOT`` set, that folder's data/ and outputs/;
without it, the folders beside the script, as in the starter (:func:`work_root`). Figures
are written atomically and never through a link. Only numpy and ``common``, as in the
autograder's archive.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

from common.checks import check_shape, implausible_measurements


def safe_console() -> None:
    """Let the mains print under an ASCII locale (``LC_ALL=C``): characters the console
    cannot encode (the m² of a message) are written as escapes instead of raising."""
    for stream in (sys.stdout, sys.stderr):
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")


def require_matplotlib(script) -> None:
    """Import matplotlib for ``script``'s main, or stop with one line when it cannot start
    (``MPLBACKEND`` naming no backend raises inside matplotlib's own import)."""
    try:
        import matplotlib  # noqa: F401 (the check is the import)
    except (ValueError, ImportError) as error:
        text = " ".join(str(error).split())[:200]
        print(f"{Path(script).name}: error: matplotlib cannot start ({text}); unset "
              "MPLBACKEND or name one of its backends (Agg writes files)", file=sys.stderr)
        sys.exit(2)


def work_root(script) -> Path:
    """The folder of data/ and outputs/ for ``script``: ``PSET4_ROOT`` (a leading ``~``
    expanded, a relative path made absolute) when set, else the folder of ``script``.

    An empty ``PSET4_ROOT`` raises ``ValueError`` (it would silently mean the current folder).
    """
    value = os.environ.get("PSET4_ROOT")
    if value is None:
        return Path(script).resolve().parent
    if not value.strip():
        raise ValueError("PSET4_ROOT is set but empty: unset it (data/ and outputs/ then lie "
                         "beside the script) or name a folder")
    return Path(os.path.abspath(os.path.expanduser(value.strip())))


def data_folder(script) -> Path:
    """Where ``script``'s main and ``Q4_solution`` read the course's arrays: data/ of
    :func:`work_root`."""
    return work_root(script) / "data"


def output_folder(script) -> Path:
    """Where ``script``'s main writes its PNGs: outputs/ of :func:`work_root`."""
    return work_root(script) / "outputs"


def read_main_inputs(script, files: dict, made_by: str = "pset4 data") -> list[np.ndarray]:
    """The arrays of ``files`` ({file name: trailing shape}) in ``data_folder(script)``, in
    order; only numpy and ``common``, as in the autograder's archive.

    Raises ``FileNotFoundError`` (a missing file, naming ``made_by``, the command that
    makes it) or ``ValueError`` (an unreadable or empty one, one of another shape, or one
    with a non-finite value other than a whole row of NaN), each with a one-line message
    naming the file.
    """
    folder = data_folder(script)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder}: expected the data folder, got a file")
    arrays = []
    for name, shape in files.items():
        path = folder / name
        if not path.exists():
            raise FileNotFoundError(f"{path} is missing: the course's files go in {folder} "
                                    f"(`{made_by}` makes it there)")
        if not path.is_file():
            raise ValueError(f"{path}: expected a regular .npy file, got a folder, pipe or "
                             "device")
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as error:  # EOFError: an empty file
            raise ValueError(f"{path}: not a readable .npy file ({numpy_reason(error, path)})") \
                from None
        array = check_shape(str(path), array, shape)
        bad = ~np.isfinite(array)
        if array.ndim == 2:  # a whole row of NaN is a missing value (measurements)
            bad &= ~np.isnan(array).all(axis=1, keepdims=True)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{path}: expected finite values (or a whole row of NaN: "
                             f"missing), got {np.round(array[row], 4).tolist()} in row {row}")
        arrays.append(array)
    return arrays


def numpy_reason(error: Exception, path) -> str:
    """Why numpy refused the file at ``path``, without its advice to allow pickles (which
    would run code from the file): no .npy header at all, or an array of Python objects."""
    text = " ".join(str(error).split())
    if "allow_pickle" not in text:
        return text
    try:
        with open(path, "rb") as file:
            header = file.read(6)
    except OSError:
        header = b""
    return ("it holds Python objects, not numbers" if header == b"\x93NUMPY"
            else "it has no .npy header: not a file written by numpy.save")


def check_fly_data(script, prefix: str, states: np.ndarray, measurements: np.ndarray) -> None:
    """``ValueError`` naming the file unless ``<prefix>_state.npy``'s states (N, 6) are one
    per measurement and finite (no missing rows: :func:`read_main_inputs` checked the rest),
    and ``<prefix>_measurement.npy``'s measurements (N, m) are such as a camera can make
    (``common.checks.implausible_measurements``)."""
    folder = data_folder(script)
    state_file, measurement_file = (folder / f"{prefix}_{kind}.npy"
                                    for kind in ("state", "measurement"))
    if len(states) != len(measurements):
        raise ValueError(f"{state_file}: expected one state per measurement (rows t = 1..N), "
                         f"got {len(states)} rows here and {len(measurements)} in "
                         f"{measurement_file.name}")
    bad = ~np.isfinite(states).all(axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{state_file}: expected finite values, got "
                         f"{np.round(states[row], 4).tolist()} in row {row}")
    problem = implausible_measurements(measurements)
    if problem is not None:
        raise ValueError(f"{measurement_file}: {problem}")


def write_main_figures(script, figures: dict) -> list[Path]:
    """Save each figure of ``figures`` ({name: matplotlib Figure}) as <name>.png in
    ``output_folder(script)`` (made when missing); return the paths.

    A name already taken by anything but a regular file (a folder, a link) is refused with
    ``ValueError`` before anything is written. Each PNG is written whole to a temporary
    file beside it and then renamed over the old one, so a full disk or a kill leaves the
    earlier PNG as it was, and a link in its place is never followed.
    """
    folder = output_folder(script)
    paths = [folder / f"{name}.png" for name in figures]
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise ValueError(f"{folder}: expected a folder for the PNGs, got a "
                         f"{'link' if folder.is_symlink() else 'file'}")
    for path in paths:
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise ValueError(f"{path}: expected a PNG file or nothing there, got a "
                             f"{'link' if path.is_symlink() else 'folder or device'}")
    folder.mkdir(parents=True, exist_ok=True)
    sweep_stale_temporaries(folder)
    for path, fig in zip(paths, figures.values()):
        save_atomically(path, lambda tmp, fig=fig: fig.savefig(tmp, dpi=120, format="png"))
    return paths


#: A temporary of :func:`save_atomically`: ``.<name>.main-<pid>.<random>.tmp``.
_TEMPORARY = re.compile(r"^\..+\.main-(?P<pid>\d+)\.[^.]+\.tmp$")


def sweep_stale_temporaries(folder: Path) -> list[Path]:
    """Remove the temporaries that killed mains left in ``folder`` (those of a writer that
    is gone; never another's file, nor one of a main still running). Returns them."""
    removed = []
    for path in folder.iterdir():
        match = _TEMPORARY.match(path.name)
        if match is None or not path.is_file() or path.is_symlink():
            continue
        try:
            os.kill(int(match["pid"]), 0)
            continue  # its writer runs
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue
        path.unlink(missing_ok=True)
        removed.append(path)
    return removed


def save_atomically(path: Path, write) -> None:
    """Call ``write(temporary path)`` and rename the file over ``path``; on any failure the
    temporary file is removed and ``path`` is untouched. ``OSError`` names ``path``."""
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.main-{os.getpid()}.", suffix=".tmp",
                                   dir=path.parent)
    os.close(handle)
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as error:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(error.errno, f"{path}: cannot be written ({error.strerror or error})") \
            from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
