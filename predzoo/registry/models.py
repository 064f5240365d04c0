"""Whole models from names: the registry hands the encoder its graph-layer class and the decoder plugin.

The model package never looks anything up by name; it is built here, from classes the registry resolves,
so the dependency runs one way (registry → model).

>>> model = build_predictor("gat2", "pgp")               # registry.toml presets
>>> model = build_predictor("gat2", "pgp", eval_samples=200)  # a decoder option overridden
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from predzoo.model.encoder import Encoder, EncoderConfig
from predzoo.model.predictor import Predictor, Stage
from predzoo.registry.components import get_decoder, get_graph_layer_cls, list_decoders
from predzoo.registry.registry_file import Presets, load_presets


def build_encoder(config: EncoderConfig | None = None) -> Encoder:
    """An :class:`Encoder` with the graph layer its config names (``none``, ``gcn``, ``gat`` or a plugin's)."""
    config = config or EncoderConfig()
    return Encoder(config, get_graph_layer_cls(config.graph_layer))


def build_predictor_from_config(
    encoder: EncoderConfig | None = None, decoder: str = "pgp", stage: Stage = "finetune", **options: Any
) -> Predictor:
    """A :class:`Predictor` from an :class:`EncoderConfig` and a decoder plugin name with ``options``."""
    enc = build_encoder(encoder)
    return Predictor(enc, get_decoder(decoder, enc.dims, **options), stage)


def build_predictor(
    encoder: str = "gat2",
    decoder: str = "pgp",
    *,
    registry: Presets | str | Path | None = None,
    stage: Stage = "finetune",
    **options: Any,
) -> Predictor:
    """A :class:`Predictor` from ``registry.toml`` preset names; ``options`` override the decoder preset's.

    A ``decoder`` that names no preset but a decoder plugin (a third party's, say) is built with the
    plugin's defaults.

    :param registry: parsed :class:`~predzoo.registry.Presets`, or the path of a ``registry.toml``
        (default: the lookup order of :func:`~predzoo.registry.registry_path`).
    """
    presets = registry if isinstance(registry, Presets) else load_presets(registry)
    enc = build_encoder(presets.encoder(encoder).config)
    if decoder not in presets.decoders and decoder in list_decoders():
        return Predictor(enc, get_decoder(decoder, enc.dims, **options), stage)
    preset = presets.decoder(decoder)
    return Predictor(enc, get_decoder(preset.plugin, enc.dims, **{**preset.options, **options}), stage)
