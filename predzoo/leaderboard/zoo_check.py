"""The check every shipped model carries: its metrics on a small fixed split, and the re-score that
compares them.

The split is the SUMO-town ``tiny`` preset's ``val``, simulated deterministically on any machine, so
:func:`recheck` (``predzoo models check``, and CI for :data:`CHECK_MODEL`) sees, at
:data:`CHECK_TOLERANCE`, any change between the data and the metrics that moves a number.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from predzoo.data.manifest import read_manifest
from predzoo.errors import PredzooError
from predzoo.evaluation.metrics import json_metrics
from predzoo.model.predictor import Predictor
from predzoo.pipeline import SUMO_VERSION, DataSource, ensure_cache, scoring_maps, sumo_town
from predzoo.zoo import is_number, load_shipped, read_zoo

#: the split every shipped model is re-scored on: small, and made the same way on every machine
CHECK_PRESET, CHECK_SEED = "tiny", 0
#: how far a re-scored metric may move from its stored value before the check fails
CHECK_TOLERANCE = 1e-6

#: the model CI re-scores, where the zoo has it (else its first): the paper's full model
CHECK_MODEL = "gat2-pgp"


@dataclass(frozen=True)
class CheckSplit:
    """A small split, its dataroot (for the map metrics) and its prepared cache."""

    source: DataSource
    cache: Path
    #: how it was made, for the index: preset, seed, split, samples, digests
    description: dict[str, Any]


def check_split(
    workers: int = 2,
    progress: Callable[[str, float], None] | None = None,
    dataroot: str | Path | None = None,
) -> CheckSplit:
    """The SUMO-town ``tiny`` preset's ``val``, cached under ``$PREDZOO_HOME``; simulated there on first
    use unless ``dataroot`` is that preset's seed-0 dataroot already."""
    if dataroot is not None:
        source = DataSource(Path(dataroot), SUMO_VERSION)
    else:
        source = sumo_town(CHECK_PRESET, CHECK_SEED, progress)
    cache = ensure_cache(source, source.test, workers=workers)
    description = {"preset": CHECK_PRESET, "seed": CHECK_SEED, "split": source.test, **split_facts(cache)}
    return CheckSplit(source, cache, description)


def split_facts(cache: str | Path) -> dict[str, Any]:
    """Samples and digests of a prepared cache, from its manifest (empty where it is not there)."""
    try:
        manifest = read_manifest(cache)
    except PredzooError:
        manifest = None
    if not manifest:
        return {}
    key = manifest["key"]
    return {
        "samples": sum(int(s.get("samples", 0)) for s in manifest["shards"].values()),
        "tokens_digest": key.get("tokens_digest"),
        "scene_config_digest": key.get("config_digest"),
    }


def check_metrics(model: Predictor, seed: int, check: CheckSplit) -> dict[str, float | None]:
    """``model``'s metrics on the check split, by the scoring loop of ``run`` and ``evaluate``."""
    from predzoo.data.dataset import CacheDataset
    from predzoo.evaluation.scoring import score

    dataset = CacheDataset(check.cache)
    adapter, maps = scoring_maps(check.source, dataset.config)
    return json_metrics(score(model, dataset, seed, adapter=adapter, maps=maps, baseline=False).metrics)


def metric_changes(
    stored: dict[str, float | None], now: dict[str, float | None], tolerance: float = CHECK_TOLERANCE
) -> list[str]:
    """Each metric that moved more than ``tolerance``, appeared, vanished or is not finite now, with
    both values: a NaN (JSON's None) never passes, not even beside a stored NaN."""
    out = []
    for name in sorted(set(stored) | set(now)):
        a, b = stored.get(name, "absent"), now.get(name, "absent")
        if not finite(b):
            out.append(f"{name}: stored {a!r}, now {b!r} (not a finite number)")
        elif isinstance(a, float | int) and isinstance(b, float | int):
            if abs(a - b) > tolerance:
                out.append(f"{name}: stored {a!r}, now {b!r} (moved {b - a:+.3g})")
        else:
            out.append(f"{name}: stored {a!r}, now {b!r}")
    return out


def finite(value: Any) -> bool:
    """Whether a stored metric is a finite number (JSON keeps a NaN as None)."""
    return is_number(value) and math.isfinite(value)


def as_number(value: Any) -> float:
    """A stored metric as a float: None (how JSON keeps a NaN) and anything not a number are NaN."""
    return float(value) if finite(value) else math.nan


def recheck(name: str, check: CheckSplit, folder: str | Path | None = None) -> list[str]:
    """Re-score the shipped model ``name`` on ``check`` and say which stored check values moved, at
    :data:`CHECK_TOLERANCE` (never a looser one an index states)."""
    zoo = read_zoo(folder)
    entry = zoo.get(name)
    model, _ = load_shipped(name, folder)
    data = [
        f"check split {k}: stored {zoo.check.get(k)!r}, now {check.description.get(k)!r} (its data changed)"
        for k in ("samples", "tokens_digest", "scene_config_digest")
        if zoo.check.get(k) != check.description.get(k)
    ]
    return data + metric_changes(entry.check_metrics, check_metrics(model, entry.seed, check))
