"""The benchmarks run (fast configuration) and report what they measured; no timing asserted."""

import importlib
import math

import pytest

from pset4.cli import BENCHMARKS


@pytest.mark.parametrize("module_name", BENCHMARKS)
def test_benchmark_runs_and_reports_positive_times(module_name):
    table, numbers = importlib.import_module(module_name).run(fast=True)
    assert len(table.splitlines()) >= 3  # a title, a header and at least one row
    timings = {k: v for k, v in numbers.items() if k.endswith(("_ms", "_us_per_step"))}
    assert timings, numbers
    assert all(math.isfinite(v) and v > 0 for v in timings.values()), timings
