"""The prediction heads side by side: one training step and one inference step of every head on the gat2
encoder, on the first 32 targets of a prepared cache (SUMO-town quick val: real-sized lane graphs).

Run (one process, so the heads share the machine's state; report the per-sample figures as ratios to
PGP's, measured in the same run)::

    PREDZOO_BENCH_CACHE=<cache> python -m pytest benchmarks/bench_heads.py --benchmark-enable -q \\
        --benchmark-columns=median,iqr --benchmark-sort=name

Each head is its registry preset (PGP with the paper's 200 training and 1000 inference samples). Heads
that learn priors fit them first on the cache's own futures, so what is timed is the fitted head (a
CoverNet's logit layer, for one, grows with its set). ``extra_info`` has the decoder's parameter count and
the median milliseconds per sample.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from predzoo.data.batch import collate
from predzoo.data.dataset import CacheDataset
from predzoo.model import Predictor
from predzoo.registry import build_predictor

BATCH = 32
HEADS = ("pgp", "mtp", "multipath", "covernet", "mtr")


@pytest.fixture(scope="module")
def cache(bench_cache: Path) -> CacheDataset:
    return CacheDataset(bench_cache)


@pytest.fixture(scope="module")
def batch(cache: CacheDataset) -> Any:
    return collate([cache[i] for i in range(min(BATCH, len(cache)))])


def fitted(head: str, cache: CacheDataset) -> Predictor:
    torch.manual_seed(0)
    model = build_predictor("gat2", head)
    if model.decoder.learns_priors:
        futures = np.stack([np.asarray(cache[i].target_future, np.float32) for i in range(len(cache))])
        model.decoder.set_priors(model.decoder.fit_priors(futures, seed=0))
    return model


def _info(benchmark: Any, model: Predictor, per_sample: bool) -> None:
    benchmark.extra_info.update(
        decoder_parameters=sum(p.numel() for p in model.decoder.parameters() if p.requires_grad),
        threads=torch.get_num_threads(),
    )
    if per_sample and benchmark.stats:
        benchmark.extra_info["median_ms_per_sample"] = benchmark.stats.stats.median * 1000 / BATCH


@pytest.mark.parametrize("head", HEADS)
def test_training_step(benchmark: Any, head: str, cache: CacheDataset, batch: Any) -> None:
    """Forward, losses, backward and an Adam step (PGP in its fine-tuning stage, with traversals)."""
    model = fitted(head, cache).train()
    model.set_stage("finetune")
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    step = iter(range(10**9))

    def train_step() -> float:
        pred = model(batch, generator=torch.Generator().manual_seed(next(step)))
        loss = model.loss(batch, pred)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    loss = benchmark.pedantic(train_step, rounds=7, warmup_rounds=1)
    assert np.isfinite(loss)
    _info(benchmark, model, per_sample=True)


@pytest.mark.parametrize("head", HEADS)
def test_inference(benchmark: Any, head: str, cache: CacheDataset, batch: Any) -> None:
    """``Predictor.predict``: the encoder and the head, K = 10 modes out."""
    model = fitted(head, cache).eval()
    step = iter(range(10**9))
    pred = benchmark.pedantic(
        lambda: model.predict(batch, generator=torch.Generator().manual_seed(next(step))),
        rounds=7,
        warmup_rounds=1,
    )
    assert pred.traj.shape[1] == 10 and torch.isfinite(pred.traj).all()
    _info(benchmark, model, per_sample=True)
