"""The shard format: a round trip is exact, and damage is detected."""

from __future__ import annotations

import numpy as np
import pytest

from predzoo.data.shards import ShardReader, write_shard
from predzoo.errors import CacheError
from predzoo.schema import ARRAY_FIELDS, STRING_FIELDS
from predzoo.testing import random_batch_samples


def test_round_trip_is_exact(tmp_path):
    samples = random_batch_samples(seed=0, size=7)
    path = tmp_path / "shard-00000.bin"
    size, digest = write_shard(path, samples)
    assert size == path.stat().st_size and len(digest) == 32
    reader = ShardReader(path)
    assert len(reader) == 7
    for original, back in zip(samples, (reader[i] for i in range(7)), strict=True):
        for name, dtype in ARRAY_FIELDS.items():
            got = getattr(back, name)
            assert got.dtype == dtype, name
            np.testing.assert_array_equal(got, getattr(original, name), err_msg=name)
        for name in STRING_FIELDS:
            assert getattr(back, name) == getattr(original, name)
        back.validate()


def test_no_temporary_file_is_left(tmp_path):
    write_shard(tmp_path / "s.bin", random_batch_samples(seed=1, size=2))
    assert [p.name for p in tmp_path.iterdir()] == ["s.bin"]


def test_truncated_and_foreign_files_are_detected(tmp_path):
    path = tmp_path / "s.bin"
    write_shard(path, random_batch_samples(seed=2, size=3))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CacheError, match="truncated"):
        ShardReader(path)
    path.write_bytes(b"not a shard at all")
    with pytest.raises(CacheError, match="bad magic"):
        ShardReader(path)
    path.write_bytes(data[:20])
    with pytest.raises(CacheError, match="corrupt"):
        ShardReader(path)
