"""The policy header π_route and batched graph traversals (paper §4.2, appendix A.5).

Edges are kept as a list (torch-geometric style), never as a padded ``(B, N, max_out_degree)`` table with
float masks: each directed edge (u, v) is scored by ``MLP(98→32→32→1)`` on
``[h_motion, h_u, h_v, one-hot(edge type)]``; the edge from u to the *end* state is scored, as in the
public reference, by its own ``MLP(64→32→32→1)`` on ``[h_motion, h_u]``. A log-softmax over each node's
outgoing edges plus its end edge gives π(v|u); every real node has at least its end edge, so no group is
empty and nothing becomes NaN. Padded nodes have no edges and are never scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from predzoo.model.layers import (
    ConcatMLP,
    invert_cdf,
    random_like,
    sample_categorical,
    segment_log_softmax,
)
from predzoo.model.types import EncoderOutput

#: index of the end state in traversals and in ``gt_edges``.
END = -1
NUM_EDGE_TYPES = 2


@dataclass
class PolicyOutput:
    """π_route for a batch, edge list form.

    ``edge_log_prob[e]`` is log π(v|u) of ``edge_index[:, e]``; ``end_log_prob[b, n]`` is log π(end|n)
    (0 at padded nodes, which are never visited). For every real node u,
    ``sum_e exp(edge_log_prob[e] : src(e) = u) + exp(end_log_prob[u]) == 1``.
    """

    #: (2, E) flat padded indices ``b * N + n``.
    edge_index: Tensor
    #: (E,)
    edge_log_prob: Tensor
    #: (B, N)
    end_log_prob: Tensor
    #: (B, N) bool
    node_mask: Tensor

    @property
    def shape(self) -> tuple[int, int]:
        b, n = self.node_mask.shape
        return int(b), int(n)

    def edge_lookup(self, src: Tensor, dst: Tensor) -> tuple[Tensor, Tensor]:
        """Edge ids of flat ``(src, dst)`` pairs and whether each exists (ids of missing ones are junk)."""
        b, n = self.shape
        keys = self.edge_index[0] * (b * n) + self.edge_index[1]
        order = keys.argsort()
        sorted_keys = keys[order]
        query = src * (b * n) + dst
        pos = torch.searchsorted(sorted_keys, query).clamp_max(max(len(keys) - 1, 0))
        if len(keys) == 0:
            return pos, torch.zeros_like(query, dtype=torch.bool)
        return order[pos], sorted_keys[pos] == query

    def transition_table(self) -> tuple[Tensor, Tensor]:
        """``(B*N, 1 + max_out_degree)`` next-state and probability tables; column 0 is the end state.

        Unused slots have probability 0 and next state ``END``; padded nodes' rows are all zero.
        """
        b, n = self.shape
        src, dst = self.edge_index
        device = src.device
        degree = torch.bincount(src, minlength=b * n)
        width = 1 + (int(degree.max()) if len(src) else 0)
        order = torch.argsort(src, stable=True)
        src_s, dst_s = src[order], dst[order]
        first = degree.cumsum(0) - degree
        slot = torch.arange(len(src_s), device=device) - first[src_s] + 1
        next_state = torch.full((b * n, width), END, dtype=torch.long, device=device)
        next_state[src_s, slot] = dst_s
        prob = torch.zeros(b * n, width, device=device)
        prob[src_s, slot] = self.edge_log_prob.detach()[order].exp()
        prob[:, 0] = self.end_log_prob.detach().exp().reshape(-1) * self.node_mask.reshape(-1)
        return next_state, prob


class PolicyHeader(nn.Module):
    """Scores every outgoing edge and the end edge of each node; returns a :class:`PolicyOutput`.

    Args:
        motion_dim: size of h_motion (32).
        node_dim: size of the node encodings (32).
        hidden: the two hidden layer sizes (32, 32).

    Shapes:
        - **input:** an :class:`EncoderOutput` with E edges over B×N padded nodes
        - **output:** log-probabilities ``(E,)`` and ``(B, N)``
    """

    def __init__(self, motion_dim: int = 32, node_dim: int = 32, hidden: Sequence[int] = (32, 32)) -> None:
        super().__init__()
        self.edge_mlp = ConcatMLP([motion_dim, node_dim, node_dim, NUM_EDGE_TYPES], [*hidden, 1])
        self.end_mlp = ConcatMLP([motion_dim, node_dim], [*hidden, 1])

    def forward(self, enc: EncoderOutput) -> PolicyOutput:
        b, n = enc.node_mask.shape
        flat = enc.nodes.reshape(b * n, -1)
        src, dst = enc.edge_index
        real = enc.node_mask.reshape(-1).nonzero().squeeze(-1)
        # each input of the first layer projected where it lives (per batch element, per node, per edge
        # type) and gathered per edge: the same layer as on the concatenated per-edge inputs, on ~3x
        # fewer rows (a SUMO-town batch has ~3 edges per node)
        types = torch.eye(NUM_EDGE_TYPES, dtype=flat.dtype, device=flat.device)
        edge_pre = self.edge_mlp.head.gathered(
            (enc.motion, src // n), (flat, src), (flat, dst), (types, enc.edge_type)
        )
        edge_logit = self.edge_mlp.tail_from(edge_pre, overwrite=True).squeeze(-1)
        end_pre = self.end_mlp.head.gathered((enc.motion, real // n), (flat, real))
        end_logit = self.end_mlp.tail_from(end_pre, overwrite=True).squeeze(-1)
        logp = segment_log_softmax(torch.cat([edge_logit, end_logit]), torch.cat([src, real]), b * n)
        end = torch.zeros(b * n, dtype=logp.dtype, device=logp.device).index_put((real,), logp[len(src) :])
        return PolicyOutput(
            edge_index=enc.edge_index,
            edge_log_prob=logp[: len(src)],
            end_log_prob=end.view(b, n),
            node_mask=enc.node_mask,
        )


@torch.no_grad()
def sample_traversals(
    policy: PolicyOutput,
    start_node_mask: Tensor,
    num_samples: int,
    horizon: int,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Roll out π_route ``num_samples`` times per batch element for ``horizon`` nodes, all at once.

    The start node is drawn uniformly from ``start_node_mask``; each step draws an outgoing edge or the
    end state, which is absorbing. A batch element without start nodes gets only ``END``.

    :returns: ``(B, S, H)`` int64 node indices (per sample, not flat), ``END`` (−1) after the end state.
    """
    b, n = policy.shape
    next_state, prob = policy.transition_table()
    cdf = prob.cumsum(-1)
    has_start = start_node_mask.any(-1, keepdim=True)  # (B, 1)
    start = sample_categorical(start_node_mask.to(prob.dtype), num_samples, generator)  # (B, S)
    offset = (torch.arange(b, device=start.device) * n)[:, None]
    state = torch.where(has_start, start + offset, END).reshape(-1)  # (B*S,) flat
    walk = _live_walkers if state.device.type == "cpu" else every_walker
    steps = walk(state, cdf, next_state, horizon, generator)
    flat = steps.t().reshape(b, num_samples, horizon)
    return torch.where(flat >= 0, flat - offset[..., None], END)


def _live_walkers(
    state: Tensor, cdf: Tensor, next_state: Tensor, horizon: int, generator: torch.Generator | None
) -> Tensor:
    """``(H, W)`` flat node ids of ``W`` walkers from ``state``, stepping only those not yet absorbed by
    the end state (most end early; the CPU path).

    Every walker still draws its uniform each step, so the draws, and the traversals, are those of
    :func:`every_walker`, whichever walkers are still going.
    """
    steps = state.new_full((horizon, state.shape[0]), END)
    steps[0] = state
    width, next_flat = next_state.shape[1], next_state.reshape(-1)
    alive = (state >= 0).nonzero().squeeze(-1)
    node = state[alive]
    for t in range(1, horizon):
        u = random_like("uniform", (state.shape[0], 1), cdf, generator)
        if not len(alive):
            continue
        choice = invert_cdf(cdf.index_select(0, node), u.index_select(0, alive)).squeeze(-1)
        node = next_flat.index_select(0, node * width + choice)
        steps[t].index_copy_(0, alive, node)
        going = (node >= 0).nonzero().squeeze(-1)
        alive, node = alive.index_select(0, going), node.index_select(0, going)
    return steps


def every_walker(
    state: Tensor, cdf: Tensor, next_state: Tensor, horizon: int, generator: torch.Generator | None
) -> Tensor:
    """The same stepping every walker every step, absorbed ones included: no host synchronisation per
    step (the GPU path), and the reference the CPU path is tested against."""
    steps = [state]
    width, next_flat = next_state.shape[1], next_state.reshape(-1)
    for _ in range(1, horizon):
        u = random_like("uniform", (state.shape[0], 1), cdf, generator)
        row = state.clamp_min(0)
        choice = invert_cdf(cdf.index_select(0, row), u).squeeze(-1)
        state = torch.where(state >= 0, next_flat.index_select(0, row * width + choice), END)
        steps.append(state)
    return torch.stack(steps)


def ground_truth_traversals(gt_node_seq: Tensor, num_samples: int, horizon: int) -> Tensor:
    """``(B, S, H)`` the ground-truth node sequence repeated S times, cut or −1-padded to the horizon."""
    b, g = gt_node_seq.shape
    seq = gt_node_seq[:, :horizon]
    if g < horizon:
        seq = torch.cat([seq, seq.new_full((b, horizon - g), END)], 1)
    return seq.unsqueeze(1).expand(b, num_samples, horizon)


def behaviour_cloning_loss(policy: PolicyOutput, gt_edges: Tensor) -> Tensor:
    """Σ −log π(v|u) over the ground-truth edges (paper eq. 3), averaged over the batch.

    ``gt_edges`` rows are (b, u, v) with v = −1 for the end edge. Edges absent from the policy's graph
    (a proximal edge when the preset drops proximal edges) or from padded nodes cannot be scored and are
    skipped.
    """
    b, n = policy.shape
    if gt_edges.numel() == 0:
        return policy.edge_log_prob.sum() * 0.0 + policy.end_log_prob.sum() * 0.0
    gb, gu, gv = gt_edges.unbind(-1)
    valid = policy.node_mask[gb, gu]
    is_end = gv < 0
    end_terms = policy.end_log_prob[gb, gu]
    eid, found = policy.edge_lookup(gb * n + gu, gb * n + gv.clamp_min(0))
    edge_terms = policy.edge_log_prob[eid] if len(policy.edge_log_prob) else torch.zeros_like(end_terms)
    terms = torch.where(is_end, end_terms, edge_terms)
    keep = valid & (is_end | found)
    return -torch.where(keep, terms, torch.zeros_like(terms)).sum() / b
