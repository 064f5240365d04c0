"""Preparation cost: milliseconds per sample after the per-map precompute, bytes per sample, peak memory.

Run: ``python -m pytest benchmarks/bench_prepare.py --benchmark-enable -q`` (targets: ≤ 20 ms per sample on
one core, ≤ 50 KB of cache per sample, peak memory bounded by the map and the shard size).
"""

from __future__ import annotations

import resource
import time

import pytest
from predzoo_plugins.datasets.nuscenes.adapter import NuScenesAdapter, SkipSample

from predzoo.data.cache import prepare


@pytest.fixture(scope="module")
def loaded(bench_dataroot):
    root, version, split = bench_dataroot
    t0 = time.perf_counter()
    adapter = NuScenesAdapter(root, version)
    tokens = adapter.split_tokens(split)[:2000]
    load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for name in adapter.maps_of(tokens):
        adapter.lane_graph(name)
    return adapter, tokens, load_s, time.perf_counter() - t0


def test_build_per_sample(benchmark, loaded):
    adapter, tokens, load_s, map_s = loaded
    sample_count = min(len(tokens), 200)

    def build_all() -> int:
        built = 0
        for token in tokens[:sample_count]:
            try:
                adapter.build(token)
                built += 1
            except SkipSample:
                pass
        return built

    built = benchmark.pedantic(build_all, rounds=3, iterations=1)
    assert built > 0
    if benchmark.stats is None:  # --benchmark-disable: nothing was timed
        return
    per_sample_ms = benchmark.stats.stats.median / sample_count * 1e3
    benchmark.extra_info.update(
        samples=sample_count, built=built, per_sample_ms=per_sample_ms, load_s=load_s, map_precompute_s=map_s
    )


def test_prepare_bytes_and_memory(benchmark, loaded, bench_dataroot, tmp_path):
    adapter, tokens, _, _ = loaded
    _, _, split = bench_dataroot
    out = tmp_path / "cache"

    def run():
        for p in out.glob("*"):
            p.unlink()
        return prepare(adapter, split, out, workers=2, limit=len(tokens))

    summary = benchmark.pedantic(run, rounds=1, iterations=1)
    peak_parent = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    benchmark.extra_info.update(
        samples=summary.written,
        bytes_per_sample=summary.bytes_per_sample,
        peak_rss_parent_mb=peak_parent,
        peak_rss_worker_mb=peak_child,
        wall_per_sample_ms=summary.seconds / max(summary.written, 1) * 1e3,
    )
    assert summary.bytes_per_sample < 50 * 1024
