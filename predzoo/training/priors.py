"""What a head learns from the training split before training (anchors, trajectory sets, intention
points), fitted once and cached beside the training cache.

The file is keyed by the digest of everything the fit depends on (the cache's manifest key, the targets
used, the decoder's name and config, the seed), so a second run with the same recipe reads it instead of
fitting again, and a changed recipe never reads a stale one. It is a ``.npz`` read without pickle; one
that does not open or does not fit the decoder's buffers is fitted again (and rewritten where the folder
allows). What the decoder then holds travels in its checkpoints as buffers.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path

import numpy as np

from predzoo.data.dataset import CacheDataset
from predzoo.data.shards import atomic_write
from predzoo.errors import StorageError
from predzoo.model.base import Decoder
from predzoo.options import config_dict

PRIORS_DIR = "priors"


def training_futures(train_set: CacheDataset, count: int, mirrored: bool = False) -> np.ndarray:
    """(count, F, 2) float32 ground-truth futures of the first ``count`` training targets as stored, and
    with ``mirrored`` their mirror images (x → −x) after them, (2 count, F, 2): a head trained with flips
    sees both, so its anchors should cover both."""
    if count <= 0:
        raise ValueError("no training targets to fit priors on")
    plain = CacheDataset(train_set.cache_dir, verify=False)  # flips are added here, not drawn at random
    futures = np.stack([np.asarray(plain[i].target_future, np.float32) for i in range(count)])
    if mirrored:
        futures = np.concatenate([futures, futures * np.array([-1.0, 1.0], np.float32)])
    return futures


def priors_digest(decoder: Decoder, train_set: CacheDataset, count: int, seed: int) -> str:
    """The digest that names a fitted prior: cache key, target count, mirroring, decoder name and
    config, seed."""
    recipe = {
        "cache": train_set.manifest["key"],
        "targets": count,
        "mirrored": train_set.flip_prob > 0,
        "decoder": decoder.name,
        "config": config_dict(decoder.config),
        "seed": seed,
    }
    return hashlib.sha256(json.dumps(recipe, sort_keys=True, default=str).encode()).hexdigest()[:20]


def fit_training_priors(decoder: Decoder, train_set: CacheDataset, count: int, seed: int) -> Path | None:
    """Fit ``decoder``'s priors on the first ``count`` training targets, with their mirror images where
    training flips samples (or read them back from an earlier fit of the same recipe), and set them on
    ``decoder``. Returns the cached file, or None where the
    cache folder is read-only (the priors are then set, not stored)."""
    path = (
        train_set.cache_dir
        / PRIORS_DIR
        / f"{decoder.name}-{priors_digest(decoder, train_set, count, seed)}.npz"
    )
    cached = _read(path)
    if cached is not None:
        try:
            decoder.set_priors(cached)
            return path
        except ValueError:
            pass  # written for other shapes: fit again below
    priors = decoder.fit_priors(training_futures(train_set, count, train_set.flip_prob > 0), seed=seed)
    decoder.set_priors(priors)
    try:
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        with atomic_write(path, tmp, "fitted priors"), tmp.open("wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in priors.items()})
    except (OSError, StorageError):  # a read-only cache: the priors are set, just not kept
        return None
    return path


def _read(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file() or path.is_symlink():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        return None
