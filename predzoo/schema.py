"""The agent-centric scene sample: the one record that flows from the adapter into the cache.

Every array is float32 (coordinates, features) or int64 (indices), ragged per sample: nothing is padded
to a dataset-wide maximum. The collate in :mod:`predzoo.data.batch` pads per batch.

Frame: the target's current position is the origin, its heading is +y and its left is −x (the devkit's
``in_agent_frame``). Units: metres, seconds, radians; yaw is counter-clockwise from +x *in the agent frame*
(so the target's own current yaw is π/2).

Field reference (T = history steps including now, default 5; F = future steps, default 12;
A = surrounding agents; N = lane nodes; P = lane poses over all nodes; L = max poses per node, 20):

==================  ==============  ========================================================================
field               shape, dtype    meaning
==================  ==============  ========================================================================
instance_token      str             devkit instance token of the target
sample_token        str             devkit sample token (the present)
map_name            str             nuScenes location of the sample's log
origin              (3,) float64    target pose in the global frame: x, y (m), yaw (rad, CCW from +x)
target_hist         (T, 5) f32      oldest → now; columns x, y, speed (m/s), acceleration (m/s²),
                                    yaw rate (rad/s). Motion states the devkit gives as NaN (no previous
                                    annotation, or one older than ``max_time_diff``) are stored as 0
target_hist_mask    (T,) bool       True where the target has an annotation at that step
agent_hist          (A, T, 6) f32   the same five columns plus a pedestrian flag (1.0 pedestrian, 0.0 vehicle)
agent_hist_mask     (A, T) bool     True where the agent has an annotation at that step
node_poses          (P, 5) f32      lane poses, node after node: x, y, yaw, on-stop-line, on-crosswalk (0/1)
node_lengths        (N,) int64      poses per node (1 … L); ``node_poses`` splits at its cumulative sum
succ_edges          (Es, 2) int64   successor edges (u, v): v is the next snippet of u's lane, or the first
                                    snippet of a lane u's lane leads into
prox_edges          (Ep, 2) int64   proximal edges, both directions listed; never also a successor edge
agent_node_pairs    (M, 2) int64    (node, agent) pairs with the agent's current position within
                                    ``agent_node_dist`` of a pose of the node
start_nodes         (S,) int64      candidate nodes for the start of a traversal (never empty when N > 0)
target_future       (F, 2) f32      ground-truth future positions x, y
gt_node_seq         (G,) int64      ground-truth traversal: the visited nodes in the order first visited
gt_edges            (Eg, 2) int64   visited edges (u, v); v == END (−1) is the terminal edge to the end state
==================  ==============  ========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

#: index standing for the end state in ``gt_edges``.
END = -1

TARGET_FEATURES = ("x", "y", "speed", "acceleration", "yaw_rate")
AGENT_FEATURES = (*TARGET_FEATURES, "is_pedestrian")
NODE_FEATURES = ("x", "y", "yaw", "on_stop_line", "on_crosswalk")

#: array fields and their dtype, in cache order.
ARRAY_FIELDS: dict[str, np.dtype] = {
    "origin": np.dtype(np.float64),
    "target_hist": np.dtype(np.float32),
    "target_hist_mask": np.dtype(np.bool_),
    "agent_hist": np.dtype(np.float32),
    "agent_hist_mask": np.dtype(np.bool_),
    "node_poses": np.dtype(np.float32),
    "node_lengths": np.dtype(np.int64),
    "succ_edges": np.dtype(np.int64),
    "prox_edges": np.dtype(np.int64),
    "agent_node_pairs": np.dtype(np.int64),
    "start_nodes": np.dtype(np.int64),
    "target_future": np.dtype(np.float32),
    "gt_node_seq": np.dtype(np.int64),
    "gt_edges": np.dtype(np.int64),
}
STRING_FIELDS = ("instance_token", "sample_token", "map_name")


@dataclass
class SceneSample:
    """One prediction target at one sample, agent-centric; see the module docstring for every field."""

    instance_token: str
    sample_token: str
    map_name: str
    origin: np.ndarray
    target_hist: np.ndarray
    target_hist_mask: np.ndarray
    agent_hist: np.ndarray
    agent_hist_mask: np.ndarray
    node_poses: np.ndarray
    node_lengths: np.ndarray
    succ_edges: np.ndarray
    prox_edges: np.ndarray
    agent_node_pairs: np.ndarray
    start_nodes: np.ndarray
    target_future: np.ndarray
    gt_node_seq: np.ndarray
    gt_edges: np.ndarray

    @property
    def token(self) -> str:
        """The challenge's ``{instance}_{sample}`` identifier."""
        return f"{self.instance_token}_{self.sample_token}"

    @property
    def num_nodes(self) -> int:
        return int(self.node_lengths.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.agent_hist.shape[0])

    def node_offsets(self) -> np.ndarray:
        """(N + 1,) start of each node in ``node_poses``."""
        return np.concatenate([[0], np.cumsum(self.node_lengths)]).astype(np.int64)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose dtype, shape or indices are inconsistent."""
        for f in fields(self):
            if f.name in ARRAY_FIELDS:
                value = getattr(self, f.name)
                want = ARRAY_FIELDS[f.name]
                if not isinstance(value, np.ndarray) or value.dtype != want:
                    got = getattr(value, "dtype", type(value).__name__)
                    raise ValueError(f"SceneSample.{f.name}: expected {want} array, got {got}")
        t = self.target_hist.shape[0]
        a, n = self.num_agents, self.num_nodes
        checks = [
            ("origin", self.origin.shape == (3,)),
            ("target_hist", self.target_hist.shape == (t, 5)),
            ("target_hist_mask", self.target_hist_mask.shape == (t,)),
            ("agent_hist", self.agent_hist.ndim == 3 and self.agent_hist.shape[1:] == (t, 6)),
            ("agent_hist_mask", self.agent_hist_mask.shape == (a, t)),
            ("node_poses", self.node_poses.ndim == 2 and self.node_poses.shape[1] == 5),
            ("node_lengths", int(self.node_lengths.sum()) == self.node_poses.shape[0]),
            ("target_future", self.target_future.ndim == 2 and self.target_future.shape[1] == 2),
        ]
        for name, index_range in (
            ("succ_edges", n),
            ("prox_edges", n),
            ("gt_node_seq", n),
            ("start_nodes", n),
        ):
            arr = getattr(self, name)
            checks.append((name, arr.size == 0 or (arr.min() >= 0 and arr.max() < index_range)))
        for name in ("succ_edges", "prox_edges", "agent_node_pairs", "gt_edges"):
            arr = getattr(self, name)
            checks.append((name, arr.ndim == 2 and arr.shape[1] == 2))
        pairs = self.agent_node_pairs
        checks.append(
            (
                "agent_node_pairs",
                pairs.size == 0 or (pairs[:, 0].max() < n and pairs[:, 1].max() < a and pairs.min() >= 0),
            )
        )
        ge = self.gt_edges
        checks.append(
            ("gt_edges", ge.size == 0 or (ge[:, 0].min() >= 0 and ge.max() < n and ge.min() >= END))
        )
        checks.append(("start_nodes", n == 0 or self.start_nodes.size > 0))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"SceneSample.{name} is inconsistent (shape {getattr(self, name).shape})")
        for name in ("target_hist", "agent_hist", "node_poses", "target_future"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"SceneSample.{name} holds NaN or inf")
