"""MTP: multimodal regression of K trajectories and their probabilities (Cui et al., 2019; paper A.7).

Multi-head attention (32 heads, 128 dims) with the query from h_motion aggregates all node encodings into
C; a hidden layer on [h_motion, C] feeds two fully connected heads of size 240 (K = 10 trajectories of 12
(x, y) points) and 10 (mode logits). Loss (the reference's MTP loss without variances): the ADE of the mode
closest to the ground truth plus ``cls_weight`` × the cross-entropy of choosing that mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from predzoo import Decoder, EncoderDims, EncoderOutput, Prediction, Targets, hookimpl
from predzoo.model.layers import AttentionPool, ConcatLinear
from predzoo.model.sampling_decoder import winner_takes_all


@dataclass(frozen=True)
class MTPConfig:
    num_modes: int = 10
    future_steps: int = 12
    embed_dim: int = 128
    num_heads: int = 32
    #: hidden layer between [h_motion, C] and the two output heads.
    hidden_dim: int = 128
    cls_weight: float = 1.0


class MTPDecoder(Decoder):
    """Global attention context → K trajectories + K logits in one shot (no sampling)."""

    name = "mtp"
    Config = MTPConfig

    def __init__(self, config: MTPConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        self.attention = AttentionPool(d.motion, d.node, c.embed_dim, c.num_heads)
        self.hidden = ConcatLinear([d.motion, c.embed_dim], c.hidden_dim)
        self.traj_head = nn.Linear(c.hidden_dim, c.num_modes * c.future_steps * 2)
        self.prob_head = nn.Linear(c.hidden_dim, c.num_modes)

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        c = self.config
        b = enc.batch_size
        context = self.attention(enc.motion, enc.nodes, enc.node_mask)
        h = F.leaky_relu(self.hidden(enc.motion, context))
        traj = self.traj_head(h).view(b, c.num_modes, c.future_steps, 2)
        logits = self.prob_head(h)
        order = logits.argsort(dim=-1, descending=True, stable=True)
        traj = traj.gather(1, order[:, :, None, None].expand_as(traj))
        logits = logits.gather(1, order)
        return Prediction(traj=traj, probs=logits.softmax(-1), aux={"logits": logits})

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        reg, best = winner_takes_all(pred.traj, targets.future)
        cls = F.cross_entropy(pred.aux["logits"], best, reduction="none")
        reg, cls = reg.mean(), cls.mean()
        return {"reg": reg, "cls": cls, "total": reg + self.config.cls_weight * cls}


@hookimpl
def predzoo_register_decoders() -> list[type[MTPDecoder]]:
    return [MTPDecoder]
