"""One config object for everything that shapes a scene sample.

Every threshold and extent used by the adapter and the cache lives here with the PGP paper's default,
so that a cache can be keyed by :meth:`SceneConfig.digest` and rebuilt when any of them changes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

#: bump when the meaning of a cached field changes, so old caches rebuild.
SCHEMA_VERSION = 3  # 2: ground-truth traversals walk the densified path, one out-edge per node; 3: crops
# keep whole nodes, proximal edges compare node directions


@dataclass(frozen=True)
class SceneConfig:
    """Horizons, extents and graph thresholds (paper §3 and appendix A)."""

    past_seconds: float = 2.0
    future_seconds: float = 6.0
    frequency_hz: float = 2.0
    #: map extent in the agent frame, metres: (x_min, x_max, y_min, y_max); +y is the target's heading.
    extent: tuple[float, float, float, float] = (-50.0, 50.0, -20.0, 80.0)
    #: spacing of lane-centerline poses, metres.
    pose_spacing: float = 1.0
    #: a lane node holds at most this many poses (20 poses at 1 m = 20 m snippets).
    node_max_poses: int = 20
    #: proximal edges: nodes closer than this (metres) whose directions differ by less than the yaw threshold.
    proximal_dist: float = 4.0
    proximal_yaw: float = math.pi / 4
    #: what the yaw threshold compares: ``"node"``, the two nodes' directions of motion (the circular mean
    #: of their poses' yaws; the paper: "their directions of motion are within a yaw threshold", which
    #: keeps crossing lanes in junctions apart; the reference does the same), or ``"pose"``, the two
    #: poses found within ``proximal_dist`` (predzoo's caches before schema 3, which joined 22 % of node pairs whose
    #: directions differ by more than π/4 on SUMO-town, mostly connectors fanning out of one lane).
    proximal_yaw_of: str = "node"
    #: which lane poses a sample keeps: ``"node"``, every pose of each node with a pose inside the extent
    #: (the reference's ``discard_poses_outside_extent``: a node at the edge stays whole, so fast targets
    #: still see the lane they will drive on up to ~19 m past it), or ``"pose"``, only the poses inside
    #: (caches before schema 3). The paper says "map elements within an area of [-50, 50] m laterally and
    #: [-20, 80] m longitudinally", which either reads.
    crop: str = "node"
    #: agent-node attention is restricted to agents whose current position is this close to a node's poses.
    agent_node_dist: float = 10.0
    #: ground-truth traversal: a point of the path is matched to the nearest centerline piece whose yaw
    #: agrees within this threshold and that lies within ``traversal_max_dist`` metres.
    traversal_yaw: float = math.pi / 4
    traversal_max_dist: float = 5.0
    #: the walk follows the future interpolated this many points per 2 Hz step, from the current pose
    #: (the reference's tenfold), and keeps its node until the path is this far from all of it (1.5 m).
    traversal_densify: int = 10
    traversal_leave_dist: float = 1.5
    #: distance to a node: ``"segment"`` (to its centerline, between poses) or ``"pose"`` (to its nearest
    #: pose, the reference's ``assign_pose_to_node``).
    traversal_distance: str = "segment"
    #: candidate start nodes: nodes with a pose this close to the target, heading within ``start_yaw``.
    start_dist: float = 3.0
    start_yaw: float = math.pi / 4
    #: the devkit returns NaN motion states when consecutive annotations are further apart than this.
    max_time_diff: float = 1.5
    #: category prefixes kept as surrounding agents.
    vehicle_prefix: str = "vehicle"
    pedestrian_prefix: str = "human.pedestrian"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def past_steps(self) -> int:
        """History length including the present state (5 at 2 s / 2 Hz)."""
        return round(self.past_seconds * self.frequency_hz) + 1

    @property
    def future_steps(self) -> int:
        """Number of future points (12 at 6 s / 2 Hz)."""
        return round(self.future_seconds * self.frequency_hz)

    @property
    def extent_radius(self) -> float:
        """Radius of a circle around the target that holds the whole extent."""
        x0, x1, y0, y1 = self.extent
        return math.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))

    def __post_init__(self) -> None:
        for name, value, choices in (
            ("proximal_yaw_of", self.proximal_yaw_of, ("node", "pose")),
            ("crop", self.crop, ("node", "pose")),
        ):
            if value not in choices:
                raise ValueError(f"SceneConfig.{name} must be one of {', '.join(choices)}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown SceneConfig key(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}"
            )
        data = dict(data)
        if "extent" in data:
            data["extent"] = tuple(float(v) for v in data["extent"])
        return cls(**data)

    def digest(self) -> str:
        """A short hash of every field and the schema version; the cache's key."""
        payload = json.dumps({"schema": SCHEMA_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]
