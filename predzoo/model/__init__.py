"""The model: the shared lane-graph encoder, the decoder/graph-layer base classes and :class:`Predictor`."""

from predzoo.model.base import Decoder, EncoderDims, GraphLayer, NoConfig
from predzoo.model.encoder import Encoder, EncoderConfig
from predzoo.model.predictor import Predictor
from predzoo.model.types import EncoderOutput, Prediction, Targets

__all__ = [
    "Decoder",
    "Encoder",
    "EncoderConfig",
    "EncoderDims",
    "EncoderOutput",
    "GraphLayer",
    "NoConfig",
    "Prediction",
    "Predictor",
    "Targets",
]
