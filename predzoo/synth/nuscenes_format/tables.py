"""The 13 tables of a nuScenes-format dataroot, the prediction split file, and ``write_dataroot``, which
checks every record and writes them with the maps.

The ego track is stored the way real nuScenes stores it: one ``LIDAR_TOP`` key-frame ``sample_data`` per
sample pointing at an ``ego_pose`` (the point-cloud files themselves are not written). Every scene gets
its own log, whose location is its map's name.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import shapely

from predzoo.synth.nuscenes_format.map_json import _build_map_json, _write_basemap
from predzoo.synth.nuscenes_format.records import (
    ATTRIBUTES,
    CATEGORIES,
    MAP_HASHES,
    MAP_SIZES,
    MOVING_SPEED,
    POSITION_DECIMALS,
    ROTATION_DECIMALS,
    VISIBILITIES,
    AgentTrack,
    MapLayers,
    SceneRecord,
    _check_in_box,
    _check_unique,
    _token_prefix,
    attribute_token,
    category_token,
    instance_token,
    make_token,
    sample_token,
    scene_token,
)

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

_ATTRIBUTE_TOKENS = {a: attribute_token(a) for a in ATTRIBUTES}
_LIDAR_SENSOR = make_token("sensor", "LIDAR_TOP")
_LIDAR_CALIBRATION = make_token("calibrated_sensor", "LIDAR_TOP")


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
    _check_destination(root, version)
    if not maps:
        raise ValueError("at least one map is needed (the devkit indexes map records unconditionally)")
    _check_unique((m.name for m in maps), "map name")
    _check_unique((s.name for s in scenes), "scene name")
    map_jsons = [_build_map_json(m) for m in maps]
    map_names = {m.name for m in maps}
    checked = [_check_scene(s, map_names) for s in scenes]
    prediction_scenes = _prediction_scenes(scenes, prediction_targets)
    tables = _build_tables(maps, scenes, checked)

    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    try:
        _write_files(tmp, version, tables, maps, map_jsons, prediction_scenes)
        _move_into_place(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root / version


def _check_destination(root: Path, version: str) -> None:
    if not version or "/" in version or version in (".", ".."):
        raise ValueError(f"invalid version {version!r}")
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(f"{root} exists and is not an empty directory; remove it first")


def _prediction_scenes(
    scenes: Sequence[SceneRecord], prediction_targets: dict[str, list[tuple[str, int]]] | None
) -> dict[str, list[str]]:
    """``prediction_scenes.json``: each scene's targets as ``<instance>_<sample>``, each checked to exist."""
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
    return prediction_scenes


def _build_tables(
    maps: Sequence[MapLayers], scenes: Sequence[SceneRecord], checked: Sequence[tuple[np.ndarray, np.ndarray]]
) -> dict[str, list]:
    """Every table's records: the fixed ones, each scene's, and one map record per map."""
    tables: dict[str, list] = {t: [] for t in TABLES}
    tables.update(_fixed_tables())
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
    return tables


def _fixed_tables() -> dict[str, list[dict]]:
    """The tables that do not depend on the scenes: categories, attributes, visibilities, the one sensor."""
    return {
        "category": [
            {"token": category_token(c), "name": c, "description": f"nuScenes category {c}"}
            for c in CATEGORIES
        ],
        "attribute": [
            {"token": attribute_token(a), "name": a, "description": f"nuScenes attribute {a}"}
            for a in ATTRIBUTES
        ],
        "visibility": [{"token": t, "level": lvl, "description": d} for t, lvl, d in VISIBILITIES],
        "sensor": [{"token": _LIDAR_SENSOR, "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [
            {
                "token": _LIDAR_CALIBRATION,
                "sensor_token": _LIDAR_SENSOR,
                "translation": [0.0, 0.0, 1.84],
                "rotation": [1.0, 0.0, 0.0, 0.0],
                "camera_intrinsic": [],
            }
        ],
    }


def _write_files(
    folder: Path,
    version: str,
    tables: dict[str, list],
    maps: Sequence[MapLayers],
    map_jsons: Sequence[tuple[dict, list[shapely.Polygon]]],
    prediction_scenes: dict[str, list[str]],
) -> None:
    """Write the whole dataroot into ``folder``."""
    (folder / version).mkdir()
    for table in TABLES:
        _dump(folder / version / f"{table}.json", tables[table])
    (folder / "maps" / "expansion").mkdir(parents=True)
    (folder / "maps" / "prediction").mkdir()
    for m, (obj, drivable) in zip(maps, map_jsons, strict=True):
        _dump(folder / "maps" / "expansion" / f"{m.name}.json", obj)
        _write_basemap(folder / "maps" / f"{MAP_HASHES[m.name]}.png", drivable)
    map_names = {m.name for m in maps}
    for other in sorted(set(MAP_SIZES) - map_names):  # the devkit's load_all_maps opens all four
        _dump(folder / "maps" / "expansion" / f"{other}.json", _build_map_json(MapLayers(other, []))[0])
    _dump(folder / "maps" / "prediction" / "prediction_scenes.json", prediction_scenes)


def _move_into_place(tmp: Path, root: Path) -> None:
    tmp.chmod(0o755)  # mkdtemp makes it 0700
    try:
        os.replace(tmp, root)  # atomic; replaces an empty directory, refuses one with entries
    except OSError as err:
        raise FileExistsError(f"{root} appeared while writing (another writer?); nothing replaced") from err


def _dump(path: Path, obj: object) -> None:
    path.write_text(json.dumps(obj))


# ------------------------------------------------------------------------------------------- scenes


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
    """Append one scene's records to ``tables``: its log, scene, samples, ego track and agents."""
    samples = [sample_token(scene.name, i) for i in range(ts.size)]
    log_tok = make_token("log", scene.name)
    _log_and_scene(scene, ts, samples, log_tok, tables)
    ts_list = ts.tolist()
    _sample_records(scene.name, samples, ts_list, tables)
    _ego_track(scene.name, samples, ts_list, ego, tables)
    times_s = (ts - ts[0]) / 1e6
    for agent in scene.agents:
        _agent_track(scene.name, agent, samples, times_s, tables)


def _log_and_scene(
    scene: SceneRecord, ts: np.ndarray, samples: list[str], log_tok: str, tables: dict[str, list]
) -> None:
    name = scene.name
    date = datetime.fromtimestamp(int(ts[0]) / 1e6, tz=UTC).strftime("%Y-%m-%d")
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
            "token": scene_token(name),
            "log_token": log_tok,
            "nbr_samples": ts.size,
            "first_sample_token": samples[0],
            "last_sample_token": samples[-1],
            "name": name,
            "description": scene.description,
        }
    )


def _sample_records(name: str, samples: list[str], ts_list: list[int], tables: dict[str, list]) -> None:
    s_tok = scene_token(name)
    n = len(samples)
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


def _ego_track(
    name: str, samples: list[str], ts_list: list[int], ego: np.ndarray, tables: dict[str, list]
) -> None:
    """The ego poses, each behind a ``LIDAR_TOP`` key-frame ``sample_data`` as in real nuScenes."""
    n = len(samples)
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


def _agent_track(
    name: str, agent: AgentTrack, samples: list[str], times_s: np.ndarray, tables: dict[str, list]
) -> None:
    """One agent's instance and its annotations, one per sample of its track."""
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


# -------------------------------------------------------------------------------- prediction targets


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
