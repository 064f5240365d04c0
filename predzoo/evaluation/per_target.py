"""Per-target metric values of a scored run, kept beside ``metrics.json`` for paired comparisons.

A table cell is a mean over thousands of targets, and two rows differ by less than the spread between
targets; comparing them on the *same* targets (the leaderboard's paired intervals) needs each target's
value, not just the mean. One compressed ``.npz`` per run: ``tokens`` (the ``instance_sample`` tokens)
and one float32 array per metric in the same order, about 60 bytes a target.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

PER_TARGET = "per_target.npz"


def save_per_target(path: Path, tokens: list[str], values: dict[str, np.ndarray]) -> Path:
    """Write ``tokens`` and each metric's per-target values (float32), atomically (before ``metrics.json``)."""
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    arrays = {k: np.asarray(v, np.float32) for k, v in values.items()}
    np.savez_compressed(tmp, tokens=np.asarray(tokens, dtype=str), **arrays)
    os.replace(tmp, path)
    return path


def load_per_target(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
    """(tokens, metric → values) of a ``per_target.npz``, or ``None`` when it is missing or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return data["tokens"], {k: data[k] for k in data.files if k != "tokens"}
    except (OSError, ValueError, KeyError):
        return None
