"""Files predzoo owns in a folder it writes (a cache, a run): it writes them by replacing them, never
through a link, since a link planted at one of its names would make it write wherever the link points."""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from pathlib import Path

from predzoo.errors import PredzooError


def refuse_links(folder: Path, names: Sequence[str], error: type[PredzooError] = PredzooError) -> None:
    """Raise ``error`` (one line) when an entry of ``folder`` that matches one of ``names`` (shell
    patterns) is a symbolic link."""
    if not folder.is_dir():
        return
    for entry in folder.iterdir():
        if entry.is_symlink() and any(fnmatch.fnmatch(entry.name, pattern) for pattern in names):
            raise error(
                f"{entry} is a symbolic link where predzoo writes a file of its own; refusing to write"
                " through it (remove the link)"
            )
