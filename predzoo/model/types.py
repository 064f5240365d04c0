"""The records that flow between the encoder, a decoder plugin and the trainer.

Shapes: B samples, N padded nodes, E directed graph edges, K modes, S samples per target, H traversal
horizon (nodes), F future steps (12), D encoding size (32).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

if TYPE_CHECKING:
    from predzoo.data.batch import Batch


@dataclass
class EncoderOutput:
    """What every decoder sees: the shared encoder's output and the graph it runs on.

    ``edge_index`` holds the edges a traversal may take (successor, plus proximal when the encoder preset
    uses them) as flat padded indices ``b * N + n``, exactly like :class:`~predzoo.data.batch.Batch`.
    Padded rows of ``nodes`` are exactly zero.
    """

    #: (B, D) h_motion, the target's history encoding.
    motion: Tensor
    #: (B, N, D) final node encodings.
    nodes: Tensor
    #: (B, N) bool, True for a real node.
    node_mask: Tensor
    #: (2, E) int64 directed edges usable by a traversal, flat indices ``b * N + n``.
    edge_index: Tensor
    #: (E,) int64 edge type: 0 successor, 1 proximal.
    edge_type: Tensor
    #: (B, N) bool, candidate start nodes of a traversal.
    start_node_mask: Tensor
    #: (B, T, 5) the target's raw history (x, y, speed, acceleration, yaw rate), for physics baselines.
    target_hist: Tensor | None = None
    #: (B, T) bool
    target_hist_mask: Tensor | None = None
    #: (B, N, L, 2) the (x, y) of every node's poses (the lane centerlines, agent frame), and (B, N, L)
    #: bool the real ones: for decoders that check samples against the lanes (``lane_filter_dist``).
    node_poses: Tensor | None = None
    node_pose_mask: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def max_nodes(self) -> int:
        return int(self.nodes.shape[1])


@dataclass
class Targets:
    """Training targets, passed to ``Decoder.loss`` and, for teacher forcing, to ``Decoder.forward``."""

    #: (B, F, 2) ground-truth future positions.
    future: Tensor
    #: (B, G) int64 ground-truth node sequence, −1 padded (G may be 0 wide).
    gt_node_seq: Tensor
    #: (Eg, 3) int64 visited edges (b, u, v); v == −1 is the edge to the end state.
    gt_edges: Tensor

    @classmethod
    def from_batch(cls, batch: Batch) -> Targets:
        return cls(future=batch.target_future, gt_node_seq=batch.gt_node_seq, gt_edges=batch.gt_edges)


@dataclass
class Prediction:
    """A decoder's output: K modes with probabilities, and optionally the raw samples they summarise.

    ``traj`` and ``probs`` are what metrics score; modes are sorted by probability, most likely first.
    ``aux`` carries decoder-private tensors its ``loss`` needs (policy log-probabilities, logits, …);
    metrics and exporters ignore it.
    """

    #: (B, K, F, 2) predicted trajectories in the agent frame.
    traj: Tensor
    #: (B, K) mode probabilities, each row summing to 1.
    probs: Tensor
    #: (B, S, F, 2) the sampled trajectories that were clustered into ``traj``, if any.
    samples: Tensor | None = None
    #: (B, S, H) int64 node indices of the traversal behind each sample, −1 after the end state.
    traversals: Tensor | None = None
    aux: dict[str, Any] = field(default_factory=dict)

    @property
    def num_modes(self) -> int:
        return int(self.traj.shape[1])

    def detach(self) -> Prediction:
        """A copy without autograd history (for metrics and logging)."""

        def cut(value: Any) -> Any:
            return value.detach() if isinstance(value, torch.Tensor) else value

        return replace(
            self,
            **{f.name: cut(getattr(self, f.name)) for f in fields(self) if f.name != "aux"},
            aux={k: cut(v) for k, v in self.aux.items()},
        )
