"""Model cost on the CPU: one PGP training step and one inference step at batch 32.

Run: ``python -m pytest benchmarks/bench_model.py --benchmark-enable -q`` (targets: a training step
≤ 300 ms; inference ≤ 5 ms per sample at batch 32). Setting: encoder ``gat2``, decoder ``pgp`` with the
paper's 1000 traversal samples, horizon 15 and K = 10 modes, on :func:`predzoo.testing.random_batch_samples`
scenes (8 lane nodes, 6 agents each). ``PREDZOO_BENCH_DEPTH`` deepens the synthetic lane tree
(depth 5 → 32 nodes per scene) to see how the cost grows with the graph. Real SUMO-town and nuScenes
graphs are larger (~90 nodes): ``bench_real.py`` times those, per component, from a prepared cache.
"""

from __future__ import annotations

import os

import pytest
import torch

from predzoo.data.batch import collate
from predzoo.registry import build_predictor
from predzoo.testing import random_batch_samples

BATCH = 32


@pytest.fixture(scope="module")
def batch():
    depth = int(os.environ.get("PREDZOO_BENCH_DEPTH", "3"))
    return collate(random_batch_samples(0, BATCH, depth=depth))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_predictor("gat2", "pgp")


def _info(benchmark, model, batch, per_sample: bool) -> None:
    benchmark.extra_info.update(
        parameters=model.num_parameters(),
        batch=batch.size,
        nodes=batch.max_nodes,
        samples=model.decoder.num_samples(),
        modes=model.decoder.config.num_modes,
        threads=torch.get_num_threads(),
    )
    if per_sample and benchmark.stats:
        benchmark.extra_info["median_ms_per_sample"] = benchmark.stats.stats.median * 1000 / batch.size


@pytest.mark.parametrize("stage", ["finetune", "pretrain"])
def test_pgp_training_step(benchmark, model, batch, stage):
    """Forward, losses, backward and an Adam step; ``finetune`` samples traversals, ``pretrain`` does not."""
    model.train().set_stage(stage)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    step = iter(range(10**9))

    def train_step() -> float:
        pred = model(batch, generator=torch.Generator().manual_seed(next(step)))
        loss = model.loss(batch, pred)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    loss = benchmark.pedantic(train_step, rounds=10, warmup_rounds=2)
    assert torch.isfinite(torch.tensor(loss))
    _info(benchmark, model, batch, per_sample=False)
    model.set_stage("finetune")


def test_pgp_inference(benchmark, model, batch):
    """``Predictor.predict``: encoder, policy roll-outs, route attention, decoding and K-means."""
    step = iter(range(10**9))
    pred = benchmark.pedantic(
        lambda: model.predict(batch, generator=torch.Generator().manual_seed(next(step))),
        rounds=10,
        warmup_rounds=2,
    )
    assert pred.traj.shape == (BATCH, 10, 12, 2)
    _info(benchmark, model, batch, per_sample=True)
