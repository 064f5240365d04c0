"""Whole models from names: the one way to build a :class:`Predictor`.

The model package never looks anything up by name; it is built here, from classes the registry resolves,
so the dependency runs one way (registry → model).

>>> model = build_predictor("gat2", "pgp")                    # registry.toml presets
>>> model = build_predictor("gat2", "pgp", eval_samples=200)  # a decoder option overridden
>>> model = build_predictor(EncoderConfig(num_layers=1), "constvel")  # a config, a plugin's defaults
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from predzoo.model.encoder import Encoder, EncoderConfig
from predzoo.model.predictor import Predictor, Stage
from predzoo.registry.components import get_decoder, get_graph_layer_cls, list_decoders
from predzoo.registry.registry_file import Presets, load_presets


def build_predictor(
    encoder: str | EncoderConfig = "gat2",
    decoder: str = "pgp",
    *,
    registry: Presets | str | Path | None = None,
    stage: Stage = "finetune",
    **options: Any,
) -> Predictor:
    """A :class:`Predictor` of an encoder and a decoder; ``options`` override the decoder's.

    :param encoder: an encoder preset of ``registry.toml`` or an :class:`EncoderConfig`.
    :param decoder: a decoder preset of ``registry.toml`` or, where no preset has the name, a decoder
        plugin (a third party's, say), built with the plugin's defaults.
    :param registry: parsed :class:`~predzoo.registry.Presets`, or the path of a ``registry.toml``
        (default: the lookup order of :func:`~predzoo.registry.registry_path`); read only for names.
    """
    presets = registry if isinstance(registry, Presets) else load_presets(registry)
    config = presets.encoder(encoder).config if isinstance(encoder, str) else encoder
    enc = Encoder(config, get_graph_layer_cls(config.graph_layer))
    if decoder not in presets.decoders and decoder in list_decoders():
        return Predictor(enc, get_decoder(decoder, enc.dims, **options), stage)
    preset = presets.decoder(decoder)
    return Predictor(enc, get_decoder(preset.plugin, enc.dims, **{**preset.options, **options}), stage)
