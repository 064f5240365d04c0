"""Generators derived from a run's seed, so no result depends on global RNG state."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import ParamSpec, TypeVar

import numpy as np
import torch

P = ParamSpec("P")
R = TypeVar("R")

#: the "epoch" evaluation draws use, distinct from every training epoch
EVAL_EPOCH = 1 << 30


def step_generator(seed: int, epoch: int, step: int, rank: int = 0) -> torch.Generator:
    """The generator of one forward pass; a pure function of its arguments."""
    mixed = np.random.SeedSequence([seed, epoch, step, rank]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(mixed) & ((1 << 63) - 1))


@contextmanager
def deterministic_kernels(device: str | torch.device = "cpu") -> Iterator[None]:
    """Within: torch's deterministic CPU kernels (the previous setting is restored after).

    Why: the backward of advanced indexing (``h[idx]``, used throughout the encoder and the decoders)
    is ``index_put_(..., accumulate=True)``, which on the CPU, with more than one thread and at least
    32,768 elements, adds into the gradient with *atomic* float adds from every thread
    (``aten/src/ATen/native/cpu/IndexKernel.cpp``): the order of the additions, and so the low bits of
    the gradient, depend on how the threads are scheduled, i.e. on the load of the machine. Two copies
    of one run side by side then drift apart after a few hundred steps. Deterministic mode takes the
    serial loop instead (and is faster there: the atomic adds contend for a few cache lines). CUDA
    keeps its own setting: its deterministic kernels are slower and need ``CUBLAS_WORKSPACE_CONFIG``.

    Deterministic mode also fills every new uninitialised tensor with NaN by default
    (``torch.utils.deterministic.fill_uninitialized_memory``), a debugging aid against reading memory
    never written. predzoo writes every tensor it allocates before reading it, so the fill is turned
    off here: it wrote each of the decoders' and the GRU scan's buffers once more (about 3 % of an
    inference at S = 1000), and results are the same bits either way.
    """
    if torch.device(device).type != "cpu":
        yield
        return
    before = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
        torch.utils.deterministic.fill_uninitialized_memory,
    )
    torch.use_deterministic_algorithms(True, warn_only=True)
    torch.utils.deterministic.fill_uninitialized_memory = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
        torch.utils.deterministic.fill_uninitialized_memory = before[2]


def on_deterministic_kernels(fn: Callable[P, R]) -> Callable[P, R]:
    """Run ``fn`` inside :func:`deterministic_kernels` for its ``device`` keyword (default CPU)."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        with deterministic_kernels(kwargs.get("device", "cpu")):  # type: ignore[arg-type]
            return fn(*args, **kwargs)

    return wrapper
