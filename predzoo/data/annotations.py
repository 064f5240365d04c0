"""Motion states by the nuScenes devkit's definitions (``prediction/helper.py``), vectorised over tracks:
speed and yaw rate from the previous annotation, acceleration from the previous speed, NaN (with the
reason in ``motion_gap``) when there is no previous annotation or it is more than ``max_time_diff``
seconds old. Every dataset plugin uses them, so that the features mean the same everywhere; the
nuScenes plugin's annotation index applies them to every annotation of a dataroot.
"""

from __future__ import annotations

import numpy as np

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
