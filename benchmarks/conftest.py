"""Benchmark inputs: the fixture dataroot by default, or any dataroot named by the environment.

``PREDZOO_BENCH_DATAROOT``/``PREDZOO_BENCH_VERSION``/``PREDZOO_BENCH_SPLIT`` point the preparation
benchmark at a larger dataroot (SUMO-town or real nuScenes).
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
