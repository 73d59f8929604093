"""Pick the torch device: CUDA, then Apple MPS, then the CPU."""

from __future__ import annotations


def choose_device(preferred: str | None = None):
    """Return a ``torch.device``: ``preferred`` if given, else CUDA, MPS or CPU, first available."""
    import torch

    if preferred:
        return torch.device(preferred)
    if torch.cuda.is_available():
        return torch.device("cuda")
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


#: The most threads ``PSET4_THREADS`` may ask for: more than any CPU this runs on has cores
#: (torch itself takes up to 2**31 - 1 and then starts them all).
MAX_THREADS = 1024


def threads_value(value: str | None) -> int | None:
    """``PSET4_THREADS`` as a thread count in 1 .. :data:`MAX_THREADS`, or None when unset or
    blank (choose freely).

    Raises ``BadEnvironmentError`` for anything else (``abc``, ``0``, ``-1``, ``1.5``,
    ``99999999999999999999``): silently running with another count than the one asked for
    would hide the mistake.
    """
    from pset4.errors import BadEnvironmentError

    if value is None or not value.strip():
        return None
    try:
        threads = int(value.strip())
    except ValueError:
        threads = 0
    if not 1 <= threads <= MAX_THREADS:
        raise BadEnvironmentError(f"PSET4_THREADS={value!r} is not a whole number of threads "
                                  f"from 1 to {MAX_THREADS}: set it to 1, 2, ... or unset it "
                                  "to use the free cores")
    return threads


def _busy_and_total_jiffies(cpus) -> tuple[int, int] | None:
    """(busy, total) CPU time of the CPUs ``cpus`` from /proc/stat, or None off Linux."""
    busy = total = 0
    try:
        with open("/proc/stat") as f:
            for line in f:
                name, *values = line.split()
                if not (name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cpus):
                    continue
                # user nice system idle iowait irq softirq steal (guest time is in user).
                fields = [int(v) for v in values[:8]]
                total += sum(fields)
                busy += sum(fields) - fields[3] - fields[4]
    except (OSError, ValueError, IndexError):
        return None
    return (busy, total) if total else None


def _cpu_quota() -> float | None:
    """The cgroup v2 CPU quota in CPUs (``/sys/fs/cgroup/cpu.max``), or None if unlimited."""
    from pathlib import Path

    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        return None


def free_cpu_threads(sample_seconds: float = 0.3) -> int:
    """Torch CPU threads to use: ``PSET4_THREADS`` if set, else the cores other work leaves.

    A ``PSET4_THREADS`` that is not a whole number >= 1 raises ``BadEnvironmentError``.

    On a shared machine more threads than free cores make each step several times slower
    (the threads wait on each other). The other work is measured now, over
    ``sample_seconds``, as the busy time of this process's CPUs (its affinity mask) less
    this process's own, so that the stage that ran just before (the renderer's workers,
    say) does not count, as it would in the load average. Capped by a cgroup CPU quota.
    """
    import os
    import time

    chosen = threads_value(os.environ.get("PSET4_THREADS"))
    if chosen is not None:
        return chosen
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cores = len(cpus) if cpus else (os.cpu_count() or 1)
    quota = _cpu_quota()
    if quota is not None:
        cores = max(1, min(cores, int(quota)))
    before, own_before = (_busy_and_total_jiffies(cpus) if cpus else None), time.process_time()
    if before is None:
        return cores
    time.sleep(sample_seconds)
    after, own_after = _busy_and_total_jiffies(cpus), time.process_time()
    if after is None or after[1] <= before[1]:
        return cores
    own = (own_after - own_before) * os.sysconf("SC_CLK_TCK")
    busy_fraction = max(0.0, after[0] - before[0] - own) / (after[1] - before[1])
    return max(1, min(cores, round(cores - busy_fraction * len(cpus))))
