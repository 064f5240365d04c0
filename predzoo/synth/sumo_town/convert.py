"""FCD → nuScenes scene records: pick egos, cut 20 s scenes, turn agents near the ego into tracks.

All per-pose work is vectorised over the FCD rows; the only Python loops are over scenes and tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from predzoo.geometry import wrap_angle
from predzoo.synth.nuscenes_format import AgentTrack, SceneRecord

from .demand import ALL_TYPES, VType
from .simulate import STEP_S, Fcd

SCENE_FRAMES = 41  # 20 s at 2 Hz, both ends included, as in nuScenes
#: a pose that moves further than this in one 0.5 s step is a teleport: the track is split there
MAX_STEP_M = 15.0
#: the fallback for a vType that is not ours (e.g. SUMO's DEFAULT_VEHTYPE)
_DEFAULT_CAR = VType("default", "passenger", "vehicle.car", 5.0, 1.8, 1.5)
_EPOCH_US = 1_535_000_000_000_000  # 2018-08, about when nuScenes was recorded


@dataclass
class Poses:
    """FCD rows as box-centre poses in map coordinates, sorted by (frame, agent)."""

    frame: np.ndarray
    agent: np.ndarray
    xy: np.ndarray  # (R, 2) box centre, shifted into the map box
    yaw: np.ndarray  # (R,) radians, CCW from +x, in (-pi, pi]
    speed: np.ndarray
    ids: list[str]
    vtypes: list[VType]
    frame_start: np.ndarray  # rows of frame k are frame_start[k - k_min] : frame_start[k - k_min + 1]
    k_min: int


def to_poses(fcd: Fcd, offset: np.ndarray) -> Poses:
    """FCD poses to box centres: SUMO's FCD ``x, y`` is the front bumper's centre and ``angle`` is in
    navigational degrees (0 along +y, clockwise), so yaw = radians(90 − angle) and centre = front −
    L/2·heading (a person's ``x, y`` is taken as its centre)."""
    vtypes = [ALL_TYPES.get(str(t), _DEFAULT_CAR) for t in fcd.types]
    half_len = np.array([0.0 if v.vclass == "pedestrian" else v.length / 2.0 for v in vtypes])[fcd.agent]
    yaw = wrap_angle(np.radians(90.0 - fcd.angle))
    xy = np.stack([fcd.x - half_len * np.cos(yaw), fcd.y - half_len * np.sin(yaw)], axis=1) + offset
    order = np.lexsort((fcd.agent, fcd.frame))
    frame = fcd.frame[order]
    k_min = int(frame[0]) if len(frame) else 0
    k_max = int(frame[-1]) if len(frame) else -1
    frame_start = np.searchsorted(frame, np.arange(k_min, k_max + 2))
    return Poses(
        frame=frame,
        agent=fcd.agent[order],
        xy=xy[order],
        yaw=yaw[order],
        speed=fcd.speed[order],
        ids=[str(i) for i in fcd.ids],
        vtypes=vtypes,
        frame_start=frame_start,
        k_min=k_min,
    )


def window_rows(p: Poses, k0: int, frames: int) -> slice:
    """The rows of frames ``k0 … k0 + frames - 1`` (rows are sorted by frame)."""
    a = min(max(k0 - p.k_min, 0), len(p.frame_start) - 1)
    b = min(max(k0 + frames - p.k_min, 0), len(p.frame_start) - 1)
    return slice(int(p.frame_start[a]), int(p.frame_start[b]))


def agent_paths(p: Poses, rows: slice, k0: int, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agents present at every frame of the window: (agents, positions (A, frames, 2), yaw (A, frames))."""
    ag = p.agent[rows]
    fr = p.frame[rows] - k0
    counts = np.bincount(ag, minlength=len(p.ids))
    full = np.flatnonzero(counts == frames)
    if len(full) == 0:
        return full, np.zeros((0, frames, 2)), np.zeros((0, frames))
    slot = np.full(len(p.ids), -1)
    slot[full] = np.arange(len(full))
    sel = slot[ag] >= 0
    pos = np.zeros((len(full), frames, 2))
    yaw = np.zeros((len(full), frames))
    pos[slot[ag[sel]], fr[sel]] = p.xy[rows][sel]
    yaw[slot[ag[sel]], fr[sel]] = p.yaw[rows][sel]
    return full, pos, yaw


def pick_egos(
    p: Poses, k0: int, max_egos: int, separation: float, rng: np.random.Generator, min_travel: float = 15.0
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Cars present for the whole scene that drive at least ``min_travel`` m, kept ``separation`` m apart
    at every frame so that scenes of one time slot do not show the same traffic."""
    rows = window_rows(p, k0, SCENE_FRAMES)
    agents, pos, yaw = agent_paths(p, rows, k0, SCENE_FRAMES)
    if len(agents) == 0:
        return []
    is_car = np.array([p.vtypes[a].category == "vehicle.car" for a in agents], dtype=bool)
    travel = np.linalg.norm(np.diff(pos, axis=1), axis=2).sum(axis=1)
    steps = np.linalg.norm(np.diff(pos, axis=1), axis=2).max(axis=1)
    ok = np.flatnonzero(is_car & (travel >= min_travel) & (steps <= MAX_STEP_M))
    chosen: list[int] = []
    for i in rng.permutation(ok):
        if len(chosen) >= max_egos:
            break
        if chosen:
            d = np.linalg.norm(pos[chosen] - pos[i][None], axis=2).min()
            if d < separation:
                continue
        chosen.append(int(i))
    return [(int(agents[i]), pos[i], yaw[i]) for i in chosen]


def build_scene(
    p: Poses,
    k0: int,
    ego: tuple[int, np.ndarray, np.ndarray],
    radius: float,
    map_name: str,
    time_base_us: int,
    description: str,
) -> SceneRecord:
    """One scene: every agent within ``radius`` of the ego, one track per run of consecutive frames."""
    _, ego_pos, ego_yaw = ego
    rows = window_rows(p, k0, SCENE_FRAMES)
    fr = p.frame[rows] - k0
    xy = p.xy[rows]
    keep = np.linalg.norm(xy - ego_pos[fr], axis=1) <= radius
    ag = p.agent[rows][keep]
    fr = fr[keep]
    xy = xy[keep]
    yaw = p.yaw[rows][keep]
    order = np.lexsort((fr, ag))
    ag, fr, xy, yaw = ag[order], fr[order], xy[order], yaw[order]
    # a new track where the agent changes, a frame is skipped (it left the radius) or it jumps (teleport)
    brk = np.ones(len(ag), dtype=bool)
    if len(ag) > 1:
        jump = np.linalg.norm(np.diff(xy, axis=0), axis=1) > MAX_STEP_M
        brk[1:] = (ag[1:] != ag[:-1]) | (fr[1:] != fr[:-1] + 1) | jump
    starts = np.flatnonzero(brk)
    ends = np.r_[starts[1:], len(ag)]
    tracks: list[AgentTrack] = []
    runs: dict[int, int] = {}
    for s, e in zip(starts, ends, strict=True):
        a = int(ag[s])
        j = runs.get(a, 0)
        runs[a] = j + 1
        vt = p.vtypes[a]
        sumo_id = p.ids[a].replace("_", "-")
        tracks.append(
            AgentTrack(
                key=f"{sumo_id}-{j}",
                category=vt.category,
                size=(vt.width, vt.length, vt.height),
                first_frame=int(fr[s]),
                poses=np.column_stack([xy[s:e], yaw[s:e]]),
            )
        )
    frames = np.arange(SCENE_FRAMES)
    timestamps = time_base_us + (k0 + frames) * int(STEP_S * 1e6)
    return SceneRecord(
        name="",
        map_name=map_name,
        timestamps_us=timestamps.astype(np.int64),
        ego_poses=np.column_stack([ego_pos, ego_yaw]),
        agents=tracks,
        description=description,
    )


def time_base_us(map_index: int) -> int:
    """Each map's simulation clock starts on its own day, so timestamps never collide across maps."""
    return _EPOCH_US + map_index * 86_400 * 1_000_000
