"""Every sample annotation of a nuScenes dataroot as flat numpy arrays, with the devkit's motion states.

``PredictHelper`` answers one (instance, sample) question at a time by walking ``prev`` links in
Python. Preparation asks tens of thousands of them per split, so the same quantities are computed here
once, vectorised over all annotations, with the devkit's exact definitions
(:func:`predzoo.data.annotations.motion_states`), and a target's future by the helper's ``_iterate``
rule. Tests check both against the helper.

Lookups are numpy arrays (sorted keys, row ranges), not dicts of Python strings, so that the devkit's
tables can be released after indexing and forked workers share these pages without copying them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from predzoo.data.annotations import (
    BUFFER,
    PEDESTRIAN,
    UNKNOWN,
    VEHICLE,
    motion_states,
    quaternion_yaw_array,
)

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes


@dataclass
class AnnotationIndex:
    """Flat per-annotation arrays (M rows) and the lookups preparation needs."""

    xy: np.ndarray  # (M, 2) float64 global box centre
    yaw: np.ndarray  # (M,) float64
    time: np.ndarray  # (M,) float64 seconds
    prev: np.ndarray  # (M,) int64, −1 where there is none
    next: np.ndarray  # (M,) int64, −1 where there is none
    category: np.ndarray  # (M,) int8: UNKNOWN, VEHICLE, PEDESTRIAN
    speed: np.ndarray  # (M,) float64, NaN as the devkit
    accel: np.ndarray
    yaw_rate: np.ndarray
    motion_gap: np.ndarray  # (M,) int8: MOTION_OK, TRACK_START, TIME_GAP or NON_FINITE
    keys: np.ndarray  # (M,) bytes "instance_sample", sorted
    key_rows: np.ndarray  # (M,) row of each sorted key
    samples: np.ndarray  # (S,) bytes sample tokens, sorted
    sample_rows: np.ndarray  # (S + 1,) ranges into ``rows_by_sample``
    rows_by_sample: np.ndarray  # (M,) annotation rows grouped by sample
    sample_maps: np.ndarray  # (S,) index into ``map_names`` of each sorted sample
    map_names: list[str]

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
        nxt = np.array([row.get(a["next"], -1) for a in anns], np.int64)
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

        speed, accel, yaw_rate, motion_gap = motion_states(xy, yaw, time, prev, max_time_diff)

        keys = np.array([f"{a['instance_token']}_{a['sample_token']}" for a in anns], dtype=np.bytes_)
        key_order = np.argsort(keys, kind="stable")
        ann_samples = np.array([a["sample_token"] for a in anns], dtype=np.bytes_)
        samples = np.array(sorted(s["token"] for s in nusc.sample), dtype=np.bytes_)
        sample_of_row = np.searchsorted(samples, ann_samples)
        rows_by_sample = np.argsort(sample_of_row, kind="stable")
        sample_rows = np.searchsorted(sample_of_row[rows_by_sample], np.arange(samples.size + 1))
        scene_map = {sc["token"]: nusc.get("log", sc["log_token"])["location"] for sc in nusc.scene}
        map_names = sorted(set(scene_map.values()))
        map_of = {s["token"]: map_names.index(scene_map[s["scene_token"]]) for s in nusc.sample}
        sample_maps = np.array([map_of[t.decode()] for t in samples], np.int64)
        return cls(
            xy=xy,
            yaw=yaw,
            time=time,
            prev=prev,
            next=nxt,
            category=category,
            speed=speed,
            accel=accel,
            yaw_rate=yaw_rate,
            motion_gap=motion_gap,
            keys=keys[key_order],
            key_rows=key_order.astype(np.int64),
            samples=samples,
            sample_rows=sample_rows.astype(np.int64),
            rows_by_sample=rows_by_sample.astype(np.int64),
            sample_maps=sample_maps,
            map_names=map_names,
        )

    def row_of(self, instance: str, sample: str) -> int | None:
        """The annotation row of an (instance, sample) pair, or None."""
        key = f"{instance}_{sample}".encode()
        i = int(np.searchsorted(self.keys, key))
        return int(self.key_rows[i]) if i < self.keys.size and self.keys[i] == key else None

    def _sample_index(self, sample: str) -> int | None:
        key = sample.encode()
        i = int(np.searchsorted(self.samples, key))
        return i if i < self.samples.size and self.samples[i] == key else None

    def rows_of_sample(self, sample: str) -> np.ndarray:
        """Annotation rows of every agent annotated in ``sample``."""
        i = self._sample_index(sample)
        if i is None:
            return np.zeros(0, np.int64)
        return self.rows_by_sample[self.sample_rows[i] : self.sample_rows[i + 1]]

    def map_of_sample(self, sample: str) -> str | None:
        """The map (log location) of a sample, or None for an unknown sample."""
        i = self._sample_index(sample)
        return None if i is None else self.map_names[self.sample_maps[i]]

    def future_rows(self, row: int, seconds: float, frequency_hz: float = 2.0) -> np.ndarray:
        """The rows after ``row`` within ``seconds``, by the devkit's ``_iterate`` rule (at most
        ``frequency_hz · seconds`` annotations, each less than ``seconds + BUFFER`` after the start)."""
        out: list[int] = []
        start, cur = self.time[row], row
        while len(out) < int(frequency_hz * seconds):
            cur = int(self.next[cur])
            if cur < 0 or self.time[cur] - start >= seconds + BUFFER:
                break
            out.append(cur)
        return np.asarray(out, np.int64)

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
