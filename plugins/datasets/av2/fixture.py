"""A small Argoverse 2 dataroot of known geometry, written through ``av2``'s own serializer and the map
JSON schema that ``ArgoverseStaticMap.from_json`` reads: the test data of the AV2 path.

The map (metres, relative to ``ORIGIN``; x east, y north), lanes 3.5 m wide:

* lane 1: northbound, (0, −40) → (0, 0); its left neighbour is lane 5.
* lane 2: northbound through the junction, (0, 0) → (0, 30), successor of lane 1.
* lane 3: the right turn, a quarter circle of radius 15 about (15, 0) from (0, 0) to (15, 15), the other
  successor of lane 1 (``is_intersection``).
* lane 4: eastbound, (15, 15) → (45, 15), successor of lane 3.
* lane 5: northbound, (−3.5, −40) → (−3.5, 0), no successor.
* a crosswalk over lane 2 between y = 17.5 and 21.5; one drivable area around everything.

Tracks: the focal vehicle drives lane 1 at 6 m/s, turns right on lane 3 and ends 4.4 m into lane 4 (at
the present, step 49, it is at (0, −8)); a scored vehicle drives lane 5 at 5 m/s; a pedestrian walks east
on the crosswalk; a cyclist is seen for the last second only (a fragment); a static object (left out as
an agent). ``scenario`` variants break one thing each, for the bad-input tests.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

ORIGIN = np.array([1000.0, 2000.0])
WIDTH = 3.5
RADIUS = 15.0
#: arc length along lane 1 → lane 3 → lane 4 where each starts
TURN_START, TURN_LENGTH = 40.0, RADIUS * math.pi / 2
SPEED = 6.0
PRESENT_S = 32.0  # arc length of the focal vehicle at step 49


def _points(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in xy + ORIGIN]


def _straight(a: tuple[float, float], b: tuple[float, float], n: int = 11) -> np.ndarray:
    return np.linspace(a, b, n)


def _offset(center: np.ndarray, dist: float) -> np.ndarray:
    """``center`` moved ``dist`` metres to its left (negative: right)."""
    d = np.gradient(center, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return center + dist * np.stack([-d[:, 1], d[:, 0]], axis=1)


def _turn(n: int = 31) -> np.ndarray:
    phi = np.linspace(0.0, math.pi / 2, n)
    return np.stack([RADIUS - RADIUS * np.cos(phi), RADIUS * np.sin(phi)], axis=1)


def _lane(lane_id: int, center: np.ndarray, successors: list[int], **extra: object) -> dict:
    record = {
        "id": lane_id,
        "lane_type": "VEHICLE",
        "left_lane_boundary": _points(_offset(center, WIDTH / 2)),
        "right_lane_boundary": _points(_offset(center, -WIDTH / 2)),
        "left_lane_mark_type": "DASHED_WHITE",
        "right_lane_mark_type": "SOLID_WHITE",
        "left_neighbor_id": None,
        "right_neighbor_id": None,
        "predecessors": [],
        "successors": successors,
        "is_intersection": False,
    }
    record.update(extra)
    return record


def map_json(missing_successor: bool = False) -> dict:
    """The fixture map in AV2's JSON schema (``drivable_areas``, ``lane_segments``, ``pedestrian_crossings``)."""
    lanes = [
        _lane(1, _straight((0, -40), (0, 0)), [2, 3], left_neighbor_id=5),
        _lane(2, _straight((0, 0), (0, 30)), [], predecessors=[1]),
        _lane(3, _turn(), [4], predecessors=[1], is_intersection=True),
        _lane(4, _straight((15, 15), (45, 15)), [], predecessors=[3]),
        _lane(5, _straight((-3.5, -40), (-3.5, 0)), [99] if missing_successor else [], right_neighbor_id=1),
    ]
    area = np.array([[-10, -45], [50, -45], [50, 25], [5, 25], [5, 35], [-10, 35], [-10, -45]], float)
    crossing = {
        "id": 7,
        "edge1": _points(np.array([[-5.0, 17.5], [5.0, 17.5]])),
        "edge2": _points(np.array([[-5.0, 21.5], [5.0, 21.5]])),
    }
    return {
        "drivable_areas": {"6": {"id": 6, "area_boundary": _points(area)}},
        "lane_segments": {str(r["id"]): r for r in lanes},
        "pedestrian_crossings": {"7": crossing},
    }


def focal_pose(s: float) -> tuple[float, float, float]:
    """Position and heading at arc length ``s`` along lane 1 → lane 3 → lane 4 (fixture frame)."""
    if s <= TURN_START:
        return 0.0, -40.0 + s, math.pi / 2
    if s <= TURN_START + TURN_LENGTH:
        phi = (s - TURN_START) / RADIUS
        return RADIUS - RADIUS * math.cos(phi), RADIUS * math.sin(phi), math.pi / 2 - phi
    return RADIUS + (s - TURN_START - TURN_LENGTH), RADIUS, 0.0


def _states(poses: list[tuple[float, float, float]], steps: range) -> list:
    from av2.datasets.motion_forecasting.data_schema import ObjectState

    out = []
    for (x, y, h), t in zip(poses, steps, strict=True):
        out.append(
            ObjectState(
                observed=t < 50,
                timestep=t,
                position=(float(x + ORIGIN[0]), float(y + ORIGIN[1])),
                heading=float(h),
                velocity=(0.0, 0.0),
            )
        )
    return out


def scenario(scenario_id: str, variant: str = "") -> object:
    """The fixture scenario; ``variant`` ``no_focal`` names a focal track that is not there, ``short_focal``
    ends the focal track after 8 s."""
    from av2.datasets.motion_forecasting.data_schema import (
        ArgoverseScenario,
        ObjectType,
        Track,
        TrackCategory,
    )

    steps = range(110)
    focal_steps = range(80) if variant == "short_focal" else steps
    focal = [focal_pose(PRESENT_S + SPEED * (t - 49) / 10) for t in focal_steps]
    scored = [(-3.5, -30.0 + 0.5 * t, math.pi / 2) for t in steps]
    ped = [(-4.0 + 0.1 * t, 19.5, 0.0) for t in steps]
    cyclist_steps = range(40, 110)
    cyclist = [(2.0, -20.0 + 0.4 * t, math.pi / 2) for t in cyclist_steps]
    static = [(8.0, -5.0, 0.0) for _ in steps]
    tracks = [
        Track("focal", _states(focal, focal_steps), ObjectType.VEHICLE, TrackCategory.FOCAL_TRACK),
        Track("scored", _states(scored, steps), ObjectType.VEHICLE, TrackCategory.SCORED_TRACK),
        Track("ped", _states(ped, steps), ObjectType.PEDESTRIAN, TrackCategory.UNSCORED_TRACK),
        Track("bike", _states(cyclist, cyclist_steps), ObjectType.CYCLIST, TrackCategory.TRACK_FRAGMENT),
        Track("cone", _states(static, steps), ObjectType.STATIC, TrackCategory.TRACK_FRAGMENT),
    ]
    return ArgoverseScenario(
        scenario_id=scenario_id,
        timestamps_ns=np.arange(110, dtype=np.int64) * 100_000_000,
        tracks=tracks,
        focal_track_id="absent" if variant == "no_focal" else "focal",
        city_name="PIT",
        map_id=None,
        slice_id=None,
    )


def write_scenario(root: Path, split: str, scenario_id: str, variant: str = "") -> Path:
    """One scenario folder: the parquet through ``serialize_argoverse_scenario_parquet``, the map JSON.

    Variants: ``no_map`` (no map JSON), ``no_focal``, ``short_focal``, ``unknown_type`` (an object type
    string that is no ``ObjectType``), ``missing_successor`` (lane 5 leads into a lane the map lacks).
    """
    from av2.datasets.motion_forecasting.scenario_serialization import serialize_argoverse_scenario_parquet

    folder = root / split / scenario_id
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"scenario_{scenario_id}.parquet"
    serialize_argoverse_scenario_parquet(path, scenario(scenario_id, variant))  # type: ignore[arg-type]
    if variant == "unknown_type":
        import pandas as pd

        frame = pd.read_parquet(path)
        frame.loc[frame["track_id"] == "cone", "object_type"] = "hovercraft"
        frame.to_parquet(path)
    if variant != "no_map":
        data = map_json(missing_successor=variant == "missing_successor")
        (folder / f"log_map_archive_{scenario_id}.json").write_text(json.dumps(data))
    return folder


def write_av2_fixture(out: str | Path, variants: dict[str, str] | None = None) -> Path:
    """A dataroot with 3 ``train`` and 2 ``val`` scenarios of the fixture (ids ``fixture-<split>-<k>``),
    plus any ``{scenario_id: variant}`` in ``variants`` (written to ``val``)."""
    root = Path(out)
    for split, n in (("train", 3), ("val", 2)):
        for k in range(n):
            write_scenario(root, split, f"fixture-{split}-{k}")
    for sid, variant in (variants or {}).items():
        write_scenario(root, "val", sid, variant)
    return root
