"""Realism figures of a nuScenes-format dataroot, read back through the devkit as a model would read it.

- Vehicles on the road: the share of vehicle annotation positions inside the map's drivable area
  (the drivable polygons from ``NuScenesMap.extract_polygon``, tested vectorised with shapely).
- The manoeuvre mix of the prediction samples over their 6 s future, from
  ``PredictHelper.get_future_for_agent(..., in_agent_frame=True)`` (the target heads along +y, its right is
  +x): a turn when the heading changes by more than ``TURN_DEG``; a lane change when the heading ends
  within ``LANE_CHANGE_MAX_DEG`` of the start but the path ends ``LANE_CHANGE_M`` or more to the side;
  stopping when a moving target comes to a standstill, starting when a standing one drives off;
  straight otherwise.
- Ground-truth traversals, built by predzoo's adapter: the share found, the share that start at a start
  node (where sampled traversals begin) and the share with one ground-truth out-edge per visited node.
- Pedestrians, and the sample count of every prediction split.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import shapely

if TYPE_CHECKING:
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

SPLITS = ("train", "train_val", "val")
MANOEUVRES = ("straight", "left_turn", "right_turn", "lane_change", "stop_or_start")
TURN_DEG = 35.0
LANE_CHANGE_MAX_DEG = 12.0
LANE_CHANGE_M = 2.0  # more than half a 3.2 m lane
LANE_CHANGE_MAX_M = 8.0
STOPPED_MPS = 0.5
MOVING_MPS = 2.0
THRESHOLDS = {"vehicles_on_drivable": 0.99, "traversal_found": 0.95}


def classify_manoeuvre(future_xy: np.ndarray, dyaw: float, v0: float, dt: float = 0.5) -> tuple[str, str]:
    """(class, detail) of one future in the agent frame; ``detail`` splits stop_or_start into both."""
    path = np.vstack([np.zeros((1, 2)), future_xy])
    speeds = np.linalg.norm(np.diff(path, axis=0), axis=1) / dt
    v_start = v0 if math.isfinite(v0) else float(speeds[0])
    v_end = float(speeds[-2:].mean())
    deg = math.degrees(dyaw)
    lateral = float(future_xy[-1, 0])
    if deg > TURN_DEG:
        return "left_turn", "left_turn"
    if deg < -TURN_DEG:
        return "right_turn", "right_turn"
    if abs(deg) < LANE_CHANGE_MAX_DEG and LANE_CHANGE_M <= abs(lateral) <= LANE_CHANGE_MAX_M:
        return "lane_change", "lane_change"
    if v_start > MOVING_MPS and speeds.min() < STOPPED_MPS:
        return "stop_or_start", "stopping"
    if v_start < STOPPED_MPS * 2 and v_end > MOVING_MPS:
        return "stop_or_start", "starting"
    return "straight", "straight"


def _yaw(rotation: list[float]) -> float:
    w, x, y, z = rotation
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def realism_report(dataroot: str | Path, version: str = "v1.0-trainval", max_samples: int = 5000) -> dict:
    """Figures for the docs and the tests; ``max_samples`` caps the manoeuvre count (evenly strided)."""
    from nuscenes import NuScenes
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.prediction import PredictHelper

    dataroot = str(dataroot)
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    anns = _count_annotations(nusc)
    on_drivable, share_on_drivable = _vehicles_on_drivable(dataroot, anns.vehicles_by_map)

    split_tokens = {s: get_prediction_challenge_split(s, dataroot=dataroot) for s in SPLITS}
    scenes_of = {}
    for split, tokens in split_tokens.items():
        scenes_of[split] = len({nusc.get("sample", t.split("_")[1])["scene_token"] for t in tokens})
    every = [t for s in SPLITS for t in split_tokens[s]]
    stride = max(1, math.ceil(len(every) / max_samples)) if every else 1
    mix, detail = _manoeuvre_mix(PredictHelper(nusc), every[::stride])
    n_mix = sum(mix.values())
    built, found, at_start, one_out = _traversal_counts(dataroot, version, every[::stride])

    ped_ann = sum(v for k, v in anns.categories.items() if k.startswith("human.pedestrian"))
    report = {
        "dataroot": dataroot,
        "version": version,
        "scenes": len(nusc.scene),
        "samples": len(nusc.sample),
        "annotations": len(nusc.sample_annotation),
        "categories": dict(sorted(anns.categories.items())),
        "vehicles_on_drivable": share_on_drivable,
        "vehicles_on_drivable_per_map": on_drivable,
        "prediction_samples": {s: len(t) for s, t in split_tokens.items()},
        "prediction_scenes": scenes_of,
        "manoeuvres_counted": n_mix,
        "manoeuvres": {m: mix[m] / n_mix if n_mix else 0.0 for m in MANOEUVRES},
        "manoeuvre_counts": {**{m: mix[m] for m in MANOEUVRES}, "stopping": detail["stopping"],
                             "starting": detail["starting"]},
        "traversal_found": found / built if built else float("nan"),
        "traversal_samples": built,
        "traversal_starts_at_start_node": at_start / found if found else float("nan"),
        "traversal_one_out_edge_per_node": one_out / built if built else float("nan"),
        "pedestrian_annotations": ped_ann,
        "pedestrian_instances": len(anns.pedestrian_instances),
        "samples_with_pedestrians": (
            len(anns.samples_with_pedestrians) / len(nusc.sample) if nusc.sample else 0.0
        ),
    }  # fmt: skip
    report["checks"] = {
        "vehicles_on_drivable>=0.99": report["vehicles_on_drivable"] >= THRESHOLDS["vehicles_on_drivable"],
        "every_manoeuvre_present": all(mix[m] > 0 for m in MANOEUVRES),
        "traversal_found>=0.95": report["traversal_found"] >= THRESHOLDS["traversal_found"],
        "traversal_one_out_edge_per_node": report["traversal_one_out_edge_per_node"] == 1.0,
        "pedestrians_present": ped_ann > 0,
        "splits_non_empty": all(len(t) > 0 for t in split_tokens.values()),
    }
    return report


@dataclass
class _Annotations:
    """What one pass over the annotations gathers."""

    vehicles_by_map: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    categories: Counter[str] = field(default_factory=Counter)
    pedestrian_instances: set[str] = field(default_factory=set)
    samples_with_pedestrians: set[str] = field(default_factory=set)


def _count_annotations(nusc: NuScenes) -> _Annotations:
    """Annotations per category, vehicle positions per map, and which tracks and samples have pedestrians."""
    location_of_scene = {s["token"]: nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    location_of_sample = {s["token"]: location_of_scene[s["scene_token"]] for s in nusc.sample}
    out = _Annotations()
    for ann in nusc.sample_annotation:
        cat = ann["category_name"]
        out.categories[cat] += 1
        if cat.startswith("vehicle"):
            location = location_of_sample[ann["sample_token"]]
            out.vehicles_by_map.setdefault(location, []).append(ann["translation"][:2])
        elif cat.startswith("human.pedestrian"):
            out.pedestrian_instances.add(ann["instance_token"])
            out.samples_with_pedestrians.add(ann["sample_token"])
    return out


def _vehicles_on_drivable(
    dataroot: str, by_map: dict[str, list[tuple[float, float]]]
) -> tuple[dict[str, float], float]:
    """The share of vehicle positions inside the drivable area, per map and over all of them."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    on_drivable: dict[str, float] = {}
    total_on, total = 0, 0
    for map_name in sorted(by_map):
        nmap = NuScenesMap(dataroot=dataroot, map_name=map_name)
        polys = [nmap.extract_polygon(tok) for rec in nmap.drivable_area for tok in rec["polygon_tokens"]]
        area = shapely.unary_union(polys)
        shapely.prepare(area)
        xy = np.asarray(by_map[map_name], dtype=np.float64)
        inside = shapely.intersects_xy(area, xy[:, 0], xy[:, 1])
        on_drivable[map_name] = float(inside.mean())
        total_on += int(inside.sum())
        total += len(xy)
    return on_drivable, total_on / total if total else float("nan")


def _manoeuvre_mix(helper: PredictHelper, tokens: list[str]) -> tuple[Counter[str], Counter[str]]:
    """The manoeuvre classes of the prediction targets' 6 s futures, and the same with stop_or_start split."""
    mix: Counter[str] = Counter()
    detail: Counter[str] = Counter()
    for token in tokens:
        inst, sample = token.split("_")
        fut = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=True)
        if len(fut) < 2:
            continue
        recs = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=True, just_xy=False)
        ann = helper.get_sample_annotation(inst, sample)
        dyaw = _yaw(recs[-1]["rotation"]) - _yaw(ann["rotation"])
        dyaw = math.atan2(math.sin(dyaw), math.cos(dyaw))
        v0 = helper.get_velocity_for_agent(inst, sample)
        cls, det = classify_manoeuvre(np.asarray(fut), dyaw, float(v0))
        mix[cls] += 1
        detail[det] += 1
    return mix, detail


def _traversal_counts(dataroot: str, version: str, tokens: list[str]) -> tuple[int, int, int, int]:
    """Of the targets predzoo's adapter builds (the path training uses): how many were built, how many
    have a ground-truth traversal, how many of those start at a start node, and how many take one
    out-edge per visited node."""
    from predzoo.data.adapter import DEFAULT_DATASET
    from predzoo.data.scene import SkipSample
    from predzoo.registry import open_dataset

    adapter = open_dataset(DEFAULT_DATASET, dataroot, version=version)
    built = found = at_start = one_out = 0
    for token in tokens:
        try:
            sample, _ = adapter.build(token)
        except SkipSample:
            continue
        built += 1
        seq, gt = sample.gt_node_seq, sample.gt_edges
        found += seq.size > 0
        # sampled traversals begin at a start node: a ground truth that does not supervises a choice
        # that sampling never makes
        at_start += seq.size > 0 and bool(np.isin(seq[0], sample.start_nodes))
        one_out += np.unique(gt[:, 0]).size == gt.shape[0] if gt.size else True
    return built, found, at_start, one_out


def format_report(report: dict) -> str:
    """A short human-readable rendering of :func:`realism_report`."""
    lines = [
        f"dataroot {report['dataroot']} ({report['version']}): {report['scenes']} scenes, "
        f"{report['samples']} samples, {report['annotations']} annotations",
        "prediction samples: "
        + ", ".join(
            f"{s} {report['prediction_samples'][s]} ({report['prediction_scenes'][s]} scenes)" for s in SPLITS
        ),
        f"vehicle positions on the drivable area: {report['vehicles_on_drivable']:.4%} "
        + "("
        + ", ".join(f"{m} {v:.4%}" for m, v in report["vehicles_on_drivable_per_map"].items())
        + ")",
        f"manoeuvres over the 6 s future (n={report['manoeuvres_counted']}): "
        + ", ".join(f"{m} {v:.1%}" for m, v in report["manoeuvres"].items())
        + f" [stopping {report['manoeuvre_counts']['stopping']}, starting {report['manoeuvre_counts']['starting']}]",
        f"ground-truth traversal found for {report['traversal_found']:.2%} of {report['traversal_samples']} targets, "
        f"starting at a start node in {report['traversal_starts_at_start_node']:.2%}, "
        f"one out-edge per node in {report['traversal_one_out_edge_per_node']:.2%}",
        f"pedestrians: {report['pedestrian_annotations']} annotations, {report['pedestrian_instances']} tracks, "
        f"in {report['samples_with_pedestrians']:.1%} of samples",
        "checks: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in report["checks"].items()),
    ]
    return "\n".join(lines)
