"""The per-map lane graph: every lane cut into nodes once, so that a sample only crops and transforms.

Built once per map from any dataset's centerlines through :meth:`MapLaneGraph.from_centerlines` (the
dataset plugins give them: nuScenes' from the devkit's arclines, Argoverse 2's from its lane segments). Each lane and lane connector is resampled at uniform spacing ≤ ``pose_spacing`` along its arc length
and split into the fewest equal nodes of at most ``node_max_poses`` poses. Successor edges
follow the lane and its ``connectivity``; proximal edges join nodes with a pair of poses closer than
``proximal_dist`` whose directions of motion differ by less than ``proximal_yaw`` (``proximal_yaw_of``)
and that are not successors either way.
Flags come from vectorised shapely 2 predicates, neighbours from a KD-tree: no per-pose Python loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from predzoo.geometry import polygon_union, wrap_angle
from predzoo.scene_config import SceneConfig


def centerline_poses(xy: np.ndarray) -> np.ndarray:
    """``(P, 3)`` poses x, y, yaw of a centerline given as ``(P, 2)`` points: each point takes the heading of
    the segment it starts, the last one that of the segment it ends (for maps without stored headings)."""
    xy = np.asarray(xy, np.float64)[:, :2]
    seg = np.diff(xy, axis=0)
    yaw = np.arctan2(seg[:, 1], seg[:, 0]) if len(seg) else np.zeros(1)
    return np.concatenate([xy, np.concatenate([yaw, yaw[-1:]])[: len(xy), None]], axis=1)


def resample_polyline(poses: np.ndarray, spacing: float) -> np.ndarray:
    """Resample (P, 3) poses (x, y, yaw) at uniform arc-length spacing ≤ ``spacing``, keeping both ends."""
    xy = poses[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])  # the devkit repeats the joint of consecutive arcline pieces
    xy, yaw = xy[keep], np.unwrap(poses[keep, 2])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    length = arc[-1]
    n = max(2, math.ceil(length / spacing - 1e-9) + 1) if length > 0 else 1
    s = np.linspace(0.0, length, n)
    out = np.empty((n, 3))
    out[:, 0] = np.interp(s, arc, xy[:, 0])
    out[:, 1] = np.interp(s, arc, xy[:, 1])
    out[:, 2] = wrap_angle(np.interp(s, arc, yaw))
    return out


@dataclass
class MapLaneGraph:
    """All nodes of one map in the global frame, with their edges and a spatial index.

    ``poses`` (P, 5): x, y, yaw, on-stop-line, on-crosswalk; node ``i`` holds
    ``poses[offsets[i]:offsets[i + 1]]``. ``succ`` and ``prox`` are (E, 2) global node index pairs
    (``prox`` lists both directions); ``lane_of_node`` indexes ``lane_tokens``.
    """

    map_name: str
    poses: np.ndarray
    offsets: np.ndarray
    lane_of_node: np.ndarray
    lane_tokens: list[str]
    succ: np.ndarray
    prox: np.ndarray
    node_boxes: shapely.STRtree

    @property
    def num_nodes(self) -> int:
        return int(self.offsets.shape[0] - 1)

    @classmethod
    def from_centerlines(
        cls,
        map_name: str,
        lanes: Mapping[str, np.ndarray],
        successors: Mapping[str, Sequence[str]],
        stop_lines: Sequence[shapely.Geometry],
        crosswalks: Sequence[shapely.Geometry],
        config: SceneConfig,
    ) -> MapLaneGraph:
        """The graph of any map given as centerlines: the one rule every dataset's lanes go through.

        :param lanes: lane id → ``(P, 3)`` centerline poses x, y, yaw (:func:`centerline_poses` makes them
            from points), in the order nodes are numbered.
        :param successors: lane id → the ids of the lanes it leads into; ids not in ``lanes`` are ignored
            (the caller decides whether that is worth a note).
        :param stop_lines: polygons that set the on-stop-line flag; ``crosswalks`` the on-crosswalk flag.
        """
        lane_tokens = list(lanes)
        lane_index = {t: i for i, t in enumerate(lane_tokens)}

        chunks: list[np.ndarray] = []
        lane_of_node: list[int] = []
        first_node: list[int] = []
        last_node: list[int] = []
        for li, token in enumerate(lane_tokens):
            poses = resample_polyline(np.asarray(lanes[token], np.float64), config.pose_spacing)
            pieces = math.ceil(poses.shape[0] / config.node_max_poses)
            first_node.append(len(chunks))
            for piece in np.array_split(poses, pieces):
                chunks.append(piece)
                lane_of_node.append(li)
            last_node.append(len(chunks) - 1)

        n = len(chunks)
        lengths = np.array([c.shape[0] for c in chunks], np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        xyyaw = np.concatenate(chunks) if chunks else np.zeros((0, 3))
        node_of_pose = np.repeat(np.arange(n), lengths)

        # successor edges: along each lane, then from a lane's last node to each outgoing lane's first node
        lane_arr = np.asarray(lane_of_node, np.int64)
        same_lane = np.flatnonzero(lane_arr[:-1] == lane_arr[1:]) if n > 1 else np.zeros(0, np.int64)
        succ = [np.stack([same_lane, same_lane + 1], axis=1)]
        for li, token in enumerate(lane_tokens):
            targets = [first_node[lane_index[o]] for o in successors.get(token, ()) if o in lane_index]
            if targets:
                succ.append(np.array([[last_node[li], t] for t in targets], np.int64))
        succ_edges = np.unique(np.concatenate(succ).reshape(-1, 2), axis=0)

        prox_edges = _proximal_edges(xyyaw, node_of_pose, succ_edges, n, config)

        flags = np.zeros((xyyaw.shape[0], 2))
        for col, polys in ((0, stop_lines), (1, crosswalks)):
            if len(polys):
                flags[:, col] = shapely.contains_xy(polygon_union(polys), xyyaw[:, 0], xyyaw[:, 1])

        mins = np.minimum.reduceat(xyyaw[:, :2], offsets[:-1], axis=0) if n else np.zeros((0, 2))
        maxs = np.maximum.reduceat(xyyaw[:, :2], offsets[:-1], axis=0) if n else np.zeros((0, 2))
        boxes = shapely.box(mins[:, 0], mins[:, 1], maxs[:, 0], maxs[:, 1])
        return cls(
            map_name=map_name,
            poses=np.concatenate([xyyaw, flags], axis=1),
            offsets=offsets,
            lane_of_node=lane_arr,
            lane_tokens=lane_tokens,
            succ=succ_edges,
            prox=prox_edges,
            node_boxes=shapely.STRtree(boxes),
        )

    def nodes_near(self, polygon: shapely.Geometry) -> np.ndarray:
        """Sorted indices of nodes whose bounding box intersects ``polygon`` (global frame)."""
        return np.sort(self.node_boxes.query(polygon, predicate="intersects"))


def _proximal_edges(
    xyyaw: np.ndarray, node_of_pose: np.ndarray, succ: np.ndarray, n: int, config: SceneConfig
) -> np.ndarray:
    """Node pairs closer than ``proximal_dist`` (some pose pair) whose directions of motion differ by less
    than ``proximal_yaw``, minus successors; both directions, sorted.

    The directions compared are the nodes' (``config.proximal_yaw_of == "node"``: the circular mean of
    each node's pose yaws, paper §3) or those of the two close poses (``"pose"``).
    """
    if xyyaw.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    from scipy.spatial import cKDTree  # here, so that listing the dataset plugins stays light

    pairs = cKDTree(xyyaw[:, :2]).query_pairs(config.proximal_dist, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros((0, 2), np.int64)
    u, v = node_of_pose[pairs[:, 0]], node_of_pose[pairs[:, 1]]
    if config.proximal_yaw_of == "pose":
        yaw_u, yaw_v = xyyaw[pairs[:, 0], 2], xyyaw[pairs[:, 1], 2]
    else:
        direction = node_directions(xyyaw[:, 2], node_of_pose, n)
        yaw_u, yaw_v = direction[u], direction[v]
    keep = (u != v) & (np.abs(wrap_angle(yaw_u - yaw_v)) < config.proximal_yaw)
    nodes = np.unique(np.stack([np.minimum(u, v), np.maximum(u, v)], axis=1)[keep], axis=0)
    if succ.size:
        key = nodes[:, 0] * n + nodes[:, 1]
        succ_key = np.concatenate([succ[:, 0] * n + succ[:, 1], succ[:, 1] * n + succ[:, 0]])
        nodes = nodes[~np.isin(key, succ_key)]
    both = np.concatenate([nodes, nodes[:, ::-1]])
    return both[np.lexsort((both[:, 1], both[:, 0]))].astype(np.int64)


def node_directions(yaw: np.ndarray, node_of_pose: np.ndarray, n: int) -> np.ndarray:
    """``(n,)`` each node's direction of motion: the circular mean of its poses' yaws (radians)."""
    s = np.bincount(node_of_pose, weights=np.sin(yaw), minlength=n)
    c = np.bincount(node_of_pose, weights=np.cos(yaw), minlength=n)
    return np.arctan2(s, c)
