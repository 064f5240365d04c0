"""Score a finished run on the test split and write its report: ``metrics.json``, plots, the baseline."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from predzoo.checkpoints import load_model
from predzoo.config import SceneConfig
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.evaluation.baselines import constant_velocity
from predzoo.evaluation.evaluate import predictions
from predzoo.evaluation.maps import EvalMaps
from predzoo.evaluation.metrics import MetricAccumulator, format_table
from predzoo.evaluation.per_target import PER_TARGET, save_per_target
from predzoo.model.predictor import Predictor
from predzoo.pipeline import DataSource

PLOTS = 4

__all__ = ["Scores", "evaluate_run", "format_table", "score", "scoring"]


@dataclass
class Scores:
    """What :func:`score` measured: the model's metrics, the baseline's (empty unless asked for), and the
    model's accumulator (its per-target rows)."""

    metrics: dict[str, float]
    baseline: dict[str, float]
    accumulator: MetricAccumulator


def scoring(source: DataSource, config: SceneConfig) -> tuple[Any, EvalMaps]:
    """The adapter (None for nuScenes) and the off-road/lane maps that score ``source``'s caches: a
    dataset plugin's own maps, nuScenes' from the dataroot's map files."""
    adapter = source.adapter(config)
    return adapter, (adapter and adapter.eval_maps()) or EvalMaps(source.dataroot, config)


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
    plots: Path | None = None,
) -> Scores:
    """predzoo's metrics of ``model`` on ``dataset`` plus the adapter's benchmark metrics (AV2: minFDE_6,
    brier-minFDE_6, …, computed by its package), and the same for the constant-velocity baseline.

    The one scoring loop of ``run``, the leaderboard and ``evaluate``, so they agree on every number.
    Without ``maps`` the map metrics (OffRoadRate, lanes_10) are left out; ``plots`` gets PNGs of the
    first batch's samples.
    """
    from predzoo.reports.plots import plot_sample

    # on a GPU, collated into pinned memory so the copies to the device do not block (as in training)
    loader = make_loader(dataset, batch_size, pin_memory=torch.device(device).type == "cuda")
    hz = dataset.config.frequency_hz
    acc = MetricAccumulator(maps=maps, frequency_hz=hz)
    base = MetricAccumulator(maps=maps, frequency_hz=hz) if baseline else None
    bench = adapter.benchmark_metrics() if adapter else None
    bench_cv = adapter.benchmark_metrics() if adapter and baseline else None
    if plots is not None:
        plots.mkdir(exist_ok=True)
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
        if i == 0 and plots is not None:
            for j in range(min(PLOTS, batch.size)):
                plot_sample(
                    (batch, j),
                    pred,
                    plots / f"sample-{j}.png",
                    title=f"{batch.tokens[j][:8]}… {model.decoder.name}",
                )
        done += batch.size
        if progress:
            progress(done, len(dataset))
    metrics = {**acc.compute(), **(bench.compute() if bench is not None else {})}
    base_metrics = {
        **(base.compute() if base is not None else {}),
        **(bench_cv.compute() if bench_cv is not None else {}),
    }
    return Scores(metrics, base_metrics, acc)


def evaluate_run(
    run_dir: Path,
    test_cache: Path,
    source: DataSource,
    device: str | torch.device = "cpu",
    progress: Callable[[int, int], None] | None = None,
    batch_size: int = 32,
) -> tuple[dict[str, float], dict[str, float]]:
    """Metrics of the run's best checkpoint and of the constant-velocity baseline on ``test_cache``.

    Writes ``metrics.json`` (both, plus provenance), ``per_target.npz`` (:func:`~predzoo.evaluation.per_target.save_per_target`) and
    ``plots/*.png`` into ``run_dir``.
    """
    model, ckpt = load_model(run_dir)
    model.to(device)
    dataset = CacheDataset(test_cache)
    adapter, maps = scoring(source, dataset.config)
    scores = score(
        model,
        dataset,
        ckpt["run"]["seed"],
        adapter=adapter,
        maps=maps,
        device=device,
        batch_size=batch_size,
        progress=progress,
        plots=run_dir / "plots",
    )
    metrics, baseline = scores.metrics, scores.baseline
    save_per_target(run_dir / PER_TARGET, scores.accumulator.tokens, scores.accumulator.per_sample())
    (run_dir / "metrics.json").write_text(
        json.dumps(
            {
                "metrics": metrics,
                "constant_velocity": baseline,
                "best_epoch": ckpt["best_epoch"],
                "run": ckpt["run"],
                "model": ckpt["model_description"],
                "test_split": source.test,
                "dataroot": str(source.dataroot),
                "samples": len(dataset),
            },
            indent=1,
        )
    )
    return metrics, baseline
