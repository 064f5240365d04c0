"""predzoo: a plug-in zoo of lane-graph trajectory predictors (PGP and its ablations)."""

from predzoo.config import SceneConfig
from predzoo.schema import SceneSample

__version__ = "0.1.0"
__all__ = ["SceneConfig", "SceneSample", "__version__"]
