"""The boundary probe of issue 12 (``tests/boundary_probe.py``), run quickly.

Every bad or boundary input of the probe is tried; the long filter runs are shortened to
500 steps (the covariance asymmetry of issue 12.1 broke S at step 363); a subset of the
CLI scenarios covers each kind of fault. Asserted: no silent acceptance, no silent wrong
result, no error on valid input (beyond ``OPEN_FINDINGS``, the probe's open findings,
which are reported to the lead: a fixed one must leave the list, so it cannot hide a
regression), no crash and no silently bad covariance in the hard runs, and for the CLI
one line, no traceback, a non-zero exit and nothing written.
"""

from __future__ import annotations

import importlib.util
import sys
from collections import Counter
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "boundary_probe", Path(__file__).with_name("boundary_probe.py"))
probe = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("boundary_probe", probe)
_spec.loader.exec_module(probe)

#: Silent acceptances the probe found and the lead is fixing: (function, input).
#: Each must still be a silent acceptance (a fixed one must be removed from here).
OPEN_FINDINGS: set = set()

#: The CLI scenarios run here: one of each kind of fault (the probe runs all of them).
QUICK_CLI = ("Q2E_state.npy missing", "figures: Q2E_state.npy truncated", "random bytes",
             "(99, 5)", "figures: NaN in Q3D", "corrupt outputs/metrics.json",
             "read-only data/", "PSET4_THREADS=abc", "PSET4_ROOT=''", "PSET4_FAST=2",
             "python p2.py")


@pytest.fixture(scope="module")
def cases():
    return probe.run_cases()


def test_the_probe_is_as_large_as_issue_12_asks(cases):
    assert sum(c.expect == "error" for c in cases) >= 350
    assert len(probe.hard_runs(10)) >= 30
    assert len(probe.scenarios()) >= 16


def test_the_classifier_can_fail():
    """The classifier itself: each category is reachable (the probe cannot pass vacuously)."""
    def raise_vague():
        raise RuntimeError("boom")

    def raise_clear():
        raise ValueError("x: expected shape (6,), got (5,)")

    made = [probe.classify(probe.Case("f", "l", lambda: 1, "error", ("x",))),
            probe.classify(probe.Case("f", "l", raise_vague, "error", ("x",))),
            probe.classify(probe.Case("f", "l", raise_clear, "error", ("x",))),
            probe.classify(probe.Case("f", "l", raise_clear, "value", ("x",), lambda r: None)),
            probe.classify(probe.Case("f", "l", lambda: 2, "value", (),
                                      lambda r: probe._close(r, 3)))]
    assert [c.outcome for c in made] == [probe.SILENT, probe.VAGUE, probe.GOOD,
                                         probe.VALID_ERROR, probe.WRONG]


def test_no_silent_acceptance_or_wrong_result_at_the_public_boundary(cases):
    bad = {(c.function, c.label): c for c in cases
           if c.outcome in (probe.SILENT, probe.WRONG, probe.VALID_ERROR)}
    new = [f"[{c.outcome}] {c.function}: {c.label} -> {c.detail}"
           for key, c in bad.items() if key not in OPEN_FINDINGS]
    fixed = sorted(OPEN_FINDINGS - set(bad))
    assert not new, "\n".join(new)
    assert not fixed, f"fixed: remove from OPEN_FINDINGS: {fixed}"


def test_numerically_hard_runs_succeed_or_diverge_clearly():
    runs = [probe.classify_run(r) for r in probe.hard_runs(500)]
    counts = Counter(r.outcome for r in runs)
    bad = [f"[{r.outcome}] {r.label} -> {r.detail}" for r in runs
           if r.outcome in (probe.CRASH, probe.SILENT_BAD)]
    assert not bad, "\n".join(bad)
    assert counts[probe.SUCCESS] and counts[probe.DIVERGENCE]  # both kinds are exercised


def test_cli_user_errors_are_one_line_and_write_nothing():
    chosen = probe.run_scenarios(workers=3,
                                 select=lambda s: any(k in s.label for k in QUICK_CLI))
    assert len(chosen) == len(QUICK_CLI)
    bad = [f"{s.label} -> {s.detail}" for s in chosen if s.outcome != "good"]
    assert not bad, "\n".join(bad)
