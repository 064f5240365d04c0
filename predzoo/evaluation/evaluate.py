"""Run a model over a loader: the prediction loop under validation (the trainer) and scoring
(:mod:`predzoo.evaluation.scoring`). Deterministic: every batch draws from a generator seeded by (seed, batch index)."""

from __future__ import annotations

from collections.abc import Iterator

import torch

from predzoo.data.batch import Batch
from predzoo.model.predictor import Predictor
from predzoo.model.types import Prediction
from predzoo.seeding import EVAL_EPOCH, step_generator


def predictions(
    model: Predictor, loader: torch.utils.data.DataLoader, seed: int = 0, device: torch.device | str = "cpu"
) -> Iterator[tuple[Batch, Prediction]]:
    """Yield (batch, prediction) pairs in eval mode with sampled (never ground-truth) traversals."""
    for i, batch in enumerate(loader):
        batch = batch.to(device)
        yield batch, model.predict(batch, generator=step_generator(seed, EVAL_EPOCH, i))


def evaluate_loader(
    model: Predictor,
    loader: torch.utils.data.DataLoader,
    seed: int = 0,
    device: torch.device | str = "cpu",
    maps: object | None = None,
    frequency_hz: float = 2.0,
) -> dict[str, float]:
    """Mean metrics over ``loader``; map-based metrics (offroad, lanes) need ``maps``; speeds and
    accelerations are per second at the cache's ``frequency_hz`` (nuScenes' 2 Hz, AV2's 10 Hz)."""
    from predzoo.evaluation.metrics import MetricAccumulator

    acc = MetricAccumulator(maps=maps, frequency_hz=frequency_hz)
    for batch, pred in predictions(model, loader, seed, device):
        acc.update(pred, batch)
    return acc.compute()
