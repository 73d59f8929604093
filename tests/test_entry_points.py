"""The ``pset4`` command's entry point: a user error is one line with exit status 2, and
``--only`` names stages. The graded files' own mains are the starter's
(tests/test_archive_mains.py).
"""

from pathlib import Path

import pytest

from pset4 import cli


def test_a_user_error_is_one_line_and_status_2(monkeypatch, capsys):
    from pset4.errors import BadInputError

    def fail(args):
        raise BadInputError("expected shape (N, 6), got (99, 3)", path=Path("x.npy"))

    monkeypatch.setattr(cli, "cmd_data", fail)
    monkeypatch.delenv("PSET4_FAST", raising=False)
    assert cli.main(["data", "--only", "p2"]) == 2
    assert capsys.readouterr().out.strip().splitlines() == [
        "[pset4] error: x.npy: expected shape (N, 6), got (99, 3)"]


@pytest.mark.parametrize("text", ["p2,,p3", "", ",", "p2,"])
def test_only_refuses_an_empty_stage_name(text):
    import argparse

    from pset4.cli import _stage_list

    with pytest.raises(argparse.ArgumentTypeError, match="unknown stage ''"):
        _stage_list(text)
    assert _stage_list(" p2 ,p3") == ["p2", "p3"]


@pytest.mark.parametrize("step, stage, named, value", [
    ("draw", "p2", "step", "draw"), ("figures", "p5", "stage", "p5"),
    ("figures", "p2,p3", "stage", "p2,p3")])
def test_the_notebooks_step_refuses_an_unknown_step_or_stage(step, stage, named, value):
    from pset4.notebook import run_step

    with pytest.raises(ValueError, match=rf"{named}: expected one of .*got '{value}'"):
        run_step(step, stage, fast=True)
