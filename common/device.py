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

    On a shared machine more threads than free cores make each step several times slower
    (the threads wait on each other). The other work is measured now, over
    ``sample_seconds``, as the busy time of this process's CPUs (its affinity mask) less
    this process's own, so that the stage that ran just before (the renderer's workers,
    say) does not count, as it would in the load average. Capped by a cgroup CPU quota.
    """
    import os
    import time

    if os.environ.get("PSET4_THREADS"):
        return max(1, int(os.environ["PSET4_THREADS"]))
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
