"""``predzoo data prepare``: one pass from a dataroot to a few shard files and a manifest.

The split's tokens are cut into fixed shards in split order. Worker processes (forked, so they share
the parent's devkit tables and lane graphs) build samples in small chunks; the parent writes each
shard as soon as it is complete and rewrites the manifest atomically after it. So an interrupted run
keeps every finished shard, a rerun skips the shards whose file still matches its digest, and a
changed config, dataroot or token list rebuilds from scratch. Memory is bounded by the maps and one
shard, not by the number of samples.

The folder is predzoo's alone: ``prepare`` writes only into a missing or empty folder, or one that holds
its marker (or, from before the marker, a predzoo manifest), and it holds the marker locked while it
runs, so a second prepare of the same folder waits for the first and then reuses its shards. Everything
that can stop a run (the tokens, the maps) is loaded before the first write: a run that cannot start
leaves the folder as it found it.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import signal
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from predzoo.data.adapter import DatasetAdapter
from predzoo.data.cache_folder import claim_folder
from predzoo.data.manifest import read_manifest, write_manifest
from predzoo.data.scene import SkipSample
from predzoo.data.shards import file_digest, temporary_writer, write_shard
from predzoo.scene_config import SceneConfig
from predzoo.schema import SceneSample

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
    """Build samples for a chunk; a skipped target comes back as (None, reason, {"skip_detail": ...})."""
    adapter = _WORKER_ADAPTER
    assert adapter is not None, "worker started without an adapter"
    out: list[tuple[SceneSample | None, str, dict]] = []
    for token in tokens:
        try:
            sample, notes = adapter.build(token)
            sample.validate()
            out.append((sample, "", dict(notes)))
        except SkipSample as skip:
            out.append((None, skip.reason, {"skip_detail": _skip_example(token, skip.detail)}))
        except ValueError as exc:  # validate() found a non-finite or inconsistent field
            out.append((None, "invalid", {"skip_detail": _skip_example(token, str(exc))}))
    return out


def _skip_example(token: str, detail: str) -> str:
    """``token (detail)``: the summary names the sample, so the user can look it up."""
    return token if not detail or detail == token else f"{token} ({detail})"


def _tokens_digest(tokens: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(tokens).encode()).hexdigest()[:16]


# -- the run -------------------------------------------------------------------------------------------


def cache_key(adapter: DatasetAdapter, split: str, tokens: Sequence[str], shard_size: int) -> dict:
    """What a cache is a cache of; a manifest of another key is rebuilt from scratch."""
    key = {
        "config_digest": adapter.scene.digest(),
        "dataroot": str(Path(adapter.dataroot).resolve()),
        "version": adapter.version,
        "split": split,
        "tokens_digest": _tokens_digest(tokens),
        "shard_size": shard_size,
    }
    tag = adapter.key_tag()
    if tag is not None:  # the default dataset's caches keep the key they had before datasets were plugins
        key["dataset"] = tag
    return key


@dataclass
class _Plan:
    """What a run does: the split's shards, those to build, the manifest it will write, and the shard
    files of another key that go once it starts."""

    manifest: dict
    shards: list[list[str]]
    todo: list[int]
    reused: list[dict]
    stale: list[Path]


def _shard_name(i: int) -> str:
    return f"shard-{i:05d}.bin"


def _plan(out: Path, key: dict, config: SceneConfig, tokens: Sequence[str], shard_size: int) -> _Plan:
    """Read the manifest (read only) and check each shard against it: a shard is kept when its file
    has the size and digest the manifest records."""
    manifest = read_manifest(out)
    stale: list[Path] = []
    if manifest is None or manifest["key"] != key:
        stale = sorted(out.glob("shard-*.bin"))
        manifest = {"key": key, "config": config.to_dict(), "num_targets": len(tokens), "shards": {}}
    shards = [list(tokens[i : i + shard_size]) for i in range(0, len(tokens), shard_size)]
    todo, reused = [], []
    for i in range(len(shards)):
        name = _shard_name(i)
        entry = manifest["shards"].get(name)
        path = out / name
        if (
            entry
            and path.is_file()
            and path.stat().st_size == entry["bytes"]
            and file_digest(path) == entry["digest"]
        ):
            reused.append(entry)
        else:
            manifest["shards"].pop(name, None)
            todo.append(i)
    return _Plan(manifest, shards, todo, reused, stale)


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
    on_wait: Callable[[str], None] | None = None,
) -> PrepareSummary:
    """Build (or finish) the cache of ``split`` of ``adapter``'s dataroot under ``out``, with the
    adapter's scene config; see the module docstring.

    ``progress(done, total)`` is called as targets are processed; ``limit`` keeps the first targets
    only (for smoke tests); ``release`` lets the adapter free the tables that building samples no
    longer needs before workers fork (the caller is done with them); ``on_wait(message)`` is called
    once when another prepare holds ``out`` and this one waits for it.
    """
    t0 = time.perf_counter()
    out = Path(out)
    tokens = adapter.split_tokens(split)
    if limit is not None:
        tokens = tokens[:limit]
    summary = PrepareSummary(out=out)
    with claim_folder(out, on_wait) as claim:
        plan = _plan(out, cache_key(adapter, split, tokens, shard_size), adapter.scene, tokens, shard_size)
        for entry in plan.reused:
            summary.shards_reused += 1
            _count(summary, entry)
        done = sum(len(shard) for i, shard in enumerate(plan.shards) if i not in plan.todo)
        if progress:
            progress(done, len(tokens))
        if plan.todo:  # what may stop the run (a missing map) is loaded before the first write
            adapter.preload(
                [t for i in plan.todo for t in plan.shards[i]]
            )  # before forking: workers share it
            if workers > 1 and release:
                adapter.release_tables()  # the index holds what samples need; forked workers stay small
        claim.started = True
        remove_stale_temporaries(out)  # a killed writer's half shards: space the rerun needs
        for old in plan.stale:
            old.unlink(missing_ok=True)
        plan.manifest["complete"] = not plan.todo
        write_manifest(out, plan.manifest)
        _build_shards(adapter, out, plan, summary, workers, done, progress)
        plan.manifest["complete"] = True
        plan.manifest["samples"] = summary.written
        write_manifest(out, plan.manifest)
        remove_stale_temporaries(out)
    summary.seconds = time.perf_counter() - t0
    return summary


def _build_shards(
    adapter: DatasetAdapter,
    out: Path,
    plan: _Plan,
    summary: PrepareSummary,
    workers: int,
    done: int,
    progress: Callable[[int, int], None] | None,
) -> None:
    """Build the shards of ``plan.todo`` with the adapter set for the workers, recording each one in the
    manifest as soon as it is on disk."""
    global _WORKER_ADAPTER
    if not plan.todo:
        return
    total = sum(len(shard) for shard in plan.shards)
    _WORKER_ADAPTER = adapter
    try:
        for pos, results in _run_shards([plan.shards[i] for i in plan.todo], workers):
            name = _shard_name(plan.todo[pos])
            entry = _finish_shard(out / name, results)
            plan.manifest["shards"][name] = entry
            write_manifest(out, plan.manifest)
            summary.shards_built += 1
            _count(summary, entry)
            done += len(plan.shards[plan.todo[pos]])
            if progress:
                progress(done, total)
    finally:
        _WORKER_ADAPTER = None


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
    summary.skipped.update(entry.get("skipped", {}))
    for reason, detail in entry.get("skip_examples", {}).items():
        summary.skip_examples.setdefault(reason, detail)
    summary.notes.update(entry.get("notes", {}))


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


def _ignore_interrupts() -> None:
    """In a worker: leave Ctrl-C to the parent, which stops the pool; a worker that took it too could
    die holding the pool's lock and leave the parent waiting forever."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
        with ctx.Pool(workers, initializer=_ignore_interrupts) as pool:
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
