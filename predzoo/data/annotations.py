"""Every sample annotation of a dataroot as flat numpy arrays, with the devkit's motion states.

``PredictHelper`` answers one (instance, sample) question at a time by walking ``prev`` links in
Python. Preparation asks tens of thousands of them per split, so the same quantities are computed here
once, vectorised over all annotations, with the devkit's exact definitions (``prediction/helper.py``):
speed and yaw rate from the previous annotation, acceleration from the previous speed, NaN when there is
no previous annotation or it is more than ``max_time_diff`` seconds old; and a target's future by the
helper's ``_iterate`` rule. Tests check both against the helper.

Lookups are numpy arrays (sorted keys, row ranges), not dicts of Python strings, so that the devkit's
tables can be released after indexing and forked workers share these pages without copying them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes

UNKNOWN, VEHICLE, PEDESTRIAN = 0, 1, 2
#: why an annotation's motion state (speed, acceleration, yaw rate) is undefined, in ``motion_gap``:
#: defined; the first (or, for acceleration, second) annotation of its track; the previous annotation is
#: more than ``max_time_diff`` old; a non-finite pose or time in the tables.
MOTION_OK, TRACK_START, TIME_GAP, NON_FINITE = 0, 1, 2, 3
MOTION_GAP_NAMES = {TRACK_START: "track_start", TIME_GAP: "time_gap", NON_FINITE: "non_finite"}
#: the devkit's slack on a time window (``nuscenes.prediction.helper.BUFFER``), seconds
BUFFER = 0.15


def quaternion_yaw_array(q: np.ndarray) -> np.ndarray:
    """Yaw of (M, 4) quaternions (w, x, y, z): the heading of the rotated x axis, as pyquaternion's."""
    w, x, y, z = q.T
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)  # exact for any norm


def angle_diff_array(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``nuscenes.eval.common.utils.angle_diff`` with period 2π, vectorised: a − b in [−π, π)."""
    d = np.mod(a - b + np.pi, 2 * np.pi) - np.pi
    return np.where(d > np.pi, d - 2 * np.pi, d)


def _motion_gaps(
    has_prev: np.ndarray,
    ok: np.ndarray,
    prev: np.ndarray,
    speed: np.ndarray,
    accel: np.ndarray,
    yaw_rate: np.ndarray,
) -> np.ndarray:
    """Why each row's motion state is undefined (see ``MOTION_GAP_NAMES``); ``MOTION_OK`` where it is not.

    Acceleration needs the previous speed too, so a row whose own speed is fine inherits its previous
    row's reason (the second annotation of a track is a track start for its acceleration).
    """
    own = np.where(
        ~has_prev,
        TRACK_START,
        np.where(~ok, TIME_GAP, np.where(np.isfinite(speed) & np.isfinite(yaw_rate), MOTION_OK, NON_FINITE)),
    ).astype(np.int8)
    inherited = np.where(own[prev] != MOTION_OK, own[prev], NON_FINITE).astype(np.int8)
    return np.where(own != MOTION_OK, own, np.where(np.isfinite(accel), MOTION_OK, inherited)).astype(np.int8)


def motion_states(
    xy: np.ndarray, yaw: np.ndarray, time: np.ndarray, prev: np.ndarray, max_time_diff: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Speed, acceleration, yaw rate and ``motion_gap`` of M states by ``PredictHelper``'s definitions.

    ``prev`` is each state's previous state of the same track (−1: none). Used for nuScenes annotations
    and for Argoverse 2 track states alike, so both datasets' motion features mean the same.
    """
    has_prev = prev >= 0
    p = np.where(has_prev, prev, 0)
    dt = np.where(has_prev, time - time[p], np.inf)
    ok = has_prev & (dt <= max_time_diff)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.where(ok, np.linalg.norm(xy - xy[p], axis=1) / dt, np.nan)
        yaw_rate = np.where(ok, angle_diff_array(yaw, yaw[p]) / dt, np.nan)
        accel = np.where(ok, (speed - speed[p]) / dt, np.nan)
    return speed, accel, yaw_rate, _motion_gaps(has_prev, ok, p, speed, accel, yaw_rate)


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


def motion_notes(valid: np.ndarray, gaps: np.ndarray) -> dict[str, int]:
    """Counts of one sample's history states, and of those filled with 0 by reason.

    :param valid: ``(1 + A, T)`` which history slots hold an annotation; row 0 is the target.
    :param gaps: ``(1 + A, T)`` :data:`MOTION_GAP_NAMES` code of each slot's annotation.
    :returns: ``target_states``, ``agent_states`` and ``{target,agent}_motion_filled_{reason}`` (only
        non-zero counts). ``track_start`` is expected in every dataset (the devkit has no speed for a
        track's first annotation); ``time_gap`` and ``non_finite`` point at holes or NaN in the tables.
    """
    notes = {"target_states": int(valid[0].sum()), "agent_states": int(valid[1:].sum())}
    for who, rows in (("target", slice(0, 1)), ("agent", slice(1, None))):
        filled = gaps[rows][valid[rows]]
        for code, name in MOTION_GAP_NAMES.items():
            count = int((filled == code).sum())
            if count:
                notes[f"{who}_motion_filled_{name}"] = count
    return notes
