"""The model: the shared lane-graph encoder, the decoder/graph-layer base classes and :class:`Predictor`.

The names are resolved on first use, so that importing a light module of the package
(:mod:`~predzoo.model.encoder_config`, :mod:`~predzoo.model.types`) does not import torch-geometric.
"""

from __future__ import annotations

from predzoo.lazy import lazy_exports

#: public name → module that defines it
_EXPORTS = {
    "Decoder": "predzoo.model.base",
    "EncoderDims": "predzoo.model.base",
    "GraphLayer": "predzoo.model.base",
    "Encoder": "predzoo.model.encoder",
    "EncoderConfig": "predzoo.model.encoder_config",
    "NoConfig": "predzoo.options",
    "Predictor": "predzoo.model.predictor",
    "EncoderOutput": "predzoo.model.types",
    "Prediction": "predzoo.model.types",
    "Targets": "predzoo.model.types",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("predzoo.model", _EXPORTS, globals())
