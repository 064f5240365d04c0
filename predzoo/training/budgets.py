"""Named training budgets: how long a run trains, chosen to fit the machine and the data.

``tiny`` is a smoke test; ``quick`` a first look in a few minutes on 2 CPU cores, not converged;
``short`` (:data:`RUN_DEFAULT`, what ``predzoo run`` trains unless told otherwise: about 8 minutes on 2
CPU cores) is half a cosine over 8 + 22 epochs, close to converged but not there: PGP still gains about
5 % of minADE_10 after it, more than its seeds spread (``benchmarks/RESULTS.md``, "Does 30 epochs
converge?"); it trained the first 3-seed tables (``docs/leaderboard-short/``);
``standard`` is the leaderboard's: the same cosine over 16 + 44 epochs, chosen from learning curves on
SUMO-town quick so that PGP's validation curves flatten, 3 seeds by default (``docs/leaderboard/``);
``full`` is for SUMO-town full on a workstation; ``paper`` is exactly the paper's schedule, for real
nuScenes on a GPU (appendix A.5-A.6: Adam at 1e-4, batch 32, 100 pre-training + 100 fine-tuning epochs,
200 trajectory samples in training; 1000 at evaluation, as the reference).

The short budgets choose their own learning rate (1e-3, the reference's); the sweep behind that choice on
SUMO-town quick is in ``benchmarks/RESULTS.md`` ("Learning rate of the quick budget").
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
    # half a cosine over 8 + 22 epochs, the first 3-seed tables' (docs/leaderboard-short/): chosen to fit
    # that sweep in ~3 h with its last epochs at a small rate (benchmarks/RESULTS.md, "The standard
    # budget, second choice: a cosine over 30 epochs"). On the rebuilt lane graph PGP still gains at 30
    # epochs: 16 + 44 lowered one seed's minADE_10 by 4.7 % ("Does 30 epochs converge?"). The step
    # decay of the tables before (10 + 30, ×0.5 every 10) left 18 of 33 seeds unsettled, 4 h 36 min.
    "short": {"pretrain_epochs": 8, "finetune_epochs": 22, **_COSINE},
    # the committed tables' (docs/leaderboard/): the same half cosine stretched over 16 + 44 epochs, after
    # which PGP's curves flatten (benchmarks/RESULTS.md, "A sweep at 16 + 44 epochs"); 3 seeds by default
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
