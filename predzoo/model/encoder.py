"""The shared lane-graph scene encoder (paper §4.1, appendix A.2–A.4), with the Table 2 ablation switches.

Pipeline: GRU encoders for the target (h_motion), the surrounding agents and the lane nodes → agent-node
attention (one head, each node attends only to the agents ``agent_node_mask`` allows) concatenated with
the node encoding and mixed back to 32 → ``num_layers`` graph layers from the registry over successor
(+ proximal) edges treated as undirected.

Vehicles and pedestrians share one agent encoder whose input carries the pedestrian flag (the public
reference does the same: one embedding and one GRU, the flag appended as a feature), so a batch needs no
split by class and the parameter count stays that of a single encoder.

Masking is exact: padded poses, history steps and agents are skipped rather than zero-filled into the
GRUs, and a masked agent, a padded node or a padding pose has no influence on any output.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.utils import to_undirected

from predzoo.data.batch import PROXIMAL, SUCCESSOR, Batch
from predzoo.model.base import EncoderDims, GraphLayer
from predzoo.model.encoder_config import EncoderConfig
from predzoo.model.gru import gru_last_state
from predzoo.model.layers import ConcatLinear, scaled_dot_attention
from predzoo.model.types import EncoderOutput


class SequenceEncoder(nn.Module):
    """``Linear(→embed) + LeakyReLU + GRU(hidden)`` over the valid steps of each sequence.

    Valid steps are moved to the front (keeping their order) so the GRU's output at the last valid step is
    untouched by padding; sequences with no valid step get an all-zero encoding.

    Shapes:
        - **input:** features ``(*, T, F)``, mask ``(*, T)``
        - **output:** ``(*, hidden)``
    """

    def __init__(self, in_dim: int, embed_dim: int = 16, hidden_dim: int = 32) -> None:
        super().__init__()
        self.embed = nn.Linear(in_dim, embed_dim)
        self.gru = nn.GRU(embed_dim, hidden_dim, batch_first=True)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        lead, (t, f) = x.shape[:-2], x.shape[-2:]
        x, mask = x.reshape(-1, t, f), mask.reshape(-1, t)
        encode = self.packed if x.device.type == "cpu" else self.padded
        return encode(x, mask).view(*lead, -1)

    def packed(self, x: Tensor, mask: Tensor) -> Tensor:
        """``(R, hidden)`` encodings of ``x`` (R, T, F), stepping only the valid steps
        (:func:`~predzoo.model.gru.gru_last_state`; the CPU path)."""
        lengths = mask.sum(-1)
        out = x.new_zeros(x.shape[0], self.gru.hidden_size)
        order = torch.argsort(lengths, descending=True, stable=True)
        longest = lengths[order]
        n = int((longest > 0).sum())
        if n == 0:
            return out
        order, longest = order[:n], longest[:n]
        steps = torch.argsort((~mask[order]).to(torch.uint8), dim=-1, stable=True)  # valid steps first
        running = torch.arange(int(longest[0]), device=x.device)[:, None] < longest  # (T, n), time-major
        time, row = running.nonzero(as_tuple=True)  # packed order: by step, then longest first
        embedded = F.leaky_relu(self.embed(x[order[row], steps[row, time]]))
        last = gru_last_state(embedded, running.sum(-1).tolist(), self.gru)
        return out.index_copy(0, order, last)

    def padded(self, x: Tensor, mask: Tensor) -> Tensor:
        """The same with ``nn.GRU`` over each sequence's valid steps moved to the front (off the CPU, e.g.
        cuDNN on a GPU; and the reference the packed scan is tested against)."""
        f = x.shape[-1]
        lengths = mask.sum(-1)
        rows = (lengths > 0).nonzero().squeeze(-1)
        out = x.new_zeros(x.shape[0], self.gru.hidden_size)
        if len(rows):
            order = torch.argsort((~mask[rows]).to(torch.uint8), dim=-1, stable=True)
            packed = x[rows].gather(1, order[..., None].expand(-1, -1, f))
            seq, _ = self.gru(F.leaky_relu(self.embed(packed)))
            last = seq[torch.arange(len(rows), device=x.device), lengths[rows] - 1]
            out = out.index_copy(0, rows, last)
        return out


class AgentNodeAttention(nn.Module):
    """Single-head scaled dot-product attention of each node over its nearby agents (appendix A.3).

    Query ``W_q h_node``, keys/values ``W_k h_agent``/``W_v h_agent`` (32×32 each); the output is
    concatenated with the node encoding and mixed back by ``Linear(64→32) + LeakyReLU``. A node with no
    allowed agent gets a zero context.

    Shapes:
        - **input:** nodes ``(B, N, D)``, agents ``(B, A, D)``, mask ``(B, N, A)`` bool
        - **output:** ``(B, N, D)``
    """

    def __init__(self, dim: int = 32) -> None:
        super().__init__()
        self.q_proj, self.k_proj, self.v_proj = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.mix = ConcatLinear([dim, dim], dim)

    def forward(self, nodes: Tensor, agents: Tensor, mask: Tensor) -> Tensor:
        ctx = scaled_dot_attention(self.q_proj(nodes), self.k_proj(agents), self.v_proj(agents), mask)
        return F.leaky_relu(self.mix(nodes, ctx))


def boundary_flags(batch: Batch) -> Tensor:
    """``(B, N)`` bool: real nodes with no successor edge in the batch (boundary nodes of the crop).

    Proximal edges do not count: a lane that ends at the extent's edge is a boundary node even when a
    neighbouring lane runs beside it.
    """
    b, n = batch.node_mask.shape
    has_successor = torch.zeros(b * n, dtype=torch.bool, device=batch.node_mask.device)
    has_successor[batch.edge_index[0, batch.edge_type == SUCCESSOR]] = True
    return batch.node_mask & ~has_successor.view(b, n)


class Encoder(nn.Module):
    """Encodes a :class:`~predzoo.data.batch.Batch` into an :class:`EncoderOutput`.

    Args:
        config: an :class:`EncoderConfig` (the switches of paper Table 2).
        graph_layer: the graph layer class for the slot (``config.graph_layer`` names it; the registry
            resolves the name: :func:`predzoo.registry.build_predictor`).

    Shapes:
        - **input:** a batch of B samples, N padded nodes, A padded agents
        - **output:** h_motion ``(B, 32)``, node encodings ``(B, N, 32)`` (padded rows zero)
    """

    def __init__(self, config: EncoderConfig, graph_layer: type[GraphLayer]) -> None:
        super().__init__()
        self.config = cfg = config
        d = cfg.hidden_dim
        self.target_encoder = SequenceEncoder(cfg.target_features, cfg.embed_dim, d)
        self.node_encoder = SequenceEncoder(cfg.node_features + cfg.boundary_flag, cfg.embed_dim, d)
        if cfg.agent_attention:
            self.agent_encoder = SequenceEncoder(cfg.agent_features, cfg.embed_dim, d)
            self.agent_node_attention = AgentNodeAttention(d)
        layer_config = graph_layer.make_config(**cfg.graph_layer_options)
        self.graph_layers = nn.ModuleList(graph_layer(d, layer_config) for _ in range(cfg.num_layers))

    @property
    def dims(self) -> EncoderDims:
        return EncoderDims(motion=self.config.hidden_dim, node=self.config.hidden_dim)

    def forward(self, batch: Batch) -> EncoderOutput:
        cfg = self.config
        node_mask = batch.node_mask
        motion = self.target_encoder(batch.target_hist, batch.target_hist_mask)
        node_feats = batch.node_feats
        if cfg.boundary_flag:
            flag = boundary_flags(batch).to(node_feats.dtype)
            node_feats = torch.cat([node_feats, flag[..., None, None].expand(*node_feats.shape[:-1], 1)], -1)
        nodes = self.node_encoder(node_feats, batch.node_pose_mask)
        if cfg.agent_attention:
            agents = self.agent_encoder(batch.agent_hist, batch.agent_hist_mask)
            allowed = batch.agent_node_mask & batch.agent_mask[:, None, :]
            nodes = self.agent_node_attention(nodes, agents, allowed)
        nodes = nodes * node_mask.unsqueeze(-1)

        keep = torch.ones_like(batch.edge_type, dtype=torch.bool)
        if not cfg.proximal_edges:
            keep = batch.edge_type != PROXIMAL
        edge_index, edge_type = batch.edge_index[:, keep], batch.edge_type[keep]
        if len(self.graph_layers):
            nodes = self._message_passing(nodes, node_mask, edge_index)
        return EncoderOutput(
            motion=motion,
            nodes=nodes,
            node_mask=node_mask,
            edge_index=edge_index,
            edge_type=edge_type,
            start_node_mask=batch.start_node_mask & node_mask,
            target_hist=batch.target_hist,
            target_hist_mask=batch.target_hist_mask,
            node_poses=batch.node_feats[..., :2],
            node_pose_mask=batch.node_pose_mask & node_mask.unsqueeze(-1),
        )

    def _message_passing(self, nodes: Tensor, node_mask: Tensor, edge_index: Tensor) -> Tensor:
        """Run the graph layers once over the batch's real nodes (one disconnected graph)."""
        b, n, d = nodes.shape
        flat_mask = node_mask.reshape(-1)
        compact = flat_mask.long().cumsum(0) - 1  # flat padded index -> index among real nodes
        x = nodes.reshape(b * n, d)[flat_mask]
        ei = to_undirected(compact[edge_index], num_nodes=x.shape[0])
        for layer in self.graph_layers:
            x = layer(x, ei)
        return nodes.reshape(b * n, d).masked_scatter(flat_mask[:, None], x).view(b, n, d)
