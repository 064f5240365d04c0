"""The steps ``predzoo run`` and the leaderboard share: find or make the data, prepare caches, train,
score the finished run. Each step is cached on disk, so a rerun only does what is missing.

Where things go: ``$PREDZOO_HOME`` (default ``./data``) holds SUMO-town dataroots and caches; a run's
outputs go under ``--out`` (default ``./runs``).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from predzoo.data.adapter import DEFAULT_DATASET, DatasetAdapter
from predzoo.data.cache import prepare
from predzoo.data.manifest import read_manifest
from predzoo.registry import get_dataset_cls, open_dataset
from predzoo.scene_config import SceneConfig

SUMO_VERSION = "v1.0-trainval"
#: the splits a run uses: train on ``train``, select on ``train_val``, report on ``val``
TRAIN_SPLIT, SELECT_SPLIT, TEST_SPLIT = "train", "train_val", "val"
#: sample plots a scored run gets (the first batch's first targets)
PLOTS = 4


def data_home() -> Path:
    return Path(os.environ.get("PREDZOO_HOME", "data"))


@dataclass(frozen=True)
class DataSource:
    """A dataroot, its table version, its split names and its dataset (a dataset plugin's name)."""

    dataroot: Path
    version: str
    train: str = TRAIN_SPLIT
    select: str = SELECT_SPLIT
    test: str = TEST_SPLIT
    dataset: str = DEFAULT_DATASET

    @property
    def key(self) -> str:
        text = f"{self.dataroot.resolve()}|{self.version}"
        tag = get_dataset_cls(self.dataset).key_tag()
        if tag is not None:
            text += f"|{tag}"
        return hashlib.sha256(text.encode()).hexdigest()[:10]

    def scene(self) -> SceneConfig:
        """The dataset's own scene config (frequency, history, horizon), which its caches are built with."""
        return get_dataset_cls(self.dataset).default_scene()

    def adapter(self, config: SceneConfig | None = None) -> DatasetAdapter:
        """The dataset plugin's adapter on this dataroot."""
        return open_dataset(self.dataset, self.dataroot, version=self.version, scene=config or self.scene())


def sumo_town(
    preset: str = "quick",
    seed: int = 0,
    progress: Callable[[str, float], None] | None = None,
    dataset: str = DEFAULT_DATASET,
) -> DataSource:
    """The SUMO-town dataroot of ``preset`` in ``dataset``'s format (simulated on first use, then reused),
    written by the dataset plugin's own writer."""
    cls = get_dataset_cls(dataset)
    tag = cls.key_tag()
    out = data_home() / (f"sumo-town-{preset}-seed{seed}" + (f"-{tag}" if tag else ""))
    root = cls.synthesize_sumo_town(out, preset, seed, progress)
    return DataSource(Path(root), SUMO_VERSION, dataset=dataset)


def cache_dir(source: DataSource, split: str, config: SceneConfig) -> Path:
    return data_home() / "cache" / f"{source.dataroot.name}-{source.key}" / f"{split}-{config.digest()}"


def ensure_cache(
    source: DataSource,
    split: str,
    config: SceneConfig | None = None,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """The cache folder of ``split``, prepared (or finished) if needed, with the dataset's scene config."""
    config = config or source.scene()
    out = cache_dir(source, split, config)
    manifest = read_manifest(out) if out.exists() else None
    if not (manifest and manifest.get("complete")):
        prepare(source.adapter(config), split, out, workers=workers, progress=progress, release=True)
    return out


def scoring_maps(source: DataSource, config: SceneConfig) -> tuple[DatasetAdapter, Any]:
    """The adapter that scores ``source``'s caches (its benchmark metrics) and its off-road/lane maps."""
    adapter = source.adapter(config)
    return adapter, adapter.eval_maps()


def score_run(
    run_dir: Path,
    test_cache: Path,
    source: DataSource,
    device: str | torch.device = "cpu",
    progress: Callable[[int, int], None] | None = None,
    batch_size: int = 32,
) -> tuple[dict[str, float], dict[str, float]]:
    """Metrics of the run's best checkpoint and of the constant-velocity baseline on ``test_cache``.

    Writes ``metrics.json`` (both, plus provenance), ``per_target.npz``
    (:func:`~predzoo.evaluation.per_target.save_per_target`) and ``plots/*.png`` into ``run_dir``.
    """
    from predzoo.checkpoints import load_model
    from predzoo.data.dataset import CacheDataset
    from predzoo.evaluation.metrics import json_metrics
    from predzoo.evaluation.per_target import PER_TARGET, save_per_target
    from predzoo.evaluation.scoring import score
    from predzoo.plots import plot_first_samples

    model, ckpt = load_model(run_dir)
    model.to(device)
    dataset = CacheDataset(test_cache)
    adapter, maps = scoring_maps(source, dataset.config)
    plots = run_dir / "plots"
    scores = score(
        model,
        dataset,
        ckpt["run"]["seed"],
        adapter=adapter,
        maps=maps,
        device=device,
        batch_size=batch_size,
        progress=progress,
        on_first_batch=lambda batch, pred: plot_first_samples(batch, pred, plots, model.decoder.name, PLOTS),
    )
    metrics, baseline = scores.metrics, scores.baseline
    tokens = scores.accumulator.tokens
    save_per_target(run_dir / PER_TARGET, tokens, scores.accumulator.per_sample(), adapter.scene_of(tokens))
    (run_dir / "metrics.json").write_text(
        json.dumps(
            {
                "metrics": json_metrics(metrics),
                "constant_velocity": json_metrics(baseline),
                "best_epoch": ckpt["best_epoch"],
                "run": ckpt["run"],
                "model": ckpt["model_description"],
                "test_split": source.test,
                "dataroot": str(source.dataroot),
                "samples": len(dataset),
            },
            indent=1,
            allow_nan=False,
        )
    )
    return metrics, baseline
