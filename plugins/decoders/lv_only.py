"""LV-only: trajectories conditioned on one context of the whole graph and a latent variable (A.7).

Multi-head attention (32 heads, 128 dims) with the query from h_motion aggregates *all* node encodings
into C; ``MLP([h_motion, C, z] → 128 → 24)`` with z ~ N(0, I₅) gives each sample; K-means gives the
modes. No traversals, no policy: motion-profile diversity without route diversity (paper Table 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from predzoo import EncoderDims, EncoderOutput, Prediction, Targets, hookimpl
from predzoo.model.layers import AttentionPool, ConcatMLP
from predzoo.model.sampling_decoder import SamplingConfig, SamplingDecoder, latent_samples


@dataclass(frozen=True)
class LVOnlyConfig(SamplingConfig):
    embed_dim: int = 128
    num_heads: int = 32
    latent_dim: int = 5


class LVOnlyDecoder(SamplingDecoder):
    """Global attention context + latent variable."""

    name = "lv_only"
    Config = LVOnlyConfig

    def __init__(self, config: LVOnlyConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        self.attention = AttentionPool(d.motion, d.node, c.embed_dim, c.num_heads)
        self.trajectory = ConcatMLP([d.motion, c.embed_dim, c.latent_dim], [c.hidden_dim, c.future_steps * 2])

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        c = self.config
        b, s = enc.batch_size, self.num_samples()
        context = self.attention(enc.motion, enc.nodes, enc.node_mask)
        z = latent_samples(b, s, c.latent_dim, context, generator)
        # h_motion and C summed once per target; z added into each sample's copy of that row
        rows = torch.arange(b, device=z.device).repeat_interleave(s)
        samples = self.trajectory.sampled({0: (enc.motion, None), 1: (context, None)}, rows, {2: z})
        return self.summarise(samples.view(b, s, c.future_steps, 2), generator, enc)


@hookimpl
def predzoo_register_decoders() -> list[type[LVOnlyDecoder]]:
    return [LVOnlyDecoder]
