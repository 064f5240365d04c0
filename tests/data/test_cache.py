"""``prepare``: one pass, resumable, rebuilt on a config change, corruption detected; the Dataset over it."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from predzoo.cli import main
from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.data.cache import prepare
from predzoo.data.dataset import CacheDataset, make_loader
from predzoo.data.manifest import MANIFEST
from predzoo.errors import CacheError
from predzoo.registry import open_dataset
from predzoo.scene_config import SceneConfig
from predzoo.schema import ARRAY_FIELDS
from predzoo.synth.fixture import VERSION


@pytest.fixture(scope="module")
def cache(fixture_root, adapter, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "mini_train"
    summary = prepare(adapter, "mini_train", out, shard_size=32)
    return out, summary


def test_prepare_writes_every_target_once_with_a_manifest(cache, adapter):
    out, summary = cache
    tokens = adapter.split_tokens("mini_train")
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["complete"] and manifest["num_targets"] == len(tokens)
    assert summary.written + sum(summary.skipped.values()) == len(tokens)
    assert summary.written == len(tokens)  # the fixture's targets all have a lane and a full future
    assert len(list(out.glob("shard-*.bin"))) == -(-len(tokens) // 32)
    assert summary.notes["agent_motion_filled_track_start"] > 0  # agents on their first annotation
    assert not any("time_gap" in k or "non_finite" in k for k in summary.notes)  # a clean dataroot
    ds = CacheDataset(out)
    assert len(ds) == summary.written
    assert [ds[i].token for i in range(len(ds))] == tokens
    assert summary.bytes_per_sample < 50 * 1024


def test_cached_samples_equal_freshly_built_ones(cache, adapter):
    out, _ = cache
    ds = CacheDataset(out)
    for i in (0, 17, len(ds) - 1):
        fresh, _ = adapter.build(ds[i].token)
        for name in ARRAY_FIELDS:
            np.testing.assert_array_equal(getattr(ds[i], name), getattr(fresh, name), err_msg=name)


def test_rerun_reuses_config_change_rebuilds(cache, fixture_root, adapter):
    out, _ = cache
    again = prepare(adapter, "mini_train", out, shard_size=32)
    assert again.shards_built == 0 and again.shards_reused == len(list(out.glob("shard-*.bin")))
    other = tmp = out.parent / "other"
    prepare(adapter, "mini_train", tmp, shard_size=32)
    changed = SceneConfig(proximal_dist=3.0)
    rebuilt = prepare(
        open_dataset(DEFAULT_DATASET, fixture_root, version=VERSION, scene=changed),
        "mini_train",
        other,
        shard_size=32,
    )
    assert rebuilt.shards_reused == 0 and rebuilt.shards_built > 0
    assert CacheDataset(other).config == changed


def test_corrupt_shard_is_detected_and_rebuilt(tmp_path, fixture_root, adapter):
    out = tmp_path / "c"
    prepare(adapter, "mini_train", out, shard_size=32)
    shard = sorted(out.glob("shard-*.bin"))[1]
    data = bytearray(shard.read_bytes())
    data[-10] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="corrupt"):
        CacheDataset(out)
    fixed = prepare(adapter, "mini_train", out, shard_size=32)
    assert fixed.shards_built == 1
    CacheDataset(out)


def test_interrupted_prepare_resumes_without_redoing_finished_shards(tmp_path, fixture_root, adapter):
    out = tmp_path / "c"
    calls = []

    def stop_after_first_shard(done: int, total: int) -> None:
        calls.append(done)
        if done >= 32:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        prepare(adapter, "mini_train", out, shard_size=32, progress=stop_after_first_shard)
    with pytest.raises(CacheError, match="incomplete"):
        CacheDataset(out)
    resumed = prepare(adapter, "mini_train", out, shard_size=32)
    assert resumed.shards_reused == 1 and resumed.shards_built == len(list(out.glob("shard-*.bin"))) - 1
    assert len(CacheDataset(out)) == resumed.written


def test_two_workers_write_the_same_bytes_as_one(tmp_path, fixture_root, adapter, cache):
    out, _ = cache
    two = tmp_path / "two"
    prepare(adapter, "mini_train", two, shard_size=32, workers=2)
    for shard in sorted(out.glob("shard-*.bin")):
        assert (two / shard.name).read_bytes() == shard.read_bytes()


def test_skipped_targets_are_counted_by_reason(tmp_path, fixture_root):
    behind = SceneConfig(extent=(60.0, 80.0, -20.0, -10.0))
    summary = prepare(
        open_dataset(DEFAULT_DATASET, fixture_root, version=VERSION, scene=behind),
        "mini_val",
        tmp_path / "c",
        shard_size=32,
    )
    assert summary.written == 0 and summary.skipped["no_lane"] > 0
    manifest = json.loads((tmp_path / "c" / MANIFEST).read_text())
    assert (
        sum(s["skipped"].get("no_lane", 0) for s in manifest["shards"].values()) == summary.skipped["no_lane"]
    )


def test_loader_batches_and_flip_is_seeded(cache):
    out, _ = cache
    ds = CacheDataset(out, flip_prob=0.5, seed=1)
    batch = next(iter(make_loader(ds, batch_size=8, shuffle=True, seed=0)))
    assert batch.size == 8 and batch.node_feats.shape[0] == 8
    flips = [np.array_equal(ds[i].target_future, CacheDataset(out)[i].target_future) for i in range(20)]
    assert 0 < sum(flips) < 20
    again = CacheDataset(out, flip_prob=0.5, seed=1)
    assert all(np.array_equal(ds[i].target_future, again[i].target_future) for i in range(20))


def test_cli_prepare_prints_a_summary(tmp_path, fixture_root, capsys):
    code = main(
        [
            "data",
            "prepare",
            "--dataroot",
            str(fixture_root),
            "--version",
            VERSION,
            "--split",
            "mini_val",
            "--out",
            str(tmp_path / "c"),
            "--workers",
            "1",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "samples written" in text and "bytes per sample" in text


def test_cli_reports_a_missing_dataroot_in_one_line(tmp_path, capsys):
    code = main(
        [
            "data",
            "prepare",
            "--dataroot",
            str(tmp_path / "none"),
            "--split",
            "val",
            "--out",
            str(tmp_path / "c"),
        ]
    )
    assert code == 1
    assert "does not exist" in capsys.readouterr().err


def test_a_prepare_deletes_the_half_written_shards_of_killed_writers_only(tmp_path, fixture_root, adapter):
    import socket
    import subprocess
    import sys

    from predzoo.data.cache import STALE_TEMPORARY_SECONDS
    from predzoo.data.cache_folder import MARKER

    out = tmp_path / "c"
    out.mkdir()
    (out / MARKER).touch()  # a cache folder predzoo made (prepare writes into no other)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    host = socket.gethostname()
    stale = out / f".shard-00000.bin.tmp{host}-{int(dead.stdout)}"  # a writer of this host, killed
    live = out / f".shard-00001.bin.tmp{host}-1"  # one whose writer (pid 1) is alive
    elsewhere = out / ".shard-00002.bin.tmpother-host-4000000"  # another host's, on a shared disk
    old_style = out / f".shard-00003.bin.tmp{int(dead.stdout)}"  # written before temporaries named hosts
    ancient = out / ".shard-00004.bin.tmpother-host-4000001"
    for f in (stale, live, elsewhere, old_style, ancient):
        f.write_bytes(b"x" * 100)
    past = time.time() - STALE_TEMPORARY_SECONDS - 60
    os.utime(ancient, (past, past))
    prepare(adapter, "mini_train", out, shard_size=32)
    assert not stale.exists() and not ancient.exists()
    assert live.exists() and elsewhere.exists() and old_style.exists()
    assert len(CacheDataset(out)) > 0
