"""The plugin manager: hook specs first, then every entry point of the group ``predzoo``.

predzoo's built-ins (``plugins/``, imported as ``predzoo_plugins``) are entry points of predzoo's own
distribution, so they load exactly like a third party's. Rather than pluggy's
``load_setuptools_entrypoints`` (which skips a taken name silently and stops at the first failing import),
the entry points are walked here: a plugin that fails to import or to validate is recorded with its name
and distribution while the rest load, and ``check_pending()`` runs after each plugin so a misspelt hook
is blamed on the right one. No failure stops the manager: it is listed by ``predzoo plugins``, warned
about (:class:`PluginWarning`) and named by a lookup of a name nobody provides, so a broken third-party
plugin stops only the commands that need it.

Entry-point names: the built-ins load first, so a built-in's name is never taken; a third party declaring
one is not imported, and is recorded as failed. Of two third parties sharing a name, the first in name
order loads and the second is recorded as failed, naming both.

``PREDZOO_DISABLE_PLUGIN_AUTOLOAD=1`` loads only predzoo's own entry points.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, replace
from importlib import metadata
from typing import Any

import pluggy

from predzoo import hookspecs
from predzoo.errors import PluginError

ENTRY_POINT_GROUP = "predzoo"
DISABLE_AUTOLOAD_ENV = "PREDZOO_DISABLE_PLUGIN_AUTOLOAD"
BUILTIN_DISTRIBUTION = "predzoo"


class PluginWarning(UserWarning):
    """A plugin that failed to load, or a name of it that was set aside; the rest of predzoo works."""


@dataclass(frozen=True)
class PluginInfo:
    """Where a registered (or failed) plugin came from."""

    #: the entry-point name, also its pluggy name.
    name: str
    #: the entry-point value (an importable module path), or the object's repr for a direct registration.
    module: str
    distribution: str | None = None
    version: str | None = None
    builtin: bool = False
    #: why it did not load (only for failures).
    error: str | None = None

    @property
    def provider(self) -> str:
        """``distribution version`` for messages, or ``<registered directly>`` without a distribution."""
        if self.distribution is None:
            return "<registered directly>"
        return f"{self.distribution} {self.version}".strip()

    def describe(self) -> str:
        return f"plugin '{self.name}' from {self.provider}"


def _normalise(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "-")


def _autoload_disabled() -> bool:
    return os.environ.get(DISABLE_AUTOLOAD_ENV, "").strip().lower() not in ("", "0", "false", "no")


class PluginManager(pluggy.PluginManager):
    """pluggy's manager with predzoo's specs and a record of each plugin's origin and failures."""

    def __init__(self) -> None:
        super().__init__(hookspecs.PROJECT)
        self.add_hookspecs(hookspecs)
        self.infos: dict[str, PluginInfo] = {}
        self.failures: list[PluginInfo] = []
        #: component catalogue built by :mod:`predzoo.registry.components`; dropped whenever plugins change.
        self.catalog: Any = None

    def register(self, plugin: object, name: str | None = None) -> str | None:
        self.catalog = None
        return super().register(plugin, name)

    def unregister(self, plugin: object | None = None, name: str | None = None) -> Any:
        self.catalog = None
        return super().unregister(plugin, name)

    def add_plugin(self, plugin: object, info: PluginInfo) -> None:
        """Register ``plugin`` under ``info.name`` and validate its hooks; raise a named ``PluginError``."""
        self.check_name(info)
        try:
            self.register(plugin, name=info.name)
        except (ValueError, pluggy.PluginValidationError) as exc:
            raise PluginError(f"{info.describe()} is invalid: {exc}") from exc
        try:
            self.check_pending()
        except pluggy.PluginValidationError as exc:
            self.unregister(name=info.name)
            raise PluginError(f"{info.describe()} is invalid: {exc}") from exc
        self.infos[info.name] = info

    def check_name(self, info: PluginInfo) -> None:
        """Raise a ``PluginError`` naming both plugins when ``info.name`` is taken."""
        taken = self.infos.get(info.name)
        if taken is None:
            return
        if taken.builtin and not info.builtin:
            raise PluginError(
                f"{info.describe()} uses the entry-point name '{info.name}' of predzoo's built-in "
                f"{taken.describe()}; it was not loaded (the built-in is kept): rename its entry point"
            )
        raise PluginError(
            f"{info.describe()} clashes with {taken.describe()}: both use the "
            f"entry-point name '{info.name}'; rename one"
        )

    def load_entry_points(self, entry_points: Iterable[metadata.EntryPoint] | None = None) -> None:
        """Import and register every ``predzoo`` entry point, built-ins first, recording failures instead
        of stopping."""
        if entry_points is None:
            entry_points = metadata.entry_points(group=ENTRY_POINT_GROUP)
        only_builtin = _autoload_disabled()
        infos = [(_entry_point_info(ep), ep) for ep in entry_points]
        for info, ep in sorted(infos, key=lambda pair: (not pair[0].builtin, pair[0].name)):
            if only_builtin and not info.builtin:
                continue
            try:
                self.check_name(info)  # before importing: a plugin that cannot be registered never runs
                try:
                    plugin = ep.load()
                except Exception as exc:  # any import-time failure is the plugin's, reported by name
                    raise PluginError(
                        f"{info.describe()} failed to import: {type(exc).__name__}: {exc}"
                    ) from exc
                self.add_plugin(plugin, info)
            except PluginError as exc:
                self.failures.append(replace(info, error=str(exc)))

    def raise_on_failure(self) -> None:
        """Raise the first recorded load failure as one ``PluginError``."""
        if self.failures:
            first = self.failures[0]
            more = f" (and {len(self.failures) - 1} more)" if len(self.failures) > 1 else ""
            raise PluginError(
                f"{first.error}{more}; fix or uninstall it, or set {DISABLE_AUTOLOAD_ENV}=1 to load only "
                "predzoo's own plugins"
            )


def _entry_point_info(ep: metadata.EntryPoint) -> PluginInfo:
    dist = getattr(ep, "dist", None)
    dist_name = dist.metadata["Name"] if dist is not None else None
    return PluginInfo(
        name=ep.name,
        module=ep.value,
        distribution=dist_name,
        version=dist.version if dist is not None else None,
        builtin=dist_name is not None and _normalise(dist_name) == BUILTIN_DISTRIBUTION,
    )


_manager: PluginManager | None = None


def build_plugin_manager(entry_points: Iterable[metadata.EntryPoint] | None = None) -> PluginManager:
    """A fresh manager: specs, then the entry points (all of them, or ``entry_points`` for tests)."""
    pm = PluginManager()
    pm.load_entry_points(entry_points)
    return pm


def get_plugin_manager(strict: bool = False) -> PluginManager:
    """The process-wide manager, built on first use.

    :param strict: raise a ``PluginError`` naming the plugin if any failed to load. Commands do not:
        a failure stops only a lookup of a name nobody provides (:mod:`predzoo.registry.components`).
    """
    global _manager
    if _manager is None:
        _manager = build_plugin_manager()
    if strict:
        _manager.raise_on_failure()
    return _manager


def reset_plugin_manager() -> None:
    """Forget the cached manager (tests, or after installing a plugin in-process)."""
    global _manager
    _manager = None


def list_plugins(strict: bool = False) -> list[PluginInfo]:
    """Every plugin known to the manager, loaded or failed, sorted by name."""
    pm = get_plugin_manager(strict=strict)
    return sorted([*pm.infos.values(), *pm.failures], key=lambda i: i.name)
