"""The run config: what to train, on what budget, with which optimiser — everything a run's result depends on.

Defaults follow the paper (appendix A.6): Adam at 1e-4, batch 32, pre-training along ground-truth
traversals, then fine-tuning on sampled ones. The reference code's recipe (AdamW at 1e-3, halved every
10 epochs) is the named alternative :data:`RECIPES` ``["reference"]`` (``--recipe reference``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from predzoo.errors import PluginError

OPTIMIZERS = ("adam", "adamw_step")
#: learning-rate schedules: ``step`` (lr × ``lr_gamma`` every ``lr_step_epochs``; none when that is 0)
#: and ``cosine`` (lr annealed over the run's epochs to ``lr_min_ratio`` × lr, SGDR without restarts)
LR_SCHEDULES = ("step", "cosine")
#: named optimiser settings: the paper's (appendix A.6) and the public reference code's
#: (nachiket92/PGP configs: AdamW, lr 1e-3, StepLR step 10, gamma 0.5).
RECIPES: dict[str, dict[str, Any]] = {
    "paper": {"optimizer": "adam", "lr": 1e-4, "lr_step_epochs": 0},
    "reference": {"optimizer": "adamw_step", "lr": 1e-3, "lr_step_epochs": 10, "lr_gamma": 0.5},
}


@dataclass(frozen=True)
class RunConfig:
    """One training run. :meth:`digest` keys checkpoints and leaderboard results."""

    encoder: str = "gat2"
    decoder: str = "pgp"
    seed: int = 0
    #: epochs of each stage: decoding along the ground-truth traversal, then along sampled traversals.
    pretrain_epochs: int = 4
    finetune_epochs: int = 8
    batch_size: int = 32
    optimizer: str = "adam"
    lr: float = 1e-4
    weight_decay: float = 0.0
    #: step decay (``adamw_step``; also applied to ``adam`` when ``lr_step_epochs`` > 0): lr × gamma every N epochs.
    lr_step_epochs: int = 0
    lr_gamma: float = 0.5
    #: ``step`` (above) or ``cosine``: half a cosine from ``lr`` at the first epoch to
    #: ``lr_min_ratio × lr`` after the last, over pre-training and fine-tuning together, stepped per
    #: epoch. Neither the paper (constant 1e-4) nor the reference (step) uses it; it is the short
    #: budgets' choice, so that their last epochs run at a small rate and the curves settle.
    lr_schedule: str = "step"
    lr_min_ratio: float = 0.01
    grad_clip: float = 10.0
    flip_prob: float = 0.5
    #: trajectory samples per target in training and at evaluation, for decoders that sample (0: the
    #: preset's value; paper A.5: 200 in training; the reference evaluates with 1000). Budget settings,
    #: so decoders without these options ignore them.
    train_samples: int = 0
    eval_samples: int = 0
    #: future points the decoder outputs (0: the decoder's default, 12 = 6 s at 2 Hz). ``train`` sets it
    #: from the training cache when that cache's horizon differs (AV2: 60 points at 10 Hz), so the model's
    #: output length always comes from the dataset's scene config, and a checkpoint rebuilds with it.
    future_steps: int = 0
    #: decoder preset overrides, checked against the decoder's Config (an unknown key is an error).
    decoder_options: dict[str, Any] = field(default_factory=dict)
    #: the first N training / validation samples only (0 = all): for smoke tests and tiny leaderboards.
    train_limit: int = 0
    val_limit: int = 0
    #: DataLoader worker processes (does not change results).
    num_workers: int = 0
    #: early stopping: end fine-tuning after this many fine-tuning epochs without a better validation
    #: minADE_10 than the best so far (0: train every epoch). The epochs become an upper bound.
    patience: int = 0
    #: start from these weights instead of the seed's initialisation: a shipped model's name
    #: (``predzoo models``), a run folder (its ``best.pt``) or a checkpoint file ("": none). The
    #: encoder's and decoder's shapes must match; a model that learns priors keeps the ones it brings.
    init_from: str = ""
    #: the SHA-256 of the file ``init_from`` named when the run began: the same name may ship other
    #: weights later, and a run that started from them is another run
    init_digest: str = ""

    @property
    def epochs(self) -> int:
        return self.pretrain_epochs + self.finetune_epochs

    def stage_of(self, epoch: int) -> str:
        return "pretrain" if epoch < self.pretrain_epochs else "finetune"

    def patience_exhausted(self, last_epoch: int, best_epoch: int) -> bool:
        """Whether early stopping ends the run after ``last_epoch`` (0-based; −1 before any): ``patience``
        fine-tuning epochs have passed since the best epoch (or since fine-tuning began, if later)."""
        if self.patience <= 0 or last_epoch < self.pretrain_epochs:
            return False
        return last_epoch - max(best_epoch, self.pretrain_epochs - 1) >= self.patience

    @property
    def step_epochs(self) -> int:
        """Epochs between step decays (0: none): ``lr_step_epochs``, else the reference's 10 with
        ``adamw_step``."""
        return self.lr_step_epochs or (10 if self.optimizer == "adamw_step" else 0)

    def schedule_summary(self) -> str:
        """One line for reports: epochs, optimiser, learning-rate schedule and sample counts."""
        if self.lr_schedule == "cosine":
            rate = f"{self.lr:g}, cosine to {self.lr * self.lr_min_ratio:g}"
        else:
            step = self.step_epochs
            rate = f"{self.lr:g}" + (f", ×{self.lr_gamma:g} every {step} epochs" if step else ", constant")
        samples = f"; {self.train_samples} / {self.eval_samples} samples" if self.train_samples else ""
        return (
            f"{self.pretrain_epochs} + {self.finetune_epochs} epochs, {self.optimizer} at {rate}, "
            f"batch {self.batch_size}{samples}"
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        known = {f.name: f for f in dataclasses.fields(cls)}
        if "num_samples" in data:  # checkpoints before 0.2 had one count for training and evaluation
            data = dict(data)
            count = data.pop("num_samples")
            data.setdefault("train_samples", count)
            data.setdefault("eval_samples", count)
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise PluginError(
                f"unknown run option(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        config = cls(**data)
        if config.optimizer not in OPTIMIZERS:
            raise PluginError(
                f"unknown optimizer {config.optimizer!r}; choose one of {', '.join(OPTIMIZERS)}"
            )
        if not 0.0 <= config.lr_min_ratio <= 1.0:
            raise PluginError(f"lr_min_ratio must be in [0, 1], got {config.lr_min_ratio}")
        if config.lr_schedule not in LR_SCHEDULES:
            raise PluginError(
                f"unknown lr_schedule {config.lr_schedule!r}; choose one of {', '.join(LR_SCHEDULES)}"
            )
        return config

    def digest(self) -> str:
        """Everything that shapes the result (not the number of loader workers)."""
        payload = {k: v for k, v in self.to_dict().items() if k != "num_workers"}
        if not self.patience:  # digests of runs without early stopping stay those of before it existed
            payload.pop("patience")
        if not self.init_from:  # ... and those of runs from scratch those of before fine-tuning existed
            payload.pop("init_from")
            payload.pop("init_digest")
        if self.lr_schedule == "step":  # ... and those of step-decay runs those of before cosine existed
            payload.pop("lr_schedule")
            payload.pop("lr_min_ratio")
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
