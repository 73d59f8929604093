"""Validated reads: an input file is checked (shape, dtype, finiteness, completeness) when it
is read, and a bad one is a ``pset4.errors`` kind naming the file, what was expected, what
was found and the command that remakes it. Never a silent conversion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.main_files import numpy_reason
from pset4.errors import BadInputError, MissingInputError


def _shape_text(expected: tuple) -> str:
    names = ", ".join("N" if e is None else str(e) for e in expected)
    return f"({names},)" if len(expected) == 1 else f"({names})"


def load_array(path: Path, expected: tuple, *, command: str, allow_nan_rows: bool = False,
               what: str = "array") -> np.ndarray:
    """Read a real-valued .npy file and check it; return it as float64.

    ``expected`` lists the dimensions: an int is a required size, ``None`` any size.
    ``command`` is what makes (or remakes) the file, named in every error. With
    ``allow_nan_rows`` a row that is entirely NaN is allowed (a missing value); any
    other NaN or inf is refused. Raises ``MissingInputError`` when the file does not
    exist and ``BadInputError`` when it is corrupt, not numeric, of another shape, or
    not finite; never a bare numpy error.
    """
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{what} is missing", path=path, command=command)
    if not path.is_file():  # a pipe would block np.load forever, a folder fail obscurely
        raise BadInputError(f"expected a regular .npy file, got a "
                            f"{'folder' if path.is_dir() else 'pipe, socket or device'}",
                            path=path, command=command)
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise BadInputError(f"not a readable .npy file ({numpy_reason(error, path)})", path=path,
                            command=command) from None
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "fiu":
        kind = type(array).__name__ if not isinstance(array, np.ndarray) else array.dtype
        raise BadInputError(f"expected a real-valued {what}, got {kind}", path=path,
                            command=command)
    shape_ok = array.ndim == len(expected) and all(
        e is None or e == s for e, s in zip(expected, array.shape))
    if not shape_ok:
        raise BadInputError(f"expected shape {_shape_text(expected)}, got {array.shape}",
                            path=path, command=command)
    array = array.astype(np.float64)
    finite = np.isfinite(array)
    if allow_nan_rows and array.ndim >= 2:
        finite |= np.isnan(array).all(axis=-1, keepdims=True)
    if not finite.all():
        first = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise BadInputError(f"expected finite values, got {array[first]} at index {first}",
                            path=path, command=command)
    return array


#: The first bytes of every PNG file, and its last chunk (an empty IEND with its CRC).
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def check_png(path: Path, *, command: str) -> Path:
    """Raise ``MissingInputError`` / ``BadInputError`` (naming ``command``) unless ``path`` is
    a complete PNG: the signature at the start and the IEND chunk at the end, so a file
    truncated by a killed writer is caught without decoding it."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError("figure is missing", path=path, command=command)
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(PNG_SIGNATURE))
            fh.seek(max(0, path.stat().st_size - len(PNG_END)))
            tail = fh.read()
    except OSError as error:
        raise BadInputError(f"cannot be read ({error.strerror or error})", path=path,
                            command=command) from None
    if head != PNG_SIGNATURE or tail != PNG_END:
        raise BadInputError("not a complete PNG file (truncated or corrupt)", path=path,
                            command=command)
    return path
