"""The files of the starter's mains (``python p2.py`` .. ``python p4.py``): the course's
arrays in the data/ folder beside the script, the PNGs into outputs/ beside it.

Only numpy and ``common``, as in the autograder's archive.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.checks import check_shape


def read_main_inputs(script, files: dict, made_by: str = "pset4 data") -> list[np.ndarray]:
    """The arrays of ``files`` ({file name: trailing shape}) in the data/ folder beside
    ``script``, in order; only numpy and ``common``, as in the autograder's archive.

    Raises ``FileNotFoundError`` (a missing file, naming ``made_by``, the command that
    makes it) or ``ValueError`` (an unreadable one, or one of another shape), each with a
    one-line message naming the file.
    """
    folder = Path(script).resolve().parent / "data"
    arrays = []
    for name, shape in files.items():
        path = folder / name
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing: the course's files go in {folder} "
                                    f"(`{made_by}` makes it there, or in $PSET4_ROOT/data "
                                    "when PSET4_ROOT is set: copy it here)")
        try:
            array = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise ValueError(f"{path}: not a readable .npy file ({numpy_reason(error, path)})") \
                from None
        arrays.append(check_shape(str(path), array, shape))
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


def check_rows(name: str, states: np.ndarray, measurements: np.ndarray) -> None:
    """``ValueError`` unless ``states`` has a row for each of the N measurements (t = 1..N)."""
    if len(states) != len(measurements):
        raise ValueError(f"{name}: expected {len(measurements)} rows (one per measurement), "
                         f"got {len(states)}")


def write_main_figures(script, figures: dict) -> list[Path]:
    """Save each figure of ``figures`` ({name: matplotlib Figure}) as outputs/<name>.png
    beside ``script`` (the folder is made when missing); return the paths.

    A name already taken by anything but a regular file (a folder, a link) is refused with
    ``ValueError`` before anything is written.
    """
    folder = Path(script).resolve().parent / "outputs"
    paths = [folder / f"{name}.png" for name in figures]
    for path in paths:
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise ValueError(f"{path}: expected a PNG file or nothing there, got a "
                             f"{'link' if path.is_symlink() else 'folder or device'}")
    folder.mkdir(parents=True, exist_ok=True)
    for path, fig in zip(paths, figures.values()):
        fig.savefig(path, dpi=120)
    return paths
