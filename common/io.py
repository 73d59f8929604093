"""Safe file output: atomic writes that never overwrite a user's file without ``force``."""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from common.errors import BadInputError, MissingInputError
from common.paths import METRICS_PATH


class ExistsError(FileExistsError):
    """Raised when a file exists and ``force`` was not given."""


def refuse_overwrite(path: Path, force: bool) -> None:
    """Raise ``ExistsError`` if ``path`` exists and ``force`` is False."""
    if Path(path).exists() and not force:
        raise ExistsError(f"{path} exists; not overwriting it (pass --force to regenerate)")


@contextmanager
def atomic_path(path: Path, force: bool = False):
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    A crash leaves either the old file or none, never a half-written one.
    """
    path = Path(path)
    refuse_overwrite(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes the file private; use the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_npy(path: Path, array: np.ndarray, force: bool = False) -> Path:
    """Write ``array`` to ``path`` (.npy) atomically; refuse to overwrite unless ``force``."""
    with atomic_path(path, force) as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.asarray(array))
    return Path(path)


def load_metrics(path: Path = METRICS_PATH) -> dict:
    """The metrics written so far (an empty dict when there are none)."""
    path = Path(path)
    return json.loads(path.read_text()) if path.exists() else {}


def update_metrics(section: str, values: dict, path: Path = METRICS_PATH) -> dict:
    """Merge ``values`` into ``metrics[section]`` and rewrite the file atomically."""
    metrics = load_metrics(path)
    metrics.setdefault(section, {}).update(jsonable(values))
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    return metrics


def jsonable(value):
    """``value`` with numpy arrays and scalars (also inside dicts and lists) as Python types."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def keep_existing(path: Path, force: bool) -> bool:
    """True, after saying so, when ``path`` exists and ``force`` is False: the caller keeps it."""
    if Path(path).exists() and not force:
        print(f"  {path} exists; kept (pass --force to regenerate)", flush=True)
        return True
    return False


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
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise BadInputError(f"not a readable .npy file ({error})", path=path,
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


def load_json(path: Path, *, command: str, what: str = "file") -> dict:
    """Read a JSON object from ``path``; ``MissingInputError`` / ``BadInputError`` naming
    ``command`` when it is absent, corrupt or not an object."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{what} is missing", path=path, command=command)
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BadInputError(f"not a readable JSON file ({error})", path=path,
                            command=command) from None
    if not isinstance(value, dict):
        raise BadInputError(f"expected a JSON object, got {type(value).__name__}", path=path,
                            command=command)
    return value
