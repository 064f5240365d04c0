"""``registry.toml``: named encoder and decoder presets and the leaderboard's tables.

Layout (see the file itself for the paper's settings)::

    [encoder.gat2]                      # an encoder preset: EncoderConfig fields
    graph_layer = "gat"
    num_layers = 2
    [encoder.gat2.graph_layer_options]  # the graph layer plugin's own Config fields
    heads = 1

    [decoder.pgp]                       # a decoder preset: the plugin's Config fields
    plugin = "pgp"                      # optional, defaults to the preset name
    train_samples = 200

    [leaderboard.encoder_ablation]      # one table of the leaderboard
    caption = "Encoder ablations"
    metrics = ["minADE_5", ...]
    rows = [{ encoder = "suc", decoder = "pgp", label = "E_suc" }, ...]

Every key is checked: an unknown key, an unknown plugin or preset name, or a value of the wrong type is a
``PluginError`` naming the key, e.g. ``registry.toml: encoder.gat2.num_layers: expected int, got str``.
Where it is read from: an explicit path, else ``$PREDZOO_REGISTRY``, else ``./registry.toml``, else the
copy packaged with predzoo (``predzoo/registry/registry.toml``, a link to the checkout's top-level
``registry.toml`` that the wheel stores as a file, so there is one source).
"""

from __future__ import annotations

import importlib.resources
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from predzoo.errors import PluginError, did_you_mean
from predzoo.leaderboard_rows import LeaderboardRow, LeaderboardTable
from predzoo.model.encoder_config import EncoderConfig
from predzoo.options import build_config, config_dict
from predzoo.registry.components import catalog, get_component, get_decoder

REGISTRY_ENV = "PREDZOO_REGISTRY"
REGISTRY_FILE = "registry.toml"


@dataclass(frozen=True)
class EncoderPreset:
    name: str
    config: Any  # EncoderConfig
    description: str = ""


@dataclass(frozen=True)
class DecoderPreset:
    name: str
    plugin: str
    options: dict[str, Any]
    description: str = ""

    def build(self, dims: Any = None) -> Any:
        return get_decoder(self.plugin, dims, **self.options)


@dataclass(frozen=True)
class Presets:
    """The parsed ``registry.toml``."""

    path: Path
    encoders: dict[str, EncoderPreset]
    decoders: dict[str, DecoderPreset]
    leaderboard: dict[str, LeaderboardTable]

    def encoder(self, name: str) -> EncoderPreset:
        return _lookup(self.encoders, name, "encoder preset", self.path)

    def decoder(self, name: str) -> DecoderPreset:
        return _lookup(self.decoders, name, "decoder preset", self.path)

    def tables(self, extra_rows: list[LeaderboardRow] | None = None) -> dict[str, LeaderboardTable]:
        """The leaderboard tables with ``extra_rows`` (from plugins) appended, new tables created."""
        tables = dict(self.leaderboard)
        for row in extra_rows or ():
            table = tables.get(row.table) or LeaderboardTable(row.table, row.table, (), ())
            tables[row.table] = LeaderboardTable(
                table.name, table.caption, table.metrics, (*table.rows, row), table.source
            )
        return tables


def _lookup(items: dict[str, Any], name: str, what: str, path: Path) -> Any:
    if name not in items:
        known = ", ".join(sorted(items)) or "none"
        raise PluginError(f"unknown {what} '{name}' in {path} (known: {known}){did_you_mean(name, items)}")
    return items[name]


def registry_path(path: str | Path | None = None) -> Path:
    """Which ``registry.toml`` to read (see the module docstring)."""
    if path is not None:
        return Path(path)
    if os.environ.get(REGISTRY_ENV):
        return Path(os.environ[REGISTRY_ENV])
    here = Path.cwd() / REGISTRY_FILE
    if here.is_file():
        return here
    return packaged_registry()


def packaged_registry() -> Path:
    """The ``registry.toml`` shipped inside the package (package data, found with ``importlib.resources``)."""
    resource = importlib.resources.files("predzoo.registry") / REGISTRY_FILE
    return Path(str(resource))


class _Checker:
    """Walks the parsed TOML, naming the key path in every error."""

    def __init__(self, path: Path, check_plugins: bool) -> None:
        self.path, self.check_plugins = path, check_plugins

    def fail(self, where: str, message: str) -> PluginError:
        return PluginError(f"{self.path.name}: {where}: {message}")

    def table(self, value: Any, where: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected a table, got {type(value).__name__}")
        return value

    def string(self, value: Any, where: str) -> str:
        if not isinstance(value, str):
            raise self.fail(where, f"expected str, got {type(value).__name__}")
        return value

    def strings(self, value: Any, where: str) -> tuple[str, ...]:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(where, "expected a list of str")
        return tuple(value)

    def only(self, table: dict[str, Any], known: set[str], where: str) -> None:
        for key in table:
            if key not in known:
                names = ", ".join(sorted(known))
                raise self.fail(where, f"unknown key '{key}' (known: {names}){did_you_mean(key, known)}")

    def config(self, cls: type, values: dict[str, Any], where: str) -> Any:
        try:
            return build_config(cls, values, where)
        except PluginError as exc:
            raise PluginError(f"{self.path.name}: {exc}") from None

    def component(self, kind: str, name: str, where: str) -> Any:
        catalog()  # collected first: a plugin's own failure is not this key's
        try:
            return get_component(kind, name).cls
        except PluginError as exc:
            raise self.fail(where, str(exc)) from None


def load_presets(path: str | Path | None = None, *, check_plugins: bool = True) -> Presets:
    """Parse and check ``registry.toml``.

    :param check_plugins: also check plugin names and plugin options against the registry (needs the
        plugins to load); ``False`` checks the file's own structure only.
    """
    path = registry_path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PluginError(f"{path}: registry file not found (set ${REGISTRY_ENV} to point at one)") from None
    except tomllib.TOMLDecodeError as exc:
        raise PluginError(f"{path}: invalid TOML: {exc}") from None
    chk = _Checker(path, check_plugins)
    chk.only(data, {"encoder", "decoder", "leaderboard"}, "top level")

    encoders: dict[str, EncoderPreset] = {}
    for name, raw in chk.table(data.get("encoder", {}), "encoder").items():
        where = f"encoder.{name}"
        values = dict(chk.table(raw, where))
        description = chk.string(values.pop("description", ""), f"{where}.description")
        config = chk.config(EncoderConfig, values, where)
        if check_plugins:
            layer = chk.component("graph_layer", config.graph_layer, f"{where}.graph_layer")
            chk.config(layer.Config, config.graph_layer_options, f"{where}.graph_layer_options")
        encoders[name] = EncoderPreset(name, config, description)

    decoders: dict[str, DecoderPreset] = {}
    for name, raw in chk.table(data.get("decoder", {}), "decoder").items():
        where = f"decoder.{name}"
        values = dict(chk.table(raw, where))
        description = chk.string(values.pop("description", ""), f"{where}.description")
        plugin = chk.string(values.pop("plugin", name), f"{where}.plugin")
        if check_plugins:
            cls = chk.component("decoder", plugin, f"{where}.plugin")
            values = config_dict(chk.config(cls.Config, values, where))
        decoders[name] = DecoderPreset(name, plugin, values, description)

    tables: dict[str, LeaderboardTable] = {}
    for name, raw in chk.table(data.get("leaderboard", {}), "leaderboard").items():
        where = f"leaderboard.{name}"
        table = chk.table(raw, where)
        chk.only(table, {"caption", "source", "metrics", "rows"}, where)
        rows = []
        raw_rows = table.get("rows", [])
        if not isinstance(raw_rows, list):
            raise chk.fail(f"{where}.rows", "expected a list of tables")
        for i, raw_row in enumerate(raw_rows):
            rw = f"{where}.rows[{i}]"
            row = chk.table(raw_row, rw)
            chk.only(row, {"encoder", "decoder", "label", "paper", "choose"}, rw)
            for key in ("encoder", "decoder"):
                if key not in row:
                    raise chk.fail(rw, f"missing key '{key}'")
            encoder = chk.string(row["encoder"], f"{rw}.encoder")
            decoder = chk.string(row["decoder"], f"{rw}.decoder")
            if encoder not in encoders:
                raise chk.fail(
                    f"{rw}.encoder", f"unknown encoder preset '{encoder}'{did_you_mean(encoder, encoders)}"
                )
            if decoder not in decoders:
                raise chk.fail(
                    f"{rw}.decoder", f"unknown decoder preset '{decoder}'{did_you_mean(decoder, decoders)}"
                )
            paper = chk.table(row.get("paper", {}), f"{rw}.paper")
            for metric, value in paper.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise chk.fail(f"{rw}.paper.{metric}", f"expected float, got {type(value).__name__}")
            label = chk.string(row["label"], f"{rw}.label") if "label" in row else None
            paper_values = {k: float(v) for k, v in paper.items()}
            choose = tuple(chk.strings(row.get("choose", []), f"{rw}.choose"))
            for other in choose:
                if other not in decoders:
                    raise chk.fail(
                        f"{rw}.choose", f"unknown decoder preset '{other}'{did_you_mean(other, decoders)}"
                    )
            if choose and decoder not in choose:
                raise chk.fail(f"{rw}.choose", f"must include the row's decoder '{decoder}'")
            rows.append(LeaderboardRow(name, encoder, decoder, label, paper_values, choose))
        tables[name] = LeaderboardTable(
            name=name,
            caption=chk.string(table.get("caption", name), f"{where}.caption"),
            metrics=chk.strings(table.get("metrics", []), f"{where}.metrics"),
            rows=tuple(rows),
            source=chk.string(table["source"], f"{where}.source") if "source" in table else None,
        )
    return Presets(path=path, encoders=encoders, decoders=decoders, leaderboard=tables)
