"""Benchmark inputs: the fixture dataroot by default, or any dataroot named by the environment.

``PREDZOO_BENCH_DATAROOT``/``PREDZOO_BENCH_VERSION``/``PREDZOO_BENCH_SPLIT`` point the preparation
benchmark at a larger dataroot (SUMO-town or real nuScenes), and ``PREDZOO_BENCH_CACHE`` the batch
benchmarks at a prepared cache (the figures in docs/performance.md use SUMO-town quick ``val``). Without
them every benchmark runs on the fixture, which is how the test suite runs each once
(``--benchmark-disable``) so that none rots: the figures then mean nothing, the assertions still hold.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from predzoo.synth.fixture import VERSION, write_fixture


@pytest.fixture(scope="session")
def bench_dataroot(tmp_path_factory) -> tuple[Path, str, str]:
    root = os.environ.get("PREDZOO_BENCH_DATAROOT")
    if root:
        return (
            Path(root),
            os.environ.get("PREDZOO_BENCH_VERSION", "v1.0-trainval"),
            os.environ.get("PREDZOO_BENCH_SPLIT", "train"),
        )
    return write_fixture(tmp_path_factory.mktemp("bench") / "fixture"), VERSION, "mini_train"


@pytest.fixture(scope="session")
def bench_cache(tmp_path_factory) -> Path:
    """``PREDZOO_BENCH_CACHE``, else the fixture's ``mini_val`` prepared once."""
    cache = os.environ.get("PREDZOO_BENCH_CACHE")
    if cache:
        return Path(cache)
    from predzoo.data.adapter import DEFAULT_DATASET
    from predzoo.data.cache import prepare
    from predzoo.registry import open_dataset

    root = write_fixture(tmp_path_factory.mktemp("bench-cache") / "fixture")
    out = root.parent / "val"
    prepare(open_dataset(DEFAULT_DATASET, root, version=VERSION), "mini_val", out)
    return out
