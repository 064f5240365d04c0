"""Registered plugin classes by name, torchvision style: discover, look up, build.

>>> list_decoders()
['goals_lv', 'lv_only', 'mtp', 'pgp', 'traversal_only']
>>> get_decoder_cls("pgp").Config().eval_samples
1000
>>> decoder = get_decoder("pgp", train_samples=100)

Components come from the plugins' ``predzoo_register_*`` hooks (:mod:`predzoo.hookspecs`), called once
per plugin manager (:mod:`predzoo.registry.plugin_manager`). A name registered twice is an error naming both providers, never "last
one wins"; an unknown name is an error listing the known ones.
"""

from __future__ import annotations

import fnmatch
import importlib
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from predzoo.errors import PluginError, did_you_mean
from predzoo.leaderboard_rows import LeaderboardRow
from predzoo.registry.plugin_manager import PluginInfo, PluginManager, get_plugin_manager

if TYPE_CHECKING:
    from predzoo.data.adapter import DatasetAdapter
    from predzoo.model.base import Decoder, EncoderDims, GraphLayer
    from predzoo.scene_config import SceneConfig

#: kind → (hook name, "module:class" of the base class, plural used in messages); the bases are
#: imported when plugins are first collected, so importing the registry does not import torch
KINDS: dict[str, tuple[str, str, str]] = {
    "decoder": ("predzoo_register_decoders", "predzoo.model.base:Decoder", "decoders"),
    "graph_layer": ("predzoo_register_graph_layers", "predzoo.model.base:GraphLayer", "graph layers"),
    "dataset": ("predzoo_register_datasets", "predzoo.data.adapter:DatasetAdapter", "datasets"),
}
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class Component:
    """One registered class and the plugin that provides it."""

    kind: str
    name: str
    cls: type
    plugin: PluginInfo


@dataclass
class Catalog:
    components: dict[str, dict[str, Component]]
    leaderboard_rows: list[LeaderboardRow]


def _info(pm: PluginManager, plugin_name: str, plugin: object) -> PluginInfo:
    return pm.infos.get(plugin_name) or PluginInfo(
        name=plugin_name, module=getattr(plugin, "__name__", repr(plugin))
    )


def _call_each(pm: PluginManager, hook_name: str) -> list[tuple[PluginInfo, Any]]:
    """Call every implementation of a no-argument hook, keeping track of who answered what."""
    answers = []
    for impl in getattr(pm.hook, hook_name).get_hookimpls():
        info = _info(pm, impl.plugin_name, impl.plugin)
        try:
            result = impl.function()
        except Exception as exc:
            raise PluginError(f"{info.describe()}: {hook_name}() raised {type(exc).__name__}: {exc}") from exc
        answers.append((info, result))
    return answers


def _base(kind: str) -> type:
    module, _, name = KINDS[kind][1].partition(":")
    return getattr(importlib.import_module(module), name)


def _collect(pm: PluginManager, kind: str) -> dict[str, Component]:
    hook_name, _, _ = KINDS[kind]
    base = _base(kind)
    found: dict[str, Component] = {}
    for info, result in _call_each(pm, hook_name):
        if result is None:
            continue
        if not isinstance(result, (list, tuple)):
            raise PluginError(
                f"{info.describe()}: {hook_name}() must return a list of classes, got {result!r}"
            )
        for cls in result:
            if not (isinstance(cls, type) and issubclass(cls, base)):
                raise PluginError(
                    f"{info.describe()}: {hook_name}() returned {cls!r}, which is not a predzoo.{base.__name__} "
                    "subclass"
                )
            name = getattr(cls, "name", "")
            if not isinstance(name, str) or not _NAME.match(name):
                raise PluginError(
                    f"{info.describe()}: {cls.__qualname__}.name must be a lower snake-case string, got {name!r}"
                )
            if name in found and found[name].cls is not cls:
                other = found[name]
                raise PluginError(
                    f"{kind.replace('_', ' ')} '{name}' is registered twice: {other.cls.__module__}."
                    f"{other.cls.__qualname__} by {other.plugin.describe()} and {cls.__module__}."
                    f"{cls.__qualname__} by {info.describe()}; rename one"
                )
            found[name] = Component(kind=kind, name=name, cls=cls, plugin=info)
    return dict(sorted(found.items()))


def _collect_rows(pm: PluginManager) -> list[LeaderboardRow]:
    rows = []
    for info, result in _call_each(pm, "predzoo_register_leaderboard_rows"):
        for row in result or ():
            if not isinstance(row, LeaderboardRow):
                raise PluginError(
                    f"{info.describe()}: predzoo_register_leaderboard_rows() returned {row!r}, not a LeaderboardRow"
                )
            rows.append(row)
    return rows


def catalog(pm: PluginManager | None = None) -> Catalog:
    """Every component of every kind, collected once per plugin manager."""
    pm = pm or get_plugin_manager()
    if pm.catalog is None:
        pm.catalog = Catalog(
            components={kind: _collect(pm, kind) for kind in KINDS}, leaderboard_rows=_collect_rows(pm)
        )
    return pm.catalog


def list_components(kind: str | None = None, pm: PluginManager | None = None) -> list[Component]:
    """Registered components sorted by kind, then name."""
    cat = catalog(pm)
    kinds = [kind] if kind else sorted(KINDS)
    return [c for k in kinds for c in cat.components[k].values()]


def _names(kind: str, include: str | Sequence[str] | None, exclude: str | Sequence[str] | None) -> list[str]:
    names = list(catalog().components[kind])
    if include is not None:
        pats = [include] if isinstance(include, str) else list(include)
        names = [n for n in names if any(fnmatch.fnmatch(n, p) for p in pats)]
    if exclude is not None:
        pats = [exclude] if isinstance(exclude, str) else list(exclude)
        names = [n for n in names if not any(fnmatch.fnmatch(n, p) for p in pats)]
    return names


def get_component(kind: str, name: str) -> Component:
    """The component ``name`` of ``kind``; an unknown name lists the registered ones."""
    components = catalog().components[kind]
    if name not in components:
        plural = KINDS[kind][2]
        known = ", ".join(components) or "none"
        raise PluginError(
            f"unknown {kind.replace('_', ' ')} '{name}' (registered {plural}: {known}){did_you_mean(name, components)}"
        )
    return components[name]


def list_decoders(
    include: str | Sequence[str] | None = None, exclude: str | Sequence[str] | None = None
) -> list[str]:
    """Sorted decoder names, optionally filtered by shell-style patterns."""
    return _names("decoder", include, exclude)


def get_decoder_cls(name: str) -> type[Decoder]:
    return get_component("decoder", name).cls


def get_decoder(name: str, dims: EncoderDims | None = None, **options: Any) -> Decoder:
    """Build decoder ``name`` with ``options`` checked against its ``Config`` (paper defaults otherwise)."""
    cls = get_decoder_cls(name)
    return cls(cls.make_config(**options), dims)


def list_graph_layers(
    include: str | Sequence[str] | None = None, exclude: str | Sequence[str] | None = None
) -> list[str]:
    """Sorted graph layer names, optionally filtered by shell-style patterns."""
    return _names("graph_layer", include, exclude)


def get_graph_layer_cls(name: str) -> type[GraphLayer]:
    return get_component("graph_layer", name).cls


def get_graph_layer(name: str, channels: int = 32, **options: Any) -> GraphLayer:
    cls = get_graph_layer_cls(name)
    return cls(channels, cls.make_config(**options))


def list_datasets(
    include: str | Sequence[str] | None = None, exclude: str | Sequence[str] | None = None
) -> list[str]:
    """Sorted dataset adapter names, optionally filtered by shell-style patterns."""
    return _names("dataset", include, exclude)


def get_dataset_cls(name: str) -> type[DatasetAdapter]:
    return get_component("dataset", name).cls


def open_dataset(
    name: str,
    dataroot: str | Path,
    *,
    version: str = "",
    scene: SceneConfig | None = None,
    **options: Any,
) -> DatasetAdapter:
    """The adapter of dataset ``name`` on ``dataroot`` (its table ``version`` where it has one), with the
    scene config ``scene`` (default: the dataset's own) and its options checked against its ``Config``."""
    cls = get_dataset_cls(name)
    return cls.open(dataroot, version=version, scene=scene, config=cls.make_config(**options))


def plugin_leaderboard_rows() -> list[LeaderboardRow]:
    """Rows that plugins add to the leaderboard (hook ``predzoo_register_leaderboard_rows``)."""
    return list(catalog().leaderboard_rows)
