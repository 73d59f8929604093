"""Where the project reads and writes: data under ``data/``, results under ``outputs/``.

Three environment variables configure a run, and each is checked here (a bad value is a
:class:`~pset4.errors.BadEnvironmentError`, which the ``pset4`` command prints as one
line): ``PSET4_ROOT`` (the folder holding data/ and outputs/; a leading ``~`` is expanded,
nothing else: a ``$`` is part of the name), ``PSET4_FAST`` (the small configuration) and
``PSET4_THREADS`` (torch's CPU threads, read by :func:`pset4.device.free_cpu_threads`).

Every folder is read at call time through :func:`data_dir`, :func:`output_dir`,
:func:`figure_dir` and :func:`metrics_path`; ``CODE_ROOT`` is where the code is.
"""

from __future__ import annotations

import os
from pathlib import Path

from pset4.errors import BadEnvironmentError

#: The repository: the folder holding p2.py, p1/, common/, ball/, pset4/ and report/.
CODE_ROOT = Path(__file__).resolve().parents[1]

#: Values of ``PSET4_FAST`` (lower case, stripped) that mean on and off; unset is off.
FAST_ON = {"1", "true", "yes", "on"}
FAST_OFF = {"", "0", "false", "no", "off"}


def work_root(value: str | None) -> Path:
    """The folder of data/ and outputs/ named by a ``PSET4_ROOT`` value (None: unset).

    Unset means the repository. A leading ``~`` (or ``~user``) is expanded, as the README
    says, and nothing else (``$HOME`` is a folder named so); a relative path is made
    absolute (against the current folder). Raises ``BadEnvironmentError`` for
    an empty value (it would silently mean the current folder) and for a path that is, or
    lies inside, a file; a folder that does not exist yet is fine (it is created on write).
    """
    if value is None:
        return CODE_ROOT
    text = value.strip()
    if not text:
        raise BadEnvironmentError("PSET4_ROOT is set but empty: unset it (data/ and outputs/ "
                                  "then live in the repository) or name a folder")
    root = Path(os.path.abspath(os.path.expanduser(text)))
    existing = root
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        where = "is" if existing == root else f"is inside {existing}, which is"
        raise BadEnvironmentError(f"PSET4_ROOT={value!r} {where} a file, not a folder: name "
                                  "a folder (it is created if missing)")
    return root


def fast_value(value: str | None) -> bool:
    """``PSET4_FAST`` as a bool: 1/true/yes/on or 0/false/no/off (any case), unset = off.

    Raises ``BadEnvironmentError`` for anything else (``PSET4_FAST=fast`` must not
    silently run the full configuration).
    """
    text = (value or "").strip().lower()
    if text in FAST_ON:
        return True
    if text in FAST_OFF:
        return False
    raise BadEnvironmentError(f"PSET4_FAST={value!r} is neither on (1, true, yes, on) nor off "
                              "(0, false, no, off, or unset)")


def fast_mode() -> bool:
    """True when ``PSET4_FAST`` is on: the small configuration used by CI and the notebooks' tests.

    Raises ``BadEnvironmentError`` for a value that is neither on nor off.
    """
    return fast_value(os.environ.get("PSET4_FAST"))


def check_environment(environ=None) -> None:
    """Check ``PSET4_ROOT``, ``PSET4_FAST`` and ``PSET4_THREADS`` of ``environ`` (default
    ``os.environ``) together; raise one ``UserErrors`` listing every bad value."""
    from pset4.device import threads_value
    from pset4.errors import UserError, raise_all

    environ = os.environ if environ is None else environ
    problems = []
    for check, name in ((work_root, "PSET4_ROOT"), (fast_value, "PSET4_FAST"),
                        (threads_value, "PSET4_THREADS")):
        try:
            check(environ.get(name))
        except UserError as error:
            problems.append(error)
    raise_all("bad environment values", problems)


def _root_at_import() -> Path | None:
    """``PSET4_ROOT``'s folder, or None when its value is bad (using a folder then raises)."""
    try:
        return work_root(os.environ.get("PSET4_ROOT"))
    except BadEnvironmentError:
        return None


#: Where data/ and outputs/ live: the repository, unless ``PSET4_ROOT`` names another folder.
#: Read them through the functions below, at call time (a test or a notebook may point
#: them elsewhere after the import). With a bad ``PSET4_ROOT`` they are None and each
#: function raises the ``BadEnvironmentError`` that says why.
WORK_ROOT = _root_at_import()
DATA_DIR = None if WORK_ROOT is None else WORK_ROOT / "data"
OUTPUT_DIR = None if WORK_ROOT is None else WORK_ROOT / "outputs"
FIGURE_DIR = None if OUTPUT_DIR is None else OUTPUT_DIR / "figures"
METRICS_PATH = None if OUTPUT_DIR is None else OUTPUT_DIR / "metrics.json"


def _folder(value) -> Path:
    if value is None:
        work_root(os.environ.get("PSET4_ROOT"))  # raises the BadEnvironmentError
    return Path(value)


def data_dir() -> Path:
    """The data folder: data/ of the work root."""
    return _folder(DATA_DIR)


def output_dir() -> Path:
    """The results folder: outputs/ of the work root."""
    return _folder(OUTPUT_DIR)


def figure_dir() -> Path:
    """Where the figures go: outputs/figures/."""
    return _folder(FIGURE_DIR)


def metrics_path() -> Path:
    """The metrics of every stage: outputs/metrics.json."""
    return _folder(METRICS_PATH)
