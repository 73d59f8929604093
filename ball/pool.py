"""The worker processes that render problem 4's images: a process pool whose workers die
with the process that started them, also when it is killed with -9.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

from common.progress import progress_bar

#: Fewer jobs than this are rendered in this process (a pool costs more than it saves).
POOL_MIN_JOBS = 50


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _watch_parent(parent_pid: int, period: float = 0.5) -> None:
    while True:
        time.sleep(period)
        if os.getppid() != parent_pid:
            os._exit(1)


def exit_with_parent(parent_pid: int) -> None:
    """Pool initializer: the worker dies with the process that started it (even on kill -9).

    Linux: prctl(PR_SET_PDEATHSIG, SIGKILL) through ctypes. Then, everywhere, a check of
    os.getppid() (the parent may have died before the prctl); where prctl is missing a
    daemon thread repeats that check every 0.5 s.
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def run_jobs(function, jobs, description: str, workers: int) -> list:
    """``function(job)`` of each of ``jobs``, in order, with ``workers`` processes (here in
    this process for fewer than ``POOL_MIN_JOBS`` jobs or one worker), behind a progress bar.

    Workers exit with this process (``exit_with_parent``), also when it is killed -9.
    PR_SET_PDEATHSIG fires when the *thread* that forked a worker ends; the pool forks its
    workers from this (the calling) thread, and no worker is replaced later
    (no max_tasks_per_child), so that is this process's end.
    """
    if workers > 1 and len(jobs) >= POOL_MIN_JOBS:
        with ProcessPoolExecutor(workers, initializer=exit_with_parent,
                                 initargs=(os.getpid(),)) as pool:
            return list(progress_bar(pool.map(function, jobs, chunksize=16),
                                     total=len(jobs), desc=description, unit="img"))
    return [function(job) for job in progress_bar(jobs, desc=description, unit="img")]
