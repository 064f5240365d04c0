"""Write a nuScenes-format dataroot from plain geometry and tracks.

Both the test fixture (:mod:`predzoo.synth.fixture`) and the SUMO-town default dataset produce their data
as the records below and hand them to :func:`write_dataroot`, so everything downstream reads them through
the official nuscenes-devkit exactly as it reads real nuScenes.

Coordinates are global metres of the map named by ``MapLayers.name``; yaw is radians, counter-clockwise
from +x. Agent poses are box centres.

What is written (``<dataroot>`` below), and the devkit reader each part was checked against:

- ``<version>/*.json``: the 13 tables ``NuScenes.__init__`` loads. Every scene gets its own log (location =
  map name). The ego track is stored the way real nuScenes stores it: one ``LIDAR_TOP`` key-frame
  ``sample_data`` per sample pointing at an ``ego_pose`` (the point-cloud files themselves are not
  written, so only pose look-ups work, not ``get_sample_data``). Visibility tokens are the real ones
  (``"1"`` … ``"4"``, all annotations ``"4"``); every other token is :func:`make_token` (an md5 hex digest).
- ``maps/<hash>.png``: the ``semantic_prior`` basemap of each map record (the real file name per location),
  drivable area white on black at the devkit's fixed 0.1 m/pixel, covering ``[0, max x] × [0, max y]`` of
  the map's geometry plus a margin, so ``MapMask`` look-ups are georeferenced.
- ``maps/expansion/<map>.json``: map version 1.3 for ``NuScenesMap``; lanes and connectors with polygons,
  edge lines, divider segments, ``arcline_path_3`` (one straight piece per centreline segment) and
  ``connectivity``; drivable areas, crossings, walkways and stop lines; the other layers empty. The
  locations not given get an empty map, because the devkit's ``load_all_maps`` (used by its
  ``OffRoadRate`` metric and ``StaticLayerRasterizer``) opens all four.
- ``maps/prediction/prediction_scenes.json``: ``{scene name: ["<instance>_<sample>", ...]}`` for
  ``nuscenes.eval.prediction.splits.get_prediction_challenge_split``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import shapely
from PIL import Image, ImageDraw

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


def _as_points(value: object, what: str, min_points: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < min_points:
        raise ValueError(f"{what}: expected an array of shape (N >= {min_points}, 2), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what}: contains NaN or inf")
    return arr


def _as_ring(value: object, what: str) -> np.ndarray:
    ring = _as_points(value, what, 3)
    if np.allclose(ring[0], ring[-1]):
        ring = ring[:-1]
    if ring.shape[0] < 3 or shapely.Polygon(ring).area <= 0.0:
        raise ValueError(f"{what}: a polygon needs at least 3 distinct points and a positive area")
    return ring


def _dedupe_polyline(points: np.ndarray, what: str) -> np.ndarray:
    """Drop points closer than ``MIN_SEGMENT`` to the previous kept one."""
    keep = [0]
    for i in range(1, points.shape[0]):
        if np.hypot(*(points[i] - points[keep[-1]])) >= MIN_SEGMENT:
            keep.append(i)
    if len(keep) < 2:
        raise ValueError(f"{what}: a centreline needs at least 2 distinct points")
    return points[keep]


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


# ------------------------------------------------------------------------------------------ map JSON


class _MapBuilder:
    """Accumulates the geometric layers; nodes at the same millimetre are shared between records."""

    def __init__(self, map_name: str) -> None:
        self.map_name = map_name
        self.nodes: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self._node_index: dict[tuple[int, int], str] = {}

    def node(self, x: float, y: float) -> str:
        key = (round(x * 1000.0), round(y * 1000.0))
        token = self._node_index.get(key)
        if token is None:
            token = make_token("map", self.map_name, "node", len(self.nodes))
            self._node_index[key] = token
            self.nodes.append({"token": token, "x": float(x), "y": float(y)})
        return token

    def nodes_for(self, points: np.ndarray) -> list[str]:
        return [self.node(x, y) for x, y in points.tolist()]

    def line(self, points: np.ndarray) -> str:
        token = make_token("map", self.map_name, "line", len(self.lines))
        self.lines.append({"token": token, "node_tokens": self.nodes_for(points)})
        return token

    def polygon(self, exterior: np.ndarray, holes: Sequence[np.ndarray] = ()) -> str:
        token = make_token("map", self.map_name, "polygon", len(self.polygons))
        self.polygons.append(
            {
                "token": token,
                "exterior_node_tokens": self.nodes_for(exterior),
                "holes": [{"node_tokens": self.nodes_for(h)} for h in holes],
            }
        )
        return token

    def shapely_polygon(self, poly: shapely.Polygon) -> str:
        exterior = np.asarray(poly.exterior.coords)[:-1]
        holes = [np.asarray(r.coords)[:-1] for r in poly.interiors]
        return self.polygon(exterior, holes)


def _lane_boundaries(center: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right boundaries, one point per centreline point (mitred joins, the mitre capped at 2×)."""
    seg = np.diff(center, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    tangent = np.empty_like(center)
    tangent[0], tangent[-1] = seg[0], seg[-1]
    mid = seg[:-1] + seg[1:]
    norm = np.linalg.norm(mid, axis=1, keepdims=True)
    tangent[1:-1] = np.where(norm > 1e-9, mid / np.maximum(norm, 1e-12), seg[1:])
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    seg_normal = np.stack([-seg[:, 1], seg[:, 0]], axis=1)
    cos_half = np.ones(len(center))
    cos_half[1:-1] = np.einsum("ij,ij->i", normal[1:-1], seg_normal[1:])
    offset = normal * (0.5 * width / np.clip(cos_half, 0.5, 1.0))[:, None]
    return center + offset, center - offset


def _arcline_pieces(center: np.ndarray) -> list[dict]:
    """One straight ``LSR`` piece (both arcs of zero length) per centreline segment.

    ``discretize_lane`` then reproduces every centreline point exactly and interpolates linearly between
    them; each piece yields both of its end points, so a join appears twice in a row in its output.
    """
    delta = np.diff(center, axis=0)
    length = np.hypot(delta[:, 0], delta[:, 1])
    yaw = np.arctan2(delta[:, 1], delta[:, 0])
    return [
        {
            "start_pose": [x0, y0, th],
            "end_pose": [x1, y1, th],
            "shape": "LSR",
            "radius": STRAIGHT_RADIUS,
            "segment_length": [0.0, ln, 0.0],
        }
        for (x0, y0), (x1, y1), th, ln in zip(
            center[:-1].tolist(), center[1:].tolist(), yaw.tolist(), length.tolist(), strict=True
        )
    ]


def _build_map_json(layers: MapLayers) -> tuple[dict, list[shapely.Polygon]]:
    """The expansion JSON of one map, and the drivable polygons for its basemap."""
    name = layers.name
    if name not in MAP_SIZES:
        raise ValueError(f"unknown map name {name!r}: the devkit only accepts {sorted(MAP_SIZES)}")
    _check_unique((lane.key for lane in layers.lanes), f"lane key in map {name}")
    keys = {lane.key for lane in layers.lanes}
    builder = _MapBuilder(name)

    incoming: dict[str, list[str]] = {lane.key: [] for lane in layers.lanes}
    outgoing: dict[str, list[str]] = {lane.key: [] for lane in layers.lanes}

    def link(src: str, dst: str) -> None:
        if dst not in outgoing[src]:
            outgoing[src].append(dst)
        if src not in incoming[dst]:
            incoming[dst].append(src)

    for lane in layers.lanes:
        for direction, others in (("outgoing", lane.outgoing), ("incoming", lane.incoming)):
            for other in others:
                if other not in keys:
                    raise ValueError(
                        f"map {name}: lane {lane.key!r} has {direction} key {other!r}, no such lane"
                    )
                if direction == "outgoing":
                    link(lane.key, other)
                else:
                    link(other, lane.key)

    lane_records: list[dict] = []
    connector_records: list[dict] = []
    arclines: dict[str, list[dict]] = {}
    lane_polygons: list[shapely.Polygon] = []
    for lane in layers.lanes:
        what = f"map {name}, lane {lane.key!r}"
        if lane.kind not in ("lane", "lane_connector"):
            raise ValueError(f"{what}: kind must be 'lane' or 'lane_connector', got {lane.kind!r}")
        if not lane.width > 0:
            raise ValueError(f"{what}: width must be positive, got {lane.width}")
        center = _dedupe_polyline(_as_points(lane.centerline, what, 2), what)
        left, right = _lane_boundaries(center, lane.width)
        if lane.polygon is not None:
            outline = _as_ring(lane.polygon, f"{what} polygon")
        else:
            outline = np.concatenate([right, left[::-1]])
            if not shapely.Polygon(outline).is_valid:  # too tight a curve for offsetting: buffer instead
                buffered = shapely.LineString(center).buffer(lane.width / 2, cap_style="flat")
                outline = np.asarray(buffered.exterior.coords)[:-1]
        _check_in_box(center, name, f"{what} centreline")
        _check_in_box(outline, name, f"{what} polygon")
        lane_polygons.append(shapely.Polygon(outline))
        token = lane_token(name, lane.key)
        polygon_token = builder.polygon(outline)
        arclines[token] = _arcline_pieces(center)
        if lane.kind == "lane_connector":
            connector_records.append({"token": token, "polygon_token": polygon_token})
            continue
        lane_records.append(
            {
                "token": token,
                "polygon_token": polygon_token,
                "lane_type": "CAR",
                "from_edge_line_token": builder.line(np.stack([right[0], left[0]])),
                "to_edge_line_token": builder.line(np.stack([left[-1], right[-1]])),
                "left_lane_divider_segments": [
                    {"node_token": t, "segment_type": "NIL"} for t in builder.nodes_for(left)
                ],
                "right_lane_divider_segments": [
                    {"node_token": t, "segment_type": "NIL"} for t in builder.nodes_for(right)
                ],
            }
        )

    connectivity = {
        lane_token(name, lane.key): {
            "incoming": [lane_token(name, k) for k in incoming[lane.key]],
            "outgoing": [lane_token(name, k) for k in outgoing[lane.key]],
        }
        for lane in layers.lanes
    }

    drivable: list[shapely.Polygon] = []
    drivable_records: list[dict] = []
    if layers.drivable_areas:
        for i, area in enumerate(layers.drivable_areas):
            ring = _as_ring(area, f"map {name}, drivable area {i}")
            _check_in_box(ring, name, f"map {name}, drivable area {i}")
            drivable.append(shapely.Polygon(ring))
            drivable_records.append(
                {"token": layer_token(name, "drivable_area", i), "polygon_tokens": [builder.polygon(ring)]}
            )
    elif lane_polygons:
        union = shapely.unary_union(lane_polygons)
        drivable = list(getattr(union, "geoms", [union]))
        drivable_records.append(
            {
                "token": layer_token(name, "drivable_area", 0),
                "polygon_tokens": [builder.shapely_polygon(p) for p in drivable],
            }
        )

    def simple_layer(polygons: Sequence[np.ndarray], layer: str, extra: dict) -> tuple[list[dict], list]:
        records, shapes = [], []
        for i, poly in enumerate(polygons):
            ring = _as_ring(poly, f"map {name}, {layer} {i}")
            _check_in_box(ring, name, f"map {name}, {layer} {i}")
            shapes.append(shapely.Polygon(ring))
            records.append(
                {"token": layer_token(name, layer, i), "polygon_token": builder.polygon(ring), **extra}
            )
        return records, shapes

    crossing_records, crossing_shapes = simple_layer(
        layers.ped_crossings, "ped_crossing", {"road_segment_token": ""}
    )
    walkway_records, _ = simple_layer(layers.walkways, "walkway", {})

    stop_records: list[dict] = []
    for i, stop in enumerate(layers.stop_lines):
        what = f"map {name}, stop line {i}"
        if stop.stop_line_type not in STOP_LINE_TYPES:
            raise ValueError(
                f"{what}: stop_line_type must be one of {STOP_LINE_TYPES}, got {stop.stop_line_type!r}"
            )
        ring = _as_ring(stop.polygon, what)
        _check_in_box(ring, name, what)
        cue_types = ("PED_CROSSING", "TURN_STOP")
        if stop.ped_crossing_indices is not None:
            indices = list(stop.ped_crossing_indices)
            for j in indices:
                if not 0 <= j < len(crossing_records):
                    raise ValueError(f"{what}: ped_crossing_indices has {j}, no such crossing")
        elif stop.stop_line_type in cue_types:
            shape = shapely.Polygon(ring)
            indices = [
                j for j, c in enumerate(crossing_shapes) if shape.distance(c) <= STOP_LINE_CUE_DISTANCE
            ]
        else:
            indices = []
        stop_records.append(
            {
                "token": layer_token(name, "stop_line", i),
                "polygon_token": builder.polygon(ring),
                "stop_line_type": stop.stop_line_type,
                "ped_crossing_tokens": [crossing_records[j]["token"] for j in indices],
                "traffic_light_tokens": [],
                "road_block_token": "",
            }
        )

    width, height = MAP_SIZES[name]
    obj = {
        "version": "1.3",
        "canvas_edge": [width, height],
        "polygon": builder.polygons,
        "line": builder.lines,
        "node": builder.nodes,
        "drivable_area": drivable_records,
        "road_segment": [],
        "road_block": [],
        "lane": lane_records,
        "ped_crossing": crossing_records,
        "walkway": walkway_records,
        "stop_line": stop_records,
        "carpark_area": [],
        "road_divider": [],
        "lane_divider": [],
        "traffic_light": [],
        "lane_connector": connector_records,
        "arcline_path_3": arclines,
        "connectivity": connectivity,
    }
    return obj, drivable


def _write_basemap(path: Path, drivable: Sequence[shapely.Polygon]) -> None:
    """Drivable area at 0.1 m/pixel from the origin: ``MapMask`` maps pixel = (x, height - y) / 0.1."""
    if drivable:
        max_x = max(p.bounds[2] for p in drivable) + BASEMAP_MARGIN
        max_y = max(p.bounds[3] for p in drivable) + BASEMAP_MARGIN
    else:
        max_x = max_y = BASEMAP_RESOLUTION
    w_px = max(1, math.ceil(max_x / BASEMAP_RESOLUTION))
    h_px = max(1, math.ceil(max_y / BASEMAP_RESOLUTION))
    image = Image.new("L", (w_px, h_px), 0)
    draw = ImageDraw.Draw(image)

    def to_px(coords: Sequence) -> list[tuple[float, float]]:
        arr = np.asarray(coords)[:, :2] / BASEMAP_RESOLUTION
        arr[:, 1] = h_px - arr[:, 1]
        return [tuple(p) for p in arr.tolist()]

    for poly in drivable:
        draw.polygon(to_px(poly.exterior.coords), fill=255)
        for hole in poly.interiors:
            draw.polygon(to_px(hole.coords), fill=0)
    image.save(path, format="PNG", compress_level=1)


# ------------------------------------------------------------------------------------------- tables


def _quaternion(yaw: np.ndarray) -> np.ndarray:
    """(N, 4) w, x, y, z of a rotation by ``yaw`` about +z."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=1)


def _check_scene(scene: SceneRecord, map_names: set[str]) -> tuple[np.ndarray, np.ndarray]:
    what = f"scene {scene.name!r}"
    if scene.map_name not in map_names:
        raise ValueError(
            f"{what}: map {scene.map_name!r} is not among the maps written ({sorted(map_names)})"
        )
    ts = np.asarray(scene.timestamps_us)
    if ts.ndim != 1 or ts.size < 1 or not np.issubdtype(ts.dtype, np.integer):
        raise ValueError(f"{what}: timestamps_us must be a non-empty 1-D integer array")
    if (np.diff(ts) <= 0).any():
        raise ValueError(f"{what}: timestamps_us must be strictly increasing")
    ego = np.asarray(scene.ego_poses, dtype=np.float64)
    if ego.shape != (ts.size, 3) or not np.isfinite(ego).all():
        raise ValueError(f"{what}: ego_poses must be finite with shape ({ts.size}, 3), got {ego.shape}")
    _check_in_box(ego, scene.map_name, f"{what} ego pose")
    _check_unique((a.key for a in scene.agents), f"agent key in {what}")
    for agent in scene.agents:
        awhat = f"{what}, agent {agent.key!r}"
        if agent.category not in CATEGORIES:
            raise ValueError(f"{awhat}: unknown category {agent.category!r}; use a nuScenes category name")
        if len(agent.size) != 3 or not all(s > 0 for s in agent.size):
            raise ValueError(f"{awhat}: size must be three positive numbers (width, length, height)")
        poses = np.asarray(agent.poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3 or poses.shape[0] < 1 or not np.isfinite(poses).all():
            raise ValueError(f"{awhat}: poses must be finite with shape (F >= 1, 3), got {poses.shape}")
        if agent.first_frame < 0 or agent.first_frame + poses.shape[0] > ts.size:
            raise ValueError(
                f"{awhat}: frames {agent.first_frame}..{agent.first_frame + poses.shape[0] - 1} "
                f"are outside the scene's {ts.size} samples"
            )
        _check_in_box(poses, scene.map_name, f"{awhat} pose")
    return ts.astype(np.int64), ego


def _track_speeds(poses: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """Speed at each frame from the backward difference (the first frame uses the forward one)."""
    if poses.shape[0] < 2:
        return np.zeros(poses.shape[0])
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T) / np.diff(times_s)
    return np.concatenate([step[:1], step])


def _attribute(category: str, speed: float) -> str | None:
    moving = speed > MOVING_SPEED
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cycle.with_rider"
    if category.startswith("vehicle."):
        return "vehicle.moving" if moving else "vehicle.stopped"
    if category.startswith("human.pedestrian."):
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return None


def _scene_tables(scene: SceneRecord, ts: np.ndarray, ego: np.ndarray, tables: dict[str, list]) -> None:
    name = scene.name
    s_tok = scene_token(name)
    log_tok = make_token("log", name)
    n = ts.size
    samples = [sample_token(name, i) for i in range(n)]
    date = datetime.fromtimestamp(int(ts[0]) / 1e6, tz=timezone.utc).strftime("%Y-%m-%d")
    tables["log"].append(
        {
            "token": log_tok,
            "logfile": f"predzoo-{name}",
            "vehicle": "predzoo",
            "date_captured": date,
            "location": scene.map_name,
        }
    )
    tables["scene"].append(
        {
            "token": s_tok,
            "log_token": log_tok,
            "nbr_samples": n,
            "first_sample_token": samples[0],
            "last_sample_token": samples[-1],
            "name": name,
            "description": scene.description,
        }
    )
    ts_list = ts.tolist()
    for i in range(n):
        tables["sample"].append(
            {
                "token": samples[i],
                "timestamp": ts_list[i],
                "prev": samples[i - 1] if i > 0 else "",
                "next": samples[i + 1] if i + 1 < n else "",
                "scene_token": s_tok,
            }
        )
    ego_quat = _quaternion(ego[:, 2]).round(ROTATION_DECIMALS).tolist()
    sd = [make_token("sample_data", name, "LIDAR_TOP", i) for i in range(n)]
    for i, (x, y) in enumerate(ego[:, :2].round(POSITION_DECIMALS).tolist()):
        pose_tok = make_token("ego_pose", name, i)
        tables["ego_pose"].append(
            {"token": pose_tok, "timestamp": ts_list[i], "rotation": ego_quat[i], "translation": [x, y, 0.0]}
        )
        tables["sample_data"].append(
            {
                "token": sd[i],
                "sample_token": samples[i],
                "ego_pose_token": pose_tok,
                "calibrated_sensor_token": _LIDAR_CALIBRATION,
                "timestamp": ts_list[i],
                "fileformat": "pcd",
                "is_key_frame": True,
                "height": 0,
                "width": 0,
                "filename": f"samples/LIDAR_TOP/{name}__LIDAR_TOP__{ts_list[i]}.pcd.bin",
                "prev": sd[i - 1] if i > 0 else "",
                "next": sd[i + 1] if i + 1 < n else "",
            }
        )

    times_s = (ts - ts[0]) / 1e6
    for agent in scene.agents:
        poses = np.asarray(agent.poses, dtype=np.float64)
        f0, count = agent.first_frame, poses.shape[0]
        frames = range(f0, f0 + count)
        prefix = _token_prefix("sample_annotation", name, agent.key)
        anns = [hashlib.md5(f"{prefix}{f}".encode()).hexdigest() for f in frames]  # annotation_token, inlined
        inst = instance_token(name, agent.key)
        tables["instance"].append(
            {
                "token": inst,
                "category_token": category_token(agent.category),
                "nbr_annotations": count,
                "first_annotation_token": anns[0],
                "last_annotation_token": anns[-1],
            }
        )
        speeds = _track_speeds(poses, times_s[f0 : f0 + count]).tolist()
        quats = _quaternion(poses[:, 2]).round(ROTATION_DECIMALS).tolist()
        width, length, height = (float(v) for v in agent.size)
        for j, (x, y) in enumerate(poses[:, :2].round(POSITION_DECIMALS).tolist()):
            attr = _attribute(agent.category, speeds[j])
            tables["sample_annotation"].append(
                {
                    "token": anns[j],
                    "sample_token": samples[f0 + j],
                    "instance_token": inst,
                    "visibility_token": "4",
                    "attribute_tokens": [_ATTRIBUTE_TOKENS[attr]] if attr else [],
                    "translation": [x, y, height / 2],
                    "size": [width, length, height],
                    "rotation": quats[j],
                    "prev": anns[j - 1] if j > 0 else "",
                    "next": anns[j + 1] if j + 1 < count else "",
                    "num_lidar_pts": 100,
                    "num_radar_pts": 5,
                }
            )


_ATTRIBUTE_TOKENS = {a: attribute_token(a) for a in ATTRIBUTES}
_LIDAR_SENSOR = make_token("sensor", "LIDAR_TOP")
_LIDAR_CALIBRATION = make_token("calibrated_sensor", "LIDAR_TOP")


def _dump(path: Path, obj: object) -> None:
    path.write_text(json.dumps(obj))


# ---------------------------------------------------------------------------------------------- API


def write_dataroot(
    dataroot: str | Path,
    version: str,
    maps: Sequence[MapLayers],
    scenes: Sequence[SceneRecord],
    prediction_targets: dict[str, list[tuple[str, int]]] | None = None,
) -> Path:
    """Write the 13 tables, the map expansion JSONs, basemaps and ``prediction_scenes.json``.

    ``prediction_targets`` maps scene name → (agent key, frame index) pairs; ``None`` selects them with
    :func:`default_prediction_targets`. Tokens are deterministic hex digests (no ``_``). Returns the path
    of ``<dataroot>/<version>``.

    Everything is validated first and written into a temporary sibling directory that is renamed into
    place at the end, so an interrupted write never leaves a dataroot that looks complete. ``dataroot``
    must not exist or be an empty directory (an existing dataset is never overwritten).
    """
    root = Path(dataroot)
    if not version or "/" in version or version in (".", ".."):
        raise ValueError(f"invalid version {version!r}")
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(f"{root} exists and is not an empty directory; remove it first")
    if not maps:
        raise ValueError("at least one map is needed (the devkit indexes map records unconditionally)")
    _check_unique((m.name for m in maps), "map name")
    _check_unique((s.name for s in scenes), "scene name")
    map_jsons = [_build_map_json(m) for m in maps]
    map_names = {m.name for m in maps}
    checked = [_check_scene(s, map_names) for s in scenes]

    if prediction_targets is None:
        prediction_targets = {s.name: default_prediction_targets(s) for s in scenes}
    by_name = {s.name: s for s in scenes}
    prediction_scenes: dict[str, list[str]] = {s.name: [] for s in scenes}
    for name, targets in prediction_targets.items():
        if name not in by_name:
            raise ValueError(f"prediction_targets names scene {name!r}, which is not written")
        agents = {a.key: a for a in by_name[name].agents}
        _check_unique((f"{key}@{frame}" for key, frame in targets), f"prediction target of scene {name!r}")
        for key, frame in targets:
            agent = agents.get(key)
            if agent is None or not agent.first_frame <= frame < agent.first_frame + len(agent.poses):
                raise ValueError(f"prediction target ({key!r}, {frame}) of scene {name!r} has no annotation")
            prediction_scenes[name].append(f"{instance_token(name, key)}_{sample_token(name, frame)}")

    tables: dict[str, list] = {t: [] for t in TABLES}
    tables["category"] = [
        {"token": category_token(c), "name": c, "description": f"nuScenes category {c}"} for c in CATEGORIES
    ]
    tables["attribute"] = [
        {"token": attribute_token(a), "name": a, "description": f"nuScenes attribute {a}"} for a in ATTRIBUTES
    ]
    tables["visibility"] = [{"token": t, "level": lvl, "description": d} for t, lvl, d in VISIBILITIES]
    tables["sensor"] = [{"token": _LIDAR_SENSOR, "channel": "LIDAR_TOP", "modality": "lidar"}]
    tables["calibrated_sensor"] = [
        {
            "token": _LIDAR_CALIBRATION,
            "sensor_token": _LIDAR_SENSOR,
            "translation": [0.0, 0.0, 1.84],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        }
    ]
    for scene, (ts, ego) in zip(scenes, checked, strict=True):
        _scene_tables(scene, ts, ego, tables)
    logs_by_map: dict[str, list[str]] = {m.name: [] for m in maps}
    for scene, log in zip(scenes, tables["log"], strict=True):
        logs_by_map[scene.map_name].append(log["token"])
    tables["map"] = [
        {
            "token": MAP_HASHES[m.name],
            "log_tokens": logs_by_map[m.name],
            "category": "semantic_prior",
            "filename": f"maps/{MAP_HASHES[m.name]}.png",
        }
        for m in maps
    ]

    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    try:
        (tmp / version).mkdir()
        for table in TABLES:
            _dump(tmp / version / f"{table}.json", tables[table])
        (tmp / "maps" / "expansion").mkdir(parents=True)
        (tmp / "maps" / "prediction").mkdir()
        for m, (obj, drivable) in zip(maps, map_jsons, strict=True):
            _dump(tmp / "maps" / "expansion" / f"{m.name}.json", obj)
            _write_basemap(tmp / "maps" / f"{MAP_HASHES[m.name]}.png", drivable)
        for other in sorted(set(MAP_SIZES) - map_names):  # the devkit's load_all_maps opens all four
            _dump(tmp / "maps" / "expansion" / f"{other}.json", _build_map_json(MapLayers(other, []))[0])
        _dump(tmp / "maps" / "prediction" / "prediction_scenes.json", prediction_scenes)
        tmp.chmod(0o755)  # mkdtemp makes it 0700
        try:
            os.replace(tmp, root)  # atomic; replaces an empty directory, refuses one with entries
        except OSError as err:
            raise FileExistsError(
                f"{root} appeared while writing (another writer?); nothing replaced"
            ) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root / version


#: the 13 tables ``NuScenes(...)`` loads from ``<dataroot>/<version>/``
TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)


def default_prediction_targets(scene: SceneRecord, future_frames: int = 12) -> list[tuple[str, int]]:
    """The challenge's rule: vehicles with a full future (``future_frames`` samples) that are moving.

    A target is a ``vehicle.*`` agent at a frame with at least one earlier and ``future_frames`` later
    frames in its track, whose current speed (from the previous frame) or mean speed over the future
    (path length / duration) exceeds ``MOVING_SPEED`` (0.5 m/s): a car braking to a stop counts until it
    has stopped, a parked one never. Ordered by frame, then by the scene's agent order.
    """
    if future_frames < 1:
        raise ValueError(f"future_frames must be at least 1, got {future_frames}")
    times_s = (np.asarray(scene.timestamps_us, dtype=np.int64) - int(scene.timestamps_us[0])) / 1e6
    found: list[tuple[int, int, str]] = []
    for order, agent in enumerate(scene.agents):
        if not agent.category.startswith("vehicle."):
            continue
        poses = np.asarray(agent.poses, dtype=np.float64)
        count = poses.shape[0]
        if count < future_frames + 2:
            continue
        t = times_s[agent.first_frame : agent.first_frame + count]
        step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
        travelled = np.concatenate([[0.0], np.cumsum(step)])
        idx = np.arange(1, count - future_frames)
        now = step[idx - 1] / (t[idx] - t[idx - 1])
        future = (travelled[idx + future_frames] - travelled[idx]) / (t[idx + future_frames] - t[idx])
        for i in idx[np.maximum(now, future) > MOVING_SPEED].tolist():
            found.append((agent.first_frame + i, order, agent.key))
    return [(key, frame) for frame, _, key in sorted(found)]


#: how many of the devkit's ``train`` scenes its ``train_val`` split takes (``NUM_IN_TRAIN_VAL``).
_NUM_IN_TRAIN_VAL = 200


def challenge_scene_names(split: str, count: int) -> list[str]:
    """The first ``count`` real scene names that the devkit puts in a prediction split (train, train_val, val).

    Also ``mini_train`` and ``mini_val``. ``get_prediction_challenge_split`` takes ``train`` scenes from
    index 200 on for ``train`` and the first 200 for ``train_val``; these names follow the same rule.
    """
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    names = {
        "train": splits["train"][_NUM_IN_TRAIN_VAL:],
        "train_val": splits["train"][:_NUM_IN_TRAIN_VAL],
        "val": splits["val"],
        "mini_train": splits["mini_train"],
        "mini_val": splits["mini_val"],
    }
    if split not in names:
        raise ValueError(f"unknown prediction split {split!r}; expected one of {sorted(names)}")
    available = names[split]
    if not 0 <= count <= len(available):
        raise ValueError(f"split {split!r} has {len(available)} scenes; cannot take {count}")
    return list(available[:count])
