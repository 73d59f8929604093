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


#: Set one of these to a folder to point it elsewhere (a test, a notebook); None (the
#: default) means the folder of the work root, read from ``PSET4_ROOT`` at each call.
DATA_DIR: Path | None = None
OUTPUT_DIR: Path | None = None
FIGURE_DIR: Path | None = None
METRICS_PATH: Path | None = None


def current_root() -> Path:
    """The folder of data/ and outputs/, from ``PSET4_ROOT`` now (``work_root``): a bad
    value raises the ``BadEnvironmentError`` that says why."""
    return work_root(os.environ.get("PSET4_ROOT"))


def data_dir() -> Path:
    """The data folder: data/ of the work root."""
    return Path(DATA_DIR) if DATA_DIR is not None else current_root() / "data"


def output_dir() -> Path:
    """The results folder: outputs/ of the work root."""
    return Path(OUTPUT_DIR) if OUTPUT_DIR is not None else current_root() / "outputs"


def figure_dir() -> Path:
    """Where the figures go: outputs/figures/."""
    return Path(FIGURE_DIR) if FIGURE_DIR is not None else output_dir() / "figures"


def metrics_path() -> Path:
    """The metrics of every stage: outputs/metrics.json."""
    return Path(METRICS_PATH) if METRICS_PATH is not None else output_dir() / "metrics.json"
