"""`benchmarks/bench_real.py` keeps working: every stage runs on a prepared cache and reports its parts."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from predzoo.data.cache import prepare

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_real.py"


@pytest.fixture(scope="module")
def bench_real():
    spec = importlib.util.spec_from_file_location("bench_real", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def val_cache(fixture_root, adapter, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "val"
    prepare(adapter, "mini_val", out)
    return out


def test_every_stage_reports_its_step_and_parts(bench_real, val_cache, capsys):
    threads = torch.get_num_threads()
    try:
        bench_real.main(
            ["--cache", str(val_cache), "--samples", "20", "--rounds", "1", "--threads", "1", "--json"]
        )
    finally:
        torch.set_num_threads(threads)
    results = json.loads(capsys.readouterr().out)["results"]
    assert set(results) == {"finetune S=20", "pretrain S=20", "inference S=20", "encoder S=20"}
    for name in ("finetune S=20", "pretrain S=20"):
        assert {"encoder", "backward", "adam"} <= set(results[name])
        assert results[name]["step"] >= results[name]["backward"] > 0
    assert results["inference S=20"]["per_sample"] > 0
    encoder = results["encoder S=20"]
    assert encoder["step"] >= encoder["forward"] + encoder["backward"] - 1e-6
    assert "adam" not in encoder and "kmeans" not in encoder


def test_an_unknown_stage_is_refused(bench_real, val_cache, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_real.main(["--cache", str(val_cache), "--stages", "warmup"])
    assert exc.value.code == 2 and "invalid choice: 'warmup'" in capsys.readouterr().err
