"""Plugin options: the frozen config dataclasses that plugins declare, built and checked in one place.

One place turns loose values (``registry.toml`` tables, CLI overrides, keyword arguments) into a plugin's
``Config``, so every caller gets the same messages: ``decoder.pgp.train_samples: expected int, got str``
or ``encoder.gat2: unknown key 'num_layer' (known: ...; did you mean 'num_layers'?)``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar, Literal, TypeVar, Union

from predzoo.errors import PluginError, did_you_mean

C = TypeVar("C")

_MISSING = object()


def describe_type(tp: Any) -> str:
    """A short human name for an annotation: ``int``, ``list of float``, ``'mean' | 'max'``."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        return " or ".join(describe_type(a) for a in typing.get_args(tp))
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (tuple, list):
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return f"list of {describe_type(args[0])}" if args else "list"
    if origin is dict:
        return "table"
    if tp is type(None):
        return "nothing"
    return getattr(tp, "__name__", str(tp))


def coerce(value: Any, tp: Any) -> Any:
    """Return ``value`` converted to annotation ``tp`` (int → float, list → tuple) or ``_MISSING``."""
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        for arg in typing.get_args(tp):
            out = coerce(value, arg)
            if out is not _MISSING:
                return out
        return _MISSING
    if tp is type(None):
        return None if value is None else _MISSING
    if origin is Literal:
        return value if value in typing.get_args(tp) else _MISSING
    if tp is bool:
        return value if isinstance(value, bool) else _MISSING
    if tp is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _MISSING
    if tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return float(value) if ok else _MISSING
    if tp is str:
        return value if isinstance(value, str) else _MISSING
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return _MISSING
        args = typing.get_args(tp)
        if (len(args) == 2 and args[1] is Ellipsis) or origin is list:
            elem = args[0] if args else Any
            items = [coerce(v, elem) for v in value]
        else:
            if len(args) != len(value):
                return _MISSING
            items = [coerce(v, a) for v, a in zip(value, args, strict=True)]
        if any(i is _MISSING for i in items):
            return _MISSING
        return tuple(items) if origin is tuple else list(items)
    if origin is dict or tp is dict:
        return dict(value) if isinstance(value, Mapping) else _MISSING
    return value if isinstance(value, tp) else _MISSING


def build_config(config_cls: type[C], values: Mapping[str, Any], where: str) -> C:
    """Build ``config_cls`` (a dataclass) from ``values``, checking names and types.

    :param where: the key path to name in errors, e.g. ``"decoder.pgp"``.
    :raises PluginError: on an unknown key or a value of the wrong type.
    """
    if not dataclasses.is_dataclass(config_cls):
        raise PluginError(f"{where}: {config_cls!r} is not a dataclass config")
    hints = typing.get_type_hints(config_cls)
    known = {f.name: hints.get(f.name, Any) for f in dataclasses.fields(config_cls) if f.init}
    kwargs = {}
    for key, value in values.items():
        if key not in known:
            names = ", ".join(sorted(known)) or "none"
            raise PluginError(f"{where}: unknown key '{key}' (known: {names}){did_you_mean(key, known)}")
        out = coerce(value, known[key])
        if out is _MISSING:
            raise PluginError(
                f"{where}.{key}: expected {describe_type(known[key])}, got {type(value).__name__} ({value!r})"
            )
        kwargs[key] = out
    try:
        return config_cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a __post_init__ check
        raise PluginError(f"{where}: {exc}") from exc


def config_dict(config: Any) -> dict[str, Any]:
    """The fields of a config dataclass as a plain dict (for reprs, JSON and checkpoints)."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


@dataclasses.dataclass(frozen=True)
class NoConfig:
    """The config of a plugin without options."""


class Configurable:
    """A plugin class with a registry ``name`` and a ``Config`` of options (decoders, graph layers and
    dataset adapters all are); it needs no torch, so the dataset plugins' base stays light."""

    name: ClassVar[str] = ""
    Config: ClassVar[type] = NoConfig

    @classmethod
    def make_config(cls, config: Any = None, **options: Any) -> Any:
        """``config`` (an instance of ``Config``) or ``Config`` built from ``options``, checked."""
        where = f"{cls.kind()} '{cls.name}'"
        if config is None:
            return build_config(cls.Config, options, where)
        if not isinstance(config, cls.Config):
            raise PluginError(f"{where}: expected a {cls.Config.__name__}, got {type(config).__name__}")
        if options:
            return build_config(cls.Config, {**config_dict(config), **options}, where)
        return config

    @classmethod
    def kind(cls) -> str:
        return "plugin"
