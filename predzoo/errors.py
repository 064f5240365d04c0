"""Exceptions that the CLI reports as one clear line instead of a traceback."""

from __future__ import annotations

import difflib
import errno
import shutil
from collections.abc import Iterable
from pathlib import Path


class PredzooError(Exception):
    """Base class: a problem with the user's input or environment, stated in words."""


class DatarootError(PredzooError):
    """The dataroot, a table, a map file or a split is missing or malformed."""


class CacheError(PredzooError):
    """A cache file is corrupt or was written with another config."""


class PluginError(PredzooError):
    """An unknown plugin name, a plugin that fails to import, or a broken preset."""


class CheckpointError(PredzooError):
    """A checkpoint that is missing, damaged, more than tensors and plain data, or of another model."""


class StorageError(PredzooError):
    """A file that cannot be written (a full disk, a read-only folder); the message names the path and
    the free space, since that is what the user needs to fix it."""


class TrainingError(PredzooError):
    """Training that cannot go on: a loss term or a validation metric went non-finite."""


class SubmissionError(PredzooError):
    """A challenge submission that cannot be written: no format for the dataset, a file of another format."""


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` when a known name is close to ``name``, else ``""``."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""


def format_bytes(count: float) -> str:
    """``1.5 GB`` for 1.5e9: decimal units, as ``df -H`` prints them."""
    units = ("B", "kB", "MB", "GB", "TB")
    power = 0
    while abs(count) >= 1000 and power < len(units) - 1:
        count /= 1000
        power += 1
    return f"{count:.0f} B" if power == 0 else f"{count:.1f} {units[power]}"


def storage_error(path: str | Path, exc: BaseException, what: str = "file") -> StorageError:
    """One line for a failed write of ``path``: the reason, and the free space of the disk it is on
    (a full disk is the usual cause, and the free space says whether it is this time)."""
    path = Path(path)
    if isinstance(exc, OSError):
        reason = exc.strerror or errno.errorcode.get(exc.errno or 0, "") or str(exc)
    else:  # torch's zip writer reports a failed write as a RuntimeError
        reason = next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = f"{format_bytes(shutil.disk_usage(folder).free)} free on its disk"
    except OSError:
        free = "free space unknown"
    return StorageError(f"cannot write {what} {path}: {reason} ({free})")
