"""Generators derived from a run's seed, so no result depends on global RNG state."""

from __future__ import annotations

import numpy as np
import torch

#: the "epoch" evaluation draws use, distinct from every training epoch
EVAL_EPOCH = 1 << 30


def step_generator(seed: int, epoch: int, step: int, rank: int = 0) -> torch.Generator:
    """The generator of one forward pass; a pure function of its arguments."""
    mixed = np.random.SeedSequence([seed, epoch, step, rank]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(mixed) & ((1 << 63) - 1))
