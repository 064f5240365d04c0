"""predzoo: a plug-in zoo of lane-graph trajectory predictors (PGP and its ablations).

Plugins import everything they need from here: ``hookimpl`` and the base types they subclass or return.
The names are resolved on first use, so ``import predzoo`` (and the data tools) stay light and do not
import torch until a model type is asked for.
"""

from __future__ import annotations

from predzoo.lazy import lazy_exports

__version__ = "0.1.0"

#: public name → module that defines it
_EXPORTS = {
    "SceneConfig": "predzoo.scene_config",
    "SceneSample": "predzoo.schema",
    "DatasetAdapter": "predzoo.data.adapter",
    "SubmissionFormat": "predzoo.data.adapter",
    "SkipSample": "predzoo.data.scene",
    "hookimpl": "predzoo.hookspecs",
    "Decoder": "predzoo.model",
    "EncoderDims": "predzoo.model",
    "EncoderOutput": "predzoo.model",
    "GraphLayer": "predzoo.model",
    "NoConfig": "predzoo.options",
    "Prediction": "predzoo.model",
    "Predictor": "predzoo.model",
    "Targets": "predzoo.model",
    "LeaderboardRow": "predzoo.leaderboard_rows",
    "from_pretrained": "predzoo.zoo",
    "shipped_models": "predzoo.zoo",
}
__all__ = sorted([*_EXPORTS, "__version__"])


__getattr__, __dir__ = lazy_exports("predzoo", _EXPORTS, globals())
