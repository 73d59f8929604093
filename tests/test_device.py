"""pset4.device: the CPU threads a run may take."""


def test_free_cpu_threads_leaves_the_cores_other_work_uses(monkeypatch):
    import os
    import time

    from pset4 import device

    monkeypatch.delenv("PSET4_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(device, "_cpu_quota", lambda: None)
    # Four CPUs: of 1,200 jiffies that passed, 600 were busy, none of them this process's.
    readings = iter([(0, 0), (600, 1200)])
    monkeypatch.setattr(device, "_busy_and_total_jiffies", lambda cpus: next(readings))
    monkeypatch.setattr(time, "sleep", lambda seconds: None)
    monkeypatch.setattr(time, "process_time", lambda: 0.0)
    assert device.free_cpu_threads() == 2  # two cores busy elsewhere, two left
    readings = iter([(0, 0), (0, 1200)])
    monkeypatch.setattr(device, "_cpu_quota", lambda: 3.0)
    assert device.free_cpu_threads() == 3  # idle, but a quota of three CPUs
    monkeypatch.setenv("PSET4_THREADS", "5")
    assert device.free_cpu_threads() == 5


def test_free_cpu_threads_on_this_machine():
    import os

    from pset4.device import free_cpu_threads

    assert 1 <= free_cpu_threads(0.05) <= os.cpu_count()

