"""Issue 13.6: each piece of configuration is stated once, and every stage's full and fast
sizes follow one pattern: a dict keyed by ``fast`` (False: the full run, True: --fast)."""

from dataclasses import fields

import pytest

import p2
import p3
import p4
from p1 import depth_pipeline, losses, train_depth
from pset4 import cli


def test_depth_training_uses_the_loss_modules_weights():
    defaults = {f.name: f.default for f in fields(train_depth.DepthTrainConfig)}
    assert (defaults["appearance_weight"], defaults["lr_weight"], defaults["smoothness_weight"],
            defaults["alpha"]) == (losses.APPEARANCE_WEIGHT, losses.LR_WEIGHT,
                                   losses.SMOOTHNESS_WEIGHT, losses.ALPHA)


def test_figures_evaluate_the_pairs_training_evaluated():
    assert depth_pipeline.HELD_OUT_PAIRS[False] == train_depth.HELD_OUT_PAIRS
    assert train_depth.summary_path(train_depth.SHIPPED_CHECKPOINT).name == \
        "depth_checkpoint.json"


@pytest.mark.parametrize("table", [p2.MONTE_CARLO_RUNS, p3.MONTE_CARLO_RUNS, p3.PARTICLE_RUNS,
                                   p3.PARTICLES, p3.CHECK_RUNS, p4.TRAINING, p4.CHECKPOINT_FILES,
                                   depth_pipeline.HELD_OUT_PAIRS, train_depth.CONFIGS,
                                   train_depth.CHECKPOINTS])
def test_every_full_fast_size_is_one_dict_keyed_by_fast(table):
    assert set(table) == {False, True} and table[False] != table[True]


def test_one_command_table_for_the_parser_and_pset4_all():
    table = cli.commands()
    assert set(cli.ALL_STEPS) <= set(table)
    parser_commands = cli.build_parser()._subparsers._group_actions[0].choices
    assert list(parser_commands) == list(table)
