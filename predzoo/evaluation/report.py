"""Score a finished run on the test split and write its report: ``metrics.json``, plots, the baseline."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import torch

from predzoo.checkpoints import load_model
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.evaluation.baselines import constant_velocity
from predzoo.evaluation.evaluate import predictions
from predzoo.evaluation.maps import EvalMaps
from predzoo.evaluation.metrics import MetricAccumulator, format_table
from predzoo.evaluation.per_target import PER_TARGET, save_per_target
from predzoo.pipeline import DataSource

PLOTS = 4

__all__ = ["evaluate_run", "format_table"]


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
    from predzoo.reports.plots import plot_sample

    model, ckpt = load_model(run_dir)
    model.to(device)
    dataset = CacheDataset(test_cache)
    loader = make_loader(dataset, batch_size)
    adapter = source.adapter(dataset.config)
    maps = (adapter and adapter.eval_maps()) or EvalMaps(source.dataroot, dataset.config)
    hz = dataset.config.frequency_hz
    acc, base = MetricAccumulator(maps=maps, frequency_hz=hz), MetricAccumulator(maps=maps, frequency_hz=hz)
    # the dataset's own benchmark metrics (AV2: minFDE_6, brier-minFDE_6, …), computed by its package
    bench = [adapter.benchmark_metrics(), adapter.benchmark_metrics()] if adapter else [None, None]
    plots = run_dir / "plots"
    plots.mkdir(exist_ok=True)
    seed = ckpt["run"]["seed"]
    done = 0
    for i, (batch, pred) in enumerate(predictions(model, loader, seed=seed, device=device)):
        cv = constant_velocity(batch, dt=1.0 / hz)
        acc.update(pred, batch)
        base.update(cv, batch)
        for accumulator, p in zip(bench, (pred, cv), strict=True):
            if accumulator is not None:
                accumulator.update(p, batch)
        if i == 0:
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
    metrics, baseline = acc.compute(), base.compute()
    for accumulator, out in zip(bench, (metrics, baseline), strict=True):
        if accumulator is not None:
            out.update(accumulator.compute())
    save_per_target(run_dir / PER_TARGET, acc.tokens, acc.per_sample())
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
