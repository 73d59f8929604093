"""Progress bars: live on a terminal and in a notebook, a line every 30 s in a log.

Every bar of the project is made by :func:`progress_bar`. Where nobody watches (stderr,
where tqdm draws, is not a terminal and this is not a notebook's kernel) there is no bar:
tqdm's ``mininterval`` does not stop a log from filling with ``\\r`` redraws, since
``set_postfix`` refreshes by default and bypasses it. A :class:`LogProgress` takes its
place and prints one plain line every ``LOG_INTERVAL`` seconds of a long step (what it
does, how far, the elapsed and the estimated remaining time, the latest postfix), so a CI
log or a file shows life.
"""

from __future__ import annotations

import sys
import time

#: Seconds between two lines of a :class:`LogProgress`.
LOG_INTERVAL = 30.0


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
    """A ``tqdm.auto`` bar over ``iterable`` (``options`` as tqdm's: desc, total, unit, ...)
    where :func:`bars_wanted`; elsewhere a :class:`LogProgress` (a line every 30 s). Not
    ``enabled``: a disabled tqdm bar, which still iterates, counts and accepts
    ``update``/``set_postfix``, and draws nothing."""
    from tqdm.auto import tqdm

    if enabled and not bars_wanted():
        return LogProgress(iterable, **options)
    return tqdm(iterable, disable=not enabled, **options)


def _duration(seconds: float) -> str:
    minutes, seconds = divmod(int(round(seconds)), 60)
    return f"{minutes} min {seconds:02d} s" if minutes else f"{seconds} s"


class LogProgress:
    """The part of tqdm's interface the project uses (iteration, ``update``, ``set_postfix``,
    ``close``, a context manager), printing to stdout one line every ``LOG_INTERVAL``
    seconds: ``  <desc>: 5/15 (33 %), 1 min 20 s elapsed, about 2 min 40 s left (loss=...)``,
    and a last line when a step of more than ``LOG_INTERVAL`` seconds ends."""

    def __init__(self, iterable=None, *, desc: str = "working", total=None, **_):
        self.iterable, self.desc = iterable, desc
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.n, self.postfix, self.closed = total, 0, "", False
        self.start = self.last = time.monotonic()

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update()
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.monotonic() - self.last >= LOG_INTERVAL:
            self._say()

    def set_postfix(self, refresh: bool = True, **values) -> None:
        self.postfix = ", ".join(f"{key}={value}" for key, value in values.items())

    def close(self) -> None:
        if not self.closed and time.monotonic() - self.start >= LOG_INTERVAL:
            self._say(done=True)
        self.closed = True

    def _say(self, done: bool = False) -> None:
        if self.closed:
            return
        now = time.monotonic()
        elapsed = now - self.start
        where = f"{self.n}"
        left = ""
        if self.total:
            where += f"/{self.total} ({100 * self.n / self.total:.0f} %)"
            if 0 < self.n < self.total:
                left = f", about {_duration(elapsed * (self.total - self.n) / self.n)} left"
        state = "done" if done else "elapsed"
        extra = f" ({self.postfix})" if self.postfix else ""
        print(f"  {self.desc}: {where}, {_duration(elapsed)} {state}{left}{extra}", flush=True)
        self.last = now
