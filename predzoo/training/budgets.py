"""Named training budgets: how long a run trains, chosen to fit the machine and the data.

- ``tiny``: a smoke test. ``quick``: a first look in minutes on 2 CPU cores, not converged.
- ``short`` (:data:`RUN_DEFAULT`, what ``predzoo run`` trains unless told otherwise): half a cosine over
  8 + 22 epochs; PGP still gains a few per cent of minADE_10 after it, more than its seeds spread
  (``results/leaderboard-short/`` holds its 3-seed tables).
- ``standard``: the leaderboard's, the same cosine over 16 + 44 epochs, after which PGP's validation
  curves flatten on SUMO-town quick (``results/leaderboard/``); 3 seeds by default.
- ``full``: SUMO-town full on a workstation. ``paper``: exactly the paper's schedule, for real nuScenes on
  a GPU (appendix A.5-A.6: Adam at 1e-4, batch 32, 100 pre-training + 100 fine-tuning epochs).

The short budgets use the reference's learning rate, 1e-3, which a learning-rate sweep on SUMO-town
quick confirmed for these budgets. Every budget names its trajectory
samples (200 in training, 1,000 at evaluation, as the reference; 100 and 100 for ``tiny``): they are part
of each run's config and so of its leaderboard key.
"""

from __future__ import annotations

from typing import Any

from predzoo.errors import PluginError

#: what ``short`` and ``standard`` share: the same schedule, so they differ only in its length
_COSINE: dict[str, Any] = {
    "train_samples": 200,
    "eval_samples": 1000,
    "lr": 1e-3,
    "lr_schedule": "cosine",
    "lr_min_ratio": 0.01,
}

BUDGETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "pretrain_epochs": 1,
        "finetune_epochs": 1,
        "train_limit": 256,
        "val_limit": 64,
        "train_samples": 100,
        "eval_samples": 100,
        "lr": 1e-3,
    },
    "quick": {
        "pretrain_epochs": 4,
        "finetune_epochs": 8,
        "train_samples": 200,
        "eval_samples": 1000,
        "lr": 1e-3,
    },
    # half a cosine over 8 + 22 epochs: the main job's, minutes on 2 cores
    "short": {"pretrain_epochs": 8, "finetune_epochs": 22, **_COSINE},
    # the committed tables' (results/leaderboard/): the same half cosine over 16 + 44 epochs
    "standard": {"pretrain_epochs": 16, "finetune_epochs": 44, **_COSINE},
    "full": {
        "pretrain_epochs": 10,
        "finetune_epochs": 20,
        "train_samples": 200,
        "eval_samples": 1000,
        "lr": 1e-3,
    },
    "paper": {
        "pretrain_epochs": 100,
        "finetune_epochs": 100,
        "batch_size": 32,
        "optimizer": "adam",
        "lr": 1e-4,
        "train_samples": 200,
        "eval_samples": 1000,
    },
}


#: the budget of ``predzoo run`` and ``predzoo train`` without ``--budget``: the leaderboard's schedule at half
#: its epochs, so that the main job takes minutes, not a quarter of an hour
RUN_DEFAULT = "short"

#: seeds per combination that ``predzoo leaderboard`` trains by default under a budget (else 1)
DEFAULT_SEEDS: dict[str, int] = {"short": 3, "standard": 3}


def default_seeds(name: str) -> int:
    return DEFAULT_SEEDS.get(name, 1)


def budget(name: str) -> dict[str, Any]:
    """The RunConfig fields of a budget (a copy)."""
    if name not in BUDGETS:
        raise PluginError(f"unknown budget {name!r}; choose one of {', '.join(BUDGETS)}")
    return {k: (dict(v) if isinstance(v, dict) else v) for k, v in BUDGETS[name].items()}
