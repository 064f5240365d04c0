"""Read a nuScenes-format dataroot through the devkit and build one :class:`SceneSample` per target.

The devkit does the reading: ``NuScenes`` loads the tables, ``get_prediction_challenge_split`` names
the targets, ``NuScenesMap`` gives the lanes. What is expensive is done once: the lane graph per map
(:class:`MapLaneGraph`) and the poses, links and motion states of every annotation
(:class:`AnnotationIndex`, which follows ``PredictHelper``'s definitions and is tested against it). A
sample then only crops and transforms arrays, and the devkit's tables — gigabytes for a nuScenes-sized
dataroot — can be released before worker processes fork (:meth:`NuScenesAdapter.release_tables`).
"""

from __future__ import annotations

import contextlib
import gc
import io
import itertools
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import shapely
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.prediction import PredictHelper

from predzoo.config import SceneConfig
from predzoo.data.annotations import PEDESTRIAN, AnnotationIndex, motion_notes
from predzoo.data.lane_graph import MapLaneGraph
from predzoo.data.nuscenes_writer import TABLES
from predzoo.errors import DatarootError
from predzoo.geometry import wrap_angle
from predzoo.schema import END, SceneSample

SPLITS = ("mini_train", "mini_val", "train", "train_val", "val")


class SkipSample(Exception):
    """A target that cannot become a sample; ``reason`` is counted in the cache manifest."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def check_dataroot(dataroot: str | Path, version: str) -> Path:
    """Raise :class:`DatarootError` naming the first missing folder or table."""
    root = Path(dataroot)
    if not root.is_dir():
        raise DatarootError(f"dataroot {root} does not exist (pass --dataroot, or omit it for SUMO-town)")
    tables = root / version
    if not tables.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v"))
        raise DatarootError(f"no version folder {tables}; versions here: {', '.join(found) or 'none'}")
    missing = [t for t in TABLES if not (tables / f"{t}.json").is_file()]
    if missing:
        raise DatarootError(f"{tables} lacks table(s): {', '.join(f'{t}.json' for t in missing)}")
    return root


def _local(xy: np.ndarray, origin_xy: np.ndarray, rot: np.ndarray) -> np.ndarray:
    return (xy - origin_xy) @ rot.T


class NuScenesAdapter:
    """Samples from one dataroot/version; maps and indices are built lazily and kept."""

    def __init__(self, dataroot: str | Path, version: str, config: SceneConfig | None = None) -> None:
        self.dataroot = check_dataroot(dataroot, version)
        self.version = version
        self.config = config or SceneConfig()
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.nusc = NuScenes(version=version, dataroot=str(self.dataroot), verbose=False)
        except (KeyError, json.JSONDecodeError, AssertionError) as exc:
            raise DatarootError(f"the devkit could not load {self.dataroot / version}: {exc!r}") from exc
        self.helper: PredictHelper | None = PredictHelper(self.nusc)
        self.index = AnnotationIndex.build(
            self.nusc, self.config.max_time_diff, self.config.vehicle_prefix, self.config.pedestrian_prefix
        )
        self._graphs: dict[str, MapLaneGraph] = {}

    # -- lookups -------------------------------------------------------------------------------------
    def split_tokens(self, split: str) -> list[str]:
        """The ``instance_sample`` tokens of a prediction-challenge split (devkit)."""
        if split not in SPLITS:
            raise DatarootError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        path = self.dataroot / "maps" / "prediction" / "prediction_scenes.json"
        if not path.is_file():
            raise DatarootError(f"{path} is missing: the devkit reads the challenge splits from it")
        return get_prediction_challenge_split(split, dataroot=str(self.dataroot))

    def lane_graph(self, map_name: str) -> MapLaneGraph:
        """The lane graph of ``map_name``, built on first use."""
        if map_name not in self._graphs:
            path = self.dataroot / "maps" / "expansion" / f"{map_name}.json"
            if not path.is_file():
                raise DatarootError(f"map expansion file {path} is missing (map {map_name!r})")
            nusc_map = NuScenesMap(dataroot=str(self.dataroot), map_name=map_name)
            self._graphs[map_name] = MapLaneGraph.build(nusc_map, self.config)
        return self._graphs[map_name]

    def maps_of(self, tokens: list[str]) -> list[str]:
        """The distinct maps the tokens' samples lie on, sorted."""
        found = {self.index.map_of_sample(t.rpartition("_")[2]) for t in tokens}
        return sorted(m for m in found if m)

    def release_tables(self) -> None:
        """Drop the devkit's tables (the index holds all that samples need) to free their memory."""
        self.nusc = None
        self.helper = None
        gc.collect()

    # -- one sample ----------------------------------------------------------------------------------
    def build(self, token: str) -> tuple[SceneSample, Counter]:
        """The sample for ``instance_sample`` token, and notes to count (see :func:`motion_notes`, ``no_history``).

        Raises :class:`SkipSample` for a target that cannot be used (no annotation, short or non-finite
        future, no lane node within the extent).
        """
        cfg, idx = self.config, self.index
        notes: Counter = Counter()
        try:
            instance, sample = token.split("_")
        except ValueError as exc:
            raise SkipSample("bad_token", token) from exc
        row = idx.row_of(instance, sample)
        if row is None:
            raise SkipSample("no_annotation", token)

        origin_xy, yaw0 = idx.xy[row], float(idx.yaw[row])
        angle = math.pi / 2 - yaw0  # the devkit's angle_of_rotation: heading → +y
        c, s = math.cos(angle), math.sin(angle)
        rot = np.array([[c, -s], [s, c]])

        future = _local(idx.xy[idx.future_rows(row, cfg.future_seconds, cfg.frequency_hz)], origin_xy, rot)
        if future.shape[0] < cfg.future_steps:
            raise SkipSample("short_future", f"{future.shape[0]} of {cfg.future_steps} points")
        future = future[: cfg.future_steps]
        if not np.isfinite(future).all():
            raise SkipSample("nan_future", token)

        # target and surrounding agents share one vectorised path
        rows = idx.rows_of_sample(sample)
        rows = rows[(rows != row) & (idx.category[rows] != 0)]
        x0, x1, y0, y1 = cfg.extent
        cur = _local(idx.xy[rows], origin_xy, rot)
        inside = (cur[:, 0] >= x0) & (cur[:, 0] <= x1) & (cur[:, 1] >= y0) & (cur[:, 1] <= y1)
        rows = rows[inside]
        all_rows = np.concatenate([[row], rows])
        hist_rows = idx.history_rows(all_rows, cfg.past_steps, cfg.frequency_hz)
        valid = hist_rows >= 0
        h = np.maximum(hist_rows, 0)
        feats = np.zeros((*hist_rows.shape, 6), np.float64)
        feats[..., :2] = _local(idx.xy[h], origin_xy, rot)
        motion = np.stack([idx.speed[h], idx.accel[h], idx.yaw_rate[h]], axis=-1)
        notes.update(motion_notes(valid, idx.motion_gap[h]))
        feats[..., 2:5] = np.where(np.isfinite(motion), motion, 0.0)
        feats[..., 5] = (idx.category[h] == PEDESTRIAN).astype(np.float64)
        feats[~valid] = 0.0
        if valid[0].sum() == 1:
            notes["no_history"] += 1

        agent_cur = feats[1:, -1, :2]
        map_name = idx.map_of_sample(sample)
        nodes = self._crop_graph(map_name, origin_xy, angle, rot)
        node_poses, node_lengths, succ, prox = nodes
        n = node_lengths.shape[0]
        node_of_pose = np.repeat(np.arange(n), node_lengths)
        offsets = np.concatenate([[0], np.cumsum(node_lengths)])

        pairs = np.zeros((0, 2), np.int64)
        if rows.size:
            d = np.linalg.norm(node_poses[:, None, :2] - agent_cur[None, :, :], axis=-1)
            near = np.minimum.reduceat(d, offsets[:-1], axis=0) <= cfg.agent_node_dist
            pairs = np.argwhere(near).astype(np.int64)

        start_nodes = _start_nodes(node_poses, node_of_pose, cfg)
        gt_seq, gt_edges = _ground_truth_traversal(future, node_poses, node_of_pose, succ, prox, cfg)
        if gt_seq.size == 0:
            notes["no_traversal"] += 1

        sample_rec = SceneSample(
            instance_token=instance,
            sample_token=sample,
            map_name=map_name,
            origin=np.array([origin_xy[0], origin_xy[1], yaw0], np.float64),
            target_hist=feats[0, :, :5].astype(np.float32),
            target_hist_mask=valid[0],
            agent_hist=feats[1:].astype(np.float32),
            agent_hist_mask=valid[1:],
            node_poses=node_poses.astype(np.float32),
            node_lengths=node_lengths,
            succ_edges=succ,
            prox_edges=prox,
            agent_node_pairs=pairs,
            start_nodes=start_nodes,
            target_future=future.astype(np.float32),
            gt_node_seq=gt_seq,
            gt_edges=gt_edges,
        )
        return sample_rec, notes

    def _crop_graph(
        self, map_name: str, origin_xy: np.ndarray, angle: float, rot: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nodes with poses inside the extent, in the agent frame, and the edges among them."""
        graph = self.lane_graph(map_name)
        x0, x1, y0, y1 = self.config.extent
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) @ rot + origin_xy
        cand = graph.nodes_near(shapely.Polygon(corners))
        if cand.size == 0:
            raise SkipSample("no_lane", "no lane node within the extent")
        starts, ends = graph.offsets[cand], graph.offsets[cand + 1]
        counts = ends - starts
        pose_rows = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        poses = graph.poses[pose_rows].copy()
        poses[:, :2] = _local(poses[:, :2], origin_xy, rot)
        poses[:, 2] = wrap_angle(poses[:, 2] + angle)
        inside = (poses[:, 0] >= x0) & (poses[:, 0] <= x1) & (poses[:, 1] >= y0) & (poses[:, 1] <= y1)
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

        return poses[inside], kept_counts[keep].astype(np.int64), induced(graph.succ), induced(graph.prox)


def _start_nodes(node_poses: np.ndarray, node_of_pose: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """Nodes with a pose near the target and heading its way; else the node of the nearest pose."""
    d = np.linalg.norm(node_poses[:, :2], axis=1)
    aligned = np.abs(wrap_angle(node_poses[:, 2] - math.pi / 2)) < cfg.start_yaw
    hit = np.unique(node_of_pose[(d <= cfg.start_dist) & aligned])
    if hit.size == 0:
        hit = node_of_pose[[int(np.argmin(d))]]
    return hit.astype(np.int64)


def _densify(future: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """The path from the current pose (0, 0) through the 2 Hz future, ``factor`` points per step.

    Linear interpolation, as the reference does (tenfold), so that the walk sees the target leave its
    start node within the first 0.5 s and never jumps over a short connector. Returns the points
    ``(1 + factor · T, 2)`` and their headings: a point takes the direction of its 2 Hz step; a step of
    at most 0.2 m (standing) keeps the last direction moved in, and before any move the target's own
    heading (π/2 in the agent frame).
    """
    path = np.concatenate([[[0.0, 0.0]], future])
    steps = np.diff(path, axis=0)
    moving = np.linalg.norm(steps, axis=1) > 0.2
    heading = np.arctan2(steps[:, 1], steps[:, 0])
    last = np.maximum.accumulate(np.where(moving, np.arange(len(steps)), -1))
    heading = np.where(last >= 0, heading[np.maximum(last, 0)], math.pi / 2)
    given = np.arange(len(path), dtype=np.float64)
    query = np.linspace(0.0, len(steps), len(steps) * factor + 1)
    dense = np.stack([np.interp(query, given, path[:, 0]), np.interp(query, given, path[:, 1])], axis=1)
    dense_heading = np.concatenate([[math.pi / 2], np.repeat(heading, factor)])
    return dense, dense_heading


def _centerline_distances(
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


def _ground_truth_traversal(
    future: np.ndarray,
    node_poses: np.ndarray,
    node_of_pose: np.ndarray,
    succ: np.ndarray,
    prox: np.ndarray,
    cfg: SceneConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The nodes the target drives through, in order, and the edges it takes (paper §4.3, eq. 3).

    The walk starts at the current pose (t = 0) and follows the future densified
    ``traversal_densify``-fold (:func:`_densify`). A point is matched to the nearest centerline piece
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
    whatever its heading, and stops at the first point outside the map extent (here no node lies beyond
    it, so the walk just stays on its node). Its pose distance is ``traversal_distance = "pose"``.

    :returns: ``gt_node_seq`` (G,) and ``gt_edges`` (G' , 2) with ``END`` as the terminal edge's target;
        both empty when no point matches any node.
    """
    empty = np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    if node_poses.shape[0] == 0:
        return empty
    points, heading = _densify(future, max(1, int(cfg.traversal_densify)))
    dist = _centerline_distances(points, node_poses, node_of_pose, cfg)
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
