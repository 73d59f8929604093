"""The boundary probe (``tests/boundary_probe.py``), run quickly.

Every bad or boundary input of the probe is tried; the long filter runs are shortened to
500 steps (a covariance that drifted from symmetry used to break S by step 363); a subset
of the CLI scenarios covers each kind of fault. Asserted: no silent acceptance, no silent
wrong result, no error on valid input (beyond ``OPEN_FINDINGS``, the probe's known open
findings: a fixed one must leave the list, so it cannot hide a regression), no crash and
no silently bad covariance in the hard runs, and for the CLI one line, no traceback, a
non-zero exit and nothing written.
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

#: Silent acceptances the probe found that are not fixed yet: (function, input).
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


#: The public calls the probe must try, each with a bad input refused clearly and a valid one
#: checked against its reference (the flip's constructor takes no data to check).
PROBED = ("bilinear_sampler", "generate_image_left", "generate_image_right",
          "StereoRandomFlip._flip", "StereoRandomFlip.__call__", "Q2_solution.observation",
          "Q2_solution.observation_state_jacobian", "Q2_solution.simulation",
          "Q2_solution.EKF", "Q3_solution.observation", "Q3_solution.observation_state_jacobian",
          "Q3_solution.simulation", "Q3_solution.EKF", "Q4_solution.KF", "Q4_solution.observation",
          "Q4_solution.observation_state_jacobian", "run_filter", "draw_2d", "draw_3d")


def test_each_public_call_is_refused_bad_input_and_checked_on_valid_input(cases):
    """The probe cannot pass by trying nothing: every call of ``PROBED`` met at least one
    bad input it refused clearly and one valid input whose result matched the reference."""
    refused = {c.function for c in cases if c.expect == "error" and c.outcome == probe.GOOD}
    checked = {c.function for c in cases if c.expect == "value" and c.outcome == probe.GOOD}
    assert not set(PROBED) - refused, sorted(set(PROBED) - refused)
    assert not set(PROBED) - checked, sorted(set(PROBED) - checked)
    assert "StereoRandomFlip.__init__" in refused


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


@pytest.mark.slow
def test_cli_user_errors_are_one_line_and_write_nothing():
    chosen = probe.run_scenarios(workers=3,
                                 select=lambda s: any(k in s.label for k in QUICK_CLI))
    assert len(chosen) == len(QUICK_CLI)
    bad = [f"{s.label} -> {s.detail}" for s in chosen if s.outcome != "good"]
    assert not bad, "\n".join(bad)
