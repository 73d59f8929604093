"""``pset4.cli.stage_main`` runs one stage as the ``pset4`` command does: the commands
``data``, ``train`` (where the stage trains) and ``figures`` with ``--only`` that stage, the
same options (``--fast``/``--force``) and the same error handling. The graded files' own
mains are the starter's (tests/test_archive_mains.py).
"""

from pathlib import Path

import pytest

from pset4 import cli


@pytest.fixture
def calls(monkeypatch):
    record = []
    for name in ("cmd_data", "cmd_train", "cmd_figures"):
        monkeypatch.setattr(cli, name, lambda args, name=name: record.append(
            (name, list(args.only), args.fast, args.force)))
    monkeypatch.setattr(cli, "summary", lambda stage=None: f"summary of {stage}")
    monkeypatch.setattr(cli, "sweep", lambda: [])
    monkeypatch.delenv("PSET4_FAST", raising=False)
    return record


@pytest.mark.parametrize("stage, trains", [("p1", False), ("p2", False), ("p3", False),
                                           ("p4", True)])
def test_stage_main_runs_data_train_figures_of_that_stage(calls, stage, trains, capsys):
    assert cli.stage_main(stage, ["--fast"]) == 0
    steps = ["cmd_data", "cmd_train", "cmd_figures"] if trains else ["cmd_data", "cmd_figures"]
    assert calls == [(step, [stage], True, False) for step in steps]
    assert capsys.readouterr().out.strip().endswith(f"summary of {stage}")


def test_stage_main_parses_force_and_refuses_unknown_options(calls, capsys):
    assert cli.stage_main("p2", ["--force"]) == 0 and calls[0][3] is True
    with pytest.raises(SystemExit) as caught:
        cli.stage_main("p3", ["--fasst"])
    assert caught.value.code == 2 and "python p3.py" in capsys.readouterr().err


def test_a_user_error_is_one_line_and_status_2(monkeypatch, capsys):
    from pset4.errors import BadInputError

    def fail(args):
        raise BadInputError("expected shape (N, 6), got (99, 3)", path=Path("x.npy"))

    monkeypatch.setattr(cli, "cmd_data", fail)
    monkeypatch.setattr(cli, "sweep", lambda: [])
    assert cli.stage_main("p2", []) == 2
    assert capsys.readouterr().out.strip().splitlines() == [
        "[pset4] error: x.npy: expected shape (N, 6), got (99, 3)"]


@pytest.mark.parametrize("text", ["p2,,p3", "", ",", "p2,"])
def test_only_refuses_an_empty_stage_name(text):
    import argparse

    from pset4.cli import _stage_list

    with pytest.raises(argparse.ArgumentTypeError, match="unknown stage ''"):
        _stage_list(text)
    assert _stage_list(" p2 ,p3") == ["p2", "p3"]
