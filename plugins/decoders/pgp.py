"""PGP: trajectories conditioned on lane-graph traversals and a latent variable (paper §4.2–4.3, A.5–A.6).

The policy header samples ``train_samples`` (``eval_samples`` in eval mode) traversals of ``horizon`` nodes; multi-head attention (32 heads,
128 dims) with the query from h_motion aggregates the node encodings along each traversal (plus a fixed
positional code for the order along the path, as in the public reference) into a context C;
``MLP([h_motion, C, z] → 128 → 24)`` with z ~ N(0, I₅) gives one trajectory per sample; batched K-means
gives K = 10 modes.

Pre-training (``Predictor.set_stage("pretrain")``) passes the targets to ``forward``, which then decodes
along the ground-truth traversal instead of sampled ones (rows without one fall back to sampling).
Loss: winner-takes-all ADE on the modes + ``bc_weight`` × behaviour cloning (paper eq. 6).
At evaluation, ``lane_filter_dist`` (off by default; :mod:`predzoo.model.sampling_decoder`) can leave the samples
that stray from every lane out of the K-means.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from predzoo import EncoderDims, EncoderOutput, Prediction, Targets, hookimpl
from predzoo.model.layers import AttentionPool, ConcatMLP, sinusoidal_positions, unique_rows
from predzoo.model.policy import (
    PolicyHeader,
    behaviour_cloning_loss,
    ground_truth_traversals,
    sample_traversals,
)
from predzoo.model.sampling_decoder import SamplingConfig, SamplingDecoder, latent_samples


@dataclass(frozen=True)
class TraversalConfig(SamplingConfig):
    """Options of the traversal-conditioned decoders (PGP, Traversal-only)."""

    #: nodes per traversal, the start node included.
    horizon: int = 15
    #: size of the route context C.
    embed_dim: int = 128
    num_heads: int = 32
    #: hidden layers of the policy header's MLPs.
    policy_hidden: tuple[int, int] = (32, 32)
    #: weight of the behaviour-cloning loss (paper eq. 6: 1).
    bc_weight: float = 1.0
    #: add a sinusoidal code of each node's position along the traversal to its encoding.
    positional_encoding: bool = True


@dataclass(frozen=True)
class PGPConfig(TraversalConfig):
    #: size of the latent variable z ~ N(0, I).
    latent_dim: int = 5


class PGPDecoder(SamplingDecoder):
    """Traversals + latent variable (the full PGP decoder)."""

    name = "pgp"
    Config = PGPConfig
    teacher_forced = True

    def __init__(self, config: TraversalConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        self.latent_dim = int(getattr(c, "latent_dim", 0))
        self.policy = PolicyHeader(d.motion, d.node, c.policy_hidden)
        self.attention = AttentionPool(d.motion, d.node, c.embed_dim, c.num_heads)
        parts = [d.motion, c.embed_dim] + ([self.latent_dim] if self.latent_dim else [])
        self.trajectory = ConcatMLP(parts, [c.hidden_dim, c.future_steps * 2])
        positions = sinusoidal_positions(c.horizon, d.node) if c.positional_encoding else torch.zeros(0)
        self.register_buffer("positions", positions, persistent=False)

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        c = self.config
        b, s = enc.batch_size, self.num_samples()
        policy = self.policy(enc)
        if targets is None:
            traversals = sample_traversals(policy, enc.start_node_mask, s, c.horizon, generator)
        else:  # teacher forcing: decode along the ground-truth traversal where there is one
            traversals = ground_truth_traversals(targets.gt_node_seq, s, c.horizon)
            known = traversals[:, :, :1] >= 0
            if not bool(known.all()):
                sampled = sample_traversals(policy, enc.start_node_mask, s, c.horizon, generator)
                traversals = torch.where(known, traversals, sampled)
        context, owner, inverse = self.route_context(enc, traversals)
        # h_motion and C are summed once per distinct route; z, the one part that differs per sample,
        # is added into each sample's copy of its route's row
        per_sample = {2: latent_samples(b, s, self.latent_dim, context, generator)} if self.latent_dim else {}
        shared = {0: (enc.motion, owner), 1: (context, None)}
        samples = self.trajectory.sampled(shared, inverse, per_sample).view(b, s, c.future_steps, 2)
        pred = self.summarise(samples, generator, enc)
        pred.traversals = traversals
        pred.aux["policy"] = policy
        return pred

    def route_context(self, enc: EncoderOutput, traversals: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Context C of each distinct (batch element, traversal) pair, the batch element of each, and the
        ``(B, S)`` index of every sample's pair.

        Traversals repeat a lot (1000 roll-outs over a handful of routes), so attention runs once per
        distinct one: one :func:`unique_rows` over the whole batch, no loop over batch elements.
        """
        b, s, h = traversals.shape
        owner = torch.arange(b, device=traversals.device)[:, None, None].expand(b, s, 1)
        rows, inverse = unique_rows(torch.cat([owner, traversals], -1).view(b * s, h + 1))
        positions = self.positions if self.positions.numel() else None
        context = self.attention.along_paths(enc.motion, enc.nodes, rows[:, 1:], rows[:, 0], positions)
        return context, rows[:, 0], inverse.view(b, s)

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        reg = self.regression_loss(pred, targets)
        bc = behaviour_cloning_loss(pred.aux["policy"], targets.gt_edges)
        return {"reg": reg, "bc": bc, "total": reg + self.config.bc_weight * bc}


@hookimpl
def predzoo_register_decoders() -> list[type[PGPDecoder]]:
    return [PGPDecoder]
