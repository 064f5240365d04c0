"""Road networks: ``netgenerate`` builds them, sumolib reads them back as nuScenes map layers.

One network per nuScenes location. SUMO keeps its own coordinates (netgenerate moves a net's node and
centre-line boundary to start at (0, 0), so lane outlines reach below it); everything we write is
shifted by ``offset`` so that every lane, junction and sidewalk outline lies inside the fixed box of the
map whose name it takes (the devkit's raster tools draw every map over that box).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon

from predzoo.synth.nuscenes_format import MAP_SIZES, LaneRecord, MapLayers, StopLineRecord

from .tools import SumoTools

if TYPE_CHECKING:
    import sumolib

#: stop-line polygons reach this far back from the end of a signalised lane (metres): deep enough for a
#: lane pose at 1 m spacing to fall inside.
STOP_LINE_DEPTH = 2.0


@dataclass(frozen=True)
class NetSpec:
    """One network: which nuScenes map it stands for, how netgenerate builds it and how busy it is."""

    map_name: str
    kind: str  # "grid", "spider" or "rand"
    options: tuple[str, ...]  # netgenerate options beyond the shared ones
    veh_period: float  # mean seconds between vehicle departures (randomTrips -p)
    ped_period: float  # mean seconds between pedestrian departures
    fringe_factor: float = 1.0  # randomTrips --fringe-factor; matters only for nets with dead-end stubs
    margin: float = 60.0  # distance of the network's outline from the map box's lower-left corner


#: options every network shares: lights where the traffic warrants them, sidewalks and crossings (so
#: pedestrians walk over junctions instead of jumping across them), left-turn pockets.
SHARED_OPTIONS: tuple[str, ...] = (
    "--tls.guess",
    "--sidewalks.guess",
    "--crossings.guess",
    "--default.junctions.radius",
    "6",
)


def build_network(tools: SumoTools, spec: NetSpec, seed: int, workdir: Path) -> Path:
    """Run netgenerate; returns the ``.net.xml`` path (in SUMO's own coordinates)."""
    if spec.kind not in ("grid", "spider", "rand"):
        raise ValueError(f"unknown network kind {spec.kind!r} (known: grid, spider, rand)")
    if spec.map_name not in MAP_SIZES:
        raise ValueError(f"unknown map {spec.map_name!r} (known: {', '.join(MAP_SIZES)})")
    out = workdir / f"{spec.map_name}.net.xml"
    args = [f"--{spec.kind}", *SHARED_OPTIONS, *spec.options, "--seed", str(seed), "-o", out.name]
    tools.run("netgenerate", args, cwd=workdir)
    return out


def _key(prefix: str, sumo_id: str) -> str:
    """The record key of a SUMO lane. The writer hashes keys into tokens, so SUMO's ids (with their
    ``_``, ``.``, ``:`` and leading ``-`` of reverse edges) are kept as they are: any rewriting risks
    collisions such as ``-106_1`` and ``106_1``."""
    return prefix + sumo_id


def _ribbon(shape: np.ndarray, width: float) -> Polygon:
    """The outline of a lane: its centreline buffered by half its width, flat ends."""
    return LineString(shape).buffer(width / 2.0, cap_style="flat", join_style="round", quad_segs=4)


def _parts(geom: shapely.Geometry) -> list[Polygon]:
    if isinstance(geom, Polygon):
        return [geom] if not geom.is_empty else []
    if isinstance(geom, MultiPolygon):
        return [g for g in geom.geoms if not g.is_empty]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _parts(g)]
    return []


def _rings(geom: shapely.Geometry, min_area: float = 0.5) -> list[np.ndarray]:
    """Exterior rings as (Q, 2) arrays (the writer's polygons have no holes), closing point dropped."""
    return [np.asarray(p.exterior.coords)[:-1, :2].copy() for p in _parts(geom) if p.area >= min_area]


@dataclass
class SumoNet:
    """A network read back: its map layers (shifted into the box) and what the conversion needs."""

    map_name: str
    offset: np.ndarray  # (2,) added to SUMO coordinates
    layers: MapLayers
    lane_of_sumo: dict[str, str] = field(default_factory=dict)  # SUMO lane id -> lane/connector key
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # shifted outline bounds


def read_network(net_path: Path, map_name: str, margin: float) -> SumoNet:
    """Convert a SUMO network into :class:`MapLayers` in the map's box.

    Vehicle lanes of normal edges become lanes; each vehicle connection's internal lanes (one piece, or
    two where SUMO splits a turn at an internal junction to wait for crossing traffic) are merged into one
    lane connector from the incoming to the outgoing lane.
    """
    import sumolib

    net = sumolib.net.readNet(
        str(net_path), withInternal=True, withPedestrianConnections=True, withPrograms=True
    )
    edges = net.getEdges()
    lo, hi = _outline_bounds(net, edges)
    offset = np.array([margin, margin]) - lo
    width, height = MAP_SIZES[map_name]
    if hi[0] + offset[0] > width - margin or hi[1] + offset[1] > height - margin:
        raise ValueError(
            f"network for {map_name} spans {hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m, "
            f"which does not fit its box {width} x {height} m with margin {margin} m"
        )

    found = _Found(offset)
    _read_edges(found, edges)
    _read_connectors(found, net, edges)
    _read_junctions(found, net, edges)
    # the writer takes hole-free polygons: keep the pieces (edges, junctions) instead of one union with
    # city blocks as holes; merge only what touches within one piece
    drivable_rings = [r for g in found.drivable for r in _rings(g)]
    for rec in found.lanes.values():
        rec.outgoing = sorted(set(rec.outgoing))
        rec.incoming = sorted(set(rec.incoming))

    bounds = (
        float(lo[0] + offset[0]),
        float(lo[1] + offset[1]),
        float(hi[0] + offset[0]),
        float(hi[1] + offset[1]),
    )
    layers = MapLayers(
        name=map_name,
        lanes=list(found.lanes.values()),
        drivable_areas=drivable_rings,
        ped_crossings=found.crossings,
        walkways=found.walkways,
        stop_lines=found.stop_lines,
    )
    return SumoNet(
        map_name=map_name, offset=offset, layers=layers, lane_of_sumo=found.lane_of_sumo, bounds=bounds
    )


def _outline_bounds(net: sumolib.net.Net, edges: list) -> tuple[np.ndarray, np.ndarray]:
    """Lower-left and upper-right corners of every lane and junction outline, in SUMO's coordinates.

    Taken from the shapes, not the net's ``convBoundary``: that covers node positions and edge centre
    lines only, and lane half widths and sidewalks stick out of those.
    """
    pts = [np.asarray(lane.getShape(), dtype=np.float64)[:, :2] for e in edges for lane in e.getLanes()]
    pts += [
        np.asarray(n.getShape(), dtype=np.float64)[:, :2] for n in net.getNodes() if len(n.getShape()) > 0
    ]
    allp = np.concatenate(pts)
    return allp.min(axis=0) - 4.0, allp.max(axis=0) + 4.0


@dataclass
class _Found:
    """What ``read_network`` collects, in the order it is written (record order fixes the tokens)."""

    offset: np.ndarray
    lanes: dict[str, LaneRecord] = field(default_factory=dict)
    lane_of_sumo: dict[str, str] = field(default_factory=dict)
    drivable: list[shapely.Geometry] = field(default_factory=list)
    walkways: list[np.ndarray] = field(default_factory=list)
    crossings: list[np.ndarray] = field(default_factory=list)
    stop_lines: list[StopLineRecord] = field(default_factory=list)

    def shifted(self, shape: list) -> np.ndarray:
        return np.asarray(shape, dtype=np.float64)[:, :2] + self.offset


def _is_vehicle_lane(lane: sumolib.net.lane.Lane) -> bool:
    return lane.allows("passenger")


def _read_edges(found: _Found, edges: list) -> None:
    """Lanes and their drivable ribbons from normal edges; sidewalks, crossings and walking areas."""
    for edge in edges:
        func = edge.getFunction()
        if func == "":
            ribbons = []
            for lane in edge.getLanes():
                shape = found.shifted(lane.getShape())
                if _is_vehicle_lane(lane):
                    key = _key("lane:", lane.getID())
                    found.lanes[key] = LaneRecord(
                        key=key, centerline=shape, kind="lane", width=float(lane.getWidth())
                    )
                    found.lane_of_sumo[lane.getID()] = key
                    ribbons.append(_ribbon(shape, lane.getWidth() + 0.05))
                elif lane.allows("pedestrian"):
                    found.walkways += _rings(_ribbon(shape, lane.getWidth()))
            if ribbons:
                found.drivable.append(shapely.unary_union(ribbons))
        elif func == "crossing":
            for lane in edge.getLanes():
                found.crossings += _rings(_ribbon(found.shifted(lane.getShape()), lane.getWidth()))
        elif func == "walkingarea":
            for lane in edge.getLanes():
                ring = found.shifted(lane.getShape())
                if len(ring) >= 3:
                    found.walkways += _rings(Polygon(ring).buffer(0))


def _read_connectors(found: _Found, net: sumolib.net.Net, edges: list) -> None:
    """One lane connector per vehicle connection, and a stop line at the end of each signalised lane."""
    lanes = found.lanes
    for edge in edges:
        if edge.getFunction() != "":
            continue
        for lane in edge.getLanes():
            if lane.getID() not in found.lane_of_sumo:
                continue
            src = found.lane_of_sumo[lane.getID()]
            signalised = False
            for conn in lane.getOutgoing():
                dst_lane = conn.getToLane()
                if dst_lane.getID() not in found.lane_of_sumo:
                    continue
                dst = found.lane_of_sumo[dst_lane.getID()]
                signalised |= conn.getTLSID() != ""
                via = conn.getViaLaneID()
                if not via:
                    lanes[src].outgoing.append(dst)
                    lanes[dst].incoming.append(src)
                    continue
                pieces = _internal_pieces(net, via, dst_lane.getID())
                line = _connector_line(found, pieces, lanes[src], lanes[dst])
                key = _key("conn:", pieces[0].getID())
                if key in lanes:
                    continue
                lanes[key] = LaneRecord(
                    key=key,
                    centerline=line,
                    kind="lane_connector",
                    width=float(pieces[0].getWidth()),
                    outgoing=[dst],
                    incoming=[src],
                )
                for p in pieces:
                    found.lane_of_sumo[p.getID()] = key
                lanes[src].outgoing.append(key)
                lanes[dst].incoming.append(key)
            if signalised:
                found.stop_lines.append(StopLineRecord(_stop_line(lanes[src].centerline, lanes[src].width)))


def _internal_pieces(net: sumolib.net.Net, via: str, dst_lane_id: str) -> list[sumolib.net.lane.Lane]:
    """The internal lanes a connection runs through, from its first ``via`` lane to ``dst_lane_id``.

    A second piece is not the next lane index of the first one's edge but another internal edge, found
    from the first piece's own outgoing connection.
    """
    pieces = []
    while via:
        piece = net.getLane(via)
        pieces.append(piece)
        nxt = [c for c in piece.getOutgoing() if c.getToLane().getID() == dst_lane_id]
        via = nxt[0].getViaLaneID() if nxt else ""
    return pieces


def _connector_line(
    found: _Found, pieces: list[sumolib.net.lane.Lane], src: LaneRecord, dst: LaneRecord
) -> np.ndarray:
    """The pieces' centrelines joined, repeated points dropped; the straight gap if nothing is left."""
    shape = [found.shifted(p.getShape()) for p in pieces]
    line = np.concatenate(
        [shape[0]] + [s[1:] if np.allclose(s[0], prev[-1]) else s for prev, s in itertools.pairwise(shape)]
    )
    keep = np.r_[True, np.any(np.abs(np.diff(line, axis=0)) > 1e-6, axis=1)]
    line = line[keep]
    if len(line) < 2:
        line = np.stack([src.centerline[-1], dst.centerline[0]])
    return line


def _read_junctions(found: _Found, net: sumolib.net.Net, edges: list) -> None:
    """Each junction's drivable area: its outline less its walking areas (those are sidewalk corners),
    with the ribbons of its internal vehicle lanes."""
    walk_by_node: dict[str, list[Polygon]] = {}
    for edge in edges:
        if edge.getFunction() == "walkingarea":
            for lane in edge.getLanes():
                ring = found.shifted(lane.getShape())
                if len(ring) >= 3:
                    walk_by_node.setdefault(edge.getFromNode().getID(), []).append(Polygon(ring).buffer(0))
    ribbons_by_node: dict[str, list[Polygon]] = {}
    for edge in edges:
        if edge.getFunction() == "internal":
            for lane in edge.getLanes():
                if _is_vehicle_lane(lane) and len(lane.getShape()) >= 2:
                    ribbon = _ribbon(found.shifted(lane.getShape()), lane.getWidth())
                    ribbons_by_node.setdefault(edge.getFromNode().getID(), []).append(ribbon)
    for node in net.getNodes():
        pieces = list(ribbons_by_node.get(node.getID(), []))
        shape = node.getShape()
        has_vehicles = any(_is_vehicle_lane(lane) for e in node.getIncoming() for lane in e.getLanes())
        if has_vehicles and len(shape) >= 3:
            poly = Polygon(found.shifted(shape)).buffer(0)
            walks = walk_by_node.get(node.getID())
            if walks:
                poly = poly.difference(shapely.unary_union(walks))
            pieces.append(poly)
        if pieces:
            found.drivable.append(shapely.unary_union(pieces))


def _stop_line(centerline: np.ndarray, width: float) -> np.ndarray:
    """A thin rectangle across the lane at its end: SUMO's stop line is the end of the incoming lane's
    shape, where its internal lanes start."""
    end = centerline[-1]
    # direction over the last metres, robust to a tiny last segment
    back = centerline[-2]
    for p in centerline[-2::-1]:
        back = p
        if np.linalg.norm(end - p) > 0.5:
            break
    d = end - back
    d = d / max(np.linalg.norm(d), 1e-9)
    depth = min(STOP_LINE_DEPTH, float(np.linalg.norm(end - centerline[0])))
    n = np.array([-d[1], d[0]]) * (width / 2.0)
    return np.stack([end + n, end - n, end - n - d * depth, end + n - d * depth])
