"""The one scoring loop: a model's metrics on a cache, the constant-velocity baseline's, and the
dataset's own benchmark metrics, so ``run``, the leaderboard and ``evaluate`` agree on every number."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.evaluation.baselines import constant_velocity
from predzoo.evaluation.evaluate import predictions
from predzoo.evaluation.maps import EvalMaps
from predzoo.evaluation.metrics import MetricAccumulator, format_table
from predzoo.model.predictor import Predictor

if TYPE_CHECKING:
    from predzoo.data.batch import Batch
    from predzoo.model.types import Prediction

__all__ = ["Scores", "format_table", "score"]


@dataclass
class Scores:
    """What :func:`score` measured: the model's metrics, the baseline's (empty unless asked for), and the
    model's accumulator (its per-target rows)."""

    metrics: dict[str, float]
    baseline: dict[str, float]
    accumulator: MetricAccumulator


def score(
    model: Predictor,
    dataset: CacheDataset,
    seed: int,
    *,
    adapter: Any = None,
    maps: EvalMaps | None = None,
    baseline: bool = True,
    device: str | torch.device = "cpu",
    batch_size: int = 32,
    progress: Callable[[int, int], None] | None = None,
    on_first_batch: Callable[[Batch, Prediction], None] | None = None,
) -> Scores:
    """predzoo's metrics of ``model`` on ``dataset`` plus the adapter's benchmark metrics (AV2: minFDE_6,
    brier-minFDE_6, …, computed by its package), and the same for the constant-velocity baseline.

    The one scoring loop of ``run``, the leaderboard and ``evaluate``, so they agree on every number.
    Without ``maps`` the map metrics (OffRoadRate, lanes_10) are left out; ``plots`` gets PNGs of the
    first batch's samples.
    """

    # on a GPU, collated into pinned memory so the copies to the device do not block (as in training)
    loader = make_loader(dataset, batch_size, pin_memory=torch.device(device).type == "cuda")
    hz = dataset.config.frequency_hz
    acc = MetricAccumulator(maps=maps, frequency_hz=hz)
    base = MetricAccumulator(maps=maps, frequency_hz=hz) if baseline else None
    bench = adapter.benchmark_metrics() if adapter else None
    bench_cv = adapter.benchmark_metrics() if adapter and baseline else None
    done = 0
    for i, (batch, pred) in enumerate(predictions(model, loader, seed=seed, device=device)):
        acc.update(pred, batch)
        if bench is not None:
            bench.update(pred, batch)
        if base is not None:
            cv = constant_velocity(batch, dt=1.0 / hz)
            base.update(cv, batch)
            if bench_cv is not None:
                bench_cv.update(cv, batch)
        if i == 0 and on_first_batch is not None:
            on_first_batch(batch, pred)
        done += batch.size
        if progress:
            progress(done, len(dataset))
    metrics = {**acc.compute(), **(bench.compute() if bench is not None else {})}
    base_metrics = {
        **(base.compute() if base is not None else {}),
        **(bench_cv.compute() if bench_cv is not None else {}),
    }
    return Scores(metrics, base_metrics, acc)
