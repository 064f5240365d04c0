"""Every sample annotation of a dataroot as flat numpy arrays, with the devkit's motion states.

``PredictHelper`` answers one (instance, sample) question at a time by walking ``prev`` links in
Python. Preparation asks tens of thousands of them per split, so the same quantities are computed here
once, vectorised over all annotations, with the devkit's exact definitions (``prediction/helper.py``):
speed and yaw rate from the previous annotation, acceleration from the previous speed, NaN when there is
no previous annotation or it is more than ``max_time_diff`` seconds old. A test checks them against the
helper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from nuscenes.nuscenes import NuScenes

UNKNOWN, VEHICLE, PEDESTRIAN = 0, 1, 2


def quaternion_yaw_array(q: np.ndarray) -> np.ndarray:
    """Yaw of (M, 4) quaternions (w, x, y, z): the heading of the rotated x axis, as pyquaternion's."""
    w, x, y, z = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def angle_diff_array(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``nuscenes.eval.common.utils.angle_diff`` with period 2π, vectorised: a − b in [−π, π)."""
    d = np.mod(a - b + np.pi, 2 * np.pi) - np.pi
    return np.where(d > np.pi, d - 2 * np.pi, d)


@dataclass
class AnnotationIndex:
    """Flat per-annotation arrays (M rows) and the lookups preparation needs."""

    xy: np.ndarray  # (M, 2) float64 global box centre
    yaw: np.ndarray  # (M,) float64
    time: np.ndarray  # (M,) float64 seconds
    prev: np.ndarray  # (M,) int64, −1 where there is none
    category: np.ndarray  # (M,) int8: UNKNOWN, VEHICLE, PEDESTRIAN
    speed: np.ndarray  # (M,) float64, NaN as the devkit
    accel: np.ndarray
    yaw_rate: np.ndarray
    by_sample: dict[str, np.ndarray]  # sample token → annotation rows
    by_key: dict[tuple[str, str], int]  # (instance, sample) → row
    map_of_sample: dict[str, str]  # sample token → map name (log location)

    @classmethod
    def build(
        cls,
        nusc: NuScenes,
        max_time_diff: float = 1.5,
        vehicle_prefix: str = "vehicle",
        pedestrian_prefix: str = "human.pedestrian",
    ) -> AnnotationIndex:
        anns = nusc.sample_annotation
        m = len(anns)
        row = {a["token"]: i for i, a in enumerate(anns)}
        sample_time = {s["token"]: s["timestamp"] * 1e-6 for s in nusc.sample}
        xy = np.array([a["translation"][:2] for a in anns], np.float64).reshape(m, 2)
        quat = np.array([a["rotation"] for a in anns], np.float64).reshape(m, 4)
        time = np.array([sample_time[a["sample_token"]] for a in anns], np.float64)
        prev = np.array([row.get(a["prev"], -1) for a in anns], np.int64)
        names = [a["category_name"] for a in anns]
        category = np.array(
            [
                VEHICLE
                if n.startswith(vehicle_prefix)
                else PEDESTRIAN
                if n.startswith(pedestrian_prefix)
                else UNKNOWN
                for n in names
            ],
            np.int8,
        )
        yaw = quaternion_yaw_array(quat) if m else np.zeros(0)

        has_prev = prev >= 0
        p = np.where(has_prev, prev, 0)
        dt = np.where(has_prev, time - time[p], np.inf)
        ok = has_prev & (dt <= max_time_diff)
        with np.errstate(divide="ignore", invalid="ignore"):
            speed = np.where(ok, np.linalg.norm(xy - xy[p], axis=1) / dt, np.nan)
            yaw_rate = np.where(ok, angle_diff_array(yaw, yaw[p]) / dt, np.nan)
            accel = np.where(ok, (speed - speed[p]) / dt, np.nan)

        by_sample: dict[str, list[int]] = {}
        by_key: dict[tuple[str, str], int] = {}
        for i, a in enumerate(anns):
            by_sample.setdefault(a["sample_token"], []).append(i)
            by_key[(a["instance_token"], a["sample_token"])] = i
        scene_map = {sc["token"]: nusc.get("log", sc["log_token"])["location"] for sc in nusc.scene}
        map_of_sample = {s["token"]: scene_map[s["scene_token"]] for s in nusc.sample}
        return cls(
            xy=xy,
            yaw=yaw,
            time=time,
            prev=prev,
            category=category,
            speed=speed,
            accel=accel,
            yaw_rate=yaw_rate,
            by_sample={k: np.asarray(v, np.int64) for k, v in by_sample.items()},
            by_key=by_key,
            map_of_sample=map_of_sample,
        )

    def history_rows(self, rows: np.ndarray, steps: int, frequency_hz: float) -> np.ndarray:
        """(len(rows), steps) annotation rows of each track's past, oldest first, −1 where missing.

        A past annotation goes into the slot of its time offset from the present, so a gap in a
        track leaves an empty slot instead of shifting the history.
        """
        out = np.full((rows.shape[0], steps), -1, np.int64)
        out[:, -1] = rows
        now = self.time[rows]
        cur = rows.copy()
        for _ in range(steps - 1):
            cur = np.where(cur >= 0, self.prev[np.maximum(cur, 0)], -1)
            cur = np.where(cur >= 0, cur, -1)
            slot = steps - 1 - np.rint((now - self.time[np.maximum(cur, 0)]) * frequency_hz).astype(np.int64)
            valid = (cur >= 0) & (slot >= 0) & (slot < steps - 1)
            out[np.flatnonzero(valid), slot[valid]] = cur[valid]
        return out
