"""Registered plugin classes by name, torchvision style: discover, look up, build.

>>> list_decoders()
['covernet', 'goals_lv', 'lv_only', 'mtp', 'mtr', 'multipath', 'pgp', 'traversal_only']
>>> get_decoder_cls("pgp").Config().eval_samples
1000
>>> decoder = get_decoder("pgp", train_samples=100)

Components come from the plugins' ``predzoo_register_*`` hooks (:mod:`predzoo.hookspecs`), called once
per plugin manager (:mod:`predzoo.registry.plugin_manager`). An unknown name is an error listing the known
ones, and the plugins that failed to load (one of them may be its provider).

A name registered twice is never "last one wins". A built-in's name always means the built-in: a third
party's class of that name is set aside with a :class:`~predzoo.registry.plugin_manager.PluginWarning`.
A name that two third parties register is refused: looking it up is an error naming both, and every
other name still works. A plugin whose hook raises or returns something else than a list of classes
gives no components and is recorded like a plugin that failed to import. ``predzoo plugins`` lists all
of it, clashes and failures included.
"""

from __future__ import annotations

import fnmatch
import importlib
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from predzoo.errors import PluginError, did_you_mean
from predzoo.leaderboard_rows import LeaderboardRow
from predzoo.registry.plugin_manager import (
    DISABLE_AUTOLOAD_ENV,
    PluginInfo,
    PluginManager,
    PluginWarning,
    get_plugin_manager,
)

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


@dataclass(frozen=True)
class Clash:
    """A component set aside because another plugin registered its name too."""

    component: Component
    message: str


@dataclass
class Catalog:
    """Every usable component by kind and name, and what was set aside while collecting them."""

    components: dict[str, dict[str, Component]] = field(default_factory=dict)
    leaderboard_rows: list[LeaderboardRow] = field(default_factory=list)
    #: plugins that failed to load, or whose hook failed or answered wrongly (``error`` says how)
    problems: list[PluginInfo] = field(default_factory=list)
    clashes: list[Clash] = field(default_factory=list)
    #: (kind, name) → the error a lookup of a name two third parties claim raises
    refused: dict[tuple[str, str], str] = field(default_factory=dict)


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _info(pm: PluginManager, plugin_name: str, plugin: object) -> PluginInfo:
    return pm.infos.get(plugin_name) or PluginInfo(
        name=plugin_name, module=getattr(plugin, "__name__", repr(plugin))
    )


def _answers(pm: PluginManager, hook_name: str, cat: Catalog) -> Iterator[tuple[PluginInfo, Any]]:
    """Call every implementation of a no-argument hook; one that raises is recorded as a problem."""
    for impl in getattr(pm.hook, hook_name).get_hookimpls():
        info = _info(pm, impl.plugin_name, impl.plugin)
        try:
            result = impl.function()
        except Exception as exc:
            error = f"{info.describe()}: {hook_name}() raised {type(exc).__name__}: {exc}"
            cat.problems.append(replace(info, error=_one_line(error)))
            continue
        if result is not None:
            yield info, result


def _base(kind: str) -> type:
    module, _, name = KINDS[kind][1].partition(":")
    return getattr(importlib.import_module(module), name)


def _checked_classes(info: PluginInfo, hook_name: str, base: type, result: Any) -> list[type]:
    """The classes a hook returned, or a ``PluginError`` naming the plugin and what is wrong."""
    if not isinstance(result, (list, tuple)):
        raise PluginError(f"{info.describe()}: {hook_name}() must return a list of classes, got {result!r}")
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
    return list(result)


def _where(c: Component) -> str:
    return f"{c.cls.__module__}.{c.cls.__qualname__} by {c.plugin.describe()}"


def _collect(pm: PluginManager, kind: str, cat: Catalog) -> dict[str, Component]:
    """The components of ``kind`` by name, each name settled as the module docstring says."""
    hook_name, _, _ = KINDS[kind]
    base = _base(kind)
    claims: dict[str, list[Component]] = {}
    for info, result in _answers(pm, hook_name, cat):
        try:
            classes = _checked_classes(info, hook_name, base, result)
        except PluginError as exc:
            cat.problems.append(replace(info, error=_one_line(str(exc))))
            continue
        for cls in classes:
            same = claims.setdefault(cls.name, [])
            if not any(c.cls is cls for c in same):
                same.append(Component(kind=kind, name=cls.name, cls=cls, plugin=info))
    what = kind.replace("_", " ")
    found: dict[str, Component] = {}
    for name, claimants in sorted(claims.items()):
        claimants.sort(key=lambda c: (not c.plugin.builtin, c.plugin.name))
        builtins = [c for c in claimants if c.plugin.builtin]
        if len(claimants) == 1 or len(builtins) == 1:
            found[name] = claimants[0]
            for other in claimants[1:]:
                cat.clashes.append(
                    Clash(
                        other,
                        f"{what} '{name}' of {other.plugin.describe()} ({other.cls.__module__}."
                        f"{other.cls.__qualname__}) is set aside: the name belongs to predzoo's built-in "
                        f"{claimants[0].cls.__module__}.{claimants[0].cls.__qualname__}; rename it",
                    )
                )
            continue
        message = f"{what} '{name}' is registered twice: {' and '.join(map(_where, claimants))}; rename one"
        cat.refused[(kind, name)] = message
        cat.clashes.extend(Clash(c, message) for c in claimants)
    return found


def _collect_rows(pm: PluginManager, cat: Catalog) -> list[LeaderboardRow]:
    rows = []
    for info, result in _answers(pm, "predzoo_register_leaderboard_rows", cat):
        rows_given = result if isinstance(result, (list, tuple)) else [result]
        bad = [row for row in rows_given if not isinstance(row, LeaderboardRow)]
        if bad:
            error = f"{info.describe()}: predzoo_register_leaderboard_rows() returned {bad[0]!r}, not a LeaderboardRow"
            cat.problems.append(replace(info, error=_one_line(error)))
            continue
        rows.extend(rows_given)
    return rows


def catalog(pm: PluginManager | None = None) -> Catalog:
    """Every component of every kind, collected once per plugin manager; what was set aside on the way
    is warned about then (:class:`~predzoo.registry.plugin_manager.PluginWarning`)."""
    pm = pm or get_plugin_manager()
    if pm.catalog is None:
        cat = Catalog(problems=[replace(f, error=_one_line(f.error or "")) for f in pm.failures])
        cat.components = {kind: _collect(pm, kind, cat) for kind in KINDS}
        cat.leaderboard_rows = _collect_rows(pm, cat)
        pm.catalog = cat
        _warn(cat)
    return pm.catalog


def _warn(cat: Catalog) -> None:
    messages = [
        f"{p.error} (the rest of predzoo works; {DISABLE_AUTOLOAD_ENV}=1 loads only predzoo's own plugins)"
        for p in cat.problems
    ]
    messages += [c.message for c in cat.clashes]
    for message in dict.fromkeys(messages):
        warnings.warn(message, PluginWarning, stacklevel=4)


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
    """The component ``name`` of ``kind``; an unknown name lists the registered ones, and the plugins
    that failed to load (its provider may be one of them)."""
    cat = catalog()
    if (kind, name) in cat.refused:
        raise PluginError(cat.refused[(kind, name)])
    components = cat.components[kind]
    if name not in components:
        plural = KINDS[kind][2]
        known = ", ".join(components) or "none"
        failed = ""
        if cat.problems:
            more = f" (and {len(cat.problems) - 1} more)" if len(cat.problems) > 1 else ""
            failed = f"; a plugin that failed to load may provide it: {cat.problems[0].error}{more}"
        raise PluginError(
            f"unknown {kind.replace('_', ' ')} '{name}' (registered {plural}: {known})"
            f"{did_you_mean(name, components)}{failed}"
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
