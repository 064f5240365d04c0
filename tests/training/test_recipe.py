"""The training recipe: the paper's budget exactly, the reference's as a named option, and separate
sample counts for training and evaluation."""

from __future__ import annotations

import argparse

import pytest
import torch

from predzoo.checkpoints import build_model
from predzoo.commands.run import add_parser
from predzoo.commands.run import run_config_from_args as config_of
from predzoo.data.batch import collate
from predzoo.run_config import RunConfig
from predzoo.testing import random_batch_samples
from predzoo.training.budgets import budget
from predzoo.training.trainer import _optimizer, _scheduler


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    return parser.parse_args(["train", "--train-cache", "a", "--val-cache", "b", "--out", "c", *argv])


def test_the_paper_budget_is_the_papers_schedule():
    run = RunConfig.from_dict(budget("paper"))  # appendix A.5-A.6
    assert (run.optimizer, run.lr, run.batch_size) == ("adam", 1e-4, 32)
    assert (run.pretrain_epochs, run.finetune_epochs) == (100, 100)
    assert (run.train_samples, run.eval_samples) == (200, 1000)
    assert _scheduler(run, _optimizer(run, torch.nn.Linear(2, 2))) is None  # a constant learning rate


def test_the_reference_recipe_is_adamw_halved_every_ten_epochs():
    run = config_of(parse("--budget", "paper", "--recipe", "reference"))
    optimizer = _optimizer(run, torch.nn.Linear(2, 2))
    scheduler = _scheduler(run, optimizer)
    assert isinstance(optimizer, torch.optim.AdamW) and run.lr == 1e-3
    lrs = []
    for _ in range(25):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == lrs[9] == 1e-3 and lrs[10] == lrs[19] == 5e-4 and lrs[20] == 2.5e-4


def test_sample_flags_set_training_and_evaluation_counts():
    assert (config_of(parse()).train_samples, config_of(parse()).eval_samples) == (200, 1000)  # quick
    both = config_of(parse("--num-samples", "30"))
    assert (both.train_samples, both.eval_samples) == (30, 30)
    one = config_of(parse("--num-samples", "30", "--eval-samples", "50"))
    assert (one.train_samples, one.eval_samples) == (30, 50)


@pytest.mark.parametrize("decoder", ["pgp", "traversal_only", "lv_only", "goals_lv"])
def test_decoders_draw_the_training_count_in_training_and_the_evaluation_count_otherwise(decoder):
    run = RunConfig(decoder=decoder, train_samples=20, eval_samples=50)
    model = build_model(run)
    batch = collate(random_batch_samples(0, 3))
    model.train()
    assert model(batch, generator=torch.Generator().manual_seed(0)).samples.shape[1] == 20
    assert model.predict(batch, generator=torch.Generator().manual_seed(0)).samples.shape[1] == 50


def test_a_checkpoint_with_one_sample_count_still_loads():
    old = {**RunConfig().to_dict(), "num_samples": 40}
    del old["train_samples"], old["eval_samples"]
    run = RunConfig.from_dict(old)
    assert (run.train_samples, run.eval_samples) == (40, 40)
