"""The map expansion JSON (map version 1.3, what ``NuScenesMap`` reads) and the basemap PNG of one map.

Lanes and connectors get polygons, edge lines, divider segments, ``arcline_path_3`` (one straight piece
per centreline segment) and ``connectivity``; drivable areas, crossings, walkways and stop lines their
polygons; the other layers are written empty. Node, line and polygon tokens are numbered in the order
the records are built, so that order is part of the output.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely
from PIL import Image, ImageDraw

from predzoo.synth.nuscenes_format.records import (
    BASEMAP_MARGIN,
    BASEMAP_RESOLUTION,
    MAP_SIZES,
    MIN_SEGMENT,
    STOP_LINE_CUE_DISTANCE,
    STOP_LINE_TYPES,
    STRAIGHT_RADIUS,
    LaneRecord,
    MapLayers,
    StopLineRecord,
    _check_in_box,
    _check_unique,
    lane_token,
    layer_token,
    make_token,
)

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
    connectivity = _connectivity(layers)
    builder = _MapBuilder(name)
    lane_records, connector_records, arclines, lane_polygons = _lane_layers(builder, layers)
    drivable, drivable_records = _drivable_layer(builder, layers, lane_polygons)
    crossing_records, crossing_shapes = _polygon_layer(
        builder, layers.ped_crossings, "ped_crossing", {"road_segment_token": ""}
    )
    walkway_records, _ = _polygon_layer(builder, layers.walkways, "walkway", {})
    stop_records = _stop_line_layer(builder, layers.stop_lines, crossing_records, crossing_shapes)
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


def _connectivity(layers: MapLayers) -> dict[str, dict[str, list[str]]]:
    """Each lane's ``incoming`` and ``outgoing`` tokens: the union of what both ends of a link declare."""
    name = layers.name
    keys = {lane.key for lane in layers.lanes}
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
    return {
        lane_token(name, lane.key): {
            "incoming": [lane_token(name, k) for k in incoming[lane.key]],
            "outgoing": [lane_token(name, k) for k in outgoing[lane.key]],
        }
        for lane in layers.lanes
    }


def _lane_outline(lane: LaneRecord, map_name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A lane's checked centreline, its left and right boundaries and its polygon outline."""
    what = f"map {map_name}, lane {lane.key!r}"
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
    _check_in_box(center, map_name, f"{what} centreline")
    _check_in_box(outline, map_name, f"{what} polygon")
    return center, left, right, outline


def _lane_layers(
    builder: _MapBuilder, layers: MapLayers
) -> tuple[list[dict], list[dict], dict[str, list[dict]], list[shapely.Polygon]]:
    """The ``lane`` and ``lane_connector`` records, their arclines, and the lane polygons."""
    lane_records: list[dict] = []
    connector_records: list[dict] = []
    arclines: dict[str, list[dict]] = {}
    lane_polygons: list[shapely.Polygon] = []
    for lane in layers.lanes:
        center, left, right, outline = _lane_outline(lane, layers.name)
        lane_polygons.append(shapely.Polygon(outline))
        token = lane_token(layers.name, lane.key)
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
    return lane_records, connector_records, arclines, lane_polygons


def _drivable_layer(
    builder: _MapBuilder, layers: MapLayers, lane_polygons: list[shapely.Polygon]
) -> tuple[list[shapely.Polygon], list[dict]]:
    """The drivable polygons and records: the given areas, or else one record of the lanes' union."""
    name = layers.name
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
    return drivable, drivable_records


def _polygon_layer(
    builder: _MapBuilder, polygons: Sequence[np.ndarray], layer: str, extra: dict
) -> tuple[list[dict], list[shapely.Polygon]]:
    """Records of a layer made of one polygon each (crossings, walkways), and their shapes."""
    name = builder.map_name
    records, shapes = [], []
    for i, poly in enumerate(polygons):
        ring = _as_ring(poly, f"map {name}, {layer} {i}")
        _check_in_box(ring, name, f"map {name}, {layer} {i}")
        shapes.append(shapely.Polygon(ring))
        records.append(
            {"token": layer_token(name, layer, i), "polygon_token": builder.polygon(ring), **extra}
        )
    return records, shapes


def _stop_line_layer(
    builder: _MapBuilder,
    stop_lines: Sequence[StopLineRecord],
    crossing_records: list[dict],
    crossing_shapes: list[shapely.Polygon],
) -> list[dict]:
    """The ``stop_line`` records, each with the crossings it guards."""
    name = builder.map_name
    stop_records: list[dict] = []
    for i, stop in enumerate(stop_lines):
        what = f"map {name}, stop line {i}"
        if stop.stop_line_type not in STOP_LINE_TYPES:
            raise ValueError(
                f"{what}: stop_line_type must be one of {STOP_LINE_TYPES}, got {stop.stop_line_type!r}"
            )
        ring = _as_ring(stop.polygon, what)
        _check_in_box(ring, name, what)
        indices = _stop_line_cues(stop, ring, len(crossing_records), crossing_shapes, what)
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
    return stop_records


def _stop_line_cues(
    stop: StopLineRecord, ring: np.ndarray, crossings: int, crossing_shapes: list[shapely.Polygon], what: str
) -> list[int]:
    """The crossings a stop line guards: those given, else the near ones for the types that have a cue."""
    if stop.ped_crossing_indices is not None:
        indices = list(stop.ped_crossing_indices)
        for j in indices:
            if not 0 <= j < crossings:
                raise ValueError(f"{what}: ped_crossing_indices has {j}, no such crossing")
        return indices
    if stop.stop_line_type in ("PED_CROSSING", "TURN_STOP"):
        shape = shapely.Polygon(ring)
        return [j for j, c in enumerate(crossing_shapes) if shape.distance(c) <= STOP_LINE_CUE_DISTANCE]
    return []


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
