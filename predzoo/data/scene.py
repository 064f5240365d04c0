"""What every dataset adapter does once it has a target's track and its neighbours: the agent frame,
history features, the crop of the lane graph, agent-node pairs, start nodes, the ground-truth traversal.

An adapter (nuScenes through the devkit, Argoverse 2 through ``av2``) reads its own files and turns them
into global poses and motion states; from there on a sample is built here, by one rule for every
dataset, so that a lane node, an edge or a traversal means the same on each.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import shapely

from predzoo.data.annotations import PEDESTRIAN, motion_notes
from predzoo.data.lane_graph import MapLaneGraph
from predzoo.geometry import wrap_angle
from predzoo.scene_config import SceneConfig
from predzoo.schema import END, SceneSample


class SkipSample(Exception):
    """A target that cannot become a sample; ``reason`` is counted in the cache manifest."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class AgentFrame:
    """The devkit's ``in_agent_frame``: origin at the target, its heading along +y, its left along −x."""

    origin_xy: np.ndarray
    yaw: float

    @property
    def angle(self) -> float:
        """The devkit's ``angle_of_rotation``: heading → +y."""
        return math.pi / 2 - self.yaw

    @property
    def rot(self) -> np.ndarray:
        c, s = math.cos(self.angle), math.sin(self.angle)
        return np.array([[c, -s], [s, c]])

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """Global ``(..., 2)`` points in this frame; a non-finite point stays non-finite, without a
        warning (callers mask or skip it)."""
        with np.errstate(invalid="ignore", over="ignore"):
            return (xy - self.origin_xy) @ self.rot.T


def inside_extent(local_xy: np.ndarray, extent: tuple[float, float, float, float]) -> np.ndarray:
    """Which agent-frame points lie inside ``extent`` (x_min, x_max, y_min, y_max), bounds included."""
    x0, x1, y0, y1 = extent
    x, y = local_xy[..., 0], local_xy[..., 1]
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)


def history_features(
    hist_rows: np.ndarray,
    frame: AgentFrame,
    xy: np.ndarray,
    motion: tuple[np.ndarray, np.ndarray, np.ndarray],
    category: np.ndarray,
    motion_gap: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, Counter]:
    """``(1 + A, T, 6)`` history features of the target (row 0) and its agents, their mask and notes.

    :param hist_rows: ``(1 + A, T)`` rows into the per-state arrays, oldest first, −1 where a track has
        no state at that step.
    :param xy: ``(M, 2)`` global positions of the M states; ``motion`` their speed, acceleration and yaw
        rate, each ``(M,)`` (NaN where undefined: stored as 0 and counted in the notes by ``motion_gap``);
        ``category`` ``(M,)`` codes of :mod:`predzoo.data.annotations` (``PEDESTRIAN`` sets the flag).
        Only the rows a history uses are read, so per-dataroot arrays are passed without a copy.

    A state whose position is not finite (a NaN in the tables) is masked like a missing one, so one bad
    pose costs its own slot, not every sample it appears in; the notes count such slots
    (``target_poses_masked_non_finite``, ``agent_poses_masked_non_finite``), while the motion notes
    count every state the tables hold.
    """
    present = hist_rows >= 0
    h = np.maximum(hist_rows, 0)
    feats = np.zeros((*hist_rows.shape, 6), np.float64)
    feats[..., :2] = frame.to_local(xy[h])
    valid = present & np.isfinite(feats[..., :2]).all(axis=-1)
    m = np.stack([a[h] for a in motion], axis=-1)
    feats[..., 2:5] = np.where(np.isfinite(m), m, 0.0)
    feats[..., 5] = (category[h] == PEDESTRIAN).astype(np.float64)
    feats[~valid] = 0.0
    notes = Counter(motion_notes(present, motion_gap[h]))
    masked = present & ~valid
    for who, rows in (("target", masked[:1]), ("agent", masked[1:])):
        if rows.any():
            notes[f"{who}_poses_masked_non_finite"] += int(rows.sum())
    if valid[0].sum() == 1:
        notes["no_history"] += 1
    return feats, valid, notes


def assemble_sample(
    *,
    instance_token: str,
    sample_token: str,
    map_name: str,
    frame: AgentFrame,
    graph: MapLaneGraph,
    future: np.ndarray,
    feats: np.ndarray,
    valid: np.ndarray,
    cfg: SceneConfig,
    notes: Counter,
) -> SceneSample:
    """The :class:`SceneSample` of a target from its agent-frame future ``(F, 2)`` and the history
    features of :func:`history_features`, the graph cropped to the extent; no traversal is noted."""
    node_poses, node_lengths, succ, prox = crop_graph(graph, frame, cfg)
    n = node_lengths.shape[0]
    node_of_pose = np.repeat(np.arange(n), node_lengths)
    offsets = np.concatenate([[0], np.cumsum(node_lengths)])

    agent_cur = feats[1:, -1, :2]
    pairs = np.zeros((0, 2), np.int64)
    if agent_cur.shape[0]:
        d = np.linalg.norm(node_poses[:, None, :2] - agent_cur[None, :, :], axis=-1)
        near = np.minimum.reduceat(d, offsets[:-1], axis=0) <= cfg.agent_node_dist
        pairs = np.argwhere(near).astype(np.int64)

    starts = start_nodes(node_poses, node_of_pose, cfg)
    gt_seq, gt_edges = ground_truth_traversal(future, node_poses, node_of_pose, succ, prox, cfg)
    if gt_seq.size == 0:
        notes["no_traversal"] += 1
    return SceneSample(
        instance_token=instance_token,
        sample_token=sample_token,
        map_name=map_name,
        origin=np.array([frame.origin_xy[0], frame.origin_xy[1], frame.yaw], np.float64),
        target_hist=feats[0, :, :5].astype(np.float32),
        target_hist_mask=valid[0],
        agent_hist=feats[1:].astype(np.float32),
        agent_hist_mask=valid[1:],
        node_poses=node_poses.astype(np.float32),
        node_lengths=node_lengths,
        succ_edges=succ,
        prox_edges=prox,
        agent_node_pairs=pairs,
        start_nodes=starts,
        target_future=future.astype(np.float32),
        gt_node_seq=gt_seq,
        gt_edges=gt_edges,
    )


def crop_graph(
    graph: MapLaneGraph, frame: AgentFrame, cfg: SceneConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nodes with poses inside the extent, in the agent frame, and the edges among them.

    A node keeps all its poses (``cfg.crop == "node"``) or only those inside the extent (``"pose"``).
    """
    x0, x1, y0, y1 = cfg.extent
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) @ frame.rot + frame.origin_xy
    cand = graph.nodes_near(shapely.Polygon(corners))
    if cand.size == 0:
        raise SkipSample("no_lane", "no lane node within the extent")
    starts, ends = graph.offsets[cand], graph.offsets[cand + 1]
    counts = ends - starts
    pose_rows = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
    poses = graph.poses[pose_rows].copy()
    poses[:, :2] = frame.to_local(poses[:, :2])
    poses[:, 2] = wrap_angle(poses[:, 2] + frame.angle)
    inside = inside_extent(poses[:, :2], cfg.extent)
    node_of_pose = np.repeat(np.arange(cand.size), counts)
    kept_counts = np.bincount(node_of_pose[inside], minlength=cand.size)
    keep = kept_counts > 0
    if not keep.any():
        raise SkipSample("no_lane", "no lane pose within the extent")
    selected = cand[keep]
    local = np.full(graph.num_nodes, -1, np.int64)
    local[selected] = np.arange(selected.size)

    def induced(edges: np.ndarray) -> np.ndarray:
        if edges.size == 0:
            return np.zeros((0, 2), np.int64)
        e = local[edges]
        return e[(e >= 0).all(axis=1)]

    if cfg.crop == "node":
        poses, lengths = poses[keep[node_of_pose]], counts[keep]
    else:
        poses, lengths = poses[inside], kept_counts[keep]
    return poses, lengths.astype(np.int64), induced(graph.succ), induced(graph.prox)


def start_nodes(node_poses: np.ndarray, node_of_pose: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """Nodes with a pose near the target and heading its way; else the node of the nearest pose."""
    d = np.linalg.norm(node_poses[:, :2], axis=1)
    aligned = np.abs(wrap_angle(node_poses[:, 2] - math.pi / 2)) < cfg.start_yaw
    hit = np.unique(node_of_pose[(d <= cfg.start_dist) & aligned])
    if hit.size == 0:
        hit = node_of_pose[[int(np.argmin(d))]]
    return hit.astype(np.int64)


def densify(future: np.ndarray, factor: int, stand_dist: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """The path from the current pose (0, 0) through the 2 Hz future, ``factor`` points per step.

    Linear interpolation, as the reference does (tenfold), so that the walk sees the target leave its
    start node within the first 0.5 s and never jumps over a short connector. Returns the points
    ``(1 + factor · T, 2)`` and their headings: a point takes the direction of its 2 Hz step; a step of
    at most 0.2 m (standing) keeps the last direction moved in, and before any move the target's own
    heading (π/2 in the agent frame). ``stand_dist`` is that 0.2 m at 2 Hz; callers scale it with the
    step length (0.04 m at 10 Hz), so "standing" means the same speed, 0.4 m/s, at every frequency.
    """
    path = np.concatenate([[[0.0, 0.0]], future])
    steps = np.diff(path, axis=0)
    moving = np.linalg.norm(steps, axis=1) > stand_dist
    heading = np.arctan2(steps[:, 1], steps[:, 0])
    last = np.maximum.accumulate(np.where(moving, np.arange(len(steps)), -1))
    heading = np.where(last >= 0, heading[np.maximum(last, 0)], math.pi / 2)
    given = np.arange(len(path), dtype=np.float64)
    query = np.linspace(0.0, len(steps), len(steps) * factor + 1)
    dense = np.stack([np.interp(query, given, path[:, 0]), np.interp(query, given, path[:, 1])], axis=1)
    dense_heading = np.concatenate([[math.pi / 2], np.repeat(heading, factor)])
    return dense, dense_heading


def centerline_distances(
    points: np.ndarray, node_poses: np.ndarray, node_of_pose: np.ndarray, cfg: SceneConfig
) -> np.ndarray:
    """``(Q, P)`` distance of each point to the centerline piece starting at each node pose.

    ``segment``: the piece from a pose to the next pose of the same node (the node's last pose, and a
    pose whose next one is more than two spacings away, a cropped gap, stand alone), so a target on a lane
    is at distance 0 and a target just before a connector's first pose is not tied with the lane it
    drives on. ``pose``: the distance to the pose itself (today's rule before this change and the
    reference's, ``assign_pose_to_node``).
    """
    a = node_poses[:, :2]
    b = a.copy()
    if cfg.traversal_distance == "segment" and len(a) > 1:
        nxt = np.concatenate([a[1:], a[-1:]])
        same = np.concatenate([node_of_pose[1:] == node_of_pose[:-1], [False]])
        same &= np.linalg.norm(nxt - a, axis=1) <= 2.0 * cfg.pose_spacing
        b[same] = nxt[same]
    elif cfg.traversal_distance not in ("segment", "pose"):
        raise ValueError(f"traversal_distance must be 'segment' or 'pose', not {cfg.traversal_distance!r}")
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    rel = points[:, None, :] - a[None, :, :]
    t = np.clip((rel * ab[None]).sum(axis=-1) / length2, 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * ab[None], axis=-1)


def ground_truth_traversal(
    future: np.ndarray,
    node_poses: np.ndarray,
    node_of_pose: np.ndarray,
    succ: np.ndarray,
    prox: np.ndarray,
    cfg: SceneConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The nodes the target drives through, in order, and the edges it takes (paper §4.3, eq. 3).

    The walk starts at the current pose (t = 0) and follows the future densified
    ``traversal_densify``-fold (:func:`densify`). A point is matched to the nearest centerline piece
    whose yaw agrees with the point's heading within ``traversal_yaw`` and that lies within
    ``traversal_max_dist``; the first matched point gives the first node. The walk keeps its current
    node until the path is ``traversal_leave_dist`` or more from every piece of it (the reference's
    1.5 m), then moves to the matched node. Only transitions actually made are recorded: the paper's
    "an edge (u, v) is visited if both u and v are visited", read as DESIGN.md and the reference read it,
    consecutive nodes only. A transition back to a node already on the path erases the loop (the lane
    change undone, or a flicker between overlapping nodes), so the result is a simple path and every
    visited node has exactly one ground-truth out-edge: the edge to the next node where the graph has
    it (a jump over a missing edge leaves the node without one), the end edge for the last node.

    The reference (``get_visited_edges``) differs in ways not kept as options: it keeps revisits (so a
    node can get two visited out-edges), matches within π/3 and 5 m and else to the nearest node
    whatever its heading, and stops at the first point outside the map extent padded by half a node
    (here the walk follows the 6 s future over whatever nodes the crop kept, whole ones at the edge
    included). Its pose distance is ``traversal_distance = "pose"``.

    :returns: ``gt_node_seq`` (G,) and ``gt_edges`` (G' , 2) with ``END`` as the terminal edge's target;
        both empty when no point matches any node.
    """
    empty = np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    if node_poses.shape[0] == 0:
        return empty
    points, heading = densify(future, max(1, int(cfg.traversal_densify)), 0.4 / cfg.frequency_hz)
    dist = centerline_distances(points, node_poses, node_of_pose, cfg)
    offsets = np.flatnonzero(np.concatenate([[True], node_of_pose[1:] != node_of_pose[:-1]]))
    node_dist = np.minimum.reduceat(dist, offsets, axis=1)  # (Q, N): nodes' poses are contiguous
    ok = np.abs(wrap_angle(heading[:, None] - node_poses[None, :, 2])) < cfg.traversal_yaw
    matched = np.where(ok & (dist <= cfg.traversal_max_dist), dist, np.inf)
    best = np.argmin(matched, axis=1)
    found = np.isfinite(matched[np.arange(len(best)), best])
    assigned = np.where(found, node_of_pose[best], -1)
    if not found.any():
        return empty

    first = int(np.argmax(found))
    seq = [int(assigned[first])]
    leave = node_dist >= cfg.traversal_leave_dist
    for q in range(first + 1, len(points)):
        node, cur = int(assigned[q]), seq[-1]
        if node < 0 or node == cur or not leave[q, cur]:
            continue
        if node in seq:
            del seq[seq.index(node) + 1 :]  # loop erasure
        else:
            seq.append(node)

    seq_arr = np.asarray(seq, np.int64)
    graph = {(int(u), int(v)) for u, v in np.concatenate([succ, prox]).reshape(-1, 2).tolist()}
    edges = [(u, v) for u, v in itertools.pairwise(seq) if (u, v) in graph]
    edges.append((seq[-1], END))
    return seq_arr, np.asarray(edges, np.int64).reshape(-1, 2)
