"""The records a nuScenes-format dataroot is written from, the tokens that name them, and the constants
the devkit fixes (map boxes, basemap file names, categories, attributes, visibilities).

Coordinates are global metres of the map named by ``MapLayers.name``; yaw is radians, counter-clockwise
from +x. Agent poses are box centres.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

#: the four nuScenes locations and their fixed canvas size (width, height) in metres, origin at (0, 0);
#: the devkit's raster tools draw every map over this box.
MAP_SIZES: dict[str, tuple[float, float]] = {
    "boston-seaport": (2979.5, 2118.1),
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
}

#: file names of the real ``semantic_prior`` basemaps; the devkit's ``BitMap`` looks them up by these.
MAP_HASHES: dict[str, str] = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3",
}

#: the 23 nuScenes v1.0 categories; ``AgentTrack.category`` must be one of them (catches typos like "car").
CATEGORIES: tuple[str, ...] = (
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
)

#: the nuScenes attributes; each annotation gets the one that fits its category and current speed.
ATTRIBUTES: tuple[str, ...] = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)

#: the real visibility table (its tokens are "1" … "4" in nuScenes, not digests).
VISIBILITIES: tuple[tuple[str, str, str], ...] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

STOP_LINE_TYPES = ("TRAFFIC_LIGHT", "STOP_SIGN", "PED_CROSSING", "TURN_STOP", "YIELD")

#: decimals written for table positions (m) and quaternion components: short floats keep the JSON small
#: and fast to write; 1e-6 m and ~1e-9 rad are far below any annotation's precision.
POSITION_DECIMALS = 6
ROTATION_DECIMALS = 9
#: speed (m/s) above which an agent counts as moving, for the attributes and the default targets.
MOVING_SPEED = 0.5
#: consecutive centreline points closer than this (m) are merged: a zero-length arcline piece has no yaw.
MIN_SEGMENT = 1e-4
#: the devkit's ``MapMask`` assumes the basemap PNG is at this resolution (m/pixel).
BASEMAP_RESOLUTION = 0.1
BASEMAP_MARGIN = 10.0
#: radius written for straight arcline pieces (the value real nuScenes uses for its straight segments).
STRAIGHT_RADIUS = 999.999
#: points of a stop line and a crossing closer than this (m) link them, for PED_CROSSING / TURN_STOP lines.
STOP_LINE_CUE_DISTANCE = 5.0


@dataclass
class LaneRecord:
    """A lane or lane connector: centreline in driving direction and its connectivity.

    ``outgoing`` and ``incoming`` may be given from either side: the written ``connectivity`` is their
    union (``A.outgoing`` containing ``B`` also puts ``A`` into ``B``'s incoming, and the other way round).
    """

    key: str
    centerline: np.ndarray  # (P, 2) float64
    kind: str = "lane"  # "lane" or "lane_connector"
    width: float = 3.2
    outgoing: list[str] = field(default_factory=list)  # keys of lanes/connectors this one leads into
    incoming: list[str] = field(default_factory=list)
    polygon: np.ndarray | None = None  # (Q, 2) outline; None: the centreline offset by width / 2 each side


@dataclass
class StopLineRecord:
    polygon: np.ndarray  # (Q, 2)
    #: devkit types: TRAFFIC_LIGHT, STOP_SIGN, PED_CROSSING, TURN_STOP, YIELD
    stop_line_type: str = "TRAFFIC_LIGHT"
    #: indices into ``MapLayers.ped_crossings`` this line guards (its devkit ``cue`` for PED_CROSSING and
    #: TURN_STOP); None: the crossings within ``STOP_LINE_CUE_DISTANCE`` for those two types, else none.
    ped_crossing_indices: list[int] | None = None


@dataclass
class MapLayers:
    """Everything written to ``maps/expansion/<name>.json`` (and the basemap PNG).

    ``drivable_areas`` empty: the union of the lane polygons is written as the drivable area.
    """

    name: str  # one of MAP_SIZES
    lanes: list[LaneRecord]
    drivable_areas: list[np.ndarray] = field(default_factory=list)  # polygons (Q, 2)
    ped_crossings: list[np.ndarray] = field(default_factory=list)
    walkways: list[np.ndarray] = field(default_factory=list)
    stop_lines: list[StopLineRecord] = field(default_factory=list)


@dataclass
class AgentTrack:
    """One agent over consecutive samples of a scene."""

    key: str  # unique within the scene
    category: str  # nuScenes category name, e.g. "vehicle.car", "human.pedestrian.adult"
    size: tuple[float, float, float]  # width, length, height (the devkit's order)
    first_frame: int  # index of the scene sample where the track starts
    poses: np.ndarray  # (F, 3) float64: x, y, yaw of the box centre, one row per consecutive sample


@dataclass
class SceneRecord:
    name: str  # a real nuScenes scene name ("scene-0001") so the devkit's splits pick it up
    map_name: str
    timestamps_us: np.ndarray  # (S,) int64 sample timestamps, 2 Hz
    ego_poses: np.ndarray  # (S, 3) float64
    agents: list[AgentTrack]
    description: str = ""


# --------------------------------------------------------------------------------------------- tokens


def make_token(*parts: object) -> str:
    """A deterministic 32-hex-digit token for a record named by ``parts`` (never contains ``_``)."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _token_prefix(*parts: object) -> str:
    """The text hashed by ``make_token(*parts, last)`` without ``last``: for tokens made in bulk."""
    return "".join(f"{p}/" for p in parts)


def scene_token(scene_name: str) -> str:
    return make_token("scene", scene_name)


def sample_token(scene_name: str, frame: int) -> str:
    return make_token("sample", scene_name, frame)


def instance_token(scene_name: str, agent_key: str) -> str:
    return make_token("instance", scene_name, agent_key)


def annotation_token(scene_name: str, agent_key: str, frame: int) -> str:
    """Token of ``agent_key``'s annotation at scene sample ``frame`` (a scene index, not a track index)."""
    return make_token("sample_annotation", scene_name, agent_key, frame)


def lane_token(map_name: str, lane_key: str) -> str:
    """Token of a lane or lane connector record (also its key in ``arcline_path_3`` and ``connectivity``)."""
    return make_token("map", map_name, "lane", lane_key)


def layer_token(map_name: str, layer: str, index: int) -> str:
    """Token of record ``index`` of ``drivable_area``, ``ped_crossing``, ``walkway`` or ``stop_line``.

    The index is the position in the matching ``MapLayers`` list (``drivable_area`` has one record per
    given polygon, or a single record 0 when the area is derived from the lanes).
    """
    return make_token("map", map_name, layer, index)


def category_token(name: str) -> str:
    return make_token("category", name)


def attribute_token(name: str) -> str:
    return make_token("attribute", name)


# ----------------------------------------------------------------------------------------- validation


def _check_in_box(points: np.ndarray, map_name: str, what: str) -> None:
    """The devkit rasterises every map over its fixed canvas; geometry outside it is silently off-road."""
    width, height = MAP_SIZES[map_name]
    xy = points[:, :2]
    bad = ~((xy[:, 0] > 0.0) & (xy[:, 0] < width) & (xy[:, 1] > 0.0) & (xy[:, 1] < height))
    if bad.any():
        x, y = xy[int(np.argmax(bad))]
        raise ValueError(
            f"{what}: point ({x:.2f}, {y:.2f}) is outside the {map_name} map box "
            f"(0, 0)–({width}, {height}); coordinates must be positive and inside it"
        )


def _check_unique(keys: Iterable[str], what: str) -> None:
    seen: set[str] = set()
    for key in keys:
        if key in seen:
            raise ValueError(f"duplicate {what} {key!r}")
        seen.add(key)
