"""Base classes that plugins subclass: :class:`Decoder` and :class:`GraphLayer`.

A plugin class declares ``name`` (its lower-snake-case key in the registry, the CLI and ``registry.toml``)
and ``Config`` (a frozen dataclass holding the paper's defaults). Presets and overrides are checked
against ``Config``'s fields, so a plugin never parses options itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from predzoo.model.types import EncoderOutput, Prediction, Targets
from predzoo.options import Configurable, config_dict


@dataclass(frozen=True)
class EncoderDims:
    """Sizes of the encoder output a decoder is built for."""

    motion: int = 32
    node: int = 32


class Decoder(Configurable, nn.Module):
    """A prediction head: turns an :class:`EncoderOutput` into a :class:`Prediction` and scores it.

    Contract:

    * ``forward(enc, targets=None, *, generator=None)`` returns a :class:`Prediction`. ``targets`` is given
      only for teacher forcing (the pre-training stage decodes along the ground-truth traversal or goal);
      a decoder without such a mode ignores it. All sampling draws from ``generator`` when given.
    * ``loss(pred, targets)`` returns named scalar terms plus ``"total"``, the one to back-propagate.
    * A head that learns something from the data before training (anchors, a trajectory set, intention
      points) sets ``learns_priors`` and implements :meth:`fit_priors`; it registers what it learns as
      buffers in ``__init__`` (with their shapes, from the config), so checkpoints store them and loading
      one restores them. The trainer calls :meth:`fit_priors` once per training cache, config and seed,
      caches the result by their digest and hands it to :meth:`set_priors`.

    Shapes: see :mod:`predzoo.model.types`.
    """

    #: whether ``forward`` uses ``targets`` for teacher forcing (a pre-training stage makes sense).
    teacher_forced: ClassVar[bool] = False
    #: whether the trainer fits :meth:`fit_priors` on the training futures before the first step.
    learns_priors: ClassVar[bool] = False

    def __init__(self, config: Any = None, dims: EncoderDims | None = None) -> None:
        super().__init__()
        self.config = self.make_config(config)
        self.dims = dims or EncoderDims()

    @classmethod
    def kind(cls) -> str:
        return "decoder"

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        raise NotImplementedError(f"{type(self).__name__}.forward")

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        raise NotImplementedError(f"{type(self).__name__}.loss")

    def fit_priors(self, futures: np.ndarray, *, seed: int) -> dict[str, np.ndarray]:
        """What this head learns from the training split before training.

        :param futures: (N, F, 2) float32 ground-truth futures of the training targets, agent frame, in
            the cache's order (no augmentation).
        :param seed: the run's seed: the same seed and futures give the same arrays.
        :returns: buffer name → array of the buffer's shape (see :meth:`set_priors`).
        """
        raise NotImplementedError(f"{type(self).__name__}.fit_priors")

    def set_priors(self, priors: Mapping[str, np.ndarray]) -> None:
        """Copy ``priors`` into the buffers of the same names; a missing name or a wrong shape is a
        :class:`ValueError` naming it (a stale cached file, or a config it was not fitted for)."""
        buffers = dict(self.named_buffers())
        for name, value in priors.items():
            if name not in buffers:
                raise ValueError(f"{self.name}: no buffer {name!r} for a prior")
            target = buffers[name]
            if tuple(value.shape) != tuple(target.shape):
                raise ValueError(
                    f"{self.name}: prior {name!r} has shape {tuple(value.shape)}, "
                    f"the buffer {tuple(target.shape)}"
                )
            with torch.no_grad():
                target.copy_(torch.as_tensor(np.asarray(value), dtype=target.dtype))

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in config_dict(self.config).items())


class GraphLayer(Configurable, nn.Module):
    """One message-passing layer of the encoder's graph-layer slot, PyG style.

    Called as ``forward(x, edge_index)`` on the batch's real nodes only (one disconnected graph, as in
    torch-geometric batching); it keeps the feature size.

    Shapes:
        - **input:** node features ``(N, D)``, edge indices ``(2, E)`` (undirected, no self loops)
        - **output:** node features ``(N, D)``
    """

    def __init__(self, channels: int, config: Any = None) -> None:
        super().__init__()
        self.channels = channels
        self.config = self.make_config(config)

    @classmethod
    def kind(cls) -> str:
        return "graph layer"

    def forward(self, x: Tensor, edge_index: Tensor) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__}.forward")

    def reset_parameters(self) -> None:
        """Re-initialise the learnable parameters (called at the end of ``__init__``)."""

    def __repr__(self) -> str:
        opts = "".join(f", {k}={v!r}" for k, v in config_dict(self.config).items())
        return f"{type(self).__name__}({self.channels}, {self.channels}{opts})"
