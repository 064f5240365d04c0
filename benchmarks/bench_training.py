"""Training throughput (1 and 2 processes), evaluation cost per sample, and memory over epochs.

Run: ``python -m pytest benchmarks/bench_training.py --benchmark-enable -q -s``. Uses the fixture
dataroot (or ``PREDZOO_BENCH_DATAROOT``); the figures are per sample, so the data size matters little.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import pytest

from predzoo.checkpoints import build_model
from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.data.cache import prepare
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.evaluation.baselines import constant_velocity
from predzoo.evaluation.evaluate import predictions
from predzoo.evaluation.metrics import MetricAccumulator
from predzoo.registry import open_dataset
from predzoo.run_config import RunConfig
from predzoo.training.trainer import train

pytestmark = pytest.mark.slow  # whole training runs, one of them on two processes

RUN = RunConfig(pretrain_epochs=1, finetune_epochs=4, batch_size=32, train_limit=2048, val_limit=256)


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.fixture(scope="module")
def caches(bench_dataroot, tmp_path_factory):
    root, version, split = bench_dataroot
    out = tmp_path_factory.mktemp("bench-cache")
    val_split = "mini_val" if split == "mini_train" else "train_val"
    prepare(open_dataset(DEFAULT_DATASET, root, version=version), split, out / "train", limit=RUN.train_limit)
    prepare(open_dataset(DEFAULT_DATASET, root, version=version), val_split, out / "val", limit=RUN.val_limit)
    return out / "train", out / "val", root, version


def test_training_single_process(benchmark, caches, tmp_path):
    rss: list[float] = []

    def run():
        out = tmp_path / f"single-{len(rss)}"
        return train(
            RUN, caches[0], caches[1], out, on_event=lambda e: e["event"] == "epoch" and rss.append(rss_mb())
        )

    result = benchmark.pedantic(run, rounds=1, iterations=1)
    samples = min(RUN.train_limit, len(CacheDataset(caches[0], verify=False)))
    log = [json.loads(line) for line in (result.out_dir / "log.jsonl").read_text().splitlines()]
    assert len(log) == len(rss) > 0 and all(r["train_seconds"] > 0 for r in log)  # a line per epoch
    benchmark.extra_info.update(
        samples_per_s=[samples / r["train_seconds"] for r in log],
        rss_mb_after_each_epoch=rss,
    )


def test_training_two_processes(benchmark, caches, tmp_path):
    def run():
        out = tmp_path / "ddp"
        cmd = [
            sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29531",
            "-m", "predzoo", "train", "--budget", "quick", "--num-samples", "1000", "--pretrain-epochs", "1", "--finetune-epochs", "4",
            "--train-cache", str(caches[0]), "--val-cache", str(caches[1]), "--out", str(out),
        ]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        subprocess.run(cmd, check=True, env=env, capture_output=True)
        return out

    out = benchmark.pedantic(run, rounds=1, iterations=1)
    samples = len(CacheDataset(caches[0], verify=False))
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    epochs = [r["epoch"] for r in log]
    assert 0 < len(epochs) <= 1 + 4 and len(set(epochs)) == len(epochs), "only rank 0 writes the log"
    benchmark.extra_info.update(samples_per_s=[samples / r["train_seconds"] for r in log])


def test_evaluation_per_sample(benchmark, caches):
    model = build_model(RUN)
    dataset = CacheDataset(caches[1])
    maps = open_dataset(DEFAULT_DATASET, caches[2], version=caches[3], scene=dataset.config).eval_maps()
    loader = make_loader(dataset, 32)

    def run():
        acc = MetricAccumulator(maps=maps)
        t0 = time.perf_counter()
        for batch, pred in predictions(model, loader):
            acc.update(pred, batch)
            acc.update(constant_velocity(batch), batch)
        return time.perf_counter() - t0, acc

    seconds, acc = benchmark.pedantic(run, rounds=2, iterations=1)
    assert seconds > 0 and math.isfinite(acc.compute()["minADE_10"])
    benchmark.extra_info.update(ms_per_sample=seconds / len(dataset) * 1e3, samples=len(dataset))
