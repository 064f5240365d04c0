"""The shard file: many ragged samples in one memory-mappable file.

Layout: the magic ``PZSHARD1``, a little-endian u64 header length, a JSON header, then each array's raw
bytes at a 64-byte aligned offset. Every :class:`SceneSample` array field is stored concatenated along its
first axis over the shard's samples, with an ``(S + 1,)`` offsets array, so a sample is a slice and no
sample is padded. Index arrays are stored as int32 (half the bytes) and widened to int64 on read.

Files are written to a temporary name and renamed into place, so a reader never sees half a shard; a
write that fails (a full disk, Ctrl-C) deletes its temporary, so the space it held is free for the rerun.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import struct
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from predzoo.errors import CacheError, storage_error
from predzoo.schema import ARRAY_FIELDS, STRING_FIELDS, SceneSample

MAGIC = b"PZSHARD1"
ALIGN = 64


def _stored_dtype(dtype: np.dtype) -> np.dtype:
    return np.dtype(np.int32) if dtype == np.int64 else dtype


def file_digest(path: Path) -> str:
    """blake2b of the whole file, streamed."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def temporary_tag() -> str:
    """``<host>-<pid>``: whose half-written shard a temporary file is (see
    :func:`predzoo.data.cache.remove_stale_temporaries`); caches may sit on a disk that several hosts
    share."""
    return f"{socket.gethostname()}-{os.getpid()}"


def temporary_writer(path: Path) -> tuple[str, int | None]:
    """``(host, pid)`` of a temporary shard's writer from its name (``temporary_tag``); host ``""`` and
    pid ``None`` where the name does not say (an older predzoo wrote ``tmp<pid>``)."""
    host, _, pid = path.name.rsplit(".tmp", 1)[-1].rpartition("-")
    return host, int(pid) if host and pid.isdigit() else None


@contextmanager
def atomic_write(path: Path, tmp: Path, what: str = "file") -> Iterator[None]:
    """Rename ``tmp``, written inside the block, to ``path``; on any failure delete ``tmp`` instead (a
    full disk keeps no half file that would fill it again on the rerun), and report a failed write as
    one line naming ``path`` and the free space."""
    if tmp.is_symlink():  # a temporary name is predzoo's own: a link there is planted, never written through
        tmp.unlink()
    try:
        yield
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise storage_error(path, exc, what) from exc
        raise


def write_shard(path: Path, samples: Sequence[SceneSample]) -> tuple[int, str]:
    """Write ``samples`` atomically to ``path``; return (bytes, digest)."""
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in ARRAY_FIELDS.items():
        parts = [np.asarray(getattr(s, name)) for s in samples]
        lengths = np.array([p.shape[0] for p in parts], np.int64)
        arrays[name] = (
            np.concatenate(parts).astype(_stored_dtype(dtype), copy=False) if parts else np.zeros(0, dtype)
        )
        arrays[f"{name}.offsets"] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    header: dict = {
        "num_samples": len(samples),
        "strings": {f: [getattr(s, f) for s in samples] for f in STRING_FIELDS},
        "arrays": {},
    }
    offset = 0
    for name, arr in arrays.items():
        header["arrays"][name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "offset": offset}
        offset += -(-arr.nbytes // ALIGN) * ALIGN
    head = json.dumps(header, separators=(",", ":")).encode()
    start = -(-(len(MAGIC) + 8 + len(head)) // ALIGN) * ALIGN
    tmp = path.with_name(f".{path.name}.tmp{temporary_tag()}")
    with atomic_write(path, tmp, "shard"), open(tmp, "wb") as fh:
        fh.write(MAGIC + struct.pack("<Q", len(head)) + head)
        for name, arr in arrays.items():
            fh.seek(start + header["arrays"][name]["offset"])
            fh.write(np.ascontiguousarray(arr).tobytes())
        fh.truncate(start + offset)
        fh.flush()
        os.fsync(fh.fileno())
    return path.stat().st_size, file_digest(path)


class ShardReader:
    """Memory-mapped read access to one shard; ``reader[i]`` is a :class:`SceneSample`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with open(path, "rb") as fh:
                magic = fh.read(len(MAGIC))
                if magic != MAGIC:
                    raise CacheError(
                        f"{path} is not a predzoo shard (bad magic); delete it and re-run prepare"
                    )
                (head_len,) = struct.unpack("<Q", fh.read(8))
                header = json.loads(fh.read(head_len))
        except (OSError, struct.error, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CacheError(
                f"{path} is corrupt ({exc}); re-run `predzoo data prepare` to rebuild it"
            ) from exc
        try:
            self._map(path, header, head_len)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise CacheError(
                f"{path} has a damaged header ({type(exc).__name__}: {exc}); re-run `predzoo data prepare`"
            ) from exc

    def _map(self, path: Path, header: dict, head_len: int) -> None:
        """Check the header's layout against the file and map its arrays."""
        if set(header["strings"]) != set(STRING_FIELDS) or set(header["arrays"]) != {
            n for f in ARRAY_FIELDS for n in (f, f"{f}.offsets")
        }:
            raise ValueError("its fields are not a shard's")
        start = -(-(len(MAGIC) + 8 + head_len) // ALIGN) * ALIGN
        size = path.stat().st_size
        need = start + max(
            (-(-np.dtype(a["dtype"]).itemsize * int(np.prod(a["shape"])) // ALIGN) * ALIGN + a["offset"])
            for a in header["arrays"].values()
        )
        if size < need:
            raise CacheError(f"{path} is truncated ({size} of {need} bytes); re-run `predzoo data prepare`")
        self.num_samples = int(header["num_samples"])
        self.strings = header["strings"]
        mm = np.memmap(path, mode="r", dtype=np.uint8)
        self.arrays: dict[str, np.ndarray] = {}
        for name, a in header["arrays"].items():
            dtype = np.dtype(a["dtype"])
            count = int(np.prod(a["shape"]))
            flat = mm[start + a["offset"] : start + a["offset"] + count * dtype.itemsize].view(dtype)
            self.arrays[name] = flat.reshape(a["shape"])
        counts = {len(v) for v in self.strings.values()} | {
            len(self.arrays[f"{f}.offsets"]) - 1 for f in ARRAY_FIELDS
        }
        if counts != {self.num_samples}:
            raise ValueError(f"it claims {self.num_samples} samples, its fields hold {sorted(counts)}")

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, i: int) -> SceneSample:
        values = {}
        for name, dtype in ARRAY_FIELDS.items():
            off = self.arrays[f"{name}.offsets"]
            values[name] = np.asarray(self.arrays[name][off[i] : off[i + 1]], dtype=dtype)
        for f in STRING_FIELDS:
            values[f] = self.strings[f][i]
        return SceneSample(**values)
