"""Goals + LV: trajectories conditioned on a sampled goal node and a latent variable (appendix A.7).

A goal header ``MLP([h_node, h_motion] → 32 → 32 → 1)`` scores every real node; a softmax over the nodes
gives goal probabilities, from which ``train_samples`` (``eval_samples`` in eval mode) goals are drawn. Multi-head attention (32 heads, 128
dims) over all nodes gives C; ``MLP([h_motion, C, z, h_goal] → 128 → 24)`` gives each sample; K-means
gives the modes. Pre-training decodes with the ground-truth goal (the node whose edge to the end state is
in ``gt_edges``). Loss: winner-takes-all ADE on the modes + ``goal_weight`` × goal NLL.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from predzoo import EncoderDims, EncoderOutput, Prediction, Targets, hookimpl
from predzoo.model.layers import AttentionPool, ConcatMLP, masked_log_softmax, sample_categorical
from predzoo.model.sampling_decoder import SamplingConfig, SamplingDecoder, latent_samples


@dataclass(frozen=True)
class GoalsLVConfig(SamplingConfig):
    embed_dim: int = 128
    num_heads: int = 32
    latent_dim: int = 5
    goal_hidden: tuple[int, int] = (32, 32)
    goal_weight: float = 1.0


def ground_truth_goals(gt_edges: Tensor, batch_size: int) -> Tensor:
    """``(B,)`` the node each ground-truth traversal ends at (its edge to the end state), −1 if none."""
    goals = torch.full((batch_size,), -1, dtype=torch.long, device=gt_edges.device)
    end = gt_edges[gt_edges[:, 2] < 0]
    return goals.index_put((end[:, 0],), end[:, 1])


class GoalsLVDecoder(SamplingDecoder):
    """Goal prediction header + goal-conditioned latent-variable decoder."""

    name = "goals_lv"
    Config = GoalsLVConfig
    teacher_forced = True

    def __init__(self, config: GoalsLVConfig | None = None, dims: EncoderDims | None = None) -> None:
        super().__init__(config, dims)
        c, d = self.config, self.dims
        self.goal_header = ConcatMLP([d.node, d.motion], [*c.goal_hidden, 1])
        self.attention = AttentionPool(d.motion, d.node, c.embed_dim, c.num_heads)
        self.trajectory = ConcatMLP(
            [d.motion, c.embed_dim, c.latent_dim, d.node], [c.hidden_dim, c.future_steps * 2]
        )

    def forward(
        self, enc: EncoderOutput, targets: Targets | None = None, *, generator: torch.Generator | None = None
    ) -> Prediction:
        c = self.config
        b, s = enc.batch_size, self.num_samples()
        scores = self.goal_header(enc.nodes, enc.motion[:, None]).squeeze(-1)  # (B, N)
        goal_log_probs = masked_log_softmax(scores, enc.node_mask)  # −inf at padded nodes
        goals = sample_categorical(goal_log_probs.detach().exp(), s, generator)  # (B, S)
        if targets is not None:  # teacher forcing: the ground-truth goal where there is one
            gt = ground_truth_goals(targets.gt_edges, b)[:, None]
            goals = torch.where(gt >= 0, gt.expand(b, s), goals)
        context = self.attention(enc.motion, enc.nodes, enc.node_mask)
        # h_motion, C and the goal's encoding are summed once per (batch element, node); z, the one part
        # that differs per sample, is added into each sample's copy of its goal's row (padded nodes'
        # rows are never looked up: their goal probability is 0)
        n = enc.nodes.shape[1]
        batch = torch.arange(b, device=goals.device)
        z = latent_samples(b, s, c.latent_dim, context, generator)
        owner, rows = batch.repeat_interleave(n), goals + batch[:, None] * n
        shared = {0: (enc.motion, owner), 1: (context, owner), 3: (enc.nodes.reshape(b * n, -1), None)}
        samples = self.trajectory.sampled(shared, rows, {2: z}).view(b, s, c.future_steps, 2)
        pred = self.summarise(samples, generator, enc)
        pred.aux.update(goal_log_probs=goal_log_probs, goals=goals)
        return pred

    def loss(self, pred: Prediction, targets: Targets) -> dict[str, Tensor]:
        reg = self.regression_loss(pred, targets)
        log_probs = pred.aux["goal_log_probs"]
        b = log_probs.shape[0]
        gt = ground_truth_goals(targets.gt_edges, b)
        picked = log_probs.gather(1, gt.clamp_min(0)[:, None]).squeeze(1)
        known = (gt >= 0) & torch.isfinite(picked)  # a goal on a real node
        goal = -torch.where(known, picked, torch.zeros_like(picked)).sum() / b
        return {"reg": reg, "goal": goal, "total": reg + self.config.goal_weight * goal}


@hookimpl
def predzoo_register_decoders() -> list[type[GoalsLVDecoder]]:
    return [GoalsLVDecoder]
