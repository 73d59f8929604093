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


def _busy_and_total_jiffies() -> tuple[int, int] | None:
    """(busy, total) CPU time of the whole machine from /proc/stat, or None off Linux."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def free_cpu_threads(sample_seconds: float = 0.3) -> int:
    """Torch CPU threads to use: ``PSET4_THREADS`` if set, else the cores other work leaves.

    On a shared machine more threads than free cores make each step several times slower
    (the threads wait on each other). The other work is measured now, over
    ``sample_seconds``, as the machine's busy CPU time less this process's own, so that
    the stage that ran just before (the renderer's workers, say) does not count, as it
    would in the load average.
    """
    import os
    import time

    if os.environ.get("PSET4_THREADS"):
        return max(1, int(os.environ["PSET4_THREADS"]))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cores = cores or 1
    before, own_before = _busy_and_total_jiffies(), time.process_time()
    if before is None:
        return cores
    time.sleep(sample_seconds)
    after, own_after = _busy_and_total_jiffies(), time.process_time()
    total = after[1] - before[1]
    if total <= 0:
        return cores
    ticks = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    own = (own_after - own_before) * ticks
    machine_cores = total / (ticks * sample_seconds)  # the CPUs /proc/stat counts
    busy_cores = max(0.0, (after[0] - before[0] - own) / total * machine_cores)
    return max(1, min(cores, round(cores - busy_cores)))
