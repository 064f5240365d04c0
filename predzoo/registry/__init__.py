"""The registry: every name a user can type, and what it resolves to.

Three pieces, one idea (the pytest split of hook specs, plugin manager and config):

- :mod:`~predzoo.registry.plugin_manager` loads the plugins: predzoo's own and third parties' entry
  points of the group ``predzoo``, validated against :mod:`predzoo.hookspecs`;
- :mod:`~predzoo.registry.components` collects the classes those plugins register (decoders, graph
  layers, datasets) and looks them up by name, torchvision style;
- :mod:`~predzoo.registry.registry_file` reads ``registry.toml``: named encoder and decoder presets and
  the leaderboard's tables;

and :mod:`~predzoo.registry.models` builds whole models from those names (imported on first use, as it
needs torch: looking names up does not).
"""

from __future__ import annotations

from predzoo.registry.components import (
    Catalog,
    Component,
    catalog,
    get_component,
    get_dataset_cls,
    get_decoder,
    get_decoder_cls,
    get_graph_layer,
    get_graph_layer_cls,
    list_components,
    list_datasets,
    list_decoders,
    list_graph_layers,
    open_dataset,
    plugin_leaderboard_rows,
)
from predzoo.registry.plugin_manager import (
    DISABLE_AUTOLOAD_ENV,
    ENTRY_POINT_GROUP,
    PluginInfo,
    PluginManager,
    PluginWarning,
    build_plugin_manager,
    get_plugin_manager,
    list_plugins,
    reset_plugin_manager,
)
from predzoo.registry.registry_file import (
    DecoderPreset,
    EncoderPreset,
    Presets,
    load_presets,
    packaged_registry,
    registry_path,
)

__all__ = [
    "DISABLE_AUTOLOAD_ENV",
    "ENTRY_POINT_GROUP",
    "Catalog",
    "Component",
    "DecoderPreset",
    "EncoderPreset",
    "PluginInfo",
    "PluginManager",
    "PluginWarning",
    "Presets",
    "build_plugin_manager",
    "build_predictor",
    "catalog",
    "get_component",
    "get_dataset_cls",
    "get_decoder",
    "get_decoder_cls",
    "get_graph_layer",
    "get_graph_layer_cls",
    "get_plugin_manager",
    "list_components",
    "list_datasets",
    "list_decoders",
    "list_graph_layers",
    "list_plugins",
    "load_presets",
    "open_dataset",
    "packaged_registry",
    "plugin_leaderboard_rows",
    "registry_path",
    "reset_plugin_manager",
]


def __getattr__(name: str) -> object:
    if name == "build_predictor":
        from predzoo.registry.models import build_predictor

        return build_predictor
    raise AttributeError(f"module 'predzoo.registry' has no attribute {name!r}")
