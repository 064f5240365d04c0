"""Per-batch padding of ragged :class:`~predzoo.schema.SceneSample` records into tensors.

Padding is to the largest sample *in the batch*, never to a dataset-wide maximum. Graph edges follow
torch-geometric's batching: one disconnected graph whose node ``n`` of sample ``b`` has the flat index
``b * N + n`` (``N`` = the batch's padded node count), so ``node_enc.reshape(B * N, D)`` feeds a GNN
directly; padded nodes have no edges and so exchange no messages with real ones.

Batch fields (B samples; T history steps; A, N, L padded agent / node / pose counts; F future steps):

===================  =================  ===================================================================
field                shape, dtype       meaning
===================  =================  ===================================================================
target_hist          (B, T, 5) f32      see :mod:`predzoo.schema`
target_hist_mask     (B, T) bool
agent_hist           (B, A, T, 6) f32
agent_hist_mask      (B, A, T) bool
agent_mask           (B, A) bool        True for a real agent (some valid step)
node_feats           (B, N, L, 5) f32   x, y, yaw, on-stop-line, on-crosswalk; yaw *relative to the target's
                                        heading* (0 ahead, counter-clockwise), see :func:`collate`
node_pose_mask       (B, N, L) bool
node_mask            (B, N) bool        True for a real node
edge_index           (2, E) int64       successor and proximal edges, flat indices ``b * N + n``
edge_type            (E,) int64         0 successor, 1 proximal
agent_node_mask      (B, N, A) bool     True where agent a may attend to node n
start_node_mask      (B, N) bool        candidate start nodes of a traversal
target_future        (B, F, 2) f32
gt_node_seq          (B, G) int64       ground-truth node sequence, −1 padded
gt_edges             (Eg, 3) int64      visited edges as (b, u, v); v == −1 is the end state
origin               (B, 3) f64         global pose of each target (x, y, yaw)
tokens               list[str]          ``instance_sample`` tokens
map_names            list[str]
===================  =================  ===================================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from predzoo.geometry import wrap_angle
from predzoo.schema import SceneSample

SUCCESSOR, PROXIMAL = 0, 1
#: how ``node_feats`` gives lane yaw (see :func:`collate`); checkpoints record it, so that a model is never
#: fed another convention than it was trained on without a word
NODE_YAW = "relative"


@dataclass
class Batch:
    """Padded tensors of a batch; see the module docstring for every field."""

    target_hist: torch.Tensor
    target_hist_mask: torch.Tensor
    agent_hist: torch.Tensor
    agent_hist_mask: torch.Tensor
    agent_mask: torch.Tensor
    node_feats: torch.Tensor
    node_pose_mask: torch.Tensor
    node_mask: torch.Tensor
    edge_index: torch.Tensor
    edge_type: torch.Tensor
    agent_node_mask: torch.Tensor
    start_node_mask: torch.Tensor
    target_future: torch.Tensor
    gt_node_seq: torch.Tensor
    gt_edges: torch.Tensor
    origin: torch.Tensor
    tokens: list[str]
    map_names: list[str]

    @property
    def size(self) -> int:
        return int(self.target_hist.shape[0])

    @property
    def max_nodes(self) -> int:
        return int(self.node_mask.shape[1])

    def to(self, device: torch.device | str) -> Batch:
        """Move every tensor to ``device`` (non-blocking where possible)."""
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            moved[f.name] = value.to(device, non_blocking=True) if isinstance(value, torch.Tensor) else value
        return Batch(**moved)

    def pin_memory(self) -> Batch:
        """Called by ``DataLoader(pin_memory=True)``."""
        pinned = {}
        for f in fields(self):
            value = getattr(self, f.name)
            pinned[f.name] = value.pin_memory() if isinstance(value, torch.Tensor) else value
        return Batch(**pinned)


def collate(samples: Sequence[SceneSample], max_poses: int = 20) -> Batch:
    """Pad ``samples`` to the batch's largest agent, node and pose counts and build masks and edges.

    A sample stores each lane pose's yaw in the agent frame (π/2 = the target's heading); the batch gives
    the model that yaw relative to the heading, wrapped to (−π, π] (the reference's convention). So the
    ±π jump of the input falls on lanes running against the target, never on a route it can take; in
    the agent-frame convention it fell on lanes heading to the target's left, i.e. on left turns.
    """
    if not samples:
        raise ValueError("collate() needs at least one sample")
    padded = _Padded.allocate(samples, max_poses)
    for i, s in enumerate(samples):
        padded.fill(i, s)
    edge_index, edge_type = _flat_edges(samples, padded.node_feats.shape[1])
    gt = _batched_gt_edges(samples)
    return Batch(
        target_hist=torch.from_numpy(padded.target_hist),
        target_hist_mask=torch.from_numpy(padded.target_hist_mask),
        agent_hist=torch.from_numpy(padded.agent_hist),
        agent_hist_mask=torch.from_numpy(padded.agent_hist_mask),
        agent_mask=torch.from_numpy(padded.agent_hist_mask.any(-1)),
        node_feats=torch.from_numpy(padded.node_feats),
        node_pose_mask=torch.from_numpy(padded.node_pose_mask),
        node_mask=torch.from_numpy(padded.node_pose_mask.any(-1)),
        edge_index=torch.from_numpy(np.ascontiguousarray(edge_index)),
        edge_type=torch.from_numpy(edge_type),
        agent_node_mask=torch.from_numpy(padded.agent_node_mask),
        start_node_mask=torch.from_numpy(padded.start_node_mask),
        target_future=torch.from_numpy(padded.target_future),
        gt_node_seq=torch.from_numpy(padded.gt_node_seq),
        gt_edges=torch.from_numpy(gt),
        origin=torch.from_numpy(padded.origin),
        tokens=[s.token for s in samples],
        map_names=[s.map_name for s in samples],
    )


@dataclass
class _Padded:
    """The batch's per-sample arrays, padded with zeros (−1 for ``gt_node_seq``), before they become tensors."""

    target_hist: np.ndarray
    target_hist_mask: np.ndarray
    agent_hist: np.ndarray
    agent_hist_mask: np.ndarray
    node_feats: np.ndarray
    node_pose_mask: np.ndarray
    agent_node_mask: np.ndarray
    start_node_mask: np.ndarray
    target_future: np.ndarray
    gt_node_seq: np.ndarray
    origin: np.ndarray

    @classmethod
    def allocate(cls, samples: Sequence[SceneSample], max_poses: int) -> _Padded:
        """Empty arrays sized to the batch's largest agent, node, pose and ground-truth sequence counts."""
        b = len(samples)
        t = samples[0].target_hist.shape[0]
        f = samples[0].target_future.shape[0]
        a_max = max(1, max(s.num_agents for s in samples))
        n_max = max(1, max(s.num_nodes for s in samples))
        l_max = max(1, max((int(s.node_lengths.max()) if s.num_nodes else 0) for s in samples))
        if l_max > max_poses:
            max_poses = l_max
        g_max = max(1, max(s.gt_node_seq.shape[0] for s in samples))
        return cls(
            target_hist=np.zeros((b, t, 5), np.float32),
            target_hist_mask=np.zeros((b, t), bool),
            agent_hist=np.zeros((b, a_max, t, 6), np.float32),
            agent_hist_mask=np.zeros((b, a_max, t), bool),
            node_feats=np.zeros((b, n_max, l_max, 5), np.float32),
            node_pose_mask=np.zeros((b, n_max, l_max), bool),
            agent_node_mask=np.zeros((b, n_max, a_max), bool),
            start_node_mask=np.zeros((b, n_max), bool),
            target_future=np.zeros((b, f, 2), np.float32),
            gt_node_seq=np.full((b, g_max), -1, np.int64),
            origin=np.zeros((b, 3), np.float64),
        )

    def fill(self, i: int, s: SceneSample) -> None:
        """Copy sample ``s`` into row ``i``; lane yaw becomes relative to the target's heading."""
        self.target_hist[i] = s.target_hist
        self.target_hist_mask[i] = s.target_hist_mask
        a, n = s.num_agents, s.num_nodes
        self.agent_hist[i, :a] = s.agent_hist
        self.agent_hist_mask[i, :a] = s.agent_hist_mask
        if n:
            # scatter the ragged poses into (n, l_max) slots in one vectorised step
            lengths = s.node_lengths
            node_of_pose = np.repeat(np.arange(n), lengths)
            pose_in_node = np.arange(lengths.sum()) - np.repeat(s.node_offsets()[:-1], lengths)
            self.node_feats[i, node_of_pose, pose_in_node] = s.node_poses
            self.node_feats[i, node_of_pose, pose_in_node, 2] = wrap_angle(s.node_poses[:, 2] - np.pi / 2)
            self.node_pose_mask[i, node_of_pose, pose_in_node] = True
        if s.agent_node_pairs.size:
            self.agent_node_mask[i, s.agent_node_pairs[:, 0], s.agent_node_pairs[:, 1]] = True
        self.start_node_mask[i, s.start_nodes] = True
        self.target_future[i] = s.target_future
        self.gt_node_seq[i, : s.gt_node_seq.shape[0]] = s.gt_node_seq
        self.origin[i] = s.origin


def _flat_edges(samples: Sequence[SceneSample], n_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Every sample's successor and proximal edges as one (2, E) graph over ``b * n_max + n``, and their types."""
    edges, types = [], []
    for i, s in enumerate(samples):
        offset = i * n_max
        for kind, e in ((SUCCESSOR, s.succ_edges), (PROXIMAL, s.prox_edges)):
            if e.size:
                edges.append(e + offset)
                types.append(np.full(e.shape[0], kind, np.int64))
    edge_index = np.concatenate(edges).T if edges else np.zeros((2, 0), np.int64)
    edge_type = np.concatenate(types) if types else np.zeros((0,), np.int64)
    return edge_index, edge_type


def _batched_gt_edges(samples: Sequence[SceneSample]) -> np.ndarray:
    """The ground-truth edges of every sample as (b, u, v) rows."""
    gt_edges = [
        np.concatenate([np.full((s.gt_edges.shape[0], 1), i, np.int64), s.gt_edges], axis=1)
        for i, s in enumerate(samples)
        if s.gt_edges.size
    ]
    return np.concatenate(gt_edges) if gt_edges else np.zeros((0, 3), np.int64)


def flip_horizontal(s: SceneSample) -> SceneSample:
    """Mirror a sample about the target's heading axis (x → −x): left turns become right turns.

    Positions flip in x, yaw θ becomes π − θ, and yaw rates change sign; the graph is unchanged.
    """
    th = s.target_hist.copy()
    th[:, 0] *= -1
    th[:, 4] *= -1
    ah = s.agent_hist.copy()
    ah[..., 0] *= -1
    ah[..., 4] *= -1
    nodes = s.node_poses.copy()
    nodes[:, 0] *= -1
    nodes[:, 2] = np.arctan2(np.sin(np.pi - nodes[:, 2]), np.cos(np.pi - nodes[:, 2]))
    fut = s.target_future.copy()
    fut[:, 0] *= -1
    return SceneSample(
        **{
            **{fl.name: getattr(s, fl.name) for fl in fields(s)},
            "target_hist": th,
            "agent_hist": ah,
            "node_poses": nodes,
            "target_future": fut,
        }
    )
