"""``predzoo data prepare``: one pass from a dataroot to a few shard files and a manifest.

The split's tokens are cut into fixed shards in split order. Worker processes (forked, so they share
the parent's devkit tables and lane graphs) build samples in small chunks; the parent writes each
shard as soon as it is complete and rewrites the manifest atomically after it. So an interrupted run
keeps every finished shard, a rerun skips the shards whose file still matches its digest, and a
changed config, dataroot or token list rebuilds from scratch. Memory is bounded by the maps and one
shard, not by the number of samples.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from predzoo.data.adapter import DEFAULT_DATASET, DatasetAdapter
from predzoo.data.scene import SkipSample
from predzoo.data.shards import file_digest, temporary_writer, write_shard
from predzoo.errors import CacheError
from predzoo.schema import SceneSample

MANIFEST = "manifest.json"
CHUNK = 32  # tokens per worker task: small enough for a smooth progress bar

#: the adapter a forked worker uses (set in the parent just before the pool starts)
_WORKER_ADAPTER: DatasetAdapter | None = None


@dataclass
class PrepareSummary:
    """What a prepare run did, for the CLI's closing table and for tests."""

    out: Path
    written: int = 0
    skipped: Counter = field(default_factory=Counter)
    #: the first skipped target of each reason, as the adapter names what is wrong with it
    skip_examples: dict[str, str] = field(default_factory=dict)
    notes: Counter = field(default_factory=Counter)
    shards_built: int = 0
    shards_reused: int = 0
    seconds: float = 0.0
    bytes: int = 0

    @property
    def bytes_per_sample(self) -> float:
        return self.bytes / self.written if self.written else 0.0


def _build_chunk(tokens: Sequence[str]) -> list[tuple[SceneSample | None, str, dict]]:
    """Build samples for a chunk; a skipped target comes back as (None, reason, {})."""
    adapter = _WORKER_ADAPTER
    assert adapter is not None, "worker started without an adapter"
    out: list[tuple[SceneSample | None, str, dict]] = []
    for token in tokens:
        try:
            sample, notes = adapter.build(token)
            sample.validate()
            out.append((sample, "", dict(notes)))
        except SkipSample as skip:
            out.append((None, skip.reason, {"skip_detail": skip.detail or str(skip)}))
        except ValueError as exc:  # validate() found a non-finite or inconsistent field
            out.append((None, "invalid", {"invalid_detail": str(exc)}))
    return out


def _tokens_digest(tokens: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(tokens).encode()).hexdigest()[:16]


def read_manifest(out: Path) -> dict | None:
    path = out / MANIFEST
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CacheError(f"{path} is corrupt ({exc}); delete {out} and prepare again") from exc


def cache_dataset(out: str | Path) -> str:
    """The dataset a cache was prepared from, so commands that read a cache need no ``--dataset``.

    Its manifest key names it (``dataset``) for every dataset whose adapter gives a
    :meth:`~predzoo.data.adapter.DatasetAdapter.key_tag`; a key without it is the default dataset's.
    """
    manifest = read_manifest(Path(out))
    if manifest is None:
        raise CacheError(f"{out} holds no manifest: run `predzoo data prepare` first")
    return str(manifest.get("key", {}).get("dataset", DEFAULT_DATASET))


def _write_manifest(out: Path, manifest: dict) -> None:
    tmp = out / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    os.replace(tmp, out / MANIFEST)


def prepare(
    adapter: DatasetAdapter,
    split: str,
    out: str | Path,
    *,
    workers: int = 1,
    shard_size: int = 2048,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    release: bool = False,
) -> PrepareSummary:
    """Build (or finish) the cache of ``split`` of ``adapter``'s dataroot under ``out``, with the
    adapter's scene config; see the module docstring.

    ``progress(done, total)`` is called as targets are processed; ``limit`` keeps the first targets
    only (for smoke tests); ``release`` lets the adapter free the tables that building samples no
    longer needs before workers fork (the caller is done with them).
    """
    global _WORKER_ADAPTER
    t0 = time.perf_counter()
    config, dataroot, version, tag = adapter.scene, adapter.dataroot, adapter.version, adapter.key_tag()
    out = Path(out)
    tokens = adapter.split_tokens(split)
    out.mkdir(parents=True, exist_ok=True)
    if limit is not None:
        tokens = tokens[:limit]
    key = {
        "config_digest": config.digest(),
        "dataroot": str(Path(dataroot).resolve()),
        "version": version,
        "split": split,
        "tokens_digest": _tokens_digest(tokens),
        "shard_size": shard_size,
    }
    if tag is not None:  # the default dataset's caches keep the key they had before datasets were plugins
        key["dataset"] = tag
    manifest = read_manifest(out)
    if manifest is None or manifest.get("key") != key:
        for old in out.glob("shard-*.bin"):
            old.unlink()
        manifest = {"key": key, "config": config.to_dict(), "num_targets": len(tokens), "shards": {}}
    shards = [tokens[i : i + shard_size] for i in range(0, len(tokens), shard_size)]
    summary = PrepareSummary(out=out)

    todo: list[int] = []
    for i, _ in enumerate(shards):
        name = f"shard-{i:05d}.bin"
        entry = manifest["shards"].get(name)
        path = out / name
        if (
            entry
            and path.is_file()
            and path.stat().st_size == entry["bytes"]
            and file_digest(path) == entry["digest"]
        ):
            summary.shards_reused += 1
            _count(summary, entry)
        else:
            manifest["shards"].pop(name, None)
            todo.append(i)
    manifest["complete"] = not todo
    _write_manifest(out, manifest)

    done = sum(len(shards[i]) for i in range(len(shards)) if i not in todo)
    total = len(tokens)
    if progress:
        progress(done, total)
    if todo:
        adapter.preload([t for i in todo for t in shards[i]])  # before forking, so every worker shares it
        if workers > 1 and release:
            adapter.release_tables()  # the index holds what samples need; forked workers stay small
        _WORKER_ADAPTER = adapter
        try:
            for i, results in _run_shards([shards[i] for i in todo], workers):
                done += len(shards[todo[i]])
                name = f"shard-{todo[i]:05d}.bin"
                entry = _finish_shard(out / name, results)
                manifest["shards"][name] = entry
                _write_manifest(out, manifest)
                summary.shards_built += 1
                _count(summary, entry)
                if progress:
                    progress(done, total)
        finally:
            _WORKER_ADAPTER = None
    manifest["complete"] = True
    manifest["samples"] = summary.written
    _write_manifest(out, manifest)
    remove_stale_temporaries(out)
    summary.seconds = time.perf_counter() - t0
    return summary


#: a half-written shard untouched this long is stale whoever wrote it (a day: no shard takes that long)
STALE_TEMPORARY_SECONDS = 24 * 3600


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Delete the half-written shards (``.shard-N.bin.tmp<host>-<pid>``) that killed writers left in
    ``out``. A file of this host is stale when its process is gone; one of another host (caches may sit
    on a shared disk) or of an older predzoo (``tmp<pid>``) only when untouched for a day. Returns what
    was deleted."""
    host = socket.gethostname()
    removed = []
    for tmp in out.glob(".shard-*.bin.tmp*"):
        writer_host, pid = temporary_writer(tmp)
        try:
            age = time.time() - tmp.stat().st_mtime
        except FileNotFoundError:  # its writer just finished
            continue
        mine = writer_host == host and pid is not None
        if (mine and not _alive(pid)) or age > STALE_TEMPORARY_SECONDS:
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _count(summary: PrepareSummary, entry: dict) -> None:
    summary.written += entry["samples"]
    summary.bytes += entry["bytes"]
    summary.skipped.update(entry["skipped"])
    for reason, detail in entry.get("skip_examples", {}).items():
        summary.skip_examples.setdefault(reason, detail)
    summary.notes.update(entry["notes"])


def _finish_shard(path: Path, results: list[tuple[SceneSample | None, str, dict]]) -> dict:
    samples = [s for s, _, _ in results if s is not None]
    skipped = Counter(reason for s, reason, _ in results if s is None)
    examples: dict[str, str] = {}
    for s, reason, n in results:
        if s is None and "skip_detail" in n:
            examples.setdefault(reason, n["skip_detail"])
    notes: Counter = Counter()
    for _, _, n in results:
        notes.update({k: v for k, v in n.items() if isinstance(v, int)})
    size, digest = write_shard(path, samples)
    return {
        "samples": len(samples),
        "bytes": size,
        "digest": digest,
        "skipped": dict(skipped),
        "skip_examples": examples,
        "notes": dict(notes),
    }


def _run_shards(shards: list[list[str]], workers: int) -> Iterator[tuple[int, list]]:
    """Yield (shard position, results) in order, building chunks in ``workers`` forked processes."""
    chunks = [
        (i, shard[j : j + CHUNK]) for i, shard in enumerate(shards) for j in range(0, len(shard), CHUNK)
    ]
    pending: dict[int, list] = {}
    expected = [len(s) for s in shards]
    current = 0

    def results_iter() -> Iterator[tuple[int, list]]:
        if workers <= 1:
            for i, toks in chunks:
                yield i, _build_chunk(toks)
            return
        ctx = mp.get_context("fork")
        with ctx.Pool(workers) as pool:
            for i, res in zip(
                (c[0] for c in chunks), pool.imap(_build_chunk, [c[1] for c in chunks]), strict=True
            ):
                yield i, res

    for i, res in results_iter():
        pending.setdefault(i, []).extend(res)
        while current < len(shards) and len(pending.get(current, [])) == expected[current]:
            yield current, pending.pop(current)
            current += 1
    while current < len(shards):  # empty shards (never happens with non-empty token lists)
        yield current, pending.pop(current, [])
        current += 1
