"""A ``torch.utils.data.Dataset`` over a prepared cache, and the DataLoader that batches it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from predzoo.data.batch import collate, flip_horizontal
from predzoo.data.manifest import MANIFEST, read_manifest
from predzoo.data.shards import ShardReader, file_digest
from predzoo.errors import CacheError
from predzoo.scene_config import SceneConfig
from predzoo.schema import SceneSample


class CacheDataset(Dataset):
    """Samples of one prepared split, memory-mapped from its shards.

    :param cache_dir: a folder written by :func:`predzoo.data.cache.prepare`.
    :param flip_prob: probability of mirroring a sample (x → −x), a training augmentation; the flip is
        drawn from ``(seed, epoch, index)`` so a run is reproducible.
    :param verify: check every shard's digest against the manifest on opening.
    """

    def __init__(
        self, cache_dir: str | Path, flip_prob: float = 0.0, seed: int = 0, verify: bool = True
    ) -> None:
        self.cache_dir = Path(cache_dir)
        manifest = read_manifest(self.cache_dir)
        if manifest is None:
            raise CacheError(f"{self.cache_dir} holds no manifest: run `predzoo data prepare` first")
        if not manifest.get("complete"):
            raise CacheError(
                f"{self.cache_dir} is incomplete (interrupted prepare?): run prepare again to finish it"
            )
        self.manifest = manifest
        try:
            self.config = SceneConfig.from_dict(manifest["config"])
        except (TypeError, ValueError) as exc:
            raise CacheError(
                f"{self.cache_dir / MANIFEST} holds a scene config this predzoo does not know ({exc}); "
                "prepare the cache again"
            ) from None
        self.readers: list[ShardReader] = []
        for name in sorted(manifest["shards"]):
            entry = manifest["shards"][name]
            path = self.cache_dir / name
            if not path.is_file():
                raise CacheError(f"shard {path} is missing: run `predzoo data prepare` again")
            if verify and (path.stat().st_size != entry["bytes"] or file_digest(path) != entry["digest"]):
                raise CacheError(
                    f"shard {path} does not match its manifest digest (corrupt): run prepare again"
                )
            reader = ShardReader(path)
            if len(reader):
                self.readers.append(reader)
        self.bounds = np.cumsum([0] + [len(r) for r in self.readers])
        self.flip_prob = flip_prob
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return int(self.bounds[-1])

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw (call once per epoch, as with ``DistributedSampler``)."""
        self.epoch = epoch

    def __getitem__(self, index: int) -> SceneSample:
        if not 0 <= index < len(self):
            raise IndexError(index)
        shard = int(np.searchsorted(self.bounds, index, side="right") - 1)
        sample = self.readers[shard][index - int(self.bounds[shard])]
        if self.flip_prob > 0:
            draw = np.random.default_rng((self.seed, self.epoch, index)).random()
            if draw < self.flip_prob:
                sample = flip_horizontal(sample)
        return sample


def make_loader(
    dataset: Dataset,
    batch_size: int = 32,
    shuffle: bool = False,
    seed: int = 0,
    num_workers: int = 0,
    sampler: torch.utils.data.Sampler | None = None,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader with predzoo's collate and a seeded shuffle.

    ``pin_memory`` (for a CUDA model) collates into page-locked memory (:meth:`Batch.pin_memory`), so
    that ``Batch.to(device)``'s non-blocking copies overlap the previous step's kernels.
    """
    generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        collate_fn=collate,
        num_workers=num_workers,
        generator=generator,
        persistent_workers=num_workers > 0,
        pin_memory=pin_memory,
    )
