"""Synthetic but consistent scene samples, for plugin authors' tests and model benchmarks, and the
straightforward reference implementations that fast code is checked and timed against.

They obey every invariant of :class:`~predzoo.schema.SceneSample` (``validate()`` passes) without
needing a dataroot: a small lane tree ahead of the target, agents near it, a future along one branch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from predzoo.schema import END, SceneSample

if TYPE_CHECKING:
    import torch
    from torch import Tensor

    from predzoo.model.kmeans import KMeansResult
    from predzoo.model.layers import AttentionPool


def random_scene_sample(
    rng: np.random.Generator,
    num_agents: int = 6,
    depth: int = 3,
    branching: int = 2,
    past_steps: int = 5,
    future_steps: int = 12,
    node_poses: int = 20,
) -> SceneSample:
    """A lane tree of ``depth`` levels (each node fans out into ``branching`` children) starting at the
    target, with a parallel neighbour of the root joined by proximal edges, and a future that follows
    one random root-to-leaf path."""
    tree = _LaneTree(rng, node_poses)
    root = tree.add_node(np.array([0.0, -2.0]), np.pi / 2)
    leaves_paths = tree.grow(root, depth, branching)
    neighbour = tree.add_node(np.array([-3.5, -2.0]), np.pi / 2)
    prox = [(root, neighbour), (neighbour, root)]

    node_poses_arr = np.concatenate(tree.poses).astype(np.float32)
    route = leaves_paths[int(rng.integers(len(leaves_paths)))]
    route_xy = np.concatenate([tree.poses[i][:, :2] for i in route]).astype(np.float64)
    speed = rng.uniform(2.0, 10.0)
    future = _future_along(route_xy, speed, future_steps)
    hist = np.zeros((past_steps, 5), np.float32)
    hist[:, 1] = -speed * 0.5 * np.arange(past_steps - 1, -1, -1)
    hist[:, 2] = speed
    hist_mask = np.ones(past_steps, bool)
    agent_hist, agent_mask = _agent_histories(rng, num_agents, past_steps)
    pairs = _agent_node_pairs(node_poses_arr[:, :2], tree.lengths, agent_hist)

    gt_edges = [(u, v) for u, v in tree.succ if u in route and v in route]
    gt_edges.append((route[-1], END))
    return SceneSample(
        instance_token=f"inst{rng.integers(1 << 30):08x}",
        sample_token=f"samp{rng.integers(1 << 30):08x}",
        map_name="boston-seaport",
        origin=np.array([500.0, 500.0, np.pi / 2]),
        target_hist=hist,
        target_hist_mask=hist_mask,
        agent_hist=agent_hist,
        agent_hist_mask=agent_mask,
        node_poses=node_poses_arr,
        node_lengths=np.asarray(tree.lengths, np.int64),
        succ_edges=np.asarray(tree.succ, np.int64).reshape(-1, 2),
        prox_edges=np.asarray(prox, np.int64).reshape(-1, 2),
        agent_node_pairs=np.asarray(pairs, np.int64).reshape(-1, 2),
        start_nodes=np.asarray([root], np.int64),
        target_future=future.astype(np.float32),
        gt_node_seq=np.asarray(route, np.int64),
        gt_edges=np.asarray(gt_edges, np.int64).reshape(-1, 2),
    )


class _LaneTree:
    """Straight lane nodes of random length, and the successor edges between them."""

    def __init__(self, rng: np.random.Generator, node_poses: int) -> None:
        self.rng = rng
        self.node_poses = node_poses
        self.lengths: list[int] = []
        self.poses: list[np.ndarray] = []
        self.succ: list[tuple[int, int]] = []

    def add_node(self, start: np.ndarray, yaw: float) -> int:
        """A node from ``start`` heading ``yaw``, 1 m between poses, sometimes on a stop line or crossing."""
        k = int(self.rng.integers(self.node_poses // 2, self.node_poses + 1))
        s = np.arange(k, dtype=np.float64)
        xy = start + np.stack([np.cos(yaw) * s, np.sin(yaw) * s], axis=1)
        feats = np.zeros((k, 5), np.float32)
        feats[:, :2] = xy
        feats[:, 2] = yaw
        feats[:, 3] = (self.rng.random() < 0.2) * (s >= k - 2)
        feats[:, 4] = (self.rng.random() < 0.2) * (s < 3)
        self.poses.append(feats)
        self.lengths.append(k)
        return len(self.lengths) - 1

    def grow(self, root: int, depth: int, branching: int) -> list[list[int]]:
        """Fan out from ``root`` level by level; returns every root-to-leaf path."""
        frontier = [(root, np.pi / 2)]
        paths = {root: [root]}
        for _level in range(depth - 1):
            nxt = []
            for node, yaw in frontier:
                end = self.poses[node][-1, :2].astype(np.float64)
                for _ in range(branching):
                    child_yaw = yaw + self.rng.uniform(-0.6, 0.6)
                    child = self.add_node(end + np.array([np.cos(child_yaw), np.sin(child_yaw)]), child_yaw)
                    self.succ.append((node, child))
                    paths[child] = [*paths[node], child]
                    nxt.append((child, child_yaw))
            frontier = nxt
        return [paths[n] for n, _ in frontier]


def _future_along(route_xy: np.ndarray, speed: float, future_steps: int) -> np.ndarray:
    """Positions at 2 Hz along the route at constant ``speed``, from 2 m ahead, stopping at its end."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route_xy, axis=0), axis=1))])
    at = np.clip(speed * 0.5 * np.arange(1, future_steps + 1) + 2.0, 0, arc[-1])
    return np.stack([np.interp(at, arc, route_xy[:, 0]), np.interp(at, arc, route_xy[:, 1])], 1)


def _agent_histories(
    rng: np.random.Generator, num_agents: int, past_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Agents scattered around the target, jittering in place; the first one appears part-way through."""
    agent_hist = np.zeros((num_agents, past_steps, 6), np.float32)
    agent_hist[:, :, :2] = rng.uniform(-15, 30, (num_agents, 1, 2)) + rng.normal(
        0, 0.5, (num_agents, past_steps, 2)
    )
    agent_hist[:, :, 2] = rng.uniform(0, 8, (num_agents, 1))
    agent_hist[:, :, 5] = (rng.random((num_agents, 1)) < 0.3).astype(np.float32)
    agent_mask = np.ones((num_agents, past_steps), bool)
    if num_agents:
        agent_mask[0, : int(rng.integers(0, past_steps))] = False
        agent_hist[~agent_mask] = 0.0
    return agent_hist, agent_mask


def _agent_node_pairs(
    node_xy: np.ndarray, lengths: list[int], agent_hist: np.ndarray
) -> list[tuple[int, int]]:
    """(node, agent) for every node with a pose within 10 m of the agent's last position."""
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    pairs = []
    for a in range(agent_hist.shape[0]):
        d = np.linalg.norm(node_xy - agent_hist[a, -1, :2], axis=1)
        per_node = np.minimum.reduceat(d, offsets[:-1])
        pairs.extend((int(k), a) for k in np.flatnonzero(per_node <= 10.0))
    return pairs


def random_batch_samples(seed: int, size: int, **kwargs) -> list[SceneSample]:
    """``size`` independent samples from one seed."""
    rng = np.random.default_rng(seed)
    return [random_scene_sample(rng, **kwargs) for _ in range(size)]


__all__ = ["random_batch_samples", "random_scene_sample"]


def reference_along_paths(
    pool: AttentionPool, query: Tensor, nodes: Tensor, paths: Tensor, owner: Tensor, positions: Tensor | None
) -> Tensor:
    """Route attention the straightforward way: per-path copies of the node encodings (+ position
    code), then plain attention; what ``AttentionPool.along_paths`` computes without the copies."""
    return pool.along_paths_gathered(query, nodes, paths, owner, positions)


def reference_kmeans(
    x: Tensor,
    k: int,
    iters: int = 20,
    generator: torch.Generator | None = None,
    weights: Tensor | None = None,
) -> KMeansResult:
    """:func:`~predzoo.model.kmeans.batched_kmeans` the straightforward way: every row iterated until all
    are at a fixed point (or ``iters``); what the row-by-row early exit must reproduce bit for bit."""
    import torch

    from predzoo.model import kmeans

    with torch.no_grad():
        x, w = kmeans._checked(x, k, weights)
        centres = kmeans.kmeans_plusplus(x, k, generator, w)
        x_sq, xt = (x * x).sum(-1), x.transpose(1, 2).contiguous()
        previous, comparable = None, False
        for _ in range(iters):
            labels, dist = kmeans._assign(xt, x_sq, centres)
            if previous is not None and comparable and torch.equal(labels, previous):
                break
            centres, rows_comparable = kmeans._lloyd_update(x, labels, dist, k, centres, w)
            previous, comparable = labels, bool(rows_comparable.all())
        return kmeans._result(x, xt, x_sq, centres, k, w)


def adam_steps(model: torch.nn.Module, batch: object, steps: int = 100, lr: float = 1e-3) -> list[float]:
    """Train a :class:`~predzoo.model.Predictor` on one batch for ``steps`` Adam steps and return each
    step's total loss: the loop of a decoder plugin's learning test."""
    import torch

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss = model.loss(batch, model(batch))["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses
