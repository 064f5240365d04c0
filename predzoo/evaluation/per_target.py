"""Per-target metric values of a scored run, kept beside ``metrics.json`` for paired comparisons.

A table cell is a mean over thousands of targets, and two rows differ by less than the spread between
targets; comparing them on the *same* targets (the leaderboard's paired intervals) needs each target's
value, not just the mean; and, as targets of one scene are not independent draws, each target's scene,
which the leaderboard clusters its intervals by. One compressed ``.npz`` per run: ``tokens`` (the
``instance_sample`` tokens), ``scenes`` (the dataset's :meth:`~predzoo.data.adapter.DatasetAdapter.scene_of`
each token) and one float32 array per metric in the same order, about 100 bytes a target.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

PER_TARGET = "per_target.npz"
#: the arrays of the file that are not metrics
NOT_METRICS = ("tokens", "scenes")


class PerTargetValues(NamedTuple):
    """One scored run's per-target values: tokens, metric → values, and each target's scene (None where
    the file predates scenes)."""

    tokens: np.ndarray
    values: Mapping[str, np.ndarray]
    scenes: np.ndarray | None = None


def save_per_target(
    path: Path, tokens: Sequence[str], values: Mapping[str, np.ndarray], scenes: Sequence[str] | None = None
) -> Path:
    """Write ``tokens``, their ``scenes`` and each metric's per-target values (float32), atomically
    (before ``metrics.json``)."""
    if scenes is not None and len(scenes) != len(tokens):
        raise ValueError(f"{len(scenes)} scenes for {len(tokens)} targets")
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    arrays = {k: np.asarray(v, np.float32) for k, v in values.items()}
    if scenes is not None:
        arrays["scenes"] = np.asarray(scenes, dtype=str)
    np.savez_compressed(tmp, tokens=np.asarray(tokens, dtype=str), **arrays)
    os.replace(tmp, path)
    return path


def load_per_target(path: Path) -> PerTargetValues | None:
    """The values of a ``per_target.npz``, or ``None`` when it is missing or unreadable (read without
    pickle: the file may come from anywhere)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            metrics = {k: data[k] for k in data.files if k not in NOT_METRICS}
            scenes = data["scenes"] if "scenes" in data.files else None
            return PerTargetValues(data["tokens"], metrics, scenes)
    except (OSError, ValueError, KeyError):
        return None
