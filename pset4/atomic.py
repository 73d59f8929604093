"""Atomic writes: a file is written whole or not at all, and never over a user's file unasked.

Every write goes through :func:`atomic_path`: the data goes to a temporary file beside the
target, named ``.<name>.pset4-<pid>-<start>.<random>.tmp`` after the writing process (its
pid and its start time, so that a reused pid is not mistaken for it; ``pset4-`` so that no
user's file is mistaken for one), and is renamed onto the target when complete. A crash
leaves the old file or none, never a half-written one; a ``kill -9`` leaves the temporary,
which :func:`sweep_stale_temporaries` removes once its writer is gone (never while it runs:
concurrent runs in one root keep their files).
"""

from __future__ import annotations

import errno
import filecmp
import os
import re
import secrets
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pset4 import paths
from pset4.errors import UnwritableError, UserError


class ExistsError(UserError, FileExistsError):
    """Raised when a file exists and ``force`` was not given (a user error: pass --force)."""


def refuse_overwrite(path: Path, force: bool) -> None:
    """Raise ``ExistsError`` if ``path`` exists and ``force`` is False."""
    if Path(path).exists() and not force:
        raise ExistsError(f"{path} exists; not overwriting it (pass --force to regenerate)")


#: A temporary of :func:`atomic_path`: ``.<name>.pset4-<pid>-<start ticks>.<8 hex>.tmp``.
#: The sweep removes nothing else: a name without the ``pset4-`` marker and a writer (a
#: user's ``.backup.20240101.tmp``, say) is never the project's.
TEMP_PATTERN = re.compile(
    r"^\.(?P<name>.+)\.pset4-(?P<pid>\d+)-(?P<start>\d+)\.[0-9a-f]{8}\.tmp$")


def process_start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks after boot (/proc/<pid>/stat field 22).

    None where /proc is unavailable (not Linux) or the process does not exist.
    """
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return int(stat[stat.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _process_is_zombie(pid: int) -> bool:
    """True when ``pid`` has exited but is not reaped yet (state Z or X in /proc)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat[stat.rindex(")") + 2] in "ZX"
    except (OSError, ValueError, IndexError):
        return False


def writer_is_alive(pid: int, start: int) -> bool:
    """Whether the process that named a temporary (``pid``, start ticks ``start``) still runs.

    ``start`` 0 means unknown (no /proc when it was written): the pid alone decides. A pid
    that exists under another start time was reused by a new process: the writer is gone.
    A process of another user counts as alive (its pid exists; we may not signal it).
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    except OverflowError:
        return False
    if _process_is_zombie(pid):
        return False
    now = process_start_ticks(pid)
    return not (start and now is not None and now != start)


def _temp_name(name: str) -> str:
    """A fresh temporary name for ``name`` that says which process writes it."""
    pid = os.getpid()
    return f".{name}.pset4-{pid}-{process_start_ticks(pid) or 0}.{secrets.token_hex(4)}.tmp"


def unwritable_error(path: Path, error: Exception, what: str) -> UnwritableError:
    reason = getattr(error, "strerror", None) or str(error).strip().splitlines()[0]
    if isinstance(error, (FileExistsError, NotADirectoryError)):
        reason = "a file is in the way of a folder"
    if getattr(error, "errno", None) in (errno.ENOSPC, errno.EDQUOT, None):
        return UnwritableError(f"cannot {what} (no space left on the disk: {reason}); free "
                               "space, or point PSET4_ROOT at another disk", path=path)
    return UnwritableError(f"cannot {what} ({reason}); make it a writable folder or point "
                           "PSET4_ROOT at one", path=path)


def _create_temp(path: Path) -> Path:
    """Create the folder of ``path`` and an empty temporary beside it; ``UnwritableError``
    (naming the place) when either cannot be made."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise unwritable_error(path.parent, error, "create this folder") from None
    for _ in range(100):
        tmp = path.parent / _temp_name(path.name)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))  # umask applies
            return tmp
        except FileExistsError:
            continue
        except OSError as error:
            raise unwritable_error(path.parent, error, "write in this folder") from None
    raise FileExistsError(f"no free temporary name beside {path}")


@contextmanager
def atomic_path(path: Path, force: bool = False):
    """Yield a temporary path beside ``path``; on success rename it onto ``path``.

    A crash or an exception leaves either the old file or none, never a half-written one,
    and removes the temporary (a ``kill -9`` leaves it; see :func:`sweep_stale_temporaries`).
    Without ``force`` an existing ``path`` is refused (``ExistsError``) before anything is
    written, and a file that another process puts there while this one writes is not
    replaced: identical bytes are accepted as done, different ones raise ``ExistsError``.
    The folder or temporary that cannot be created raises ``UnwritableError``.
    """
    path = Path(path)
    refuse_overwrite(path, force)
    with scratch_path(path) as tmp:
        try:
            yield tmp
            if force:
                os.replace(tmp, path)
            else:
                _link_without_overwriting(tmp, path)
        except (OSError, RuntimeError) as error:  # torch.save's full disk is a RuntimeError
            if isinstance(error, UserError) or not _is_full_or_refused(error, path.parent):
                raise
            raise unwritable_error(path, error, "write this file") from None


#: errno values of a write that fails because of the disk or the folder, not of the code.
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM}
#: Free bytes under which a file system counts as full (numpy's short write gives no errno).
FULL_BELOW = 1 << 20


def _is_full_or_refused(error: Exception, folder: Path) -> bool:
    """Whether ``error``, raised while writing in ``folder``, is the disk's or the folder's
    fault: an ``OSError`` with an errno of :data:`WRITE_ERRNOS`, or an error without one
    (numpy's "N requested and M written", torch's "unexpected pos") while the file system
    has less than :data:`FULL_BELOW` bytes free."""
    code = getattr(error, "errno", None)
    if code is not None:
        return code in WRITE_ERRNOS
    try:
        return shutil.disk_usage(folder).free < FULL_BELOW
    except OSError:
        return False


@contextmanager
def scratch_path(path: Path):
    """Yield an empty temporary file beside ``path`` (named after this process, like those
    of :func:`atomic_path`) and remove it afterwards, whatever happens; a ``kill -9`` leaves
    it to :func:`sweep_stale_temporaries`. For files a step needs only while it runs."""
    tmp = _create_temp(Path(path))
    try:
        yield tmp
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def _link_without_overwriting(tmp: Path, path: Path) -> None:
    """Put ``tmp`` at ``path`` unless a file is there; identical bytes there count as done."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        if not filecmp.cmp(tmp, path, shallow=False):
            raise ExistsError(f"{path} appeared while this run wrote it, with other content; "
                              "not overwriting it (pass --force to regenerate)") from None
    except OSError as error:  # a file system without hard links
        if error.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
            raise
        refuse_overwrite(path, force=False)
        os.replace(tmp, path)


def sweep_stale_temporaries(*folders: Path) -> list[Path]:
    """Remove the temporaries of :func:`atomic_path` whose writer is gone; return them.

    Looks in ``folders`` and their subfolders (a missing folder is skipped, nothing is
    created, links are not followed). Only names of :data:`TEMP_PATTERN` are considered;
    one is stale when the process named in it no longer runs (or its pid now belongs to a
    process started later). Live writers' temporaries, e.g. of a concurrent run, are kept.
    """
    removed = []
    for folder in folders:
        for directory, _, names in os.walk(folder):
            for name in names:
                if not name.endswith(".tmp"):
                    continue
                path = Path(directory) / name
                match = TEMP_PATTERN.match(name)
                if match is None:
                    continue
                try:
                    stale = not writer_is_alive(int(match["pid"]), int(match["start"]))
                    if stale and path.is_file() and not path.is_symlink():
                        path.unlink()
                        removed.append(path)
                except FileNotFoundError:  # its writer finished (or another sweep) meanwhile
                    continue
                except OSError:  # not ours to remove (a read-only folder): leave it
                    continue
    return removed


def check_writable(folder: Path, *, command: str | None = None) -> None:
    """Raise ``UnwritableError`` unless files can be written in ``folder`` (made if missing).

    Tries it: creates and removes a temporary in ``folder``, or in its deepest existing
    ancestor when it does not exist yet (nothing else is created). A file where a folder
    of the path should be, a read-only folder or file system, all fail here, before a
    command has written anything. The error names that place (the same for every folder
    it blocks, so that a list of problems holds it once).
    """
    probe = Path(folder)
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise UnwritableError("is a file where a folder must be: move it away, or point "
                              "PSET4_ROOT at another folder", path=probe, command=command)
    try:
        tmp = probe / _temp_name("write-check")
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(tmp)
    except OSError as error:
        raise UnwritableError(f"cannot write here ({error.strerror or error}): make it "
                              "writable, or point PSET4_ROOT at a writable folder",
                              path=probe, command=command) from None


def save_npy(path: Path, array: np.ndarray, force: bool = False) -> Path:
    """Write ``array`` to ``path`` (.npy) atomically; refuse to overwrite unless ``force``."""
    with atomic_path(path, force) as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.asarray(array))
    return Path(path)


def save_torch(payload, path: Path, command: str) -> Path:
    """``torch.save`` of ``payload`` to ``path`` atomically. torch reports a failed write (a
    full disk, the file-size limit) as a bare ``RuntimeError``; it becomes an
    ``UnwritableError`` naming ``path`` and ``command`` (the earlier file is kept)."""
    import torch  # only the commands that save a network load torch

    try:
        with atomic_path(path, force=True) as tmp:
            torch.save(payload, tmp)
    except RuntimeError as error:
        reason = " ".join(str(error).split())[:160]
        raise UnwritableError(f"cannot be written ({reason}); free space or raise the file-size "
                              "limit, the earlier file is kept", path=path,
                              command=command) from None
    return Path(path)


def keep_existing(path: Path, force: bool) -> bool:
    """True, after saying so, when ``path`` exists and ``force`` is False: the caller keeps it."""
    if Path(path).exists() and not force:
        print(f"  {path} exists; kept (pass --force to regenerate)", flush=True)
        return True
    return False


def save_figure(fig, name: str, directory: Path | None = None, dpi: int = 150) -> Path:
    """Save ``fig`` as ``directory/name.png`` (150 dpi) atomically, close it, return the path.

    ``directory`` defaults to the figures folder (:func:`pset4.paths.figure_dir`, read at
    call time). The PNG is written to a temporary beside it and renamed when complete
    (:func:`atomic_path`): an exception or a kill during ``savefig`` leaves the previous
    figure or none, never a truncated one under the final name. The figure is closed
    either way. Wide figures of photographs can take a lower ``dpi``: at 150 they are
    megabytes.
    """
    import matplotlib.pyplot as plt

    if directory is None:
        directory = paths.figure_dir()
    path = Path(directory) / f"{name}.png"
    try:
        with atomic_path(path, force=True) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path
