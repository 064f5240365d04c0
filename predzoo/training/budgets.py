"""Named training budgets: how long a run trains, chosen to fit the machine and the data.

``quick`` fits the README's first run on 2 CPU cores (SUMO-town quick, a few minutes of training);
``full`` is for SUMO-town full on a workstation; ``paper`` is the paper's schedule for real nuScenes on a
GPU (appendix A.6: batch 32, Adam 1e-3, pre-training then fine-tuning).
"""

from __future__ import annotations

from typing import Any

from predzoo.errors import PluginError

BUDGETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "pretrain_epochs": 1,
        "finetune_epochs": 1,
        "train_limit": 256,
        "val_limit": 64,
        "num_samples": 100,
    },
    "quick": {"pretrain_epochs": 4, "finetune_epochs": 8, "num_samples": 200},
    "full": {"pretrain_epochs": 10, "finetune_epochs": 20},
    "paper": {"pretrain_epochs": 100, "finetune_epochs": 100, "optimizer": "adam", "lr": 1e-3},
}


def budget(name: str) -> dict[str, Any]:
    """The RunConfig fields of a budget (a copy)."""
    if name not in BUDGETS:
        raise PluginError(f"unknown budget {name!r}; choose one of {', '.join(BUDGETS)}")
    return {k: (dict(v) if isinstance(v, dict) else v) for k, v in BUDGETS[name].items()}
