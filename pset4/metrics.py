"""outputs/metrics.json: every stage's numbers, read checked and merged under a lock.

Each command merges its section into the file (``update_metrics``) under an ``flock`` of a
lock file beside it, so that two commands run at once keep both their numbers; the file
is replaced atomically (``pset4.atomic``). A file that is not a JSON object of objects is
never silently replaced: it holds the numbers of earlier runs.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pset4 import paths
from pset4.atomic import atomic_path, unwritable_error
from pset4.errors import BadInputError


def _metrics_fix(path: Path) -> str:
    return (f"it holds the numbers of earlier runs, so it is not replaced: repair it, or move "
            f"it aside (mv {path} {path}.bad) and rerun the commands that write it "
            "(pset4 figures, pset4 train, pset4 bench)")


def load_metrics(path: Path | None = None) -> dict:
    """The metrics written so far: {section: {name: value}} (an empty dict when there are none).

    ``path`` defaults to ``outputs/metrics.json`` (``pset4.paths.metrics_path``). A file
    that is not a JSON object of objects raises ``BadInputError`` saying how to fix it:
    the user's metrics are never silently dropped.
    """
    path = Path(path) if path is not None else _metrics_path()
    if not path.exists():
        return {}
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BadInputError(f"not valid JSON ({error}); {_metrics_fix(path)}",
                            path=path) from None
    except OSError as error:
        raise BadInputError(f"cannot be read ({error.strerror or error})", path=path) from None
    if not isinstance(metrics, dict):
        raise BadInputError(f"expected a JSON object, got {type(metrics).__name__}; "
                            f"{_metrics_fix(path)}", path=path)
    bad = [key for key, value in metrics.items() if not isinstance(value, dict)]
    if bad:
        raise BadInputError(f"expected an object per section, got "
                            f"{type(metrics[bad[0]]).__name__} for {bad[0]!r}; "
                            f"{_metrics_fix(path)}", path=path)
    return metrics


def _metrics_path() -> Path:
    return paths.metrics_path()


def lock_path(path: Path) -> Path:
    """The lock file beside ``path`` (``.<name>.lock``) that its writers take in turn."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


@contextmanager
def locked(path: Path):
    """Hold an exclusive ``fcntl.flock`` on :func:`lock_path` of ``path`` (made if missing)
    while the block runs: a read-modify-write of ``path`` inside it loses no concurrent
    update. The lock goes with the process, so a killed writer leaves none behind."""

    lock = lock_path(path)
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as error:
        raise unwritable_error(lock, error, "create this lock file") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def update_metrics(section: str, values: dict, path: Path | None = None) -> dict:
    """Merge ``values`` into ``metrics[section]`` and rewrite the file atomically.

    The read, merge and write happen under :func:`locked`, so that concurrent updates (two
    runs in one root) all survive. Raises ``BadInputError`` (and writes nothing) when the
    existing file is corrupt.
    """
    path = Path(path) if path is not None else _metrics_path()
    with locked(path):
        metrics = load_metrics(path)
        metrics.setdefault(section, {}).update(jsonable(values))
        with atomic_path(path, force=True) as tmp:
            # jsonable again: an earlier version's NaN in another section becomes null too
            tmp.write_text(json.dumps(jsonable(metrics), indent=2, sort_keys=True,
                                      allow_nan=False) + "\n", encoding="utf-8")
    return metrics


def jsonable(value):
    """``value`` with numpy arrays and scalars (also inside dicts and lists) as Python types,
    and a NaN or infinite number as None: metrics.json is strict JSON, and null there means
    "no such number" (a filter without finite NIS, say), which the report names."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
