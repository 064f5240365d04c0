"""SUMO-town written as Argoverse 2 scenarios (``predzoo data synth --format av2``): the AV2 path with no
download.

The same towns as the nuScenes-format default (:func:`predzoo.synth.sumo_town.simulate_town`: networks,
demand, seeds and split time slots), simulated at AV2's 10 Hz step, written the way AV2 ships its data:
``<split>/<id>/scenario_<id>.parquet`` through ``av2``'s own ``serialize_argoverse_scenario_parquet``,
and ``log_map_archive_<id>.json`` in the schema ``ArgoverseStaticMap.from_json`` reads.

Per 21 s time slot of a split, 11 s windows start at :data:`WINDOW_OFFSETS_S`; in each, up to
:data:`FOCALS_PER_WINDOW` cars seen for all 110 steps that move at least :data:`MIN_TRAVEL_M` become focal
tracks, one scenario each (a car is focal at most once per slot). A scenario holds every agent that
comes within :data:`TRACK_RADIUS_M` of the focal car in the window (SUMO's types as AV2 object types),
and its map is the town cropped to :data:`MAP_RADIUS_M` around the focal car at the present step, as AV2
maps are local: successor ids may point outside the crop, as they do on AV2.

Splits: ``train``, ``train_val`` and ``val`` are folders of their own (SUMO-town's time slots), so the
adapter reads ``train_val`` from its folder instead of holding out every 20th ``train`` scenario.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from predzoo.synth.nuscenes_format import MapLayers, make_token
from predzoo.synth.sumo_town import PRESETS, TownMap, build_dataroot, check_preset, simulate_town
from predzoo.synth.sumo_town.convert import agent_paths, time_base_us, window_rows
from predzoo.synth.sumo_town.presets import SPLITS
from predzoo.synth.sumo_town.synth import GENERATOR_VERSION

#: AV2's step, and a scenario's length in steps (11 s; the first 50 observed)
STEP_S, WINDOW_STEPS, OBSERVED_STEPS = 0.1, 110, 50
#: window starts within each time slot (s); slots are 21 s long, so the last window ends inside its slot
WINDOW_OFFSETS_S = (0.0, 2.5, 5.0, 7.5, 10.0)
FOCALS_PER_WINDOW = 8
MIN_TRAVEL_M = 10.0
#: a car that moves further than this in one 0.1 s step teleported (SUMO's gridlock fix): not a focal
MAX_STEP_M = 3.0
TRACK_RADIUS_M = 90.0
MAP_RADIUS_M = 150.0
#: bump when the written scenarios change for the same preset and seed
WRITER_VERSION = 1

#: nuScenes categories of SUMO-town's vTypes → AV2 object types
OBJECT_TYPES = {
    "vehicle.car": "vehicle",
    "vehicle.truck": "vehicle",
    "vehicle.bus.rigid": "bus",
    "vehicle.motorcycle": "motorcyclist",
    "vehicle.bicycle": "cyclist",
    "human.pedestrian.adult": "pedestrian",
}


def _points(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": round(float(x), 3), "y": round(float(y), 3), "z": 0.0} for x, y in xy]


def _offset(line: np.ndarray, dist: float) -> np.ndarray:
    """``line`` moved ``dist`` metres to its left (negative: right), normals averaged at the vertices."""
    d = np.diff(line, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    seg_normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    normal = np.vstack([seg_normal[:1], seg_normal[:-1] + seg_normal[1:], seg_normal[-1:]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    return line + dist * normal


def _crossing_edges(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """AV2's two parallel edges of a crosswalk, from its outline's minimum rotated rectangle (the long
    sides, same direction)."""
    rect = np.asarray(shapely.Polygon(polygon).minimum_rotated_rectangle.exterior.coords)[:4]
    sides = np.linalg.norm(rect - np.roll(rect, -1, axis=0), axis=1)
    k = int(np.argmax(sides[:2]))  # sides k and k + 2 are the long ones
    a, b, c, d = (rect[(k + i) % 4] for i in range(4))
    return np.array([a, b]), np.array([d, c])


@dataclass
class TownMapJson:
    """A town's map in AV2's records, with bounding boxes for cropping around a focal car."""

    lanes: list[dict[str, Any]]
    lane_boxes: np.ndarray  # (L, 4) min x, min y, max x, max y
    areas: list[shapely.Polygon]
    crossings: list[tuple[np.ndarray, np.ndarray]]
    crossing_centres: np.ndarray  # (C, 2)

    @classmethod
    def from_layers(cls, layers: MapLayers) -> TownMapJson:
        keys = sorted(lane.key for lane in layers.lanes)
        lane_id = {key: i + 1 for i, key in enumerate(keys)}  # stable across the town, as on AV2
        lanes, boxes = [], []
        for lane in sorted(layers.lanes, key=lambda r: r.key):
            line = np.asarray(lane.centerline, np.float64)
            connector = lane.kind == "lane_connector"
            lanes.append(
                {
                    "id": lane_id[lane.key],
                    "lane_type": "VEHICLE",
                    "left_lane_boundary": _points(_offset(line, lane.width / 2)),
                    "right_lane_boundary": _points(_offset(line, -lane.width / 2)),
                    "left_lane_mark_type": "NONE" if connector else "DASHED_WHITE",
                    "right_lane_mark_type": "NONE" if connector else "SOLID_WHITE",
                    "left_neighbor_id": None,
                    "right_neighbor_id": None,
                    "predecessors": [lane_id[k] for k in lane.incoming if k in lane_id],
                    "successors": [lane_id[k] for k in lane.outgoing if k in lane_id],
                    "is_intersection": connector,
                }
            )
            boxes.append([*(line.min(axis=0) - lane.width), *(line.max(axis=0) + lane.width)])
        crossings = [_crossing_edges(p) for p in layers.ped_crossings]
        return cls(
            lanes=lanes,
            lane_boxes=np.array(boxes, np.float64).reshape(-1, 4),
            areas=[shapely.Polygon(p) for p in layers.drivable_areas],
            crossings=crossings,
            crossing_centres=np.array([np.vstack(c).mean(axis=0) for c in crossings]).reshape(-1, 2),
        )

    def crop(self, centre: np.ndarray, radius: float = MAP_RADIUS_M) -> dict[str, Any]:
        """The map JSON of the square ``centre ± radius``: lanes touching it, drivable areas clipped to it,
        crosswalks whose centre lies in it. Ids are unique within the map (lanes 1…, others after)."""
        x0, y0, x1, y1 = centre[0] - radius, centre[1] - radius, centre[0] + radius, centre[1] + radius
        b = self.lane_boxes
        near = (b[:, 0] <= x1) & (b[:, 2] >= x0) & (b[:, 1] <= y1) & (b[:, 3] >= y0)
        lanes = {str(self.lanes[i]["id"]): self.lanes[i] for i in np.flatnonzero(near)}
        next_id = len(self.lanes) + 1
        areas: dict[str, Any] = {}
        for poly in self.areas:
            clipped = shapely.clip_by_rect(poly, x0, y0, x1, y1)
            for part in getattr(clipped, "geoms", [clipped]):
                if isinstance(part, shapely.Polygon) and not part.is_empty and part.area > 0.5:
                    areas[str(next_id)] = {
                        "id": next_id,
                        "area_boundary": _points(np.asarray(part.exterior.coords)),
                    }
                    next_id += 1
        crossings: dict[str, Any] = {}
        c = self.crossing_centres
        inside = np.flatnonzero((abs(c[:, 0] - centre[0]) <= radius) & (abs(c[:, 1] - centre[1]) <= radius))
        for i in inside:
            edge1, edge2 = self.crossings[i]
            crossings[str(next_id)] = {"id": next_id, "edge1": _points(edge1), "edge2": _points(edge2)}
            next_id += 1
        return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


@dataclass
class _Window:
    """The FCD rows of one 11 s window, frames counted from its first step."""

    agent: np.ndarray
    frame: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray


def _scenario(sid: str, w: _Window, focal: int, focal_xy: np.ndarray, town: TownMap, k0: int) -> Any:
    """The scenario of one focal car: its track first, then every agent that comes within
    :data:`TRACK_RADIUS_M` of it in the window."""
    from av2.datasets.motion_forecasting.data_schema import (
        ArgoverseScenario,
        ObjectState,
        ObjectType,
        Track,
        TrackCategory,
    )

    p = town.poses
    near = np.linalg.norm(w.xy - focal_xy[w.frame], axis=1) <= TRACK_RADIUS_M
    members = [focal, *(int(m) for m in np.unique(w.agent[near]) if m != focal)]
    tracks = []
    for a in members:
        rows = np.flatnonzero(w.agent == a)
        states = [
            ObjectState(
                observed=bool(w.frame[r] < OBSERVED_STEPS),
                timestep=int(w.frame[r]),
                position=(float(w.xy[r, 0]), float(w.xy[r, 1])),
                heading=float(w.yaw[r]),
                velocity=(float(w.speed[r] * math.cos(w.yaw[r])), float(w.speed[r] * math.sin(w.yaw[r]))),
            )
            for r in rows
        ]
        if a == focal:
            category = TrackCategory.FOCAL_TRACK
        elif len(rows) == WINDOW_STEPS:
            category = TrackCategory.SCORED_TRACK
        else:
            category = TrackCategory.UNSCORED_TRACK
        kind = OBJECT_TYPES.get(p.vtypes[a].category, "vehicle")
        tracks.append(Track(p.ids[a], states, ObjectType(kind), category))
    return ArgoverseScenario(
        scenario_id=sid,
        timestamps_ns=time_base_us(town.index) * 1000
        + (k0 + np.arange(WINDOW_STEPS, dtype=np.int64)) * 100_000_000,
        tracks=tracks,
        focal_track_id=p.ids[focal],
        city_name=town.spec.map_name,
        map_id=None,
        slice_id=None,
    )


def _scenarios_of_map(town: TownMap, root: Path, preset: str, seed: int) -> Counter:
    """Write every scenario of one simulated map under ``root/<split>/``; returns counts per split."""
    from av2.datasets.motion_forecasting.scenario_serialization import serialize_argoverse_scenario_parquet

    p = town.poses
    town_map = TownMapJson.from_layers(town.layers)
    is_car = np.array([v.category == "vehicle.car" for v in p.vtypes])
    rng = np.random.default_rng([seed, town.index, 10])
    counts: Counter = Counter()
    for split, starts in PRESETS[preset].slot_starts().items():
        for t0 in starts:
            used: set[int] = set()  # a car is focal at most once per time slot
            for offset in WINDOW_OFFSETS_S:
                k0 = round((t0 + offset) / STEP_S)
                rows = window_rows(p, k0, WINDOW_STEPS)
                agents, pos, _ = agent_paths(p, rows, k0, WINDOW_STEPS)
                step = np.linalg.norm(np.diff(pos, axis=1), axis=2)
                ok = is_car[agents] & (step.sum(axis=1) >= MIN_TRAVEL_M) & (step.max(axis=1) <= MAX_STEP_M)
                candidates = [i for i in rng.permutation(np.flatnonzero(ok)) if int(agents[i]) not in used]
                window = _Window(p.agent[rows], p.frame[rows] - k0, p.xy[rows], p.yaw[rows], p.speed[rows])
                for i in candidates[:FOCALS_PER_WINDOW]:
                    focal = int(agents[i])
                    used.add(focal)
                    sid = make_token("sumo-town-av2", preset, seed, town.spec.map_name, k0, p.ids[focal])
                    folder = root / split / sid
                    folder.mkdir(parents=True)
                    scenario = _scenario(sid, window, focal, pos[i], town, k0)
                    serialize_argoverse_scenario_parquet(folder / f"scenario_{sid}.parquet", scenario)
                    crop = town_map.crop(pos[i][OBSERVED_STEPS - 1])
                    (folder / f"log_map_archive_{sid}.json").write_text(json.dumps(crop))
                    counts[split] += 1
    return counts


def synthesize_av2(
    out: str | Path,
    preset: str = "quick",
    seed: int = 0,
    progress: Any = None,
    *,
    sumo_home: str | Path | None = None,
    workers: int | None = None,
) -> Path:
    """Simulate SUMO-town ``preset`` at 10 Hz and write it as an AV2 dataroot at ``out`` (or reuse it).

    Atomic and reused like the nuScenes-format default (:func:`predzoo.synth.sumo_town.build_dataroot`):
    ``predzoo-synth.json`` is written last, with ``"format": "av2"`` and the scenario counts per split.
    """
    from predzoo_plugins.datasets.av2.adapter import require_av2

    require_av2()
    check_preset(preset)
    report = progress or (lambda stage, fraction: None)
    # the simulation's version too: a change to networks, demand or SUMO options rebuilds this format
    stamp = {
        "preset": preset,
        "seed": seed,
        "format": "av2",
        "generator_version": GENERATOR_VERSION,
        "writer_version": WRITER_VERSION,
    }

    def fill(partial: Path) -> dict:
        for split in SPLITS:
            (partial / split).mkdir()
        per_map = simulate_town(
            preset,
            seed,
            lambda town: _scenarios_of_map(town, partial, preset, seed),
            report,
            step_s=STEP_S,
            sumo_home=sumo_home,
            workers=workers,
        )
        counts = sum(per_map, Counter())
        report("write", 0.95)
        return {
            "generator": "predzoo SUMO-town (AV2 format)",
            "maps": [m.map_name for m in PRESETS[preset].maps],
            "counts": {s: {"scenarios": counts[s]} for s in SPLITS},
            "window_offsets_s": list(WINDOW_OFFSETS_S),
            "focals_per_window": FOCALS_PER_WINDOW,
        }

    root = build_dataroot(out, stamp, fill, lambda r: all((r / split).is_dir() for split in SPLITS))
    report("done", 1.0)
    return root
