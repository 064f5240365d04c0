"""The steps ``predzoo run`` and the leaderboard share: find or make the data, prepare caches, train,
evaluate. Each step is cached on disk, so a rerun only does what is missing.

Where things go: ``$PREDZOO_HOME`` (default ``./data``) holds SUMO-town dataroots and caches; a run's
outputs go under ``--out`` (default ``./runs``).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from predzoo.config import SceneConfig
from predzoo.data.cache import NUSCENES, default_scene, open_adapter, prepare, read_manifest

SUMO_VERSION = "v1.0-trainval"
#: the splits a run uses: train on ``train``, select on ``train_val``, report on ``val``
TRAIN_SPLIT, SELECT_SPLIT, TEST_SPLIT = "train", "train_val", "val"


def data_home() -> Path:
    return Path(os.environ.get("PREDZOO_HOME", "data"))


@dataclass(frozen=True)
class DataSource:
    """A dataroot, its table version, its split names and its dataset (``nuscenes`` or a plugin's name)."""

    dataroot: Path
    version: str
    train: str = TRAIN_SPLIT
    select: str = SELECT_SPLIT
    test: str = TEST_SPLIT
    dataset: str = NUSCENES

    @property
    def key(self) -> str:
        text = f"{self.dataroot.resolve()}|{self.version}"
        if self.dataset != NUSCENES:
            text += f"|{self.dataset}"
        return hashlib.sha256(text.encode()).hexdigest()[:10]

    def adapter(self, config: SceneConfig | None = None) -> Any:
        """The dataset plugin's adapter on this dataroot (None for nuScenes, read by the devkit)."""
        if self.dataset == NUSCENES:
            return None
        return open_adapter(self.dataroot, self.version, config or default_scene(self.dataset), self.dataset)


def sumo_town(
    preset: str = "quick",
    seed: int = 0,
    progress: Callable[[str, float], None] | None = None,
    dataset: str = NUSCENES,
) -> DataSource:
    """The SUMO-town dataroot of ``preset`` in ``dataset``'s format (simulated on first use, then reused):
    nuScenes' by default, or a dataset plugin's writer (``av2``)."""
    if dataset == NUSCENES:
        from predzoo.data.sumo_town import synthesize

        root = synthesize(
            data_home() / f"sumo-town-{preset}-seed{seed}", preset=preset, seed=seed, progress=progress
        )
        return DataSource(Path(root), SUMO_VERSION)
    from predzoo.registry import get_dataset_cls

    out = data_home() / f"sumo-town-{preset}-seed{seed}-{dataset}"
    root = get_dataset_cls(dataset).synthesize_sumo_town(out, preset, seed, progress)
    return DataSource(Path(root), SUMO_VERSION, dataset=dataset)


def cache_dir(source: DataSource, split: str, config: SceneConfig) -> Path:
    return data_home() / "cache" / f"{source.dataroot.name}-{source.key}" / f"{split}-{config.digest()}"


def prepared(
    source: DataSource,
    split: str,
    config: SceneConfig | None = None,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """The cache folder of ``split``, prepared (or finished) if needed, with the dataset's scene config."""
    config = config or default_scene(source.dataset)
    out = cache_dir(source, split, config)
    manifest = read_manifest(out) if out.exists() else None
    if not (manifest and manifest.get("complete")):
        prepare(
            source.dataroot,
            source.version,
            split,
            out,
            config=config,
            workers=workers,
            progress=progress,
            dataset=source.dataset,
        )
    return out
