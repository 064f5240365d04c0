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

import contextlib
import fcntl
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
from predzoo.data.shards import atomic_write, file_digest, temporary_writer, write_shard
from predzoo.errors import CacheError
from predzoo.scene_config import SceneConfig
from predzoo.schema import SceneSample

MANIFEST = "manifest.json"
#: marks a folder as a cache that ``prepare`` made (so it may replace the shards and manifest there);
#: a running prepare holds it locked
MARKER = ".predzoo-cache"
#: what every manifest predzoo writes holds, and what each of its shard entries holds
MANIFEST_KEYS = ("key", "shards", "config")
SHARD_ENTRY_KEYS = ("samples", "bytes", "digest")
CHUNK = 32  # tokens per worker task: small enough for a smooth progress bar
#: how often a prepare tries to lock a marker that other prepares keep removing (they made it, then failed)
LOCK_ATTEMPTS = 20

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


_JSON_KINDS = {list: "an array", str: "a string", int: "a number", float: "a number", bool: "a boolean"}


def manifest_problem(manifest: object) -> str | None:
    """What keeps parsed JSON from being a predzoo cache manifest, in words; None when nothing does."""
    if not isinstance(manifest, dict):
        return f"it holds {_JSON_KINDS.get(type(manifest), 'null')}, not an object"
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        return f"it lacks {', '.join(missing)}"
    for k in MANIFEST_KEYS:
        if not isinstance(manifest[k], dict):
            return f"its {k} is not an object"
    for name, entry in manifest["shards"].items():
        if not isinstance(entry, dict) or any(k not in entry for k in SHARD_ENTRY_KEYS):
            return f"its entry of {name} lacks one of {', '.join(SHARD_ENTRY_KEYS)}"
    return None


def read_manifest(out: str | Path) -> dict | None:
    """The manifest of cache ``out``; None where there is none, a one-line ``CacheError`` where it is
    damaged or not predzoo's."""
    path = Path(out) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CacheError(f"{path} is corrupt ({exc}); delete {out} and prepare again") from exc
    problem = manifest_problem(manifest)
    if problem is not None:
        raise CacheError(
            f"{path} is not a predzoo cache manifest ({problem}); prepare the cache again into a folder of its own"
        )
    return manifest


def cache_dataset(out: str | Path) -> str:
    """The dataset a cache was prepared from, so commands that read a cache need no ``--dataset``.

    Its manifest key names it (``dataset``) for every dataset whose adapter gives a
    :meth:`~predzoo.data.adapter.DatasetAdapter.key_tag`; a key without it is the default dataset's.
    """
    manifest = read_manifest(Path(out))
    if manifest is None:
        raise CacheError(f"{out} holds no manifest: run `predzoo data prepare` first")
    return str(manifest["key"].get("dataset", DEFAULT_DATASET))


def _write_manifest(out: Path, manifest: dict) -> None:
    tmp = out / f".{MANIFEST}.tmp"
    with atomic_write(out / MANIFEST, tmp, "cache manifest"):
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))


# -- whose folder, and who writes it now -------------------------------------------------------------


def _made_by_predzoo(out: Path) -> bool:
    """The folder holds the marker, or (a cache of a predzoo that wrote none) a predzoo manifest."""
    if (out / MARKER).is_file():
        return True
    try:
        return read_manifest(out) is not None
    except CacheError:
        return False


def check_cache_folder(out: Path) -> None:
    """Refuse ``out`` unless it is missing, empty or a cache predzoo made: ``prepare`` deletes and
    replaces shards and the manifest, which it must never do in a folder of someone else's."""
    if out.exists() and not out.is_dir():
        raise CacheError(f"cache folder {out} exists and is not a folder; refusing to touch it")
    if out.is_dir() and any(out.iterdir()) and not _made_by_predzoo(out):
        raise CacheError(
            f"{out} is not empty and is not a predzoo cache (no {MARKER} or predzoo {MANIFEST}); "
            "refusing to write into it (prepare into another folder, or empty this one)"
        )


class _FolderClaim:
    """A prepare's lock on its folder (an open, locked marker), and what this run created to take it,
    so that a run that stops before its first write leaves the folder as it found it."""

    def __init__(self, out: Path, fd: int, made_folder: bool, made_marker: bool) -> None:
        self.out, self.fd = out, fd
        self.made_folder, self.made_marker = made_folder, made_marker
        #: set once the run writes: from then on the folder is the cache, whatever happens
        self.started = False

    def release(self) -> None:
        if not self.started:
            if self.made_marker:
                (self.out / MARKER).unlink(missing_ok=True)
            if self.made_folder:
                with contextlib.suppress(OSError):
                    self.out.rmdir()
        os.close(self.fd)


@contextlib.contextmanager
def _claim_folder(out: Path, on_wait: Callable[[str], None] | None) -> Iterator[_FolderClaim]:
    """Check that ``out`` may be written, create it and its marker if need be, and hold the marker's lock.

    The lock is ``flock`` on the marker; a marker that another prepare removed while this one waited
    for it (that one made it and then failed) is a different file from the one now at its path, so the
    claim starts over.
    """
    marker = out / MARKER
    for _ in range(LOCK_ATTEMPTS):
        check_cache_folder(out)
        made_folder = not out.is_dir()
        out.mkdir(parents=True, exist_ok=True)
        try:
            fd, made_marker = _open_marker(marker)
        except FileNotFoundError:  # the folder went away with another prepare's failure
            continue
        try:
            _lock(fd, out, on_wait)
            same = _same_file(fd, marker)
        except BaseException:
            os.close(fd)
            raise
        if not same:
            os.close(fd)
            continue
        _write_holder(fd)
        claim = _FolderClaim(out, fd, made_folder, made_marker)
        try:
            yield claim
        finally:
            claim.release()
        return
    raise CacheError(f"could not lock {marker}: other prepares keep removing it")


def _open_marker(marker: Path) -> tuple[int, bool]:
    try:
        return os.open(marker, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644), True
    except FileExistsError:
        return os.open(marker, os.O_RDWR), False


def _lock(fd: int, out: Path, on_wait: Callable[[str], None] | None) -> None:
    """Lock the marker; while another prepare holds it, say so through ``on_wait`` and wait for it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return
    except BlockingIOError:
        pass
    except OSError as exc:
        raise CacheError(f"cannot lock {out / MARKER} ({exc.strerror}); prepare on a local disk") from exc
    if on_wait is not None:
        on_wait(f"another prepare ({_holder(fd)}) is writing {out}; waiting for it to finish")
    fcntl.flock(fd, fcntl.LOCK_EX)


def _same_file(fd: int, path: Path) -> bool:
    try:
        now = os.stat(path)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (held.st_dev, held.st_ino) == (now.st_dev, now.st_ino)


def _write_holder(fd: int) -> None:
    """The marker's text: what it is, and who holds it (for the message of a prepare that waits)."""
    text = f"predzoo cache: `predzoo data prepare` may rewrite this folder\npid {os.getpid()} on {socket.gethostname()}\n"
    os.ftruncate(fd, 0)
    os.pwrite(fd, text.encode(), 0)


def _holder(fd: int) -> str:
    lines = os.pread(fd, 512, 0).decode(errors="replace").splitlines()
    return lines[-1] if lines and lines[-1].startswith("pid ") else "pid unknown"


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
    with _claim_folder(out, on_wait) as claim:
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
        _write_manifest(out, plan.manifest)
        _build_shards(adapter, out, plan, summary, workers, done, progress)
        plan.manifest["complete"] = True
        plan.manifest["samples"] = summary.written
        _write_manifest(out, plan.manifest)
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
            _write_manifest(out, plan.manifest)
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
