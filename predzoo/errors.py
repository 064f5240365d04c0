"""Exceptions that the CLI reports as one clear line instead of a traceback."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class PredzooError(Exception):
    """Base class: a problem with the user's input or environment, stated in words."""


class DatarootError(PredzooError):
    """The dataroot, a table, a map file or a split is missing or malformed."""


class CacheError(PredzooError):
    """A cache file is corrupt or was written with another config."""


class PluginError(PredzooError):
    """An unknown plugin name, a plugin that fails to import, or a broken preset."""


class SettingError(PredzooError, ValueError):
    """An environment variable that predzoo reads holds a value it does not know."""


class SubmissionError(PredzooError):
    """A challenge submission that cannot be written: no format for the dataset, a file of another format."""


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` when a known name is close to ``name``, else ``""``."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f"; did you mean '{close[0]}'?" if close else ""
