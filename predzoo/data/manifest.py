"""A cache's manifest: what it is a cache of (its key), its shards with their sizes and digests, and its
scene config. Only predzoo writes one, so anything else under the name is refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

from predzoo.data.adapter import DEFAULT_DATASET
from predzoo.data.shards import atomic_write
from predzoo.errors import CacheError

MANIFEST = "manifest.json"
#: what every manifest predzoo writes holds, and what each of its shard entries holds
MANIFEST_KEYS = ("key", "shards", "config")
SHARD_ENTRY_KEYS = ("samples", "bytes", "digest")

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


def write_manifest(out: Path, manifest: dict) -> None:
    tmp = out / f".{MANIFEST}.tmp"
    with atomic_write(out / MANIFEST, tmp, "cache manifest"):
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
