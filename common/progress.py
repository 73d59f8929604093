"""Progress bars: live on a terminal and in a notebook, none in a log (CI, a file, nohup).

Every bar of the project is made by :func:`progress_bar`. Where nobody watches (stderr,
where tqdm draws, is not a terminal and this is not a notebook's kernel) the bar is
disabled altogether: tqdm's ``mininterval`` does not stop a log from filling with ``\\r``
redraws, since ``set_postfix`` refreshes by default and bypasses it. A log then holds
the stages' own lines (``[pset4] train: p4``, ``training the ball detector ...``), one
or a few per stage.
"""

from __future__ import annotations

import sys


def in_notebook() -> bool:
    """Whether this process is a Jupyter kernel (IPython with a kernel app)."""
    ipython = sys.modules.get("IPython")
    shell = ipython.get_ipython() if ipython is not None else None
    return shell is not None and "IPKernelApp" in getattr(shell, "config", {})


def bars_wanted(stream=None) -> bool:
    """Whether to draw progress bars: in a notebook, or when ``stream`` (default stderr,
    where tqdm draws) is a terminal."""
    if in_notebook():
        return True
    stream = sys.stderr if stream is None else stream
    return bool(getattr(stream, "isatty", lambda: False)())


def progress_bar(iterable=None, *, enabled: bool = True, **options):
    """A ``tqdm.auto`` bar over ``iterable`` (``options`` as tqdm's: desc, total, unit, ...),
    disabled unless ``enabled`` and :func:`bars_wanted`; a disabled bar still iterates,
    counts and accepts ``update``/``set_postfix``, and draws nothing."""
    from tqdm.auto import tqdm

    return tqdm(iterable, disable=not (enabled and bars_wanted()), **options)
