"""A small nuScenes-format dataroot with a known geometry and known manoeuvres, for tests.

Everything is built from the constants below and written through
:func:`predzoo.synth.nuscenes_format.write_dataroot`, so tests can assert against the constants without
re-deriving them, and read the data back through the official devkit.

The geometry, in words (map "boston-seaport", global metres; +y is "north"):

- **Approach.** A one-way road of two lanes, 3.5 m wide, heading north (+y): ``approach_left`` at
  x = 598.25 and ``approach_right`` at x = 601.75 (the left lane has the smaller x), both from y = 500 to
  y = 560 (60 m). The road surface spans x = 596.5 … 603.5.
- **Stop line and crossing.** Near the end of the approach a stop line (type PED_CROSSING) spans the road at
  y = 551.5 … 553.0, and just after it a pedestrian crossing spans the road at y = 554.5 … 558.5.
  Walkways run along both sides of the approach (x = 592.5 … 596.5 and 603.5 … 607.5, y = 498 … 565.5).
- **Junction.** The approach lanes end at y = 560, where three lane connectors start:
  ``conn_left`` (from the left lane, a quarter circle of radius 10.75 m about (587.5, 560), ending at
  (587.5, 570.75) heading west), ``conn_straight`` (from the left lane, straight north to (598.25, 578))
  and ``conn_right`` (from the right lane, a quarter circle of radius 7.25 m about (609, 560), ending at
  (609, 567.25) heading east).
- **Exits.** Each connector leads into a 40 m lane: ``exit_left`` west along y = 570.75 to x = 547.5,
  ``exit_straight`` north along x = 598.25 to y = 618, ``exit_right`` east along y = 567.25 to x = 649.
- **Drivable area.** One polygon: the approach, the junction box (x = 587.5 … 609, y = 560 … 578), the
  cross road (y = 565.5 … 572.5) and the north road, each road extended 2 m past its lane ends.

Traffic, 20 s at 2 Hz (41 samples), identical in both scenes (the mini_train scene and the mini_val scene;
only the tokens differ, so a model fitted on one sees the same manoeuvres in the other):

- ``right_turner`` (car) starts at y = 545 in the right lane and turns right first.
- ``left_turner`` (car) starts at y = 522 in the left lane, slows to 4.5 m/s for the turn and turns left.
- ``lane_changer`` (car) starts at y = 509 in the right lane at 6 m/s, moves into the left lane over 3 s
  (y = 516 … 534) and goes straight through the junction.
- ``braker`` (car) starts at y = 522 in the right lane at 5 m/s and brakes smoothly to a standstill with
  its front bumper 0.5 m short of the stop line (box centre at y = 548.7), then waits.
- ``straight`` (car) enters the left lane at y = 500 at t = 5 s at 7 m/s and goes straight.
- ``pedestrian`` walks north on the east walkway, crosses the crossing westwards at y = 556.5 between
  the lane changer and the straight car, and walks on north on the west walkway.
- The ego vehicle follows the braker in the right lane and stops behind it.

Tracks end when their box would leave the end of their route. Positions are box centres on the lane
centreline (the lane changer's between the two lanes during its change); yaw is the path's tangent.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from predzoo.synth.nuscenes_format import (
    AgentTrack,
    LaneRecord,
    MapLayers,
    SceneRecord,
    StopLineRecord,
    challenge_scene_names,
    instance_token,
    lane_token,
    layer_token,
    sample_token,
    scene_token,
    write_dataroot,
)

VERSION = "v1.0-mini"
MAP_NAME = "boston-seaport"

LANE_WIDTH = 3.5
X_LEFT = 598.25  # centreline of the left approach lane (and of the straight connector and exit)
X_RIGHT = 601.75
Y_START = 500.0  # where the approach lanes begin
Y_JUNCTION = 560.0  # where the approach lanes end and the connectors begin
Y_STRAIGHT_EXIT = 578.0  # where the straight connector ends
Y_EXIT_LEFT = 570.75  # the west-bound exit lane
Y_EXIT_RIGHT = 567.25  # the east-bound exit lane
LEFT_RADIUS = X_LEFT - 587.5  # 10.75 m
RIGHT_RADIUS = 609.0 - X_RIGHT  # 7.25 m
EXIT_LENGTH = 40.0
APPROACH_LENGTH = Y_JUNCTION - Y_START  # 60 m

#: stop line (front edge y = STOP_LINE_Y) and crossing, both spanning the road.
STOP_LINE_Y = 551.5
STOP_LINE = np.array([[596.5, 551.5], [603.5, 551.5], [603.5, 553.0], [596.5, 553.0]])
CROSSWALK = np.array([[596.5, 554.5], [603.5, 554.5], [603.5, 558.5], [596.5, 558.5]])
WALKWAYS = (
    np.array([[592.5, 498.0], [596.5, 498.0], [596.5, 565.5], [592.5, 565.5]]),
    np.array([[603.5, 498.0], [607.5, 498.0], [607.5, 565.5], [603.5, 565.5]]),
)


def _arc(center: tuple[float, float], radius: float, start: float, stop: float, n: int) -> np.ndarray:
    theta = np.linspace(start, stop, n)
    return np.stack([center[0] + radius * np.cos(theta), center[1] + radius * np.sin(theta)], axis=1)


#: centrelines in driving direction. Curves have a point every ~0.5 m.
LANES: dict[str, np.ndarray] = {
    "approach_left": np.array([[X_LEFT, Y_START], [X_LEFT, Y_JUNCTION]]),
    "approach_right": np.array([[X_RIGHT, Y_START], [X_RIGHT, Y_JUNCTION]]),
    "conn_left": _arc((X_LEFT - LEFT_RADIUS, Y_JUNCTION), LEFT_RADIUS, 0.0, math.pi / 2, 35),
    "conn_straight": np.array([[X_LEFT, Y_JUNCTION], [X_LEFT, Y_STRAIGHT_EXIT]]),
    "conn_right": _arc((X_RIGHT + RIGHT_RADIUS, Y_JUNCTION), RIGHT_RADIUS, math.pi, math.pi / 2, 24),
    "exit_left": np.array(
        [[X_LEFT - LEFT_RADIUS, Y_EXIT_LEFT], [X_LEFT - LEFT_RADIUS - EXIT_LENGTH, Y_EXIT_LEFT]]
    ),
    "exit_straight": np.array([[X_LEFT, Y_STRAIGHT_EXIT], [X_LEFT, Y_STRAIGHT_EXIT + EXIT_LENGTH]]),
    "exit_right": np.array(
        [[X_RIGHT + RIGHT_RADIUS, Y_EXIT_RIGHT], [X_RIGHT + RIGHT_RADIUS + EXIT_LENGTH, Y_EXIT_RIGHT]]
    ),
}
LANE_KEYS = ("approach_left", "approach_right", "exit_left", "exit_straight", "exit_right")
CONNECTOR_KEYS = ("conn_left", "conn_straight", "conn_right")
#: which connector is which exit.
CONNECTORS: dict[str, str] = {"left": "conn_left", "straight": "conn_straight", "right": "conn_right"}
#: outgoing lanes of every lane and connector (incoming is the reverse).
OUTGOING: dict[str, tuple[str, ...]] = {
    "approach_left": ("conn_left", "conn_straight"),
    "approach_right": ("conn_right",),
    "conn_left": ("exit_left",),
    "conn_straight": ("exit_straight",),
    "conn_right": ("exit_right",),
    "exit_left": (),
    "exit_straight": (),
    "exit_right": (),
}
INCOMING: dict[str, tuple[str, ...]] = {
    key: tuple(src for src, outs in OUTGOING.items() if key in outs) for key in OUTGOING
}


def _polyline_length(points: np.ndarray) -> float:
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


#: centreline lengths in metres (polyline lengths, which is what the devkit's ``length_of_lane`` gives).
LANE_LENGTHS: dict[str, float] = {key: _polyline_length(line) for key, line in LANES.items()}


def _union_polygon(boxes: list[tuple[float, float, float, float]]) -> np.ndarray:
    union = shapely.unary_union([shapely.box(*b) for b in boxes]).simplify(0.0)
    assert isinstance(union, shapely.Polygon) and not union.interiors
    return np.asarray(union.exterior.coords)[:-1]


#: the one drivable-area polygon (x_min, y_min, x_max, y_max boxes merged, so no lane pose lies on an
#: internal edge, where the devkit's ``point.within`` would say no).
DRIVABLE_AREA = _union_polygon(
    [
        (596.5, 498.0, 603.5, Y_JUNCTION),  # approach
        (587.5, Y_JUNCTION, 609.0, Y_STRAIGHT_EXIT),  # junction box
        (545.5, 565.5, 587.5, 572.5),  # cross road, west
        (609.0, 565.5, 651.0, 572.5),  # cross road, east
        (596.5, Y_STRAIGHT_EXIT, 603.5, Y_STRAIGHT_EXIT + EXIT_LENGTH + 2.0),  # north road
    ]
)

# --------------------------------------------------------------------------------------------- traffic

NUM_SAMPLES = 41
SAMPLE_PERIOD_US = 500_000
SCENE_START_US = (1_535_000_000_000_000, 1_535_003_600_000_000)
#: the two scenes: the first is in the devkit's mini_train split, the second in mini_val.
SCENE_NAMES: tuple[str, str] = (
    challenge_scene_names("mini_train", 1)[0],
    challenge_scene_names("mini_val", 1)[0],
)
SCENE_SPLITS: dict[str, str] = {"mini_train": SCENE_NAMES[0], "mini_val": SCENE_NAMES[1]}

CAR_SIZE = (1.9, 4.6, 1.7)  # width, length, height
PEDESTRIAN_SIZE = (0.6, 0.6, 1.75)

#: agent key → intended manoeuvre.
AGENTS: dict[str, str] = {
    "right_turner": "turn_right",
    "left_turner": "turn_left",
    "lane_changer": "change_lane_right_to_left",
    "braker": "stop_at_stop_line",
    "straight": "go_straight",
    "pedestrian": "cross_crosswalk",
}
AGENT_CATEGORIES: dict[str, str] = {
    key: "human.pedestrian.adult" if key == "pedestrian" else "vehicle.car" for key in AGENTS
}
#: lanes each vehicle drives, in order (the lane changer's first two overlap in y: right, then left).
AGENT_ROUTES: dict[str, tuple[str, ...]] = {
    "right_turner": ("approach_right", "conn_right", "exit_right"),
    "left_turner": ("approach_left", "conn_left", "exit_left"),
    "lane_changer": ("approach_right", "approach_left", "conn_straight", "exit_straight"),
    "braker": ("approach_right",),
    "straight": ("approach_left", "conn_straight", "exit_straight"),
}
#: where the braker's box centre comes to rest: front bumper 0.5 m before the stop line.
BRAKER_STOP_Y = STOP_LINE_Y - 0.5 - CAR_SIZE[1] / 2
#: the lane changer's lateral move: from the right to the left lane between these y values.
LANE_CHANGE_Y = (516.0, 534.0)
#: a frame at which the left turner is still on the approach and its 6 s future completes the turn.
LEFT_TURN_FRAME = 8
#: a frame at which the lane changer is still in the right lane, its change ahead.
LANE_CHANGE_FRAME = 2


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _travelled(knots: list[tuple[float, float]], t: np.ndarray) -> np.ndarray:
    """Distance covered since ``knots[0]``'s time, speed easing (smoothstep) between (time, speed) knots.

    Integrated in closed form, so a car told to stop after a distance stops there exactly.
    """
    out = np.zeros_like(t)
    for (ta, va), (tb, vb) in itertools.pairwise(knots):
        u = np.clip((t - ta) / (tb - ta), 0.0, 1.0)
        out += (tb - ta) * (va * u + (vb - va) * (u**3 - u**4 / 2))
    t_last, v_last = knots[-1]
    return out + v_last * np.clip(t - t_last, 0.0, None)


def _route(keys: tuple[str, ...]) -> np.ndarray:
    return np.concatenate([LANES[keys[0]]] + [LANES[k][1:] for k in keys[1:]])


def _fillet(points: np.ndarray, radius: float, n: int = 9) -> np.ndarray:
    """Round each interior corner of a polyline with an arc, so a walker's heading turns smoothly."""
    out = [points[0]]
    for prev, corner, nxt in zip(points[:-2], points[1:-1], points[2:], strict=True):
        a = (corner - prev) / np.linalg.norm(corner - prev)
        b = (nxt - corner) / np.linalg.norm(nxt - corner)
        turn = math.acos(float(np.clip(a @ b, -1.0, 1.0)))
        cut = radius * math.tan(turn / 2)
        p0, p1 = corner - a * cut, corner + b * cut
        side = np.sign(a[0] * b[1] - a[1] * b[0])
        centre = p0 + side * radius * np.array([-a[1], a[0]])
        start = math.atan2(*(p0 - centre)[::-1])
        angles = start + side * np.linspace(0.0, turn, n)
        out.extend(centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1))
        assert np.allclose(out[-1], p1, atol=1e-9)
    out.append(points[-1])
    return np.asarray(out)


def _lane_change_path() -> np.ndarray:
    """Right lane, then a smoothstep lateral move into the left lane, then straight on."""
    y0, y1 = LANE_CHANGE_Y
    ys = np.arange(y0, y1 + 1e-9, 0.5)
    xs = X_RIGHT - (X_RIGHT - X_LEFT) * _smoothstep((ys - y0) / (y1 - y0))
    tail = _route(("approach_left", "conn_straight", "exit_straight"))
    tail = tail[tail[:, 1] > y1]
    return np.concatenate([[[X_RIGHT, Y_START]], np.stack([xs, ys], axis=1), tail])


@dataclass(frozen=True)
class _Motion:
    path: np.ndarray  # (N, 2) polyline the box centre follows
    s0: float  # where on the path it is at t_start
    t_start: float  # seconds from the scene start
    knots: tuple[tuple[float, float], ...]  # (seconds after t_start, speed m/s)
    end_margin: float = CAR_SIZE[1] / 2  # the track ends before the box passes the path's end


def _braking_knots(v0: float, cruise: float, distance: float) -> tuple[tuple[float, float], ...]:
    """Cruise at ``v0`` for ``cruise`` s, then ease to a stop exactly ``distance`` m from the start."""
    brake = 2.0 * (distance - v0 * cruise) / v0  # the smoothstep ramp covers v0 * T / 2
    assert brake > 0
    knots = ((0.0, v0), (cruise, v0)) if cruise > 0 else ((0.0, v0),)
    return (*knots, (cruise + brake, 0.0))


_EGO_STOP_Y = BRAKER_STOP_Y - CAR_SIZE[1] - 3.0
_PED_PATH = _fillet(np.array([[605.5, 550.0], [605.5, 556.5], [594.5, 556.5], [594.5, 564.0]]), 1.0)

_MOTIONS: dict[str, _Motion] = {
    "right_turner": _Motion(
        _route(AGENT_ROUTES["right_turner"]), 45.0, 0.0, ((0.0, 6.0), (1.5, 4.0), (4.5, 4.0), (7.0, 7.0))
    ),
    "left_turner": _Motion(
        _route(AGENT_ROUTES["left_turner"]),
        22.0,
        0.0,
        ((0.0, 7.0), (3.0, 7.0), (5.0, 4.5), (8.5, 4.5), (11.0, 7.0)),
    ),
    "lane_changer": _Motion(_lane_change_path(), 9.0, 0.0, ((0.0, 6.0),)),
    "braker": _Motion(
        _route(("approach_right",)), 22.0, 0.0, _braking_knots(5.0, 1.0, BRAKER_STOP_Y - 522.0)
    ),
    "straight": _Motion(_route(AGENT_ROUTES["straight"]), 0.0, 5.0, ((0.0, 7.0),)),
    "pedestrian": _Motion(_PED_PATH, 0.0, 0.0, ((0.0, 0.0), (0.4, 0.0), (1.4, 1.4)), end_margin=0.3),
}
_EGO = _Motion(_route(("approach_right",)), 1.0, 0.0, _braking_knots(5.0, 0.0, _EGO_STOP_Y - Y_START - 1.0))


def _poses(motion: _Motion, times: np.ndarray) -> np.ndarray:
    """(len(times), 3) poses along the path; yaw is the tangent over ±0.25 m (smooth at polyline joins)."""
    seg = np.hypot(*np.diff(motion.path, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = motion.s0 + _travelled(list(motion.knots), times - motion.t_start)
    s = np.minimum(s, cum[-1])

    def at(d: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(d, cum, motion.path[:, 0]), np.interp(d, cum, motion.path[:, 1])], axis=1)

    ahead = at(np.minimum(s + 0.25, cum[-1]))
    behind = at(np.maximum(s - 0.25, 0.0))
    yaw = np.arctan2(ahead[:, 1] - behind[:, 1], ahead[:, 0] - behind[:, 0])
    return np.concatenate([at(s), yaw[:, None]], axis=1)


def _track(key: str, motion: _Motion, times: np.ndarray) -> AgentTrack:
    length = _polyline_length(motion.path)
    active = np.flatnonzero(times >= motion.t_start - 1e-9)
    s = motion.s0 + _travelled(list(motion.knots), times[active] - motion.t_start)
    active = active[s <= length - motion.end_margin]
    first = int(active[0])
    assert (np.diff(active) == 1).all()
    size = PEDESTRIAN_SIZE if AGENT_CATEGORIES[key].startswith("human.") else CAR_SIZE
    return AgentTrack(key, AGENT_CATEGORIES[key], size, first, _poses(motion, times[active]))


def fixture_map() -> MapLayers:
    """The map layers described in the module docstring."""
    lanes = [
        LaneRecord(
            key,
            LANES[key].copy(),
            kind="lane_connector" if key in CONNECTOR_KEYS else "lane",
            width=LANE_WIDTH,
            outgoing=list(OUTGOING[key]),
        )
        for key in LANES
    ]
    return MapLayers(
        name=MAP_NAME,
        lanes=lanes,
        drivable_areas=[DRIVABLE_AREA.copy()],
        ped_crossings=[CROSSWALK.copy()],
        walkways=[w.copy() for w in WALKWAYS],
        stop_lines=[StopLineRecord(STOP_LINE.copy(), "PED_CROSSING", ped_crossing_indices=[0])],
    )


def fixture_scenes() -> list[SceneRecord]:
    """The two scenes (mini_train, then mini_val), each with every agent of ``AGENTS`` and the ego."""
    times = np.arange(NUM_SAMPLES) * (SAMPLE_PERIOD_US / 1e6)
    scenes = []
    for name, start in zip(SCENE_NAMES, SCENE_START_US, strict=True):
        scenes.append(
            SceneRecord(
                name=name,
                map_name=MAP_NAME,
                timestamps_us=start + np.arange(NUM_SAMPLES, dtype=np.int64) * SAMPLE_PERIOD_US,
                ego_poses=_poses(_EGO, times),
                agents=[_track(key, _MOTIONS[key], times) for key in AGENTS],
                description="predzoo fixture: two-lane approach, stop line, crossing, left/straight/right exits",
            )
        )
    return scenes


def write_fixture(dataroot: str | Path) -> Path:
    """Write the fixture dataroot (``VERSION`` tables, the ``MAP_NAME`` map) and return ``dataroot``."""
    write_dataroot(dataroot, VERSION, [fixture_map()], fixture_scenes())
    return Path(dataroot)


@dataclass(frozen=True)
class FixtureTokens:
    """Devkit tokens of the fixture's records (deterministic: the same for every written copy)."""

    lanes: dict[str, str]  # lane / connector key → lane token (also the arcline_path_3 / connectivity key)
    scenes: dict[str, str]  # scene name → scene token
    samples: dict[str, list[str]]  # scene name → sample tokens in time order
    instances: dict[tuple[str, str], str]  # (scene name, agent key) → instance token
    stop_line: str
    ped_crossing: str
    walkways: tuple[str, ...]
    drivable_area: str


def fixture_tokens() -> FixtureTokens:
    return FixtureTokens(
        lanes={key: lane_token(MAP_NAME, key) for key in LANES},
        scenes={name: scene_token(name) for name in SCENE_NAMES},
        samples={name: [sample_token(name, i) for i in range(NUM_SAMPLES)] for name in SCENE_NAMES},
        instances={(name, key): instance_token(name, key) for name in SCENE_NAMES for key in AGENTS},
        stop_line=layer_token(MAP_NAME, "stop_line", 0),
        ped_crossing=layer_token(MAP_NAME, "ped_crossing", 0),
        walkways=tuple(layer_token(MAP_NAME, "walkway", i) for i in range(len(WALKWAYS))),
        drivable_area=layer_token(MAP_NAME, "drivable_area", 0),
    )
