"""Whose folder a cache is, and who writes it now: ``prepare`` replaces shards and manifests, which it
must never do in a folder of someone else's, and two prepares of one folder must take turns.

A folder is predzoo's when it holds the marker (or, from before the marker, a predzoo manifest); a
running prepare holds the marker ``flock``-ed, so a second one waits and then reuses the shards.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
from collections.abc import Callable, Iterator
from pathlib import Path

from predzoo.data.manifest import MANIFEST, read_manifest
from predzoo.errors import CacheError
from predzoo.files import refuse_links

#: marks a folder as a cache that ``prepare`` made (so it may replace the shards and manifest there);
#: a running prepare holds it locked
MARKER = ".predzoo-cache"
#: the names ``prepare`` writes in a cache folder (shell patterns)
CACHE_FILES = (MARKER, MANIFEST, f".{MANIFEST}.tmp*", "shard-*.bin", ".shard-*.bin.tmp*")
#: what the key of every manifest predzoo ever wrote holds
OWN_KEY_FIELDS = ("config_digest", "dataroot", "version", "split", "tokens_digest", "shard_size")
#: how often a prepare tries to lock a marker that other prepares keep removing (they made it, then failed)
LOCK_ATTEMPTS = 20


def _made_by_predzoo(out: Path) -> bool:
    """The folder holds the marker, or (a cache of a predzoo that wrote none) a predzoo manifest: one
    whose key names what predzoo's keys name, not merely an object with the right three fields."""
    if (out / MARKER).is_file():
        return True
    try:
        manifest = read_manifest(out)
        return manifest is not None and all(k in manifest["key"] for k in OWN_KEY_FIELDS)
    except CacheError:
        return False


def check_cache_folder(out: Path) -> None:
    """Refuse ``out`` unless it is missing, empty or a cache predzoo made: ``prepare`` deletes and
    replaces shards and the manifest, which it must never do in a folder of someone else's."""
    if out.exists() and not out.is_dir():
        raise CacheError(f"cache folder {out} exists and is not a folder; refusing to touch it")
    refuse_links(out, CACHE_FILES, CacheError)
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
def claim_folder(out: Path, on_wait: Callable[[str], None] | None) -> Iterator[_FolderClaim]:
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
        return os.open(marker, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644), True
    except FileExistsError:
        try:
            return os.open(marker, os.O_RDWR | os.O_NOFOLLOW), False
        except OSError as exc:  # ELOOP: a link planted at the marker's name
            raise CacheError(
                f"{marker} is not a plain file ({exc.strerror}); refusing to write through it"
            ) from exc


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
